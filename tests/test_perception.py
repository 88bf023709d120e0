"""Tests of the perception half: backbone, detection (coding, targets, NMS, voting).
The rotated IoU itself is tested in test_geometry, RoI Align and the actor CNN in test_roi."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from configs import paper as paper_config
from configs import test as test_config
from ilvm_jax.geometry import BevGrid
from ilvm_jax.model import backbone as bb
from ilvm_jax.model.specs import BackboneSpec
from ilvm_jax.model import detection as det
from ilvm_jax.types import Actors
from tests.helpers import init_module

CFG = test_config.get_config()


def _grid(cfg=CFG):
  return BevGrid(cfg.data.length_m, cfg.data.width_m, cfg.data.cell_m)


def _lidar_channels(cfg):
  return cfg.data.lidar.num_sweeps * int(round(cfg.data.height_m / cfg.data.height_bin_m))


# ------------------------------------------------------------------------------- backbone


def test_backbone_output_shape_test_config():
  grid = _grid()
  nx, ny = grid.shape
  rng = np.random.default_rng(0)
  lidar = jnp.asarray(rng.uniform(size=(2, nx, ny, _lidar_channels(CFG))) > 0.9, jnp.float32)
  hd = jnp.asarray(rng.uniform(size=(2, nx, ny, 13)), jnp.float32)
  model = bb.Backbone(BackboneSpec.from_config(CFG.model))
  params = init_module(model, lidar[:, :8, :8], hd[:, :8, :8])   # params do not depend on nx, ny
  apply = jax.jit(model.apply)
  out, det_out = apply(params, lidar, hd)
  assert out.shape == (2,) + bb.feature_grid(grid).shape + (CFG.model.header_filters,)
  assert bool(jnp.all(jnp.isfinite(out)))
  assert det_out.shape[:3] == (2,) + bb.detection_grid(grid, CFG.model.det_stride).shape
  # Examples in a batch are independent (GroupNorm normalises per example).
  out0, det0 = apply(params, lidar[:1], hd[:1])
  np.testing.assert_allclose(out0[0], out[0], atol=1e-4)
  np.testing.assert_allclose(det0[0], det_out[0], atol=1e-4)


def test_backbone_pads_grids_not_divisible_by_8_and_rejects_bad_grids():
  model = bb.Backbone(BackboneSpec.from_config(CFG.model))
  x, m = jnp.zeros((1, 36, 20, 3)), jnp.zeros((1, 36, 20, 2))   # 36, 20: multiples of 4, not 8
  params = jax.eval_shape(model.init, jax.random.key(0), x, m)
  out, _ = jax.eval_shape(model.apply, params, x, m)
  assert out.shape == (1, 9, 5, CFG.model.header_filters)
  with pytest.raises(ValueError, match="data.cell_m"):
    jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 34, 20, 3)),
                   jnp.zeros((1, 34, 20, 2)))


@settings(max_examples=10, deadline=None)
@given(k=st.sampled_from([2, 4]), c=st.integers(1, 5), seed=st.integers(0, 1000))
def test_patch_stem_is_a_conv_with_kernel_equal_to_stride(k, c, seed):
  """PatchStem's space-to-depth + matmul is a (k, k) conv with stride k (VALID), the same
  weights reshaped, before the GroupNorm."""
  x = jax.random.normal(jax.random.PRNGKey(seed), (2, 4 * k, 2 * k, c))
  w = jax.random.normal(jax.random.PRNGKey(seed + 1), (k, k, c, 6))
  ref = jax.lax.conv_general_dilated(x, w, (k, k), "VALID",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
  ours = bb.space_to_depth(x, k) @ w.reshape(k * k * c, 6)
  np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)


def test_backbone_with_patch_stem_shapes_and_key_errors():
  """input_patch = 2: the streams start on the 2x grid, the outputs keep their grids; a bad
  input_patch or a det_stride finer than the patch is refused naming the key."""
  cfg = test_config.get_config()
  cfg.model.input_patch = 2
  cfg.model.lidar_layers, cfg.model.lidar_filters = (1, 1, 1), (8, 8, 8)
  cfg.model.map_layers, cfg.model.map_filters = (1, 1, 1), (4, 8, 8)
  cfg.model.strides = (1, 2, 2)
  cfg.model.header_kernels = (1, 3)
  cfg.model.det_stride = 2
  cfg.model.det_neck_kernel = 1
  x, m = jnp.zeros((1, 40, 24, 3)), jnp.zeros((1, 40, 24, 2))   # 40, 24: multiples of 8
  model = bb.Backbone(BackboneSpec.from_config(cfg.model))
  params = jax.eval_shape(model.init, jax.random.key(0), x, m)
  assert "stem" in params["params"]["lidar"] and "block0" in params["params"]["lidar"]
  assert params["params"]["lidar"]["stem"]["Dense_0"]["kernel"].shape == (12, 8)
  assert params["params"]["header0"]["Dense_0"]["kernel"].shape == (24 + 20, 16)   # 1x1: a Dense
  out, det_out = jax.eval_shape(model.apply, params, x, m)
  assert out.shape == (1, 10, 6, cfg.model.header_filters)
  assert det_out.shape == (1, 20, 12, cfg.model.det_neck_filters)
  cfg.model.det_stride = 1
  with pytest.raises(ValueError, match="model.det_stride"):
    jax.eval_shape(bb.Backbone(BackboneSpec.from_config(cfg.model)).init, jax.random.key(0), x, m)
  cfg.model.det_stride, cfg.model.input_patch = 2, 3
  with pytest.raises(ValueError, match="model.input_patch"):
    jax.eval_shape(bb.Backbone(BackboneSpec.from_config(cfg.model)).init, jax.random.key(0), x, m)


@settings(max_examples=20, deadline=None)
@given(h=st.integers(4, 13), w=st.integers(4, 13), k=st.sampled_from([2, 4]),
       seed=st.integers(0, 1000))
def test_resample_pooling_equals_flax_avg_pool_value_and_gradient(h, w, k, seed):
  """bb.resample's reshape-mean pooling is nn.avg_pool (VALID, window = stride = k), also
  for sizes that are not multiples of k (the remainder is dropped), and so is its gradient."""
  import flax.linen as nn
  x = jax.random.normal(jax.random.PRNGKey(seed), (2, h, w, 3))
  ref = lambda x: nn.avg_pool(x, (k, k), strides=(k, k), padding="VALID")
  ours = lambda x: bb.resample(x, 1.0 / k)
  np.testing.assert_allclose(ours(x), ref(x), rtol=1e-6, atol=1e-6)
  g = jax.random.normal(jax.random.PRNGKey(seed + 1), ref(x).shape)
  gr = jax.grad(lambda x: jnp.sum(ref(x) * g))(x)
  go = jax.grad(lambda x: jnp.sum(ours(x) * g))(x)
  np.testing.assert_allclose(go, gr, rtol=1e-6, atol=1e-6)


def test_paper_config_builds():
  cfg = paper_config.get_config()
  grid = _grid(cfg)
  nx, ny = grid.shape
  assert (nx, ny) == (720, 400)
  model = bb.Backbone(BackboneSpec.from_config(cfg.model))
  lidar = jax.ShapeDtypeStruct((1, nx, ny, _lidar_channels(cfg)), jnp.float32)
  hd = jax.ShapeDtypeStruct((1, nx, ny, 13), jnp.float32)
  params = jax.eval_shape(model.init, jax.random.key(0), lidar, hd)
  out, _ = jax.eval_shape(model.apply, params, lidar, hd)
  assert out.shape == (1, 180, 100, 256)
  assert sum(p.size for p in jax.tree.leaves(params)) > 5_000_000


def test_num_groups_divides():
  for g, c in ((8, 96), (32, 250), (4, 6), (8, 3), (32, 13)):
    k = bb.num_groups(g, c)
    assert 1 <= k <= min(g, c) and c % k == 0


# ------------------------------------------------------------------------------- box coding


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-70, 70), y=st.floats(-38, 38), yaw=st.floats(-3.1, 3.1),
       length=st.floats(0.5, 20.0), width=st.floats(0.5, 4.0))
def test_decode_inverts_encode(x, y, yaw, length, width):
  grid = bb.feature_grid(_grid())
  centres = jnp.asarray(grid.cell_centres())
  fx, fy = grid.shape
  xy = jnp.broadcast_to(jnp.array([x, y], jnp.float32), (1, fx, fy, 2))
  full = lambda v: jnp.full((1, fx, fy), v, jnp.float32)
  params = det.encode_boxes(xy, full(yaw), full(length), full(width), centres,
                            cell_m=grid.cell_m)
  dxy, dyaw, dl, dw = det.decode_boxes(params, grid)
  np.testing.assert_allclose(dxy, xy, atol=1e-4)
  np.testing.assert_allclose(np.asarray(dl), length, rtol=1e-5)
  np.testing.assert_allclose(np.asarray(dw), width, rtol=1e-5)
  err = (np.asarray(dyaw) - yaw + np.pi) % (2 * np.pi) - np.pi
  np.testing.assert_allclose(err, 0.0, atol=1e-5)


# ---------------------------------------------------------------------------------- NMS


def test_nms_keeps_higher_of_overlapping_and_both_distant():
  boxes = jnp.array([[0.0, 0.0, 0.0, 4.5, 2.0],      # overlaps box 1, lower score
                     [0.3, 0.1, 0.1, 4.5, 2.0],
                     [30.0, 10.0, 1.0, 4.5, 2.0],    # far away
                     [-30.0, 0.0, 0.0, 4.5, 2.0]])   # far, but invalid
  scores = jnp.array([0.6, 0.9, 0.5, 0.99])
  valid = jnp.array([True, True, True, False])
  idx, ok = jax.jit(lambda b, s, v: det.nms(b, s, 0.1, 3, valid=v, top_k=4))(boxes, scores, valid)
  assert list(np.asarray(ok)) == [True, True, False]
  assert list(np.asarray(idx)[:2]) == [1, 2]
  # Without the overlap partner both are kept, in score order.
  idx, ok = jax.jit(lambda b, s: det.nms(b, s, 0.1, 2))(boxes[jnp.array([0, 2])],
                                                        scores[jnp.array([0, 2])])
  assert list(np.asarray(idx)) == [0, 1] and bool(ok.all())


def test_nms_top_k_preselection():
  boxes = jnp.stack([jnp.arange(10.0) * 10, jnp.zeros(10), jnp.zeros(10), jnp.full(10, 4.0),
                     jnp.full(10, 2.0)], -1)
  scores = jnp.arange(10.0)
  idx, ok = jax.jit(lambda b, s: det.nms(b, s, 0.1, 5, top_k=3))(boxes, scores)
  assert list(np.asarray(idx)[np.asarray(ok)]) == [9, 8, 7]


# -------------------------------------------------------------------------------- targets


def _actors(xy, yaw, length, width, valid, points=None):
  b, n = valid.shape
  z = np.zeros((b, n), np.float32)
  points = np.full((b, n), 10, np.int32) if points is None else np.asarray(points, np.int32)
  return Actors(
      xy_m=np.asarray(xy, np.float32), yaw_rad=np.asarray(yaw, np.float32),
      length_m=np.asarray(length, np.float32), width_m=np.asarray(width, np.float32),
      speed_mps=z, class_id=np.zeros((b, n), np.int32), track_id=np.zeros((b, n), np.int32),
      valid=np.asarray(valid, bool),
      past_xy_m=np.zeros((b, n, 2, 2), np.float32), past_yaw_rad=np.zeros((b, n, 2), np.float32),
      past_valid=np.ones((b, n, 2), bool), future_xy_m=np.zeros((b, n, 3, 2), np.float32),
      future_yaw_rad=np.zeros((b, n, 3), np.float32), future_valid=np.ones((b, n, 3), bool),
      num_points_last=points, num_points_all=10 * points)


def test_detection_targets_ignore_invisible_actors():
  """An actor without returns is not a positive: its cells are ignored, except where a
  visible actor claims them; the visible actor's targets are those of the scene without it."""
  grid = bb.feature_grid(_grid())
  xy = [[[0.3, 0.7], [20.0, -10.0], [3.0, 0.7]]]
  yaw, length, width = [[0.0, 0.5, 0.0]], [[12.0, 10.0, 12.0]], [[6.0, 6.0, 6.0]]
  valid = np.array([[True, True, True]])
  seen = _actors(xy, yaw, length, width, valid, points=[[5, 0, 0]])
  cls, box, pos, ign = det.detection_targets(seen, grid, 1)
  alone = _actors(xy, yaw, length, width, np.array([[True, False, False]]))
  cls_a, box_a, pos_a, ign_a = det.detection_targets(alone, grid, 1)
  np.testing.assert_array_equal(np.asarray(pos), np.asarray(pos_a))
  np.testing.assert_array_equal(np.asarray(box), np.asarray(box_a))
  assert not bool(jnp.any(ign_a)) and not bool(jnp.any(ign & pos))
  # Actor 1 (alone in its area) is all ignored; actor 2 overlaps actor 0 and keeps only the
  # cells actor 0 does not claim.
  every = _actors(xy, yaw, length, width, valid)
  _, _, pos_all, _ = det.detection_targets(every, grid, 1)
  only1 = _actors(xy, yaw, length, width, np.array([[False, True, False]]))
  only2 = _actors(xy, yaw, length, width, np.array([[False, False, True]]))
  p1 = np.asarray(det.detection_targets(only1, grid, 1)[2])
  p2 = np.asarray(det.detection_targets(only2, grid, 1)[2])
  np.testing.assert_array_equal(np.asarray(ign), (p1 | p2) & ~np.asarray(pos))
  assert np.asarray(ign).sum() > 0 and (p2 & np.asarray(pos)).sum() > 0
  # min_points = 0: everyone is visible again.
  np.testing.assert_array_equal(np.asarray(det.detection_targets(seen, grid, 0)[2]),
                                np.asarray(pos_all))


