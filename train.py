"""Trains ILVM: flags -> `ilvm_jax.train_loop.train_and_evaluate`.

    python train.py                                  # configs/default.py into runs/default
    python train.py --config configs/test.py --workdir /tmp/ilvm_test
    python train.py --config configs/default.py --config.train.batch_size=8 --workdir runs/b8

A killed run resumes from the latest checkpoint in WORKDIR/checkpoints when restarted with the
same command. `--config.train.distributed=True` initialises multi-host JAX first. Bad input
(an unknown config key, a value of the wrong type, a bad scene file, a busy workdir, no
readable checkpoint) ends with one line `train.py: error: <what>, <where>` and exit status 2;
`--verbosity=1` shows the traceback.
"""
from absl import app, flags, logging
from ml_collections import config_flags

from ilvm_jax import cli

config_flags.DEFINE_config_file("config", "configs/default.py",
                                "Training configuration file (a get_config() module).",
                                lock_config=True)
flags.DEFINE_string("workdir", "runs/default", "Directory for checkpoints and metrics.jsonl.")
FLAGS = flags.FLAGS


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if not FLAGS["verbosity"].present:  # orbax logs every checkpoint at INFO: default WARNING
    logging.set_verbosity(logging.WARNING)
  from ilvm_jax import train_lib, train_loop
  train_lib.setup_compilation_cache(FLAGS.config.train.compilation_cache_dir)
  train_loop.train_and_evaluate(FLAGS.config, FLAGS.workdir)


if __name__ == "__main__":
  app.run(cli.absl_main(main, "train.py"), flags_parser=cli.parse_flags)
