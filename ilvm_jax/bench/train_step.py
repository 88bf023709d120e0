"""Training-step throughput: `python -m ilvm_jax.bench train_step [--config default] [--steps 10]`.

Times the jitted, donated train step (`train_lib.make_train_step`) of the chosen config on a
batch of synthetic scenes of the config's grid and channel counts (actors padded to
`data.max_actors`), reports steps/s, XLA's FLOP count of the step, the achieved FLOP/s as a
fraction of the f32 matmul peak measured in the same process, and the peak resident memory.
The last line printed is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from ilvm_jax.bench.common import cost_flops, matmul_peak_gflops, peak_rss_gib


def synthetic_batch(config, seed: int = 0):
  """A batch (numpy Scene) of `train.batch_size` synthetic scenes of the config's sizes."""
  from ilvm_jax.data import hdmap, loader, synthetic
  from ilvm_jax.geometry import BevGrid
  d = config.data
  grid = BevGrid(d.length_m, d.width_m, d.cell_m)
  rng = np.random.default_rng(seed)
  scenes = [loader.pad_actors(synthetic.make_synthetic_scene(
      rng, 30, grid.shape, cell_m=d.cell_m, num_past=d.num_past, num_future=d.num_future,
      num_sweeps=d.lidar.num_sweeps, num_height_bins=int(round(d.height_m / d.height_bin_m)),
      height_bin_m=d.height_bin_m, num_map_channels=hdmap.NUM_MAP_CHANNELS), d.max_actors)
      for _ in range(config.train.batch_size)]
  return loader.stack_scenes(scenes)


def time_steps(step, state, batch, num_steps: int):
  """Runs `step` num_steps times on the same batch: (state, last metrics, seconds per call)."""
  times, m = [], None
  for _ in range(num_steps):
    t = time.perf_counter()
    state, m = step(state, batch)
    jax.block_until_ready(m)
    times.append(time.perf_counter() - t)
  return state, m, times


def main(argv=None) -> None:
  p = argparse.ArgumentParser()
  p.add_argument("--config", default="default", choices=("default", "test", "paper"))
  p.add_argument("--steps", type=int, default=10)
  args = p.parse_args(argv)
  import importlib
  from ilvm_jax import train_lib
  config = importlib.import_module(f"configs.{args.config}").get_config()
  batch = jax.tree.map(jax.numpy.asarray, synthetic_batch(config))
  model = train_lib.build_model(config)
  state = train_lib.init_state(model, config, batch)
  step = train_lib.make_train_step(model, config)
  t0 = time.perf_counter()
  compiled = step.func.lower(state, batch, **step.keywords).compile() if hasattr(step, "func") \
      else None
  flops = cost_flops(compiled) if compiled is not None else None
  state, m = step(state, batch)  # compile (cached) + warm-up
  jax.block_until_ready(m)
  compile_s = time.perf_counter() - t0
  state, m, times = time_steps(step, state, batch, args.steps)
  med = float(np.median(times))
  peak = matmul_peak_gflops()
  achieved = flops / med / 1e9 if flops else None
  res = {"bench": "train_step", "config": args.config, "batch_size": config.train.batch_size,
         "grid": [int(batch.lidar.shape[1]), int(batch.lidar.shape[2])],
         "max_actors": config.data.max_actors, "step_s_median": round(med, 4),
         "step_s_min": round(float(np.min(times)), 4), "steps_per_s": round(1.0 / med, 3),
         "step_gflop": round(flops / 1e9, 2) if flops else None,
         "achieved_gflops": round(achieved, 2) if achieved else None,
         "matmul_gflops": round(peak, 2),
         "fraction_of_matmul_peak": round(achieved / peak, 3) if achieved else None,
         "compile_and_first_step_s": round(compile_s, 1),
         "peak_rss_gib": round(peak_rss_gib(), 3), "loss": float(m["loss"])}
  print(f"train step ({args.config}, batch {res['batch_size']}): {med:.3f} s median, "
        f"{res['steps_per_s']} steps/s, {res['step_gflop']} GFLOP/step, "
        f"{res['achieved_gflops']} GFLOP/s = {res['fraction_of_matmul_peak']} of the "
        f"{res['matmul_gflops']} GFLOP/s matmul peak; peak RSS {res['peak_rss_gib']} GiB")
  print(json.dumps(res))


if __name__ == "__main__":
  main()
