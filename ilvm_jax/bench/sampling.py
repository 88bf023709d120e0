"""Scene-sampling latency, against a PyTorch peer and at scale:
`python -m ilvm_jax.bench sampling [--peer PYTHON] [--scale] [--repeats 5]`.

Part 1 (always). One scene: `--actors` (40) valid actors at random slots of a `--budget`
(48) padded set, the default model config with `--feature_dim` (512, the paper's and the
peer's) actor features, random forecasting parameters (`ILVM.forecast` init). The jitted
`ilvm_jax.model.sampling.sample_scenes` (prior once, S latents, decoder vmapped over S in
chunks) is timed for S in `--samples`, median of `--repeats` calls after a warm-up, with the
default bucketing (the actor axis cut to the valid count rounded up to 8) and with it off
(`bucket=0`: every padded slot decoded); then a chunk sweep at S = 1000.

Part 2 (`--peer PYTHON`). The same head in PyTorch (`--peer_script`, default
../shared/peers/torch_ilvm_head.py beside the checkout; that interpreter needs torch and
numpy), run in subprocesses right after part 1 on the same sizes, `--variant factorized`:
eager, then with glibc's malloc tuned (GLIBC_TUNABLES, the peer's own recommendation), and
the speed-up of ours over each.

Part 3 (`--scale`). All-valid scenes of N in `--scale_actors` (48 128 256) x S in
`--scale_samples` (15 100 1000), the fully connected graph and the k = `--neighbours`
nearest (`model.sim_neighbours`): seconds, fraction of the matmul peak, and the peak RSS
after each cell. ru_maxrss only grows, and the cells run from small to large, so a cell's
own peak is at most its figure.

Also reported, from the same process: the f32 2048^2 matmul rate (fastest of 10 runs, at
the start and at the end, the larger one used), XLA's FLOP count of the sampler (prior once
plus S decodes, from `cost_analysis` of two single-chunk programs) and the achieved
fraction of that peak. The last line
printed is one JSON object. Perception is not included (the sampler starts from features).
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess

import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax import cli
from ilvm_jax.bench.common import call_times as _times
from ilvm_jax.bench.common import cost_flops, matmul_peak_gflops
from ilvm_jax.bench.common import peak_rss_gib as _rss_gib

SAMPLES = (1, 15, 50, 200, 1000)
PEER_SCRIPT = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", "..", "..",
                                           "shared", "peers", "torch_ilvm_head.py"))
TUNED_MALLOC = "glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=100000000000"


def matmul_gflops(repeats: int = 10, n: int = 2048) -> float:
  """f32 n x n matmul peak, GFLOP/s (`ilvm_jax.bench.common.matmul_peak_gflops`)."""
  return matmul_peak_gflops(n, repeats)


def _time(fn, repeats: int) -> float:
  """Median wall time of `repeats` calls after one warm-up call."""
  return statistics.median(_times(fn, repeats))


def _scene(num_valid: int, budget: int, feature_dim: int, seed: int = 0,
           shuffle: bool = False):
  """Random actors in the 144 m x 80 m region: x (N, D), xy (N, 2), yaw (N,), valid (N,);
  the valid ones in the first slots, or at random slots with `shuffle`."""
  r = np.random.default_rng(seed)
  slots = r.permutation(budget)[:num_valid] if shuffle else np.arange(num_valid)
  x = np.zeros((budget, feature_dim), np.float32)
  x[slots] = r.normal(size=(num_valid, feature_dim))
  xy = np.zeros((budget, 2), np.float32)
  xy[slots] = np.stack([r.uniform(-72, 72, num_valid), r.uniform(-40, 40, num_valid)], -1)
  yaw = np.zeros(budget, np.float32)
  yaw[slots] = r.uniform(-np.pi, np.pi, num_valid)
  valid = np.zeros(budget, bool)
  valid[slots] = True
  return jnp.asarray(x), jnp.asarray(xy), jnp.asarray(yaw), jnp.asarray(valid)


def _model(feature_dim: int, neighbours: int = 0):
  from configs import default
  from ilvm_jax.model.ilvm import build_model
  cfg = default.get_config()
  cfg.model.actor_feature_dim = feature_dim
  cfg.model.sim_neighbours = neighbours
  return cfg, build_model(cfg)


def _params(model, scene):
  from ilvm_jax.model.ilvm import ILVM
  return jax.jit(lambda: model.init(jax.random.PRNGKey(0), *scene, method=ILVM.forecast))()


def sampler_flops(model, params, scene, chunk: int, bucket: int) -> tuple[float, float] | None:
  """(prior FLOPs, FLOPs per sample) from XLA's estimates of two single-chunk programs
  (S = chunk and 2 chunk): XLA counts a while loop's body once, so the chunked program cannot
  be asked directly, and the prior runs once per call, not once per sample."""
  from ilvm_jax.model import sampling
  perm, kept = sampling.slot_order(scene[3], bucket)
  flops = []
  for s in (chunk, 2 * chunk):
    lowered = sampling._sample.lower(model, params, *scene, jnp.asarray(perm),  # noqa: SLF001
                                     jax.random.PRNGKey(0), s, s, kept)
    flops.append(cost_flops(lowered.compile()))
  if not all(flops):
    return None
  per_sample = (flops[1] - flops[0]) / chunk
  return flops[0] - chunk * per_sample, per_sample


def _flops(counts, num_samples: int) -> float | None:
  """FLOPs of one call with S = num_samples from `sampler_flops`' counts."""
  return counts[0] + num_samples * counts[1] if counts else None


