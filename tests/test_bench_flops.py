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
