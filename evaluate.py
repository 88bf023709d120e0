"""Evaluates a trained ILVM: flags -> `ilvm_jax.eval_lib.evaluate`.

    python evaluate.py --config configs/default.py --workdir runs/default
    python evaluate.py --config configs/default.py --workdir runs/default \\
        --config.eval.num_samples=1000 --config.eval.data_dir=DIR --config.eval.split=all
    python evaluate.py --config configs/test.py --workdir /tmp/ilvm_test --config.eval.use_gt_boxes=True

Restores the latest checkpoint of WORKDIR/checkpoints, evaluates `eval.split` (default the
test split of `data.data_dir`, or of `eval.data_dir`), writes WORKDIR/eval/metrics.json and
the figures WORKDIR/eval/*.png, and prints the metrics table. A missing checkpoint, a data
directory without scenes and a config that does not match the checkpoint each end the run
with one line naming the problem.
"""
import re
import sys

from absl import app, flags, logging
from ml_collections import config_flags

config_flags.DEFINE_config_file("config", "configs/default.py",
                                "Configuration file (a get_config() module), the one trained.",
                                lock_config=True)
flags.DEFINE_string("workdir", "runs/default", "Training directory (holds checkpoints/).")
FLAGS = flags.FLAGS


def parse_flags(argv):
  """absl parsing; an unknown `--config.` key exits with one line naming it (as train.py)."""
  try:
    return FLAGS(argv)
  except (AttributeError, KeyError) as err:
    found = re.search(r"[A-Za-z_]\w*", str(err))
    name = found.group(0) if found else str(err)
    keys = [a[2:].split("=")[0] for a in argv[1:] if a.startswith("--config.")]
    hit = [k for k in keys if name in k.split(".")] or keys
    sys.exit(f"FATAL Flags parsing error: unknown config key {', '.join(map(repr, hit))} "
             f"({name!r} is not in the config)")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  logging.set_verbosity(logging.WARNING)  # orbax logs every restore at INFO
  from ilvm_jax import eval_lib
  from ilvm_jax.types import ValidationError
  try:
    eval_lib.evaluate(FLAGS.config, FLAGS.workdir)
  except (FileNotFoundError, ValidationError, eval_lib.CheckpointMismatchError) as err:
    sys.exit(f"evaluate.py: {type(err).__name__}: {err}")


if __name__ == "__main__":
  app.run(main, flags_parser=parse_flags)