def test_detection_targets_heat_grows_with_actor_size():
  """heat_size_fraction f: the Gaussian's std along / across the actor is max(sigma, f x
  length / width): a long bus keeps heat along its axis, a small car is unchanged, and f = 0
  is the isotropic map."""
  grid = bb.feature_grid(_grid())
  centre = grid.cell_centres()[grid.shape[0] // 2, grid.shape[1] // 2]
  xy = [[[float(centre[0]), float(centre[1])], [float(centre[0]), float(centre[1]) + 12.0]]]
  yaw, length, width = [[np.pi / 2, 0.0]], [[12.0, 1.2]], [[2.5, 1.0]]
  actors = _actors(xy, yaw, length, width, np.array([[True, True]]), points=[[50, 50]])
  iso = np.asarray(det.detection_targets(actors, grid, 1)[0])[0]
  np.testing.assert_array_equal(
      iso, np.asarray(det.detection_targets(actors, grid, 1, 0.0)[0])[0])
  big = np.asarray(det.detection_targets(actors, grid, 1, 1.0 / 6.0)[0])[0]
  i, j = grid.shape[0] // 2, grid.shape[1] // 2
  cell = grid.cell_m
  along = int(round(2.0 / cell))              # 2 m along the bus (its yaw is +y)
  sigma = det.HEATMAP_SIGMA_CELLS * cell
  np.testing.assert_allclose(big[i, j + along], np.exp(-0.5 * (along * cell / 2.0) ** 2),
                             rtol=1e-5)
  np.testing.assert_allclose(iso[i, j + along], np.exp(-0.5 * (along * cell / sigma) ** 2),
                             rtol=1e-4, atol=1e-12)
  # Across the bus (2.5 m wide, 2.5 / 6 < sigma) and around the small car: unchanged.
  np.testing.assert_allclose(big[i + 1, j], iso[i + 1, j], rtol=1e-5)
  jc = j + int(round(12.0 / cell))
  np.testing.assert_allclose(big[i - 1: i + 2, jc - 1: jc + 2], iso[i - 1: i + 2, jc - 1: jc + 2],
                             rtol=1e-5)
  assert big[i, j] == 1.0 and big[i, jc] == 1.0


def test_detection_targets_positive_cells_inside_boxes():
  grid = bb.feature_grid(_grid())   # 4 m cells in the test config
  xy = [[[0.3, 0.7], [20.0, -10.0], [-40.0, 15.0], [np.nan, np.nan]],
        [[5.0, 5.0], [5.0, 5.0], [0.0, 0.0], [0.0, 0.0]]]
  yaw = [[0.4, 1.2, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]
  length = [[16.0, 2.0, 12.0, 4.0], [4.0, 4.0, 4.0, 4.0]]   # actor 1: smaller than a cell
  width = [[6.0, 1.0, 3.0, 2.0], [2.0, 2.0, 2.0, 2.0]]
  valid = np.array([[True, True, True, False], [False, False, False, False]])
  actors = _actors(xy, yaw, length, width, valid)
  cls, box, pos, ign = jax.jit(det.detection_targets, static_argnums=1)(actors, grid)
  cls2, _, _, _ = det.detection_targets(actors, grid)
  assert not bool(jnp.any(ign))    # every actor of this scene is visible
  np.testing.assert_array_equal(np.asarray(cls), np.asarray(cls2))
  fx, fy = grid.shape
  assert cls.shape == (2, fx, fy) and box.shape == (2, fx, fy, 6) and pos.dtype == jnp.bool_
  pos, box = np.asarray(pos), np.asarray(box)
  assert not pos[1].any()                                    # no valid actors, no positives
  # Heat map: 1 exactly at the valid actors' centre cells, a Gaussian of the distance to the
  # nearest centre elsewhere, nothing in the scene without actors.
  heat = np.asarray(cls)
  centre_ij = np.floor(grid.xy_to_ij(np.asarray(xy[0][:3], np.float32))).astype(int)
  np.testing.assert_array_equal(np.argwhere(heat[0] == 1.0), centre_ij[np.lexsort(centre_ij.T[::-1])])
  assert (heat[1] == 0).all() and (heat >= 0).all() and (heat <= 1).all()
  d2 = np.min(np.sum((grid.cell_centres()[..., None, :] - np.asarray(xy[0][:3])) ** 2, -1), -1)
  sigma = det.HEATMAP_SIGMA_CELLS * grid.cell_m
  expect = np.where(heat[0] == 1.0, 1.0, np.exp(-d2 / (2 * sigma ** 2)))
  np.testing.assert_allclose(heat[0], expect, rtol=1e-4, atol=1e-6)
  assert np.isfinite(box).all()
  centres = grid.cell_centres()
  dxy, dyaw, dl, dw = (np.asarray(a) for a in det.decode_boxes(jnp.asarray(box), grid))
  counts = np.zeros(3, int)
  for i, j in zip(*np.nonzero(pos[0])):
    # The decoded target is one of the valid actors, and the cell is inside it or holds its
    # centre.
    k = int(np.argmin(np.sum((np.asarray(xy[0][:3]) - dxy[0, i, j]) ** 2, -1)))
    np.testing.assert_allclose(dxy[0, i, j], xy[0][k], atol=1e-4)
    np.testing.assert_allclose([dl[0, i, j], dw[0, i, j]], [length[0][k], width[0][k]], rtol=1e-5)
    c, s = np.cos(yaw[0][k]), np.sin(yaw[0][k])
    d = centres[i, j] - np.asarray(xy[0][k])
    lx, ly = c * d[0] + s * d[1], -s * d[0] + c * d[1]
    in_box = abs(lx) <= length[0][k] / 2 + 1e-4 and abs(ly) <= width[0][k] / 2 + 1e-4
    holds_centre = np.all(np.abs(d) <= grid.cell_m / 2 + 1e-4)
    assert in_box or holds_centre
    counts[k] += 1
  assert (counts >= 1).all()            # even the 2 x 1 m actor on 4 m cells
  assert counts[0] >= 4                 # the 16 x 6 m one covers several cells
  # Every cell centre inside a valid box is positive.
  for k in range(3):
    c, s = np.cos(yaw[0][k]), np.sin(yaw[0][k])
    d = centres - np.asarray(xy[0][k])
    lx, ly = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    inside = (np.abs(lx) < length[0][k] / 2 - 1e-3) & (np.abs(ly) < width[0][k] / 2 - 1e-3)
    assert pos[0][inside].all()


def test_detect_recovers_encoded_boxes():
  grid = bb.feature_grid(_grid())
  fx, fy = grid.shape
  centres = jnp.asarray(grid.cell_centres())
  true_xy = np.array([[10.2, 3.1], [-20.5, -8.0], [40.0, 20.0]], np.float32)
  true_yaw = np.array([0.3, -2.0, 1.5], np.float32)
  cells = np.floor(np.asarray(grid.xy_to_ij(true_xy))).astype(int)
  params = jnp.zeros((1, fx, fy, 6)).at[..., 4].set(1.0)
  logits = jnp.full((1, fx, fy), -8.0)
  for k, (i, j) in enumerate(cells):
    p = det.encode_boxes(jnp.asarray(true_xy[k]), jnp.asarray(true_yaw[k]), jnp.asarray(4.5),
                         jnp.asarray(2.0), centres[i, j], cell_m=grid.cell_m)
    params = params.at[0, i, j].set(p)
    logits = logits.at[0, i, j].set(3.0 - k)
  # A duplicate of box 0 next to it with a lower score: removed by NMS.
  i, j = cells[0]
  p = det.encode_boxes(jnp.asarray(true_xy[0] + [0.5, 0.0]), jnp.asarray(0.3), jnp.asarray(4.5),
                       jnp.asarray(2.0), centres[i + 1, j], cell_m=grid.cell_m)
  params = params.at[0, i + 1, j].set(p)
  logits = logits.at[0, i + 1, j].set(0.5)
  fn = jax.jit(lambda lg, bp: det.detect(lg, bp, grid, max_detections=5, nms_iou=0.1,
                                         score_threshold=0.1, top_k=16))
  out = fn(logits, params)
  assert out["xy_m"].shape == (1, 5, 2) and out["valid"].shape == (1, 5)
  assert list(np.asarray(out["valid"][0])) == [True, True, True, False, False]
  np.testing.assert_allclose(np.asarray(out["xy_m"][0, :3]), true_xy, atol=1e-4)
  np.testing.assert_allclose(np.asarray(out["yaw_rad"][0, :3]), true_yaw, atol=1e-5)
  np.testing.assert_allclose(np.asarray(out["score"][0, :3]),
                             jax.nn.sigmoid(jnp.array([3.0, 2.0, 1.0])), rtol=1e-6)


def test_vote_boxes_weighted_mean_of_overlapping_candidates():
  kept = jnp.asarray([[0.0, 0.0, 0.1, 4.0, 2.0], [30.0, 0.0, 0.0, 4.0, 2.0]])
  cand = jnp.asarray([[0.0, 0.0, 0.1, 4.0, 2.0],
                      [0.4, 0.2, 0.1 + np.pi, 5.0, 2.0],     # reversed heading, overlapping
                      [0.0, 3.0, 0.1, 4.0, 2.0],             # beside it: IoU 0
                      [30.0, 0.0, 0.0, 4.0, 2.0]])
  w = jnp.asarray([3.0, 1.0, 5.0, 0.0])
  out = np.asarray(jax.jit(det.vote_boxes, static_argnums=3)(kept, cand, w, 0.5))
  np.testing.assert_allclose(out[0, :2], [0.1, 0.05], atol=1e-5)
  np.testing.assert_allclose(out[0, 3], np.exp(0.75 * np.log(4.0) + 0.25 * np.log(5.0)),
                             rtol=1e-5)
  np.testing.assert_allclose(out[0, [2, 4]], [0.1, 2.0], atol=1e-5)  # the flip did not cancel
  np.testing.assert_allclose(out[1], kept[1], atol=1e-6)           # only zero weights: as is


def test_detect_with_voting_keeps_the_threshold_prefix_property():
  """Detections at a threshold are the high-score prefix of those at threshold 0, voted
  boxes included (voting reads the top-k candidates whatever the threshold)."""
  grid = bb.feature_grid(_grid())
  fx, fy = grid.shape
  rng = np.random.default_rng(2)
  # Every cell regresses a noisy box of its nearest car, scored by closeness (as a head does).
  cars = rng.uniform([-60, -30], [60, 30], size=(12, 2))
  centres = np.asarray(grid.cell_centres())
  d = np.linalg.norm(centres[:, :, None] - cars, axis=-1)
  near = cars[np.argmin(d, -1)] + rng.normal(size=(fx, fy, 2)) * 0.3
  logits = jnp.asarray(3.0 - d.min(-1) + rng.normal(size=(fx, fy)) * 0.3)[None]
  full = lambda v: jnp.full((1, fx, fy), v, jnp.float32)
  params = det.encode_boxes(jnp.asarray(near[None], jnp.float32), full(0.2), full(4.5),
                            full(1.9), jnp.asarray(centres), cell_m=grid.cell_m)
  run = jax.jit(lambda thr, v: det.detect(logits, params, grid, max_detections=32, nms_iou=0.1,
                                          score_threshold=thr, top_k=128, vote_iou=v),
                static_argnums=1)
  low, high, plain = run(0.0, 0.5), run(0.9, 0.5), run(0.0, 0.0)
  n = int(np.sum(high["valid"]))
  assert 0 < n < int(np.sum(low["valid"]))
  for k in ("xy_m", "yaw_rad", "length_m", "width_m", "score"):
    np.testing.assert_allclose(np.asarray(high[k])[0, :n], np.asarray(low[k])[0, :n], atol=1e-6)
  np.testing.assert_array_equal(np.asarray(low["score"]), np.asarray(plain["score"]))
  assert np.abs(np.asarray(low["xy_m"]) - np.asarray(plain["xy_m"])).max() > 1e-3


def test_recall_threshold():
  scores = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4])
  tp = np.array([True, False, True, True, False, True])
  assert det.recall_threshold(scores, tp, 5, 0.6) == 0.6     # 3 of 5 at >= 0.6
  assert det.recall_threshold(scores, tp, 5, 0.2) == 0.9
  assert det.recall_threshold(scores, tp, 5, 0.9) == 0.4     # unreachable: keep everything
  assert det.recall_threshold(scores, tp, 0, 0.9) == float("inf")
  # Ties are not split: both 0.7 detections come in together.
  assert det.recall_threshold([0.9, 0.7, 0.7], [False, True, False], 1, 1.0) == 0.7


