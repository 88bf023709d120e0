r"""Runs an experiment suite (see `ilvm_jax.experiments`):

    python -m ilvm_jax.experiments --suite table1|ablations|beta|planning|all --workdir W \
        [--config configs/default.py] [--config.train.num_steps=600 ...]
"""
import sys

from ilvm_jax.experiments.runner import main

if __name__ == "__main__":
  sys.exit(main())
