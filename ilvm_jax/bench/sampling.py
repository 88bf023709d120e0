"""Scene-sampling latency: `python -m ilvm_jax.bench sampling [--repeats 5] [--chunks ...]`.

One scene with 40 valid actors padded to 48 (and to 64 for contrast), the default model
config (configs/default.py: SIM width 64, latent 64, 128-d actor features), random
forecasting parameters (`ILVM.forecast` init) and random actor features: the jitted
`ilvm_jax.model.ilvm.sample_scenes` (prior once, S latents, decoder vmapped over S in
chunks) is timed after a warm-up call, median of `--repeats` runs, for S in {1, 15, 50,
200, 1000} at the config's `model.sample_chunk` (0: `auto_chunk(N)`), then for S = 1000 over `--chunks`.
Perception is not included (the sampler starts from actor features).

Also reported, from the same process: the f32 2048^2 matmul rate (the machine's practical
peak: fastest of 10 runs, measured at the start and at the end, the larger one is used),
XLA's FLOP count of the sampler (`cost_analysis`) and the achieved fraction of that peak
(for the median and for the fastest S = 1000 run), and the peak resident memory
(ru_maxrss) after S = 1000 at the default chunk, before the chunk sweep (whose chunk = 1000
run raises it; `peak_rss_gib_end`). The last line printed is one JSON object.
"""
from __future__ import annotations

import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax.bench.common import call_times as _times
from ilvm_jax.bench.common import matmul_peak_gflops
from ilvm_jax.bench.common import peak_rss_gib as _rss_gib
from ilvm_jax import cli

SAMPLES = (1, 15, 50, 200, 1000)


def matmul_gflops(repeats: int = 10, n: int = 2048) -> float:
  """f32 n x n matmul peak, GFLOP/s (`ilvm_jax.bench.common.matmul_peak_gflops`)."""
  return matmul_peak_gflops(n, repeats)


def _time(fn, repeats: int) -> float:
  """Median wall time of `repeats` calls after one warm-up call."""
  return statistics.median(_times(fn, repeats))


def _scene(num_valid: int, budget: int, feature_dim: int, seed: int = 0):
  r = np.random.default_rng(seed)
  x = np.zeros((budget, feature_dim), np.float32)
  x[:num_valid] = r.normal(size=(num_valid, feature_dim))
  xy = np.zeros((budget, 2), np.float32)
  xy[:num_valid] = np.stack([r.uniform(-72, 72, num_valid), r.uniform(-40, 40, num_valid)], -1)
  yaw = np.zeros(budget, np.float32)
  yaw[:num_valid] = r.uniform(-np.pi, np.pi, num_valid)
  valid = np.arange(budget) < num_valid
  return jnp.asarray(x), jnp.asarray(xy), jnp.asarray(yaw), jnp.asarray(valid)


def _flops_per_sample(model, params, args, chunk: int) -> float | None:
  """XLA's FLOP estimate per sample, from a single-chunk program (S = chunk): XLA counts
  a while loop's body once, so the chunked S = 1000 program cannot be asked directly."""
  from ilvm_jax.model.ilvm import sample_scenes
  try:
    cost = sample_scenes.lower(model, params, *args, jax.random.PRNGKey(0), chunk,
                               chunk).compile().cost_analysis()
    if isinstance(cost, (list, tuple)):
      cost = cost[0]
    return float(cost.get("flops", 0.0)) / chunk or None
  except Exception:  # noqa: BLE001 (cost analysis is optional diagnostics)
    return None


