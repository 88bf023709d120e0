"""Rotated RoI Align and the actor CNN (ilvm_jax.model.roi): sampling pattern in the actor
frame, zeros outside the map and for padding, the custom VJP against autodiff."""
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import test as test_config
from ilvm_jax.geometry import BevGrid
from ilvm_jax.model import roi
from ilvm_jax.model.backbone import num_groups
from tests.helpers import init_module

CFG = test_config.get_config()


# ----------------------------------------------------------------------------- RoI Align


FGRID = BevGrid(144.0, 80.0, 4.0)   # (36, 20) feature cells


def _coord_features():
  c = jnp.asarray(FGRID.cell_centres())                       # (fx, fy, 2): x, y coordinates
  return jnp.concatenate([c, jnp.ones(c.shape[:-1] + (1,))], -1)[None]   # (1, fx, fy, 3)


def test_roi_constant_map_gives_constant_features_inside():
  feats = jnp.full((1,) + FGRID.shape + (2,), 3.5)
  xy = jnp.array([[[0.0, 0.0], [20.0, 5.0]]])
  yaw = jnp.array([[0.7, -2.0]])
  out = roi.rotated_roi_align(feats, FGRID, xy, yaw, behind_m=10, ahead_m=20, side_m=10, size=8)
  assert out.shape == (1, 2, 8, 8, 2)
  np.testing.assert_allclose(np.asarray(out), 3.5, rtol=1e-6)


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2])
def test_roi_samples_coordinate_pattern_in_actor_frame(yaw):
  x0, y0 = 6.0, -4.0
  out = roi.rotated_roi_align(_coord_features(), FGRID, jnp.array([[[x0, y0]]]),
                              jnp.array([[yaw]]), behind_m=10, ahead_m=30, side_m=10, size=4)
  out = np.asarray(out[0, 0])                                 # (R, R, 3)
  u = -10 + (np.arange(4) + 0.5) * 10.0                       # along the heading
  v = -10 + (np.arange(4) + 0.5) * 5.0                        # across, right to left
  if yaw == 0.0:   # rows run along +x, columns along +y
    want_x = x0 + u[:, None] + 0 * v[None]
    want_y = y0 + 0 * u[:, None] + v[None]
  else:            # heading +y: rows run along +y, columns (towards the left) along -x
    want_x = x0 - v[None] + 0 * u[:, None]
    want_y = y0 + u[:, None] + 0 * v[None]
  np.testing.assert_allclose(out[..., 0], want_x, atol=1e-4)
  np.testing.assert_allclose(out[..., 1], want_y, atol=1e-4)


def test_roi_zero_outside_map_and_padding():
  feats = jnp.ones((1,) + FGRID.shape + (1,))
  xy = jnp.array([[[500.0, 0.0], [np.nan, np.nan], [30.0, 0.0]]])
  yaw = jnp.array([[0.0, np.nan, 0.0]])
  valid = jnp.array([[True, False, True]])
  out = np.asarray(roi.rotated_roi_align(feats, FGRID, xy, yaw, valid=valid, size=8))
  assert np.isfinite(out).all()
  np.testing.assert_array_equal(out[0, :2], 0.0)
  # The default region (10 m behind, 70 ahead, 40 each side) at x = 30 m runs off the map.
  assert out[0, 2].max() == 1.0 and out[0, 2].min() == 0.0


def test_roi_gradients_custom_vjp_equal_autodiff_and_jit():
  rng = np.random.default_rng(3)
  feats = jnp.asarray(rng.normal(size=(2,) + FGRID.shape + (5,)), jnp.float32)
  xy = jnp.asarray(rng.uniform(-30, 30, (2, 3, 2)), jnp.float32)
  yaw = jnp.asarray(rng.uniform(-3, 3, (2, 3)), jnp.float32)
  valid = jnp.array([[True, True, False], [True, False, True]])
  w = jnp.asarray(rng.normal(size=(2, 3, 8, 8, 5)), jnp.float32)

  def loss(fn):
    return lambda f: jnp.sum(w * fn(f, FGRID, xy, yaw, valid=valid, size=8) ** 2)

  g_custom = jax.grad(loss(roi.rotated_roi_align))(feats)
  g_ref = jax.grad(loss(roi.rotated_roi_align_reference))(feats)
  g_jit = jax.jit(jax.grad(loss(roi.rotated_roi_align)))(feats)
  assert float(jnp.abs(g_custom).sum()) > 0                # gradients reach the feature map
  assert float(jnp.abs(g_custom).max()) > 0 and not np.all(np.asarray(g_custom) != 0)
  np.testing.assert_allclose(np.asarray(g_custom), np.asarray(g_ref), rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(g_jit), np.asarray(g_ref), rtol=1e-5, atol=1e-5)
  f_jit = jax.jit(lambda f: roi.rotated_roi_align(f, FGRID, xy, yaw, valid=valid, size=8))(feats)
  f_eager = roi.rotated_roi_align(feats, FGRID, xy, yaw, valid=valid, size=8)
  np.testing.assert_allclose(np.asarray(f_jit), np.asarray(f_eager), atol=1e-5)
  # Positions are constants for the custom VJP.
  gxy = jax.grad(lambda p: jnp.sum(roi.rotated_roi_align(feats, FGRID, p, yaw, size=8)))(xy)
  np.testing.assert_array_equal(np.asarray(gxy), 0.0)


