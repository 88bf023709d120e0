"""Planning latency: `python -m ilvm_jax.bench planning [--repeats 5] [--actors 40]`.

One hand-built scene on the default config's BEV grid (144 x 80 m at data.cell_m; a
straight 3-lane road from `planning.candidates.make_road_map`, the ego at 10 m/s) with
`--actors` valid actors (padded to the `planning.actor_budget` bucket) and S =
planning.num_samples (50) random forecast samples (constant-velocity futures plus noise).
Timed: the full `open_loop.plan_scene` per scene (host candidate generation, the exact
relevant-actor filter `planner.relevant_actors`, jitted costs over (K, S, N_relevant
padded, Tc) and the argmin), median of `--repeats` after a warm-up (compile) call, and the
device cost part alone (`costs.candidate_costs` on device-resident inputs). Also the
candidate set size K, the relevant / padded actor counts, the compile time and the peak
resident memory. CPU timings on a shared machine are noisy: compare within one run. The
last line printed is one JSON object.
"""
from __future__ import annotations

import json
import statistics
import time

import jax
import numpy as np

from ilvm_jax.bench import common
from ilvm_jax import cli


def bench_scene(num_actors: int, data_cfg, seed: int = 0):
  """(scene, grid): a synthetic scene on a straight 3-lane road (module docstring)."""
  from ilvm_jax.data.synthetic import make_synthetic_scene
  from ilvm_jax.geometry import BevGrid
  from ilvm_jax.planning.candidates import make_road_map
  grid = BevGrid(data_cfg.length_m, data_cfg.width_m, data_cfg.cell_m)
  rng = np.random.default_rng(seed)
  scene = make_synthetic_scene(rng, num_actors, grid.shape, cell_m=grid.cell_m, num_sweeps=1,
                               num_height_bins=1)
  scene = scene.replace(map=make_road_map(grid, 3.2, 1, 1))
  return scene, grid


def main() -> None:
  ap = cli.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--actors", type=int, default=40)
  args = ap.parse_args()
  from configs import default
  from ilvm_jax.planning import open_loop
  from ilvm_jax.planning.planner import Forecast
  config = default.get_config()
  num_s = int(config.planning.num_samples)
  scene, _ = bench_scene(args.actors, config.data)
  rng = np.random.default_rng(1)
  cv = open_loop.reference_forecast(scene, "constant_velocity", config.data)
  t = cv.traj_m.shape[2]
  noise = np.cumsum(rng.normal(0.0, 0.3, (num_s, args.actors, t, 2)), 2)
  fc = Forecast(traj_m=cv.traj_m + noise, valid=cv.valid, xy_m=cv.xy_m, yaw_rad=cv.yaw_rad,
                length_m=cv.length_m, width_m=cv.width_m)

  t0 = time.perf_counter()
  p = open_loop.plan_scene(scene, fc, None, config)
  first_s = time.perf_counter() - t0
  times = []
  for _ in range(args.repeats):
    t0 = time.perf_counter()
    p = open_loop.plan_scene(scene, fc, None, config)
    times.append(time.perf_counter() - t0)
  # Device part alone: the jitted cost function on device-resident inputs.
  from ilvm_jax.planning import costs as costs_lib, planner as planner_lib
  grid = open_loop.grid_of(config.data)
  cand = p.candidates
  fn_args, static = planner_lib.cost_inputs(
      cand, fc, (float(scene.ego.length_m), float(scene.ego.width_m)),
      open_loop.scene_maps(scene, grid), open_loop.scene_route(scene), config.planning, grid)
  fn = jax.jit(lambda *z: costs_lib.candidate_costs(*z, **static))
  compiled, compile_s, dev_med, dev_min = common.time_compiled(fn, fn_args, args.repeats)
  flops = common.cost_flops(compiled)
  xy = fn_args[2]["xy_m"]
  num_kept = int(np.asarray(fn_args[2]["valid"]).sum())
  k, tf = cand.xy_m.shape[:2]
  out = dict(
      benchmark="planning", backend=jax.default_backend(), num_samples=num_s,
      num_candidates=int(k), num_actors=args.actors, actors_relevant=num_kept, actors_padded=int(xy.shape[1]),
      collision_steps=int(xy.shape[2]), fine_steps=int(tf),
      plan_scene_s_median=statistics.median(times), plan_scene_s_min=min(times),
      first_call_s=first_s, costs_device_s_median=dev_med, costs_device_s_min=dev_min,
      costs_compile_s=compile_s, costs_gflop=None if flops is None else flops / 1e9,
      chosen_candidate=int(p.index), peak_rss_gib=common.peak_rss_gib())
  print(f"plan_scene median {out['plan_scene_s_median'] * 1e3:.1f} ms (S={num_s}, K={k}, "
        f"N={args.actors} {num_kept} relevant, padded to {out['actors_padded']}); device costs "
        f"{dev_med * 1e3:.1f} ms")
  print(json.dumps(out))


if __name__ == "__main__":
  main()