def _sampler(model, params, scene, key, bucket: int = 8):
  from ilvm_jax.model.sampling import sample_scenes
  return lambda s, chunk=0: sample_scenes(model, params, *scene, key, s, chunk, bucket)


class PeerError(RuntimeError):
  """The peer subprocess failed: one line naming the flag."""

  def __init__(self, what: str, where: str):
    super().__init__(what)
    self.what, self.where = what, where


def check_peer(python: str, script: str) -> None:
  """Fails in one line, before any timing, unless `python` runs and imports torch and the
  peer script exists."""
  if not os.path.isfile(script):
    raise PeerError(f"no peer script {script}", "--peer_script")
  try:
    res = subprocess.run([python, "-c", "import torch, numpy"], capture_output=True, text=True,
                         check=False)
  except OSError as e:
    raise PeerError(f"cannot run {python}: {e.strerror}", "--peer") from None
  if res.returncode != 0:
    tail = (res.stderr.strip().splitlines() or ["no output"])[-1]
    raise PeerError(f"{python} cannot import torch and numpy: {tail}", "--peer")


def run_peer(python: str, script: str, samples, budget: int, actors: int, threads: int,
             tuned: bool) -> dict:
  """The peer's JSON line (`--mode sample`), run by `python` in a subprocess."""
  env = dict(os.environ)
  env.pop("GLIBC_TUNABLES", None)
  if tuned:
    env["GLIBC_TUNABLES"] = TUNED_MALLOC
  cmd = [python, script, "--mode", "sample", "--S", ",".join(str(s) for s in samples),
         "--N", str(budget), "--valid", str(actors), "--variant", "factorized",
         "--threads", str(threads)]
  res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
  lines = [ln for ln in res.stdout.strip().splitlines() if ln.startswith("{")]
  if res.returncode != 0 or not lines:
    tail = (res.stderr.strip().splitlines() or ["no output"])[-1]
    raise PeerError(f"the peer failed ({' '.join(cmd)}): {tail}", "--peer")
  return json.loads(lines[-1])