def test_actor_cnn_shape():
  m = CFG.model
  r = (m.roi_size + 1) // 2                                   # the taps of the RoI
  x = jnp.ones((2, 3, r, r, CFG.model.header_filters))
  cnn = roi.ActorCNN(tuple(m.actor_cnn_filters), m.actor_feature_dim, m.groups)
  params = init_module(cnn, x)
  out = jax.jit(cnn.apply)(params, x)
  assert out.shape == (2, 3, m.actor_feature_dim) and bool(jnp.all(jnp.isfinite(out)))


def test_roi_non_square_grid():
  """size = (R_along, R_across): rows and columns get their own spacing."""
  out = roi.rotated_roi_align(_coord_features(), FGRID, jnp.array([[[6.0, -4.0]]]),
                              jnp.array([[0.0]]), behind_m=10, ahead_m=30, side_m=10,
                              size=(4, 2))
  assert out.shape == (1, 1, 4, 2, 3)
  u = -10 + (np.arange(4) + 0.5) * 10.0
  v = -10 + (np.arange(2) + 0.5) * 10.0
  np.testing.assert_allclose(np.asarray(out[0, 0, ..., 0]), 6.0 + u[:, None] + 0 * v, atol=1e-4)
  np.testing.assert_allclose(np.asarray(out[0, 0, ..., 1]), -4.0 + v[None] + 0 * u[:, None],
                             atol=1e-4)


@pytest.mark.parametrize("size", [8, 7, (6, 5)])
def test_taps_only_samples_the_strided_conv_taps(size):
  """taps_only returns exactly the rows and columns strided_conv_taps names of the full RoI
  (odd ones of an even axis, even ones of an odd axis), forward and backward."""
  feats = jax.random.normal(jax.random.PRNGKey(0), (1,) + FGRID.shape + (3,))
  xy, yaw = jnp.array([[[3.0, -2.0], [-5.0, 4.0]]]), jnp.array([[0.4, -2.0]])
  rows, cols = roi.roi_shape(size)
  kw = dict(behind_m=6.0, ahead_m=10.0, side_m=5.0, size=size)
  full = roi.rotated_roi_align(feats, FGRID, xy, yaw, **kw)
  taps = roi.rotated_roi_align(feats, FGRID, xy, yaw, taps_only=True, **kw)
  ref = full[:, :, roi.strided_conv_taps(rows)][:, :, :, roi.strided_conv_taps(cols)]
  assert taps.shape == (1, 2, (rows + 1) // 2, (cols + 1) // 2, 3)
  np.testing.assert_allclose(np.asarray(taps), np.asarray(ref), atol=1e-6)
  w = jax.random.normal(jax.random.PRNGKey(1), taps.shape)
  g = jax.grad(lambda f: jnp.sum(w * roi.rotated_roi_align(f, FGRID, xy, yaw, taps_only=True,
                                                           **kw)))(feats)
  g_ref = jax.grad(lambda f: jnp.sum(w * roi.rotated_roi_align(f, FGRID, xy, yaw, **kw)[
      :, :, roi.strided_conv_taps(rows)][:, :, :, roi.strided_conv_taps(cols)]))(feats)
  np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), atol=1e-5)


class _StridedActorCNN(nn.Module):
  """The ActorCNN as the paper describes it: every conv 3x3, stride 2, dilation 2 on the
  full R x R RoI (the same parameter names)."""
  filters: tuple
  feature_dim: int
  groups: int

  @nn.compact
  def __call__(self, x):
    b, n = x.shape[:2]
    x = x.reshape((b * n,) + x.shape[2:])
    for k, f in enumerate(self.filters):
      x = nn.Conv(f, (3, 3), strides=(2, 2), kernel_dilation=(2, 2), padding="SAME",
                  use_bias=False, name=f"conv{k}")(x)
      x = nn.relu(nn.GroupNorm(num_groups=num_groups(self.groups, f), name=f"gn{k}")(x))
    return nn.Dense(self.feature_dim, name="out")(jnp.max(x, (1, 2))).reshape(b, n, -1)


@pytest.mark.parametrize("r", [16, 8, 7])
def test_actor_cnn_on_the_taps_is_the_strided_cnn_on_the_full_roi(r):
  full = jax.random.normal(jax.random.PRNGKey(2), (2, 3, r, r, 5))
  filters, dim, groups = (8, 8, 16, 16), 12, 4
  ref = _StridedActorCNN(filters, dim, groups)
  params = init_module(ref, full)
  taps = full[:, :, roi.strided_conv_taps(r)][:, :, :, roi.strided_conv_taps(r)]
  ours = roi.ActorCNN(filters, dim, groups).apply(params, taps)
  np.testing.assert_allclose(np.asarray(ours), np.asarray(ref.apply(params, full)),
                             rtol=1e-4, atol=1e-5)
