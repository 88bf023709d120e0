"""Training-step throughput: `python -m ilvm_jax.bench train_step [--config default]
[--compare default] [--steps 10]`.

Times the jitted, donated train step (`train_lib.make_train_step`) of each config on a batch
of synthetic scenes of the config's grid and channel counts (actors padded to
`data.max_actors`). With `--compare`, both configs are compiled in this process and timed in
alternating rounds, so the speed ratio holds on any host even when the machine is shared.
Reported per config: steps/s, XLA's FLOP count of the step, the achieved FLOP/s as a
fraction of the f32 matmul peak measured in the same process, the cold compile (no
persistent cache) and the warm one (read back from a fresh persistent cache), and the peak
resident memory of the process after that config ran. The last line printed is one JSON
object.
"""
from __future__ import annotations

import json
import tempfile
import time

import jax
import numpy as np

from ilvm_jax.bench.common import cost_flops, matmul_peak_gflops, peak_rss_gib
from ilvm_jax import cli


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


def compile_seconds(step, state, batch) -> tuple[float, float, object]:
  """(cold s, warm s, compiled): compiled without a persistent cache, then once more after
  clearing the in-memory caches with a fresh persistent cache written by a first compile."""
  lower = lambda: step.func.lower(state, batch, **step.keywords)
  prev_dir = jax.config.jax_compilation_cache_dir
  jax.config.update("jax_compilation_cache_dir", None)
  t0 = time.perf_counter()
  compiled = lower().compile()
  cold = time.perf_counter() - t0
  with tempfile.TemporaryDirectory() as cache:
    from jax.experimental.compilation_cache import compilation_cache as cc
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    cc.reset_cache()
    jax.clear_caches()
    lower().compile()                     # writes the persistent cache
    jax.clear_caches()
    t0 = time.perf_counter()
    lower().compile()                     # reads it back
    warm = time.perf_counter() - t0
    jax.config.update("jax_compilation_cache_dir", prev_dir)
    cc.reset_cache()
  return cold, warm, compiled


def prepare(name: str):
  """Builds one config's model, state, batch and step; compiles and warms it up."""
  from ilvm_jax import train_lib
  from ilvm_jax.model import ilvm
  config = cli.load_config(name)
  train_lib.setup_prng(config.train)
  batch = jax.tree.map(jax.numpy.asarray, synthetic_batch(config))
  model = ilvm.build_model(config)
  state = train_lib.init_state(model, config, batch)
  step = train_lib.make_train_step(model, config)
  cold, warm, compiled = compile_seconds(step, state, batch)
  state, m = step(state, batch)  # first call (compiled above) + warm-up
  jax.block_until_ready(m)
  return {"name": name, "config": config, "state": state, "batch": batch, "step": step,
          "flops": cost_flops(compiled), "cold": cold, "warm": warm, "times": [],
          "num_params": int(sum(x.size for x in jax.tree.leaves(state.params))),
          "rss": peak_rss_gib()}


def report(run: dict, peak: float) -> dict:
  med = float(np.median(run["times"]))
  flops = run["flops"]
  achieved = flops / med / 1e9 if flops else None
  return {"config": run["name"], "batch_size": int(run["config"].train.batch_size),
          "grid": [int(run["batch"].lidar.shape[1]), int(run["batch"].lidar.shape[2])],
          "max_actors": int(run["config"].data.max_actors), "num_params": run["num_params"],
          "step_s_median": round(med, 4), "step_s_min": round(float(np.min(run["times"])), 4),
          "steps_per_s": round(1.0 / med, 3),
          "step_gflop": round(flops / 1e9, 2) if flops else None,
          "achieved_gflops": round(achieved, 2) if achieved else None,
          "fraction_of_matmul_peak": round(achieved / peak, 3) if achieved else None,
          "compile_cold_s": round(run["cold"], 1), "compile_warm_s": round(run["warm"], 1),
          "peak_rss_gib_after": round(run["rss"], 3)}


def main(argv=None) -> None:
  p = cli.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--config", default="default",
                 help="configs/NAME.py or a path ending in .py (default: default)")
  p.add_argument("--compare", default="",
                 help="a second config timed in the same process, e.g. default")
  p.add_argument("--steps", type=int, default=10, help="timed steps per config")
  args = p.parse_args(argv)
  runs = [prepare(args.config)]
  if args.compare:
    runs.append(prepare(args.compare))
  rounds = 2 if args.compare else 1
  for _ in range(rounds):               # alternating rounds: shared-machine noise hits both
    for run in runs:
      run["state"], _, times = time_steps(run["step"], run["state"], run["batch"],
                                          max(1, args.steps // rounds))
      run["times"] += times
      run["rss"] = max(run["rss"], peak_rss_gib())
  peak = matmul_peak_gflops()
  rows = [report(r, peak) for r in runs]
  for r in rows:
    print(f"train step ({r['config']}, batch {r['batch_size']}): {r['step_s_median']:.3f} s "
          f"median, {r['steps_per_s']} steps/s, {r['step_gflop']} GFLOP/step, "
          f"{r['fraction_of_matmul_peak']} of the {peak:.1f} GFLOP/s matmul peak; compile "
          f"cold {r['compile_cold_s']} s, warm {r['compile_warm_s']} s; peak RSS "
          f"{r['peak_rss_gib_after']} GiB")
  res = {"bench": "train_step", "matmul_gflops": round(peak, 2), "runs": rows}
  if len(rows) == 2:
    res["speedup"] = round(rows[1]["step_s_median"] / rows[0]["step_s_median"], 3)
    print(f"{rows[0]['config']} is {res['speedup']}x the steps/s of {rows[1]['config']} "
          "(same process)")
  print(json.dumps(res))


if __name__ == "__main__":
  main()
