"""Shared command-line plumbing of train.py, evaluate.py and `python -m ilvm_jax.experiments`."""
import re
import sys

from absl import flags


def parse_flags(argv):
  """absl flag parsing; an unknown `--config.` key exits with one line naming it.

  Use as `app.run(main, flags_parser=cli.parse_flags)` after defining the flags.
  """
  try:
    return flags.FLAGS(argv)
  except (AttributeError, KeyError) as err:
    found = re.search(r"[A-Za-z_]\w*", str(err))
    name = found.group(0) if found else str(err)
    keys = [a[2:].split("=")[0] for a in argv[1:] if a.startswith("--config.")]
    hit = [k for k in keys if name in k.split(".")] or keys
    sys.exit(f"FATAL Flags parsing error: unknown config key {', '.join(map(repr, hit))} "
             f"({name!r} is not in the config)")
