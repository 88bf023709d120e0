"""`python -m ilvm_jax.bench NAME [args...]`: dispatches to `ilvm_jax.bench.NAME.main()`.

The remaining arguments are left in `sys.argv[1:]` for the benchmark's own argparse.
"""
import importlib
import pkgutil
import sys

import ilvm_jax.bench as _pkg


def _available():
  return sorted(m.name for m in pkgutil.iter_modules(_pkg.__path__) if not m.name.startswith("_"))


def main() -> None:
  names = _available()
  if len(sys.argv) < 2 or sys.argv[1] in ("-h", "--help"):
    print(f"usage: python -m ilvm_jax.bench NAME [args]; NAME one of {names}")
    sys.exit(0 if len(sys.argv) >= 2 else 2)
  name = sys.argv[1]
  if name not in names:
    print(f"ilvm_jax.bench: unknown benchmark {name!r}; available: {names}", file=sys.stderr)
    sys.exit(2)
  module = importlib.import_module(f"ilvm_jax.bench.{name}")
  sys.argv = [f"python -m ilvm_jax.bench {name}"] + sys.argv[2:]
  module.main()


if __name__ == "__main__":
  main()
