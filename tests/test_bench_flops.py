"""The jaxpr FLOP counter of the benchmarks (`ilvm_jax.bench.common.matmul_flops`): exact on
hand-counted programs, scan bodies counted `length` times (XLA's cost_analysis counts a loop
body once), vmapped and differentiated programs included."""
import jax
import jax.numpy as jnp
import pytest

from ilvm_jax.bench.common import matmul_flops


def _conv(x, w):
  return jax.lax.conv_general_dilated(x, w, (1, 1), "SAME",
                                      dimension_numbers=("NHWC", "HWIO", "NHWC"))


def test_dot_vmap_and_jit_are_counted_exactly():
  a, b = jnp.ones((4, 8)), jnp.ones((8, 16))
  assert matmul_flops(jnp.dot, a, b) == 2 * 4 * 8 * 16
  assert matmul_flops(jax.jit(jnp.dot), a, b) == 2 * 4 * 8 * 16
  assert matmul_flops(jax.vmap(jnp.dot, (0, None)), jnp.ones((3, 4, 8)), b) == 3 * 2 * 4 * 8 * 16


@pytest.mark.parametrize("length", [1, 7])
def test_scan_body_counts_length_times(length):
  a, b = jnp.ones((4, 8)), jnp.ones((8, 16))

  def f(a, b):
    return jax.lax.scan(lambda c, _: (c, jnp.dot(a, b)), 0.0, None, length=length)[1]

  assert matmul_flops(jax.jit(f), a, b) == length * 2 * 4 * 8 * 16


def test_convolution_and_its_gradient():
  x, w = jnp.ones((2, 10, 10, 3)), jnp.ones((3, 3, 3, 5))
  fwd = 2 * 2 * 10 * 10 * 5 * 27
  assert matmul_flops(_conv, x, w) == fwd
  # The gradient w.r.t. the input and the kernel are two more convolutions of the same size.
  grad = jax.grad(lambda x, w: _conv(x, w).sum(), argnums=(0, 1))
  assert matmul_flops(grad, x, w) == 3 * fwd


def test_kernel_ceiling_collects_every_matmul_once_per_call_and_rebinds_them():
  """`bench.kernel_ceiling.collect_matmul_ops` groups the matmuls / convolutions of a
  differentiated, scanned program with their call counts; their FLOPs add up to
  `matmul_flops`, and a collected equation, re-bound alone, computes the same numbers."""
  import numpy as np

  from ilvm_jax.bench import kernel_ceiling as kc
  x, w, a, b = jnp.ones((2, 10, 10, 3)), jnp.ones((3, 3, 3, 5)), jnp.ones((3, 4, 8)), jnp.ones((8, 16))

  def f(x, w, a, b):
    ys = jax.lax.scan(lambda c, a_t: (c, jnp.dot(a_t, b)), 0.0, a)[1]
    return (_conv(x, w) ** 2).sum() + (ys ** 2).sum()

  g = jax.jit(jax.grad(f, argnums=(0, 1, 2, 3)))
  ops = kc.collect_matmul_ops(jax.make_jaxpr(g)(x, w, a, b).jaxpr)
  assert sum(c * fl for _, c, fl in ops.values()) == matmul_flops(g, x, w, a, b)
  # the scan's dot and its two gradient dots 3x each; the conv and its two gradient convs
  assert sum(c for _, c, _ in ops.values()) == 3 * 3 + 3
  # Re-bound alone on the program's own operands, the forward conv and the scan's dot give
  # the numbers of the convolution and the matmul they came from.
  rng = np.random.default_rng(0)
  xr = jnp.asarray(rng.standard_normal(x.shape), jnp.float32)
  wr = jnp.asarray(rng.standard_normal(w.shape), jnp.float32)
  ar = jnp.asarray(rng.standard_normal(a.shape[1:]), jnp.float32)
  br = jnp.asarray(rng.standard_normal(b.shape), jnp.float32)
  rebound = lambda e, *z: jax.jit(lambda *z: e.primitive.bind(*z, **e.params))(*z)
  shapes = {k: [tuple(v.aval.shape) for v in e.invars] for k, (e, _, _) in ops.items()}
  fwd_conv = [e for k, (e, _, _) in ops.items()
              if shapes[k] == [x.shape, w.shape] and e.outvars[0].aval.shape == (2, 10, 10, 5)]
  fwd_dot = [e for k, (e, _, _) in ops.items() if shapes[k] == [(4, 8), (8, 16)]]
  assert len(fwd_conv) == 1 and len(fwd_dot) == 1
  np.testing.assert_allclose(rebound(fwd_conv[0], xr, wr), _conv(xr, wr), rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(rebound(fwd_dot[0], ar, br), ar @ br, rtol=1e-5, atol=1e-5)
