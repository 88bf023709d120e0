"""Evaluates a trained ILVM: flags -> `ilvm_jax.eval_lib.evaluate`.

    python evaluate.py --config configs/default.py --workdir runs/default
    python evaluate.py --config configs/default.py --workdir runs/default \\
        --config.eval.num_samples=1000 --config.eval.data_dir=DIR --config.eval.split=all
    python evaluate.py --config configs/test.py --workdir /tmp/ilvm_test --config.eval.use_gt_boxes=True

Restores the latest checkpoint of WORKDIR/checkpoints, evaluates `eval.split` (default the
test split of `data.data_dir`, or of `eval.data_dir`), writes WORKDIR/eval/metrics.json and
the figures WORKDIR/eval/*.png, and prints the metrics table. A missing or unreadable
checkpoint, a data directory without scenes, a bad scene file and a config that does not
match the checkpoint each end the run with one line `evaluate.py: error: <what>, <where>`
and exit status 2 (`--verbosity=1`: with the traceback).
"""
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
  from ilvm_jax import eval_lib, train_lib
  train_lib.setup_compilation_cache(FLAGS.config.train.compilation_cache_dir)
  eval_lib.evaluate(FLAGS.config, FLAGS.workdir)


if __name__ == "__main__":
  app.run(cli.absl_main(main, "evaluate.py"), flags_parser=cli.parse_flags)
