"""Constants shared by the test modules."""
import os

# A persistent compilation cache kept across test sessions (entries are keyed by the
# program, jax version and flags, so stale ones are never used): repeated runs skip nearly
# all XLA compilation. Override with ILVM_TEST_JAX_CACHE.
JAX_CACHE = os.path.expanduser(os.environ.get("ILVM_TEST_JAX_CACHE",
                                              "~/.cache/ilvm_jax/jax_cache_tests"))
