"""Benchmarks: `python -m ilvm_jax.bench NAME [args]` runs `ilvm_jax.bench.NAME.main()`.

Each benchmark prints a human-readable table and, as its last line, one JSON object.
"""
