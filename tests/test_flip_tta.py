"""Mirror test-time augmentation of the detector (`model.det_flip_tta`,
`detection.mirror_inputs` / `merge_mirrored`): the merged head is mirror equivariant."""
import jax.numpy as jnp
import numpy as np

from ilvm_jax import inference
from ilvm_jax.data.hdmap import CH
from ilvm_jax.model import detection as det, ilvm
from tests.test_ilvm import _config, init_with


def _mirror_det(d):
  """Detections of the mirrored scene, expected: y and yaw negated."""
  return dict(d, xy_m=np.asarray(d["xy_m"]) * [1.0, -1.0], yaw_rad=-np.asarray(d["yaw_rad"]))


def test_mirror_inputs_is_an_involution_and_swaps_turn_lanes():
  rng = np.random.default_rng(0)
  lidar = jnp.asarray(rng.random((1, 6, 4, 3)), jnp.float32)
  m = jnp.asarray(rng.random((1, 6, 4, 16)), jnp.float32)
  lm, mm = det.mirror_inputs(lidar, m)
  np.testing.assert_array_equal(np.asarray(lm), np.asarray(lidar)[:, :, ::-1])
  np.testing.assert_array_equal(np.asarray(mm[..., CH["lane_left"]]),
                                np.asarray(m)[:, :, ::-1, CH["lane_right"]])
  np.testing.assert_array_equal(np.asarray(mm[..., CH["drivable"]]),
                                np.asarray(m)[:, :, ::-1, CH["drivable"]])
  l2, m2 = det.mirror_inputs(lm, mm)
  np.testing.assert_array_equal(np.asarray(l2), np.asarray(lidar))
  np.testing.assert_array_equal(np.asarray(m2), np.asarray(m))


def test_merge_mirrored_keeps_outputs_that_agree_with_their_mirror_image():
  """Head outputs encoding boxes, and the outputs encoding the mirrored boxes on the
  mirrored grid, merge to the first: the sign flips and the cell reversal are right."""
  grid = ilvm.build_model(_config()).detection_grid()
  fx, fy = grid.shape
  rng = np.random.default_rng(1)
  centres = np.asarray(grid.cell_centres())
  xy = centres + rng.uniform(-0.5, 0.5, (fx, fy, 2)) * grid.cell_m
  yaw = rng.uniform(-np.pi, np.pi, (fx, fy))
  size = lambda lo, hi: jnp.asarray(rng.uniform(lo, hi, (fx, fy)), jnp.float32)
  length, width = size(3.0, 6.0), size(1.5, 2.5)
  p = det.encode_boxes(jnp.asarray(xy, jnp.float32), jnp.asarray(yaw, jnp.float32), length,
                       width, jnp.asarray(centres), cell_m=grid.cell_m)[None]
  # The mirrored scene's outputs: the mirrored box of cell (i, j) sits at cell (i, fy-1-j).
  pm = det.encode_boxes(jnp.asarray(xy * [1.0, -1.0], jnp.float32)[:, ::-1],
                        jnp.asarray(-yaw, jnp.float32)[:, ::-1], length[:, ::-1],
                        width[:, ::-1], jnp.asarray(centres), cell_m=grid.cell_m)[None]
  logits = jnp.asarray(rng.normal(size=(1, fx, fy)), jnp.float32)
  lg, bp = det.merge_mirrored(logits, p, logits[:, :, ::-1], pm)
  np.testing.assert_allclose(np.asarray(lg), np.asarray(logits), atol=1e-6)
  np.testing.assert_allclose(np.asarray(bp), np.asarray(p), atol=1e-5)


def test_perceive_with_flip_tta_is_mirror_equivariant():
  """With the option the detections of the mirrored scene are the mirrored detections (up
  to front and back); the untrained network alone is not (so the property tests the merge,
  not the network). The box refiner, a second network after the merge, is off here."""
  gaps = {}
  for tta in (True, False):
    _, model, scene, variables = init_with(det_flip_tta=tta, box_refine=False)
    lidar, m = jnp.asarray(scene.lidar), jnp.asarray(scene.map)
    d0, _ = inference.perceive(model, variables, lidar, m)
    d1, _ = inference.perceive(model, variables, *det.mirror_inputs(lidar, m))
    want = _mirror_det(d0)
    s0, s1 = np.asarray(d0["score"]), np.asarray(d1["score"])
    assert np.asarray(d0["valid"]).sum() > 0
    if tta:
      np.testing.assert_array_equal(np.asarray(d1["valid"]), np.asarray(d0["valid"]))
      np.testing.assert_allclose(s1, s0, rtol=1e-5, atol=1e-6)
      ok = np.asarray(d0["valid"])
      np.testing.assert_allclose(np.asarray(d1["xy_m"])[ok], want["xy_m"][ok], atol=1e-4)
      dyaw = np.asarray(d1["yaw_rad"])[ok] - want["yaw_rad"][ok]
      # The same box; front and back come from each scene's own pass (merge_mirrored).
      np.testing.assert_allclose(np.sin(dyaw), 0.0, atol=1e-4)
    gaps[tta] = np.abs(np.sort(s1.ravel()) - np.sort(s0.ravel())).max()
  assert gaps[False] > 1e-4 > gaps[True]