def main(argv=None) -> None:
  p = cli.ArgumentParser()
  p.add_argument("--repeats", type=int, default=5)
  p.add_argument("--actors", type=int, default=40)
  p.add_argument("--budgets", type=int, nargs="+", default=[48, 64])
  p.add_argument("--chunks", type=int, nargs="+", default=[8, 14, 25, 50, 100, 250, 1000])
  args = p.parse_args(argv)

  from configs import default
  from ilvm_jax.model.ilvm import ILVM, auto_chunk, build_model, sample_scenes

  cfg = default.get_config()
  model = build_model(cfg)
  m = cfg.model
  config_chunk = int(m.sample_chunk)  # 0: auto_chunk(N)
  peak = matmul_gflops()
  print(f"devices: {jax.devices()}  matmul 2048^2 f32: {peak:.1f} GFLOP/s")
  print(f"model: sim_hidden {m.sim_hidden}, latent {m.latent_dim}, actor features "
        f"{m.actor_feature_dim}, T {cfg.data.num_future}; {args.actors} valid actors")
  rows, results = [], {}
  rss_after_s1000 = None
  for budget in args.budgets:
    scene = _scene(args.actors, budget, int(m.actor_feature_dim))
    params = jax.jit(lambda: model.init(jax.random.PRNGKey(0), *scene,
                                        method=ILVM.forecast))()
    key = jax.random.PRNGKey(1)
    default_chunk = config_chunk or auto_chunk(budget)
    if budget == args.budgets[0]:
      chunk0 = default_chunk
    for s in SAMPLES:
      t = _time(lambda: sample_scenes(model, params, *scene, key, s, default_chunk),
                args.repeats)
      rows.append((budget, s, min(default_chunk, s), t))
      if s == 1000 and budget == args.budgets[0]:
        rss_after_s1000 = _rss_gib()
    results[budget] = {s: t for (b, s, _, t) in rows if b == budget}
    if budget == args.budgets[0]:
      sweep = []
      for chunk in args.chunks:
        t = _time(lambda: sample_scenes(model, params, *scene, key, 1000, chunk), args.repeats)
        sweep.append((chunk, t, _rss_gib()))
      flops_per_sample = _flops_per_sample(model, params, scene, default_chunk)
      t_min_s1000 = min(_times(lambda: sample_scenes(model, params, *scene, key, 1000,
                                                      default_chunk), args.repeats))

  print(f"\n{'N pad':>6} {'S':>6} {'chunk':>6} {'seconds':>10} {'samples/s':>10}")
  for budget, s, chunk, t in rows:
    print(f"{budget:>6} {s:>6} {chunk:>6} {t:>10.4f} {s / t:>10.0f}")
  print(f"\nS = 1000, N pad {args.budgets[0]}: chunk sweep (peak RSS is cumulative)")
  print(f"{'chunk':>6} {'seconds':>10} {'peak RSS GiB':>13}")
  for chunk, t, rss in sweep:
    print(f"{chunk:>6} {t:>10.4f} {rss:>13.2f}")

  peak_end = matmul_gflops()
  print(f"\nmatmul 2048^2 f32 again at the end: {peak_end:.1f} GFLOP/s (the machine is shared)")
  peak_start, peak = peak, max(peak, peak_end)
  b0 = args.budgets[0]
  t1000 = results[b0][1000]
  best_chunk, best_t, _ = min(sweep, key=lambda r: r[1])
  out = {"seconds_s1000": round(t1000, 4), "seconds_s1000_min": round(t_min_s1000, 4),
         "chunk": chunk0, "chunk_config": config_chunk,
         "best_chunk": best_chunk, "best_seconds_s1000": round(best_t, 4),
         "matmul_gflops": round(peak, 1), "matmul_gflops_start": round(peak_start, 1),
         "matmul_gflops_end": round(peak_end, 1), "samples_per_s": round(1000 / t1000, 1),
         "peak_rss_gib": round(rss_after_s1000, 3), "peak_rss_gib_end": round(_rss_gib(), 3),
         "num_valid": args.actors, "budget": b0,
         "seconds_by_s": {str(k): round(v, 4) for k, v in results[b0].items()}}
  for b in args.budgets[1:]:
    out[f"seconds_s1000_pad{b}"] = round(results[b][1000], 4)
  if flops_per_sample:
    flops = flops_per_sample * 1000
    achieved = flops / t1000 / 1e9
    out.update({"gflop_s1000": round(flops / 1e9, 2), "achieved_gflops": round(achieved, 1),
                "fraction_of_matmul_peak": round(achieved / peak, 3),
                "fraction_of_matmul_peak_min": round(flops / t_min_s1000 / 1e9 / peak, 3),
                "floor_seconds_s1000": round(flops / 1e9 / peak, 4)})
    print(f"\nXLA flops for S=1000: {flops / 1e9:.1f} GFLOP -> {achieved:.1f} GFLOP/s achieved, "
          f"{achieved / peak:.0%} of the matmul peak (fastest run: "
          f"{flops / t_min_s1000 / 1e9 / peak:.0%}); floor {flops / 1e9 / peak:.3f} s")
  print(json.dumps(out))


if __name__ == "__main__":
  main()
