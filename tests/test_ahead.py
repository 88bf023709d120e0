"""The look-ahead numbers (ilvm_jax.model.ahead): a hand-built scene, permutation, padding,
SE(2) (quarter turns of a square grid), jit == no-jit, and the model reading them."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ilvm_jax.data.hdmap import CH, NUM_MAP_CHANNELS
from ilvm_jax.geometry import BevGrid
from ilvm_jax.model import ahead, ilvm

GRID = BevGrid(80.0, 80.0, 0.5)


def _hand_built():
  """Actor 0 at (-30, 0) heading +x on a red lane to x = -10, a junction x in [-10, 0);
  actor 1 (the leader) 12 m ahead at 6 m/s; actor 2 5 m ahead but 3 m across; actor 3 8 m
  ahead facing back; actor 4 padding holding NaN."""
  nx, ny = GRID.shape
  m = np.zeros((1, nx, ny, NUM_MAP_CHANNELS), np.float32)
  centres = GRID.cell_centres()
  x, y = centres[..., 0], centres[..., 1]
  lane = (np.abs(y) < 1.6) & (x < -10)
  m[0, lane, CH["tl_red"]] = 1.0
  m[0, (np.abs(y) < 8) & (x >= -10) & (x < 0), CH["intersection"]] = 1.0
  xy = np.array([[[-30, 0], [-18, 0.5], [-25, 3.0], [-22, 0], [np.nan, np.nan]]], np.float32)
  yaw = np.array([[0.0, 0.0, 0.0, np.pi, np.nan]], np.float32)
  valid = np.array([[1, 1, 1, 1, 0]], bool)
  vel = np.array([[[9.0, 0.0], [6.0, 0.0], [2.0, 0.0], [4.0, 0.0], [np.nan, np.nan]]],
                 np.float32)
  return m, xy, yaw, valid, vel


def test_hand_built_scene_gives_light_junction_and_leader():
  m, xy, yaw, valid, vel = _hand_built()
  out = np.asarray(ahead.ahead_context(m, GRID, xy, yaw, valid, vel))
  assert out.shape == (1, 5, ahead.NUM_AHEAD)
  a0 = out[0, 0]
  np.testing.assert_allclose(a0[0], 9.0 / ahead.AHEAD_SPEED_SCALE_MPS)
  np.testing.assert_allclose(a0[1:4], [1.0, 0.0, 0.0])            # red under it
  # the junction starts 20 m ahead: ray samples at 0.5, 1.5, ... m, the first in it is #20
  np.testing.assert_allclose(a0[4] * ahead.AHEAD_SAMPLES, 20.0, atol=1e-5)
  np.testing.assert_allclose(a0[5:8], [1.0, 0.0, 0.0])            # red before the junction
  assert a0[8] == 1.0
  np.testing.assert_allclose(a0[9:12], [1.0, 12.0 / ahead.AHEAD_RANGE_M,
                                        6.0 / ahead.AHEAD_SPEED_SCALE_MPS], rtol=1e-5)
  # actor 3 faces back: its leader search looks toward -x, where nothing is; no junction
  # within range behind it either (the map ends at -40 m, 18 m behind it)
  np.testing.assert_allclose(out[0, 3, 9:12], [0.0, 1.0, 0.0])
  np.testing.assert_array_equal(out[0, 4], 0.0)                   # padding
  assert np.all(np.isfinite(out))


def test_permutation_and_padding():
  m, xy, yaw, valid, vel = _hand_built()
  base = np.asarray(ahead.ahead_context(m, GRID, xy, yaw, valid, vel))
  perm = np.array([3, 4, 1, 0, 2])
  out = np.asarray(ahead.ahead_context(m, GRID, xy[:, perm], yaw[:, perm], valid[:, perm],
                                       vel[:, perm]))
  np.testing.assert_allclose(out, base[:, perm], atol=1e-6)
  pad = lambda a, v: np.concatenate([a, np.full(a[:, :3].shape, v, a.dtype)], 1)
  out = np.asarray(ahead.ahead_context(m, GRID, pad(xy, 1e4), pad(yaw, np.nan),
                                       pad(valid, False), pad(vel, np.nan)))
  np.testing.assert_allclose(out[:, :5], base, atol=1e-6)
  np.testing.assert_array_equal(out[:, 5:], 0.0)


def test_quarter_turn_of_the_scene_changes_nothing():
  """Rotating the map raster and every pose by 90 degrees (cell centres map onto cell
  centres on a square grid centred at the ego) leaves the numbers unchanged."""
  m, xy, yaw, valid, vel = _hand_built()
  base = np.asarray(ahead.ahead_context(m, GRID, xy, yaw, valid, vel))
  # np.rot90 (k = 1) puts old[i, j] at new[n - 1 - j, i]: the cell at (x, y) moves to (-y, x)
  m_rot = np.rot90(m, k=1, axes=(1, 2)).copy()
  xy_rot = np.stack([-xy[..., 1], xy[..., 0]], -1)
  yaw_rot = yaw + np.pi / 2
  out = np.asarray(ahead.ahead_context(m_rot, GRID, xy_rot.astype(np.float32),
                                       yaw_rot.astype(np.float32), valid, vel))
  np.testing.assert_allclose(out, base, atol=1e-4)


def test_jit_matches_no_jit():
  m, xy, yaw, valid, vel = _hand_built()
  f = lambda *a: ahead.ahead_context(a[0], GRID, *a[1:])
  np.testing.assert_allclose(np.asarray(jax.jit(f)(m, xy, yaw, valid, vel)),
                             np.asarray(f(m, xy, yaw, valid, vel)), atol=1e-6)


def test_model_reads_the_light_ahead_and_needs_a_velocity():
  """model.ahead_context: the pooled features change when the light ahead of an actor
  changes (backbone features held fixed), and the option without a velocity estimate is
  a named config error."""
  from tests.test_ilvm import init_with
  c, model, scene, variables = init_with(ahead_context=True)
  assert "ahead_features" in variables["params"]
  feats, _ = model.apply(variables, jnp.asarray(scene.lidar), jnp.asarray(scene.map),
                         method=ilvm.ILVM.perceive)
  b = scene.lidar.shape[0]
  xy = np.tile(np.array([[[-10.0, 0.0]]], np.float32), (b, 1, 1))
  yaw = np.zeros((b, 1), np.float32)
  valid = np.ones((b, 1), bool)
  pool = lambda f: model.apply(variables, f, xy, yaw, valid, method=ilvm.ILVM.pool)
  red = np.asarray(feats.map).copy()
  red[..., CH["tl_red"]] = 1.0 - red[..., CH["tl_red"]]
  x0, x1 = pool(feats), pool(feats.replace(map=jnp.asarray(red)))
  assert not np.allclose(np.asarray(x0), np.asarray(x1))
  out = model.apply(variables, scene, rngs={"latent": jax.random.PRNGKey(5)})
  assert np.all(np.isfinite(np.asarray(out["traj"])))
  c.model.motion_roi_size, c.model.local_roi_size = 0, 0
  with pytest.raises(ValueError, match="model.ahead_context"):
    ilvm.build_model(c).init({"params": jax.random.PRNGKey(0),
                              "latent": jax.random.PRNGKey(1)}, scene)
