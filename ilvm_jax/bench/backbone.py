"""Backbone latency: `python -m ilvm_jax.bench backbone [--configs default,paper] [--iters 5]
[--paper-iters 2]`.

Times the jitted forward and forward+backward (gradient of a scalar of the features with
respect to all parameters) of `ilvm_jax.model.backbone.Backbone` at batch 1 for each config
(default: 288 x 160 cells at 0.5 m; paper: 720 x 400 at 0.2 m), on whatever device JAX picks,
and measures the matmul peak (2048 x 2048 f32 `jnp.dot`, GFLOP/s) in the same process for
scale. XLA's own FLOP count of each compiled program gives the achieved GFLOP/s. Inputs are
random binary LiDAR occupancy and map rasters with the configs' channel counts. Reported:
compile time, then the median and min of `iters` timed calls after one warm-up call.
The last line printed is one JSON object with all figures.
"""
from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax.bench.common import cost_flops as _cost_flops
from ilvm_jax.bench.common import matmul_peak_gflops
from ilvm_jax.bench.common import time_compiled as _time
from ilvm_jax import cli
from ilvm_jax.model.specs import BackboneSpec


def bench_config(name: str, iters: int) -> dict:
  from configs import default, paper
  from ilvm_jax.data import hdmap, lidar_voxels
  from ilvm_jax.geometry import BevGrid
  from ilvm_jax.model.backbone import Backbone

  cfg = {"default": default, "paper": paper}[name].get_config()
  d = cfg.data
  grid = BevGrid(d.length_m, d.width_m, d.cell_m)
  nx, ny = grid.shape
  c_lidar = lidar_voxels.num_lidar_channels(d.lidar.num_sweeps, d.height_m, d.height_bin_m)
  c_map = hdmap.NUM_MAP_CHANNELS
  model = Backbone(BackboneSpec.from_config(cfg.model))
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.uniform(size=(1, nx, ny, c_lidar)) < 0.05, jnp.float32)
  m = jnp.asarray(rng.uniform(size=(1, nx, ny, c_map)) < 0.3, jnp.float32)
  # Parameters do not depend on nx, ny: initialise on a small crop (fast to compile).
  with jax.threefry_partitionable(False):
    params = jax.jit(model.init)(jax.random.key(0), x[:, :16, :16], m[:, :16, :16])
  num_params = int(sum(p.size for p in jax.tree.leaves(params)))

  fwd = jax.jit(model.apply)

  def loss(p, x, m):
    feats, det = model.apply(p, x, m)
    return jnp.mean(jnp.square(feats)) + jnp.mean(jnp.square(det))

  fwd_bwd = jax.jit(jax.value_and_grad(loss))
  out = {"config": name, "grid": [nx, ny], "cell_m": d.cell_m, "lidar_channels": c_lidar,
         "map_channels": c_map, "num_params": num_params, "iters": iters}
  for key, fn in (("fwd", fwd), ("fwd_bwd", fwd_bwd)):
    compiled, compile_s, med, best = _time(fn, (params, x, m), iters)
    flops = _cost_flops(compiled)
    out[key] = {"compile_s": round(compile_s, 3), "median_s": round(med, 4),
                "min_s": round(best, 4),
                "gflop": None if flops is None else round(flops / 1e9, 2),
                "gflops_per_s": None if flops is None else round(flops / best / 1e9, 1)}
  feats, det = jax.eval_shape(model.apply, params, x, m)
  out["feature_shape"], out["detection_shape"] = list(feats.shape), list(det.shape)
  return out


def main(argv=None) -> None:
  p = cli.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--configs", default="default,paper")
  p.add_argument("--iters", type=int, default=5, help="timed calls per config")
  p.add_argument("--paper-iters", type=int, default=2,
                 help="timed calls for the paper config (slow on a CPU)")
  args = p.parse_args(argv)
  dev = jax.devices()[0]
  peak = matmul_peak_gflops()
  rows = []
  for name in args.configs.split(","):
    rows.append(bench_config(name, args.paper_iters if name == "paper" else args.iters))
  print(f"device: {dev.platform} ({dev.device_kind}), {jax.device_count()} device(s); "
        f"matmul 2048^2 f32 peak {peak:.1f} GFLOP/s")
  print(f"{'config':8s} {'grid':>9s} {'params':>10s} {'pass':8s} {'compile s':>9s} "
        f"{'median s':>9s} {'min s':>8s} {'GFLOP':>8s} {'GFLOP/s':>8s} {'% peak':>7s}")
  for r in rows:
    for key in ("fwd", "fwd_bwd"):
      t = r[key]
      frac = "" if t["gflops_per_s"] is None else f"{100 * t['gflops_per_s'] / peak:.0f}"
      print(f"{r['config']:8s} {r['grid'][0]:>4d}x{r['grid'][1]:<4d} {r['num_params']:>10,d} "
            f"{key:8s} {t['compile_s']:>9.2f} {t['median_s']:>9.4f} {t['min_s']:>8.4f} "
            f"{t['gflop'] if t['gflop'] is not None else '-':>8} "
            f"{t['gflops_per_s'] if t['gflops_per_s'] is not None else '-':>8} {frac:>7s}")
  print(json.dumps({"benchmark": "backbone", "device": f"{dev.platform}:{dev.device_kind}",
                    "matmul_peak_gflops": round(peak, 1), "batch": 1, "results": rows}))


if __name__ == "__main__":
  main()
