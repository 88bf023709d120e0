"""Convolution lowerings on XLA:CPU: `python -m ilvm_jax.bench conv_lowering [--iters 5]`.

Why: the train step reaches a small fraction of the matmul peak (`bench train_step`) and its
FLOPs are mostly convolutions. This measures, for the default model's conv shapes (the
LiDAR stream at 288 x 160 cells, the map / header widths, the actor CNN and the motion stream
on 128 RoIs), the gradient program (forward + both backward convolutions, as training runs
them for layers after the first) of one 3x3 'SAME' convolution in three lowerings:
  * lax:    `jax.lax.conv_general_dilated` (what flax.linen.Conv emits);
  * im2col: the 9 shifted (strided) views concatenated on the channel axis, one matmul;
  * shift:  9 matmuls of the shifted views, summed.
Each row: median time and achieved FLOP rate / the f32 2048^2 matmul peak measured in the
same process. The last line is one JSON object. A diagnostic: the model uses `lax`.
"""
from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax.bench.common import matmul_peak_gflops, time_compiled
from ilvm_jax import cli

# (batch, H, W, C_in, C_out, stride) of the default config's convolutions
SHAPES = ((2, 288, 160, 50, 16, 1), (2, 288, 160, 16, 16, 1), (2, 288, 160, 16, 32, 2),
          (2, 144, 80, 32, 32, 1), (2, 144, 80, 32, 64, 2), (2, 72, 40, 64, 64, 1),
          (2, 72, 40, 96, 96, 1), (128, 16, 16, 96, 32, 2), (128, 24, 24, 16, 32, 2))


def _views(x, stride):
  b, h, w, _ = x.shape
  ho, wo = -(-h // stride), -(-w // stride)
  total_h = max((ho - 1) * stride + 3 - h, 0)
  total_w = max((wo - 1) * stride + 3 - w, 0)
  xp = jnp.pad(x, ((0, 0), (total_h // 2, total_h - total_h // 2),
                   (total_w // 2, total_w - total_w // 2), (0, 0)))
  return [xp[:, i:i + stride * (ho - 1) + 1:stride, j:j + stride * (wo - 1) + 1:stride, :]
          for i in range(3) for j in range(3)]


def conv_lax(x, w, stride):
  return jax.lax.conv_general_dilated(x, w, (stride, stride), "SAME",
                                      dimension_numbers=("NHWC", "HWIO", "NHWC"))


def conv_im2col(x, w, stride):
  v = _views(x, stride)
  p = jnp.concatenate(v, -1)
  return jnp.dot(p.reshape(-1, p.shape[-1]), w.reshape(-1, w.shape[-1])).reshape(
      p.shape[:3] + (w.shape[-1],))


def conv_shift(x, w, stride):
  return sum(jnp.einsum("bhwc,cf->bhwf", v, w[k // 3, k % 3])
             for k, v in enumerate(_views(x, stride)))


LOWERINGS = {"lax": conv_lax, "im2col": conv_im2col, "shift": conv_shift}


def main(argv=None) -> None:
  p = cli.ArgumentParser()
  p.add_argument("--iters", type=int, default=5)
  args = p.parse_args(argv)
  peak = matmul_peak_gflops()
  print(f"devices: {jax.devices()}  matmul 2048^2 f32: {peak:.1f} GFLOP/s")
  rng = np.random.default_rng(0)
  rows = []
  for (b, h, wd, ci, co, st) in SHAPES:
    x = jnp.asarray(rng.standard_normal((b, h, wd, ci)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((3, 3, ci, co)) * 0.1, jnp.float32)
    ho, wo = -(-h // st), -(-wd // st)
    flops = 3 * 2 * b * ho * wo * co * 9 * ci
    row = {"shape": [b, h, wd, ci, co, st]}
    ref = None
    for name, f in LOWERINGS.items():
      y = jax.jit(f, static_argnums=2)(x, w, st)
      ref = y if ref is None else ref
      np.testing.assert_allclose(np.asarray(y), np.asarray(ref), rtol=2e-3, atol=2e-3)
      g = jax.jit(jax.grad(lambda x, w, f=f: jnp.sum(f(x, w, st) ** 2), argnums=(0, 1)))
      _, _, med, _ = time_compiled(g, (x, w), args.iters)
      row[name] = {"ms": round(med * 1e3, 3), "peak_fraction": round(flops / med / 1e9 / peak, 3)}
    rows.append(row)
    print(f"{str((b, h, wd, ci, co, st)):>28} " + " | ".join(
        f"{n} {row[n]['ms']:8.2f} ms {row[n]['peak_fraction']:.2f}" for n in LOWERINGS),
          flush=True)
  total = {n: round(sum(r[n]["ms"] for r in rows), 2) for n in LOWERINGS}
  best = round(sum(min(r[n]["ms"] for n in LOWERINGS) for r in rows), 2)
  print(f"sum over shapes (ms): {total}; best lowering per shape: {best}")
  print(json.dumps({"matmul_gflops": round(peak, 1), "rows": rows, "sum_ms": total,
                    "best_per_shape_sum_ms": best, "device": str(jax.devices()[0])}))


if __name__ == "__main__":
  main()
