"""Helpers shared by the benchmarks: the matmul peak, timing, XLA FLOP counts, peak memory.

Benchmarks report ratios measured in ONE process (achieved FLOP/s over the matmul peak
measured by `matmul_peak_gflops` in the same run), because this machine is noisy.
"""
from __future__ import annotations

import resource
import time

import jax
import jax.numpy as jnp
import numpy as np


def cost_flops(compiled) -> float | None:
  """XLA's FLOP estimate of a compiled function, or None where the backend has none."""
  try:
    cost = compiled.cost_analysis()
  except Exception:  # noqa: BLE001 (backends without cost analysis)
    return None
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else None
  if not cost or "flops" not in cost:
    return None
  return float(cost["flops"])


def time_compiled(fn, args, iters: int):
  """Compile time (s), median and min latency (s) of `iters` calls after one warm-up.

  Returns (compiled, compile_s, median_s, min_s). Do not use with donated arguments.
  """
  t0 = time.perf_counter()
  compiled = fn.lower(*args).compile()
  compile_s = time.perf_counter() - t0
  jax.block_until_ready(compiled(*args))  # warm-up
  times = []
  for _ in range(iters):
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    times.append(time.perf_counter() - t0)
  return compiled, compile_s, float(np.median(times)), float(np.min(times))


def call_times(fn, repeats: int) -> list[float]:
  """Wall times (s) of `repeats` calls of the thunk `fn` after one warm-up (compile) call."""
  jax.block_until_ready(fn())
  ts = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    ts.append(time.perf_counter() - t0)
  return ts


def matmul_peak_gflops(n: int = 2048, iters: int = 10) -> float:
  """GFLOP/s of an n x n float32 jnp.dot, from the fastest of `iters` calls (a peak)."""
  rng = np.random.default_rng(0)
  a = jnp.asarray(rng.standard_normal((n, n)), jnp.float32)
  b = jnp.asarray(rng.standard_normal((n, n)), jnp.float32)
  _, _, _, best = time_compiled(jax.jit(jnp.dot), (a, b), iters)
  return 2.0 * n ** 3 / best / 1e9


def peak_rss_gib() -> float:
  """Peak resident memory of this process so far, GiB (ru_maxrss is KiB on Linux)."""
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20


def _sub_jaxprs(eqn):
  """(jaxpr, multiplicity) of every sub-program of one jaxpr equation other than a cond: a
  scan's body counts `length` times; a while loop's body and cond, pjit, custom_jvp /
  custom_vjp calls and remat count once (a while loop's trip count is unknown)."""
  mult = int(eqn.params.get("length", 1)) if eqn.primitive.name == "scan" else 1
  out = []
  for value in eqn.params.values():
    for v in value if isinstance(value, (tuple, list)) else (value,):
      jaxpr = getattr(v, "jaxpr", v)
      if hasattr(jaxpr, "eqns"):
        out.append((jaxpr, mult))
  return out


def eqn_matmul_flops(eqn) -> float:
  """FLOPs of one dot_general or conv_general_dilated equation: 2 x (output elements) x
  (contraction size; for a convolution the kernel window x in_ch / groups)."""
  out = float(np.prod(eqn.outvars[0].aval.shape))
  if eqn.primitive.name == "dot_general":
    (lc, _), _ = eqn.params["dimension_numbers"]
    lhs = eqn.invars[0].aval.shape
    return 2.0 * out * (int(np.prod([lhs[d] for d in lc])) if lc else 1)
  rhs = eqn.invars[1].aval.shape
  out_ch = rhs[eqn.params["dimension_numbers"].rhs_spec[0]]
  return 2.0 * out * float(np.prod(rhs)) / out_ch


MATMUL_PRIMITIVES = ("dot_general", "conv_general_dilated")


def _jaxpr_flops(jaxpr) -> float:
  total = 0.0
  for eqn in jaxpr.eqns:
    prim = eqn.primitive.name
    if prim in MATMUL_PRIMITIVES:
      total += eqn_matmul_flops(eqn)
    elif prim == "cond":   # the costliest branch
      total += max(_jaxpr_flops(b.jaxpr) for b in eqn.params["branches"])
    else:
      for sub, mult in _sub_jaxprs(eqn):
        total += mult * _jaxpr_flops(sub)
  return total


def matmul_flops(fn, *args) -> float:
  """Matmul and convolution FLOPs of one call of `fn(*args)`, counted on its jaxpr.

  Counts 2 x (output elements) x (contraction size) for every dot_general and convolution,
  with scan bodies multiplied by their length (so sequential auto-regressive rollouts and
  `lax.map` chunking are counted in full, which XLA's `cost_analysis` does not: it counts a
  loop body once); elementwise work is left out. While-loop bodies count once.
  """
  return _jaxpr_flops(jax.make_jaxpr(fn)(*args).jaxpr)
