"""`python -m ilvm_jax.bench NAME [args...]`: dispatches to `ilvm_jax.bench.NAME.main()`.

The remaining arguments are left in `sys.argv[1:]` for the benchmark's own argparse.
"""
import importlib
import pkgutil
import sys

import ilvm_jax.bench as _pkg
from ilvm_jax import cli


def _available():
  return sorted(m.name for m in pkgutil.iter_modules(_pkg.__path__) if not m.name.startswith("_"))


def main() -> None:
  names = _available()
  if len(sys.argv) < 2 or sys.argv[1] in ("-h", "--help"):
    print(f"usage: python -m ilvm_jax.bench NAME [args]; NAME one of {names}")
    sys.exit(0 if len(sys.argv) >= 2 else 2)
  name = sys.argv[1]
  cli.set_prog(f"ilvm_jax.bench {name}" if name in names else "ilvm_jax.bench")
  if name not in names:
    print(cli.format_line("error", f"unknown benchmark {name!r}; available: {names}",
                          "command line"), file=sys.stderr)
    sys.exit(cli.EXIT_ERROR)
  module = importlib.import_module(f"ilvm_jax.bench.{name}")
  sys.argv = [f"ilvm_jax.bench {name}"] + sys.argv[2:]
  cli.run(module.main, debug=cli._debug_requested(sys.argv[1:]))


if __name__ == "__main__":
  main()
