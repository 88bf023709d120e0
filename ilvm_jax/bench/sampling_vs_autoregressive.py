"""Parallel ILVM sampling vs sequential auto-regressive sampling:
`python -m ilvm_jax.bench sampling_vs_autoregressive [--repeats 7] [--samples 1 15 50]`.

One scene, 40 valid actors padded to 48, the default model config (configs/default.py:
SIM width 64, latent 64, 128-d actor features, T = 10; `model.heads` for the baselines),
random actor features and random parameters (`head.init` via 'loss'). Timed: the jitted
`head.apply(..., num_samples=S, method='sample')` of
  * 'ilvm': prior once, S latents, the SIM decoder applied to the S samples in parallel
    (broadcast over S, in cache-sized chunks of `model.sample_chunk` (0: auto, 14 samples at
    N = 48) scanned sequentially, as `ilvm.sample_scenes`: no dependency between chunks);
  * 'esp': ESP-style one-step policy, `lax.scan` over the T = 10 steps, vmapped over S;
  * 'social_lstm': LSTM + kNN social pooling, `lax.scan` over T, vmapped over S;
median of `--repeats` calls after a warm-up (compile) call. Perception is not included.

Also printed, from the same process: the f32 2048^2 matmul rate (fastest of 10 runs, at
the start and at the end; the larger is reported). The last line is one JSON object
(ilvm_s50_s, esp_s50_s, social_lstm_s50_s, speedup = esp / ilvm at S = 50, ...). The paper
claims ILVM samples much faster than auto-regressive models; whatever is measured is
reported as is (`meets_10x`).

Also printed: the matmul / convolution FLOPs of each S = 50 call, counted on its jaxpr
(`bench.common.matmul_flops`: scan bodies times their length, so the T sequential steps
count in full), and the rate each achieves. On a throughput-bound CPU a sampler's time
follows its arithmetic, not its sequential depth: the ratio of FLOPs bounds the speedup
parallel decoding can show there. The latency advantage of one parallel pass over T
dependent steps is an accelerator effect (kernel launches and synchronisation per step).
"""
from __future__ import annotations

import json
import statistics

import jax
import jax.numpy as jnp

from ilvm_jax.bench.common import matmul_flops
from ilvm_jax.bench.sampling import _scene, _times, matmul_gflops
from ilvm_jax import cli

HEADS = ("ilvm", "esp", "social_lstm")


def _init(head, scene, num_future: int):
  x, xy, yaw, valid = scene
  target = jnp.zeros(valid.shape + (num_future, 2), jnp.float32)
  target_valid = jnp.broadcast_to(valid[..., None], target.shape[:-1])
  init = jax.jit(lambda: head.init({"params": jax.random.PRNGKey(0),
                                    "sample": jax.random.PRNGKey(1)},
                                   x, xy, yaw, valid, target, target_valid, 0.0, method="loss"))
  return init()


def main(argv=None) -> None:
  p = cli.ArgumentParser()
  p.add_argument("--repeats", type=int, default=7)
  p.add_argument("--actors", type=int, default=40)
  p.add_argument("--budget", type=int, default=48)
  p.add_argument("--samples", type=int, nargs="+", default=[1, 15, 50])
  args = p.parse_args(argv)
  samples = sorted(set(args.samples) | {50})

  from configs import default
  from ilvm_jax.heads import make_head

  cfg = default.get_config()
  m, t = cfg.model, int(cfg.data.num_future)
  peak_start = matmul_gflops()
  print(f"devices: {jax.devices()}  matmul 2048^2 f32: {peak_start:.1f} GFLOP/s")
  print(f"model: sim_hidden {m.sim_hidden}, latent {m.latent_dim}, actor features "
        f"{m.actor_feature_dim}, ar_hidden {m.heads.ar_hidden}, k {m.heads.ar_neighbours}, "
        f"T {t}; {args.actors} valid actors padded to {args.budget}")
  scene = tuple(a[None] for a in _scene(args.actors, args.budget, int(m.actor_feature_dim)))
  key = jax.random.PRNGKey(2)
  results: dict[str, dict[int, float]] = {}
  flops: dict[str, float] = {}
  for name in HEADS:
    head = make_head(name, m, t)
    params = _init(head, scene, t)
    results[name] = {}
    for s in samples:
      fn = jax.jit(lambda p, k, s=s: head.apply(p, *scene, s, method="sample", rngs={"sample": k}))
      y = fn(params, key)
      assert y.shape == (s, 1, args.budget, t, 2) and bool(jnp.all(jnp.isfinite(y))), name
      results[name][s] = statistics.median(_times(lambda: fn(params, key), args.repeats))
      if s == 50:
        flops[name] = matmul_flops(fn, params, key)
  peak_end = matmul_gflops()
  peak = max(peak_start, peak_end)

  print(f"\n{'head':>12} " + " ".join(f"{'S=' + str(s):>10}" for s in samples) + "   (seconds)")
  for name in HEADS:
    print(f"{name:>12} " + " ".join(f"{results[name][s]:>10.5f}" for s in samples))
  ilvm, esp, lstm = (results[n][50] for n in HEADS)
  print(f"\nS = 50: esp / ilvm = {esp / ilvm:.2f}x, social_lstm / ilvm = {lstm / ilvm:.2f}x")
  print("S = 50 matmul FLOPs per call (jaxpr count, scans x length) and achieved rate:")
  for name in HEADS:
    rate = flops[name] / results[name][50] / 1e9
    print(f"{name:>12} {flops[name] / 1e6:10.1f} MFLOP  {rate:7.1f} GFLOP/s  "
          f"{rate / peak:.3f} of peak")
  print(f"ILVM does {flops['ilvm'] / flops['esp']:.1f}x the matmul FLOPs of ESP: at equal "
        f"FLOP rates it would be {flops['esp'] / flops['ilvm']:.2f}x as fast")
  print(f"matmul 2048^2 f32 at the end: {peak_end:.1f} GFLOP/s (the machine may be shared)")
  out = {"ilvm_s50_s": round(ilvm, 6), "esp_s50_s": round(esp, 6),
         "social_lstm_s50_s": round(lstm, 6), "speedup": round(esp / ilvm, 3),
         "speedup_social_lstm": round(lstm / ilvm, 3), "meets_10x": bool(esp / ilvm >= 10.0),
         "matmul_mflop_s50": {n: round(f / 1e6, 2) for n, f in flops.items()},
         "flop_ratio_ilvm_over_esp": round(flops["ilvm"] / flops["esp"], 3),
         "matmul_gflops": round(peak, 1), "matmul_gflops_start": round(peak_start, 1),
         "matmul_gflops_end": round(peak_end, 1), "device": str(jax.devices()[0]),
         "num_valid": args.actors, "budget": args.budget, "repeats": args.repeats,
         "seconds": {n: {str(s): round(v, 6) for s, v in r.items()} for n, r in results.items()}}
  print(json.dumps(out))


if __name__ == "__main__":
  main()