def test_detection_head_shapes():
  head = det.DetectionHead(CFG.model.det_hidden, CFG.model.groups)
  x = jnp.ones((2, 9, 5, 16))
  params = init_module(head, x)
  logits, box = jax.jit(head.apply)(params, x)
  assert logits.shape == (2, 9, 5) and box.shape == (2, 9, 5, 6)


def test_sensor_coordinates_geometry():
  """Mirror-symmetric about the ego at the grid centre, one scale on both axes, unit bearing."""
  c = np.asarray(det.sensor_coordinates(8, 4))
  assert c.shape == (8, 4, 4)
  np.testing.assert_allclose(c[::-1, :, 0], -c[:, :, 0], atol=1e-6)   # x flips with i
  np.testing.assert_allclose(c[:, ::-1, 1], -c[:, :, 1], atol=1e-6)   # y flips with j
  np.testing.assert_allclose(c[1, 0, 0] - c[0, 0, 0], c[0, 1, 1] - c[0, 0, 1], atol=1e-6)
  np.testing.assert_allclose(np.hypot(c[..., 2], c[..., 3]), 1.0, atol=1e-6)
  np.testing.assert_allclose(np.arctan2(c[..., 3], c[..., 2]),
                             np.arctan2(c[..., 1], c[..., 0]), atol=1e-6)


@pytest.mark.parametrize("coords", [False, True])
def test_detection_head_translation(coords):
  """Without the sensor coordinates the head is translation equivariant (a feature pattern
  moved by a few cells moves its outputs); with them the same pattern elsewhere reads out
  differently, which is what lets the box depend on the viewing direction."""
  head = det.DetectionHead(8, 4, 3, coords)
  rng = np.random.default_rng(0)
  x = np.zeros((1, 16, 12, 5), np.float32)
  x[0, 3:6, 3:6] = rng.normal(size=(3, 3, 5))
  moved = np.roll(x, (7, 4), axis=(1, 2))
  params = init_module(head, jnp.asarray(x))
  (l0, b0), (l1, b1) = (head.apply(params, jnp.asarray(v)) for v in (x, moved))
  same = np.allclose(np.asarray(l0)[0, 2:7, 2:7], np.asarray(l1)[0, 9:14, 6:11], atol=1e-5) and \
      np.allclose(np.asarray(b0)[0, 2:7, 2:7], np.asarray(b1)[0, 9:14, 6:11], atol=1e-5)
  assert same != coords
