"""The long recipe: the many-network data and the default model, trained 4x longer.

    python train.py --config configs/long.py --workdir runs/long
    python evaluate.py --config configs/long.py --workdir runs/long              # test
    python evaluate.py --config configs/long.py --workdir runs/long --config.eval.split=val

8000 steps of batch 2 instead of the main job's 2000: 16 000 scene visits, 13-14 epochs of
the 1 190-scene many-network dataset (configs/many_networks.py) instead of 3-4. The KL
schedule keeps its shape relative to the run: the cycles and their warm-up are 4x longer
(cycle 1200 steps, cyclic warm-up over the first 4800). About 2 hours at the default's
0.85 s per step on a 2-core host with a ~250 GFLOP/s matmul peak, resumable: a killed run
restarts from its newest checkpoint (every 500 steps) with the same command.
"""
from configs import many_networks

STEPS_FACTOR = 4


def get_config():
  c = many_networks.get_config()
  t = c.train
  t.num_steps = 2000 * STEPS_FACTOR
  t.beta_cycle_steps = 300 * STEPS_FACTOR
  t.beta_warmup_steps = 1200 * STEPS_FACTOR
  t.keep_checkpoints = 3
  return c
