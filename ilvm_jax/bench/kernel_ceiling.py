"""The train step's matmul kernels alone: `python -m ilvm_jax.bench kernel_ceiling [--config default]`.

Why: `bench train_step` reports the step's FLOP rate as a fraction of the f32 matmul peak
(issue target 0.40). This asks how far the KERNELS themselves allow: every convolution and
dot_general of the train step's jaxpr (forward and the backward ones autodiff emits; scan
bodies counted `length` times, as `bench.common.matmul_flops`) is grouped by (primitive,
operand shapes, parameters), and each distinct op is compiled and timed ALONE, on random
operands, with the whole machine to itself (fastest of `--iters` calls). The sum of
count x time is what the step would take if it did nothing but its matmuls and
convolutions, each at its isolated best, one after the other; FLOPs / that sum / the peak is
the kernels' ceiling for the step's FLOP fraction. It is an estimate, not a strict bound:
two small independent ops running side by side in the step can use the cores better than
either alone, and an op XLA fuses with its neighbours may run faster or slower in place.

Prints the step's own fraction (timed in the same process), the ceiling, and the ops with
the largest share of the ceiling time. The last line is one JSON object.
"""
from __future__ import annotations

import importlib
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax import cli
from ilvm_jax.bench.common import (MATMUL_PRIMITIVES, _sub_jaxprs, cost_flops,
                                   eqn_matmul_flops, matmul_peak_gflops)

def _key(eqn):
  return (eqn.primitive.name, tuple((v.aval.shape, str(v.aval.dtype)) for v in eqn.invars),
          repr(sorted(eqn.params.items(), key=lambda kv: kv[0])))


def collect_matmul_ops(jaxpr, mult: int = 1, out=None):
  """{key: [eqn, count, flops_per_call]} of every dot_general / convolution in `jaxpr`
  (scan bodies x length, the costliest branch of a cond, other sub-programs once)."""
  out = {} if out is None else out
  for eqn in jaxpr.eqns:
    prim = eqn.primitive.name
    if prim in MATMUL_PRIMITIVES:
      k = _key(eqn)
      if k in out:
        out[k][1] += mult
      else:
        out[k] = [eqn, mult, eqn_matmul_flops(eqn)]
    elif prim == "cond":
      best = max((collect_matmul_ops(b.jaxpr, mult) for b in eqn.params["branches"]),
                 key=lambda ops: sum(c * f for _, c, f in ops.values()))
      for k, (e, c, f) in best.items():
        out.setdefault(k, [e, 0, f])[1] += c
    else:
      for sub, m in _sub_jaxprs(eqn):
        collect_matmul_ops(sub, mult * m, out)
  return out


def time_op(eqn, iters: int, rng) -> float:
  """Fastest of `iters` calls of the jitted equation on random operands (seconds)."""
  args = [jnp.asarray(rng.standard_normal(v.aval.shape), v.aval.dtype) for v in eqn.invars]
  f = jax.jit(lambda *a: eqn.primitive.bind(*a, **eqn.params))
  jax.block_until_ready(f(*args))
  best = float("inf")
  for _ in range(iters):
    t = time.perf_counter()
    jax.block_until_ready(f(*args))
    best = min(best, time.perf_counter() - t)
  return best


def describe(eqn) -> str:
  shapes = " x ".join(str(tuple(v.aval.shape)) for v in eqn.invars)
  name = "conv" if eqn.primitive.name == "conv_general_dilated" else "dot"
  if name == "conv":
    dn = eqn.params["dimension_numbers"]
    name += f"[lhs{tuple(dn.lhs_spec)} rhs{tuple(dn.rhs_spec)}]"
  return f"{name} {shapes} -> {tuple(eqn.outvars[0].aval.shape)}"


def main(argv=None) -> None:
  p = cli.ArgumentParser()
  p.add_argument("--config", default="default", choices=("default", "test", "paper"))
  p.add_argument("--iters", type=int, default=5)
  p.add_argument("--steps", type=int, default=10)
  p.add_argument("--top", type=int, default=12)
  args = p.parse_args(argv)
  from ilvm_jax import train_lib
  from ilvm_jax.model import ilvm
  from ilvm_jax.bench.train_step import synthetic_batch, time_steps
  config = importlib.import_module(f"configs.{args.config}").get_config()
  batch = jax.tree.map(jnp.asarray, synthetic_batch(config))
  model = ilvm.build_model(config)
  state = train_lib.init_state(model, config, batch)
  step = train_lib.make_train_step(model, config)
  fn = step.func if hasattr(step, "func") else step
  kw = getattr(step, "keywords", {})
  ops = collect_matmul_ops(jax.make_jaxpr(lambda s, b: fn(s, b, **kw))(state, batch).jaxpr)

  compiled = fn.lower(state, batch, **kw).compile() if hasattr(fn, "lower") else None
  xla_flops = cost_flops(compiled) if compiled is not None else None
  state, m = step(state, batch)
  jax.block_until_ready(m)
  state, m, times = time_steps(step, state, batch, args.steps)
  step_s = float(np.min(times))

  rng = np.random.default_rng(0)
  rows = []
  for eqn, count, flops in ops.values():
    t = time_op(eqn, args.iters, rng)
    rows.append(dict(op=describe(eqn), count=count, gflop=count * flops / 1e9,
                     ms=count * t * 1e3, op_gflops=flops / t / 1e9))
  peak = matmul_peak_gflops()
  kernel_s = sum(r["ms"] for r in rows) / 1e3
  kernel_gflop = sum(r["gflop"] for r in rows)
  rows.sort(key=lambda r: -r["ms"])
  print(f"matmul 2048^2 f32 peak: {peak:.1f} GFLOP/s; {len(rows)} distinct matmul/conv ops, "
        f"{sum(r['count'] for r in rows)} calls, {kernel_gflop:.2f} GFLOP per step "
        f"(XLA cost analysis of the step: {xla_flops / 1e9 if xla_flops else float('nan'):.2f})")
  for r in rows[:args.top]:
    print(f"  {r['ms']:8.2f} ms {100 * r['ms'] / 1e3 / kernel_s:5.1f}%  x{r['count']:<3d} "
          f"{r['op_gflops'] / peak:5.2f} of peak  {r['op']}")
  ceiling = kernel_gflop / kernel_s / peak
  step_frac = kernel_gflop / step_s / peak
  print(f"step (fastest of {args.steps}): {step_s * 1e3:.1f} ms -> {step_frac:.3f} of peak; "
        f"its matmuls/convs alone, each at its isolated best: {kernel_s * 1e3:.1f} ms -> "
        f"ceiling {ceiling:.3f} of peak; step minus kernels alone: "
        f"{(step_s - kernel_s) * 1e3:.1f} ms (layout copies, normalisation, gathers, "
        "elementwise; negative where ops in the step overlap or fuse better than alone)")
  res = {"bench": "kernel_ceiling", "config": args.config, "matmul_gflops": round(peak, 1),
         "step_gflop_matmul": round(kernel_gflop, 3),
         "step_gflop_xla": round(xla_flops / 1e9, 3) if xla_flops else None,
         "step_s_min": round(step_s, 4), "step_fraction_of_peak": round(step_frac, 3),
         "kernels_alone_s": round(kernel_s, 4), "kernel_ceiling_fraction": round(ceiling, 3),
         "distinct_ops": len(rows),
         "top_ops": [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}
                     for r in rows[:args.top]]}
  print(json.dumps(res))


if __name__ == "__main__":
  main()
