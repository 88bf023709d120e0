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
import sys

from absl import app, flags, logging
from ml_collections import config_flags

from ilvm_jax import cli

config_flags.DEFINE_config_file("config", "configs/default.py",
                                "Configuration file (a get_config() module), the one trained.",
                                lock_config=True)
flags.DEFINE_string("workdir", "runs/default", "Training directory (holds checkpoints/).")
FLAGS = flags.FLAGS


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
  app.run(main, flags_parser=cli.parse_flags)