def scale_table(args, peak: float) -> list[dict]:
  """Part 3: seconds, fraction of peak and cumulative peak RSS per (graph, N, S) cell."""
  from ilvm_jax.model.sampling import auto_chunk
  rows = []
  for n in args.scale_actors:
    for k in (0, args.neighbours):
      _, model = _model(args.feature_dim, k)
      scene = _scene(n, n, args.feature_dim, seed=n)
      params = _params(model, scene)
      sample = _sampler(model, params, scene, jax.random.PRNGKey(1))
      counts = sampler_flops(model, params, scene, auto_chunk(n, neighbours=k), 8)
      for s in args.scale_samples:
        t = _time(lambda: sample(s), max(1, args.repeats // 2))
        frac = _flops(counts, s) / t / 1e9 / peak if counts else None
        rows.append({"graph": f"knn{k}" if k else "dense", "N": n, "S": s,
                     "seconds": round(t, 4), "fraction_of_peak": frac and round(frac, 3),
                     "peak_rss_gib": round(_rss_gib(), 3)})
        r = rows[-1]
        print(f"{r['graph']:>7} {n:>5} {s:>6} {t:>10.4f} "
              f"{r['fraction_of_peak'] if frac else '-':>8} {r['peak_rss_gib']:>8.2f}",
              flush=True)
  return rows


def main(argv=None) -> None:
  p = cli.ArgumentParser()
  p.add_argument("--repeats", type=int, default=5)
  p.add_argument("--actors", type=int, default=40)
  p.add_argument("--budget", type=int, default=48)
  p.add_argument("--feature_dim", type=int, default=512)
  p.add_argument("--samples", type=int, nargs="+", default=list(SAMPLES))
  p.add_argument("--chunks", type=int, nargs="+", default=[4, 8, 12, 16, 20, 32, 64])
  p.add_argument("--peer", default="", help="python interpreter with torch for the peer")
  p.add_argument("--peer_script", default=PEER_SCRIPT)
  p.add_argument("--peer_threads", type=int, default=os.cpu_count() or 1)
  p.add_argument("--scale", action="store_true")
  p.add_argument("--scale_actors", type=int, nargs="+", default=[48, 128, 256])
  p.add_argument("--scale_samples", type=int, nargs="+", default=[15, 100, 1000])
  p.add_argument("--neighbours", type=int, default=16)
  args = p.parse_args(argv)
  if args.peer:
    check_peer(args.peer, args.peer_script)
  if not 0 < args.actors <= args.budget:
    p.error(f"--actors {args.actors} must be in 1..--budget {args.budget}")

  from ilvm_jax.model.sampling import auto_chunk, bucket_size
  cfg, model = _model(args.feature_dim)
  m = cfg.model
  peak = matmul_gflops()
  print(f"devices: {jax.devices()}  matmul 2048^2 f32: {peak:.1f} GFLOP/s")
  print(f"model: sim_hidden {m.sim_hidden}, latent {m.latent_dim}, actor features "
        f"{args.feature_dim}, T {cfg.data.num_future}; {args.actors} valid actors at random "
        f"slots of {args.budget}")
  scene = _scene(args.actors, args.budget, args.feature_dim, shuffle=True)
  params = _params(model, scene)
  key = jax.random.PRNGKey(1)
  kept = bucket_size(args.actors, args.budget)
  variants = {"bucketed": (_sampler(model, params, scene, key, 8), kept),
              "no_bucket": (_sampler(model, params, scene, key, 0), args.budget)}
  seconds, rss_s1000, t_min = {}, None, None
  print(f"\n{'sampler':>10} {'N run':>6} {'S':>6} {'chunk':>6} {'seconds':>10} {'samples/s':>10}")
  for name, (sample, n_run) in variants.items():
    seconds[name] = {}
    for s in args.samples:
      times = _times(lambda: sample(s), args.repeats)
      seconds[name][s] = t = statistics.median(times)
      if s == 1000 and name == "bucketed":
        rss_s1000, t_min = _rss_gib(), min(times)
      print(f"{name:>10} {n_run:>6} {s:>6} {auto_chunk(n_run, 1, s):>6} {t:>10.4f} "
            f"{s / t:>10.0f}", flush=True)
  sample = variants["bucketed"][0]
  print(f"\nS = 1000, bucketed: chunk sweep (auto: {auto_chunk(kept, 1, 1000)})")
  sweep = {}
  for chunk in args.chunks:
    sweep[chunk] = _time(lambda: sample(1000, chunk), args.repeats)
    print(f"{chunk:>6} {sweep[chunk]:>10.4f}", flush=True)
  counts = sampler_flops(model, params, scene, auto_chunk(kept, 1, 8), 8)

  out = {"matmul_gflops_start": round(peak, 1), "num_valid": args.actors,
         "budget": args.budget, "kept": kept, "feature_dim": args.feature_dim,
         "chunk_s1000": auto_chunk(kept, 1, 1000),
         "seconds": {k: {str(s): round(t, 5) for s, t in v.items()} for k, v in seconds.items()},
         "chunk_sweep_s1000": {str(c): round(t, 4) for c, t in sweep.items()},
         "peak_rss_gib_s1000": rss_s1000 and round(rss_s1000, 3)}
  if args.peer:
    out["peer"] = {}
    for tuned in (False, True):
      name = "torch_tuned" if tuned else "torch_eager"
      print(f"\npeer {name}: {args.peer} {args.peer_script}", flush=True)
      res = run_peer(args.peer, args.peer_script, args.samples, args.budget, args.actors,
                     args.peer_threads, tuned)
      out["peer"][name] = {"seconds": res["seconds"], "matmul_gflops": res["matmul_gflops"],
                           "torch": res.get("torch"), "env": res.get("env")}
    print(f"\n{'S':>6} {'ours s':>10} {'eager s':>10} {'tuned s':>10} {'x eager':>8} "
          f"{'x tuned':>8}")
    for s in args.samples:
      ours = seconds["bucketed"][s]
      eager = out["peer"]["torch_eager"]["seconds"][str(s)]
      tuned_s = out["peer"]["torch_tuned"]["seconds"][str(s)]
      print(f"{s:>6} {ours:>10.4f} {eager:>10.4f} {tuned_s:>10.4f} {eager / ours:>8.2f} "
            f"{tuned_s / ours:>8.2f}")
    out["speedup_vs_peer"] = {
        name: {str(s): round(out["peer"][name]["seconds"][str(s)] / seconds["bucketed"][s], 3)
               for s in args.samples} for name in out["peer"]}
  if args.scale:
    print(f"\nscale: {'graph':>7} {'N':>5} {'S':>6} {'seconds':>10} {'of peak':>8} "
          f"{'RSS GiB':>8}")
    out["scale"] = scale_table(args, peak)

  peak_end = matmul_gflops()
  peak = max(peak, peak_end)
  print(f"\nmatmul 2048^2 f32 again at the end: {peak_end:.1f} GFLOP/s (the machine is shared)")
  out.update({"matmul_gflops_end": round(peak_end, 1), "matmul_gflops": round(peak, 1),
              "peak_rss_gib_end": round(_rss_gib(), 3)})
  if counts and t_min is not None:
    t1000, flops = seconds["bucketed"][1000], _flops(counts, 1000)
    out.update({"gflop_s1000": round(flops / 1e9, 2),
                "gflop_prior": round(counts[0] / 1e9, 4),
                "fraction_of_matmul_peak": round(flops / t1000 / 1e9 / peak, 3),
                "fraction_of_matmul_peak_min": round(flops / t_min / 1e9 / peak, 3),
                "floor_seconds_s1000": round(flops / 1e9 / peak, 4)})
    print(f"XLA flops for S=1000: {flops / 1e9:.1f} GFLOP (prior {counts[0] / 1e9:.3f}) -> "
          f"{out['fraction_of_matmul_peak']:.0%} of the matmul peak (fastest run "
          f"{out['fraction_of_matmul_peak_min']:.0%}); floor {out['floor_seconds_s1000']:.3f} s")
  print(json.dumps(out))


if __name__ == "__main__":
  main()
