"""Tests of the simulated LiDAR (ilvm_jax.data.lidar, lidar_voxels): ray casting, occlusion,
ego-motion compensation, voxels."""
import math
import time

import ml_collections
import numpy as np
import pytest

from configs import default, paper
from ilvm_jax import geometry
from ilvm_jax.data import lidar, lidar_voxels
from ilvm_jax.types import ValidationError


def _lidar_cfg(**overrides):
  c = default.get_config().data.lidar
  c.range_noise_m = 0.0
  c.dropout = 0.0
  for k, v in overrides.items():
    c[k] = v
  return c


def _box(x, y, yaw=0.0, length=4.0, width=2.0, z_bottom=0.0, height=1.5):
  return np.array([[x, y, yaw, length, width, z_bottom, height]], np.float64)


def _box_sdf(points, box):
  """Signed distance (m) of (M, 3) points to one (7,) box surface (negative inside)."""
  local = geometry.to_frame(points[:, :2].astype(np.float64), box[:2], box[2])
  zc = box[5] + box[6] / 2
  q = np.abs(np.concatenate([local, points[:, 2:] - zc], -1)) - np.array(
      [box[3] / 2, box[4] / 2, box[6] / 2])
  outside = np.linalg.norm(np.maximum(q, 0), axis=-1)
  return outside + np.minimum(q.max(-1), 0)


def _reference_first_hit(sensor_xyz, direction, boxes, return_box=False):
  """Brute-force 3D ray vs (ground + oriented boxes): first hit distance along the ray
  (and the index of the box hit, -1 for the ground or nothing, with return_box)."""
  best, best_k = np.inf, -1
  if direction[2] < 0:
    best = -sensor_xyz[2] / direction[2]
  for k, b in enumerate(boxes):
    o = np.concatenate([geometry.to_frame(sensor_xyz[:2], b[:2], b[2]),
                        [sensor_xyz[2] - (b[5] + b[6] / 2)]])
    c, s = math.cos(b[2]), math.sin(b[2])
    d = np.array([c * direction[0] + s * direction[1], -s * direction[0] + c * direction[1],
                  direction[2]])
    half = np.array([b[3] / 2, b[4] / 2, b[6] / 2])
    t0, t1 = -np.inf, np.inf
    for ax in range(3):
      if abs(d[ax]) < 1e-15:
        if abs(o[ax]) > half[ax]:
          t0, t1 = np.inf, -np.inf
        continue
      ta, tb = sorted(((-half[ax] - o[ax]) / d[ax], (half[ax] - o[ax]) / d[ax]))
      t0, t1 = max(t0, ta), min(t1, tb)
    if t0 <= t1 and t1 > 0 and max(t0, 0.0) < best:
      best, best_k = max(t0, 0.0), k
  return (best, best_k) if return_box else best


def test_single_box_near_face_at_right_range():
  cfg = _lidar_cfg()
  pts = lidar.cast_sweep(np.zeros(2), 0.0, _box(10.0, 0.0), cfg, 0)
  assert pts.dtype == np.float32 and pts.shape[1] == 3
  above_ground = pts[pts[:, 2] > 0.01]
  assert len(above_ground) > 20
  # Every non-ground point lies on the box: the near face (x = 8) below the roof, or the
  # roof (z = 1.5; the sensor at 1.9 m sees it).
  on_face = np.abs(above_ground[:, 0] - 8.0) < 1e-3
  on_roof = (np.abs(above_ground[:, 2] - 1.5) < 1e-3) & (above_ground[:, 0] >= 8 - 1e-3) & (
      above_ground[:, 0] <= 12 + 1e-3)
  assert (on_face | on_roof).all()
  assert on_face.sum() > 10 and on_roof.sum() > 10
  assert (np.abs(above_ground[:, 1]) <= 1.0 + 1e-3).all()
  # The forward ray (azimuth 0) of a beam that hits the face: 3D range = 8 / cos(elev).
  fwd = above_ground[on_face & (np.abs(above_ground[:, 1]) < 1e-6)]
  assert len(fwd) > 0
  r = np.linalg.norm(fwd - np.array([0, 0, cfg.sensor_height_m]), axis=-1)
  elev = np.arcsin((fwd[:, 2] - cfg.sensor_height_m) / r)
  np.testing.assert_allclose(r, 8.0 / np.cos(elev), rtol=1e-5)
  # A box taller than the sensor shows no roof; with range noise the near-face points
  # spread around the face (x = 18 m) by about the noise.
  tall = _box(20.0, 0.0, height=2.5)
  noisy = lidar.cast_sweep(np.zeros(2), 0.0, tall, _lidar_cfg(range_noise_m=0.05), 1)
  obj = noisy[noisy[:, 2] > 0.2]
  assert len(obj) > 10 and (obj[:, 2] < 2.5 + 0.05).all()
  assert 0.02 < np.std(obj[:, 0]) < 0.1 and abs(np.mean(obj[:, 0]) - 18.0) < 0.05


def test_matches_brute_force_3d_ray_casting():
  rng = np.random.default_rng(3)
  k = 12
  boxes = np.stack([rng.uniform(-25, 25, k), rng.uniform(-25, 25, k), rng.uniform(-3, 3, k),
                    rng.uniform(2, 10, k), rng.uniform(1.5, 6, k), rng.uniform(0, 1.5, k),
                    rng.uniform(0.5, 6, k)], -1)
  boxes = boxes[np.hypot(boxes[:, 0], boxes[:, 1]) > 8]  # keep the sensor outside
  cfg = _lidar_cfg(num_beams=9, azimuth_steps=120, min_elevation_deg=-30.0,
                   max_elevation_deg=10.0, max_range_m=1e4)
  params = lidar.lidar_params(cfg)
  yaw = 0.37
  s_best, az = lidar.first_hit_distances(np.array([1.0, -2.0]), yaw, boxes, params)
  sensor = np.array([1.0, -2.0, cfg.sensor_height_m])
  elev = params.elevations_rad
  hits_box = 0
  for a in range(len(az)):
    for b in range(len(elev)):
      d = np.array([math.cos(elev[b]) * math.cos(az[a]), math.cos(elev[b]) * math.sin(az[a]),
                    math.sin(elev[b])])
      ref = _reference_first_hit(sensor, d, boxes)  # 3D distance
      ground = -sensor[2] / d[2] if d[2] < 0 else np.inf
      hits_box += ref < ground - 1e-6
      got = s_best[a, b] / math.cos(elev[b])
      if np.isinf(ref):
        assert np.isinf(got)
      else:
        assert abs(got - ref) < 1e-6 * max(1.0, ref), (a, b, got, ref)
  assert hits_box > 50  # the comparison exercised box hits, not just ground


def test_return_counts_of_open_hidden_and_partly_hidden_boxes_are_exact():
  """Returns per box (what the scene format stores as actors.num_points_*): a box in the open,
  one fully hidden behind a larger one and one partly hidden; counts equal a brute-force 3D
  ray cast's, ray by ray, and the hit boxes are the ones each point lies on."""
  boxes = np.concatenate([
      _box(12.0, -8.0, yaw=0.3),                                  # 0: in the open
      _box(10.0, 0.0, length=4.0, width=5.0, height=3.0),         # 1: the occluder
      _box(20.0, 0.0, length=3.0, width=2.0, height=1.5),         # 2: fully hidden behind 1
      _box(22.0, 6.0, length=4.0, width=2.0, height=1.5)])        # 3: partly hidden behind 1
  cfg = _lidar_cfg(num_beams=16, azimuth_steps=720)
  params = lidar.lidar_params(cfg)
  pts, hit = lidar.cast_sweep_hits(np.zeros(2), 0.0, boxes, cfg, 0)
  counts = lidar.box_return_counts(hit, len(boxes))
  assert counts.dtype == np.int32 and counts.shape == (4,)
  sensor = np.array([0.0, 0.0, cfg.sensor_height_m])
  az = 2 * math.pi * np.arange(params.azimuth_steps) / params.azimuth_steps
  ref = np.zeros(4, int)
  for a in az:
    for e in params.elevations_rad:
      d = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
      r, k = _reference_first_hit(sensor, d, boxes, return_box=True)
      if k >= 0 and r <= params.max_range_m:
        ref[k] += 1
  np.testing.assert_array_equal(counts, ref)
  assert counts[0] > 20 and counts[2] == 0
  alone = lidar.box_return_counts(lidar.cast_sweep_hits(np.zeros(2), 0.0, boxes[3:], cfg, 0)[1], 1)
  assert 0 < counts[3] < alone[0]
  for k in range(4):   # every point labelled k lies on box k
    assert (np.abs(_box_sdf(pts[hit == k].astype(np.float64), boxes[k])) < 1e-3).all()
  # Range limit and dropout remove returns from the counts too.
  few = lidar.cast_sweep_hits(np.zeros(2), 0.0, boxes, _lidar_cfg(num_beams=16, azimuth_steps=720,
                                                                  dropout=0.5), 0)[1]
  assert lidar.box_return_counts(few, 4)[0] < counts[0]


def test_lidar_bev_counts_per_sweep():
  d = default.get_config().data
  d.lidar.num_sweeps = 2
  d.lidar.range_noise_m = 0.0
  d.lidar.dropout = 0.0
  poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
  near, far = _box(15.0, 0.0, height=3.0), _box(40.0, 0.0)   # near: taller than the sensor
  boxes = [np.concatenate([near, far])] * 2
  idx, counts = lidar.lidar_bev_counts(poses, boxes, poses[-1], d, 0)
  np.testing.assert_array_equal(idx, lidar.lidar_bev(poses, boxes, poses[-1], d, 0))
  assert len(counts) == 2 and all(c.shape == (2,) for c in counts)
  assert counts[1][0] > 0 and counts[1][1] == 0     # the far box is behind the near one
  assert counts[1][0] > counts[0][0]                # one metre closer: more returns


def test_occlusion_box_behind_box_gets_no_points():
  front = _box(10.0, 0.0, length=4.0, width=4.0, height=3.0)
  behind = _box(20.0, 0.0, length=2.0, width=2.0, height=2.0)
  cfg = _lidar_cfg()

  def near_behind(pts):
    return _box_sdf(pts.astype(np.float64), behind[0]) < 0.05

  alone = lidar.cast_sweep(np.zeros(2), 0.0, behind, cfg, 0)
  assert near_behind(alone).sum() > 10  # visible on its own: the test can fail
  both = lidar.cast_sweep(np.zeros(2), 0.0, np.concatenate([front, behind]), cfg, 0)
  assert near_behind(both).sum() == 0
  assert (_box_sdf(both.astype(np.float64), front[0]) < 0.05).sum() > 10
  # Nothing at all in the front box's shadow beyond it (up to the height it shadows).
  shadow = (both[:, 0] > 12.5) & (np.abs(both[:, 1]) < 1.5)
  assert shadow.sum() == 0


def test_ground_range_for_downward_beams_and_no_sky_returns():
  h = 1.9
  cfg = _lidar_cfg(num_beams=3, min_elevation_deg=-20.0, max_elevation_deg=10.0,
                   azimuth_steps=360, sensor_height_m=h)
  pts = lidar.cast_sweep(np.array([5.0, -3.0]), 0.2, np.zeros((0, 7)), cfg, 0)
  # Beams at -20, -5, +10 deg: the two downward ones hit the ground, the upward one the sky.
  assert len(pts) == 2 * 360
  np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-5)
  horiz = np.sort(np.unique(np.round(np.hypot(pts[:, 0] - 5.0, pts[:, 1] + 3.0), 3)))
  np.testing.assert_allclose(horiz, [h / math.tan(math.radians(20)),
                                     h / math.tan(math.radians(5))], atol=2e-3)
  # Beyond max range: a -1 deg beam reaches the ground at 109 m > 90 m.
  far = lidar.cast_sweep(np.zeros(2), 0.0, None,
                         _lidar_cfg(num_beams=1, min_elevation_deg=-1.0, max_elevation_deg=-1.0),
                         0)
  assert far.shape == (0, 3)


def test_dropout_fraction_roughly_as_configured():
  cfg = _lidar_cfg(num_beams=4, min_elevation_deg=-25.0, max_elevation_deg=-10.0,
                   azimuth_steps=900, dropout=0.3)
  pts = lidar.cast_sweep(np.zeros(2), 0.0, np.zeros((0, 7)), cfg, 0)
  kept = len(pts) / (4 * 900)
  assert abs(kept - 0.7) < 0.04


def test_determinism_per_seed():
  cfg = default.get_config().data.lidar  # with noise and dropout
  boxes = np.concatenate([_box(15, 3, 0.4), _box(-20, -8, 1.0, 12, 3, 0, 3.5)])
  a = lidar.cast_sweep(np.zeros(2), 0.1, boxes, cfg, np.random.default_rng(7))
  b = lidar.cast_sweep(np.zeros(2), 0.1, boxes, cfg, np.random.default_rng(7))
  c = lidar.cast_sweep(np.zeros(2), 0.1, boxes, cfg, np.random.default_rng(8))
  np.testing.assert_array_equal(a, b)
  assert a.shape != c.shape or not np.array_equal(a, c)


def _drive_past_parked_car():
  """Ego drives at 10 m/s along its heading (world yaw 0.3) past a parked car."""
  yaw = 0.3
  heading = np.array([math.cos(yaw), math.sin(yaw)])
  ego_t = np.array([100.0, 50.0])
  times = -0.1 * np.arange(9, -1, -1)  # oldest first, t - 0.9 s ... t
  poses = np.array([[*(ego_t + 10.0 * tt * heading), yaw] for tt in times])
  parked_ego = np.array([12.0, 6.0])  # in the ego frame at t
  parked_world = geometry.from_frame(parked_ego, ego_t, yaw)
  parked = _box(parked_world[0], parked_world[1], yaw + 0.5, 4.5, 1.9, 0.0, 1.6)
  return poses, [parked] * len(poses), np.array([*ego_t, yaw]), parked_ego, yaw + 0.5


def test_ego_motion_compensation_parked_car_coincides():
  poses, boxes, ego_t, parked_ego, _ = _drive_past_parked_car()
  cfg = default.get_config().data.lidar  # noise 0.03 m, dropout 0.05
  sweeps = lidar.simulate_sweeps(poses, boxes, cfg, 0)
  assert len(sweeps) == 10
  box_world = boxes[0][0]
  box_ego = np.array([*parked_ego, box_world[2] - ego_t[2], *box_world[3:]])
  tol = 4 * cfg.range_noise_m + 1e-3
  per_sweep_cells = []
  grid = geometry.BevGrid(40.0, 40.0, 0.5)
  for s, pts_world in enumerate(sweeps):
    pts = lidar.to_ego_frame(pts_world, ego_t[:2], ego_t[2])
    assert pts.dtype == np.float32
    np.testing.assert_array_equal(pts[:, 2], pts_world[:, 2])
    obj = pts[pts[:, 2] > 0.15]  # everything but the ground
    assert len(obj) > 30
    # All of them lie on the parked box's surface (in the ego frame at t) within noise.
    assert np.abs(_box_sdf(obj.astype(np.float64), box_ego)).max() < tol
    # Without compensation (in the sweep's own frame) they would be off by the ego motion.
    own = lidar.to_ego_frame(pts_world, poses[s, :2], poses[s, 2])[pts[:, 2] > 0.15]
    if s < 5:
      assert np.median(np.abs(_box_sdf(own.astype(np.float64), box_ego))) > 1.0
    idx = lidar_voxels.voxelize([obj], grid, 5.0, 1.0)
    per_sweep_cells.append({(int(i), int(j)) for i, j, _ in idx})
  # The voxels of the oldest and newest sweeps overlap.
  first, last = per_sweep_cells[0], per_sweep_cells[-1]
  assert len(first & last) >= 0.3 * min(len(first), len(last))


def test_lidar_bev_channels_follow_sweeps():
  poses, boxes, ego_t, parked_ego, _ = _drive_past_parked_car()
  d = default.get_config().data
  idx = lidar.lidar_bev(poses, boxes, ego_t, d, 0)
  nhb = lidar_voxels.num_height_bins(d.height_m, d.height_bin_m)
  nc = lidar_voxels.num_lidar_channels(d.lidar.num_sweeps, d.height_m, d.height_bin_m)
  assert nc == 10 * 5
  assert idx.dtype == np.int16 and idx.shape[1] == 3
  assert idx[:, 2].max() < nc
  # Every sweep contributes, and the parked car's cell holds occupied voxels of all sweeps
  # above the ground bin.
  assert set(np.unique(idx[:, 2] // nhb)) == set(range(10))
  grid = geometry.BevGrid(d.length_m, d.width_m, d.cell_m)
  ci, cj = np.floor(grid.xy_to_ij(parked_ego)).astype(int)
  near = (np.abs(idx[:, 0] - ci) <= 6) & (np.abs(idx[:, 1] - cj) <= 6) & (idx[:, 2] % nhb >= 1)
  assert set(np.unique(idx[near, 2] // nhb)) == set(range(10))
  # Same seed, same voxels.
  np.testing.assert_array_equal(idx, lidar.lidar_bev(poses, boxes, ego_t, d, 0))


def test_voxelize_indices_and_densify_round_trip():
  grid = geometry.BevGrid(10.0, 6.0, 1.0)  # nx = 10, ny = 6
  s0 = np.array([[-4.5, -2.5, 0.1], [-4.5, -2.5, 0.2], [4.9, 2.9, 1.99],  # dup in one voxel
                 [6.0, 0.0, 0.5], [0.0, 0.0, -0.01], [0.0, 0.0, 2.0]], np.float32)  # dropped
  s1 = np.array([[0.2, 0.3, 1.5]], np.float32)
  idx = lidar_voxels.voxelize([s0, s1], grid, 2.0, 0.5)  # 4 height bins, 8 channels
  assert idx.dtype == np.int16
  np.testing.assert_array_equal(idx, [[0, 0, 0], [5, 3, 7], [9, 5, 3]])
  dense = lidar_voxels.densify(idx, 10, 6, 8)
  assert dense.shape == (10, 6, 8) and dense.dtype == np.float32 and dense.sum() == 3
  np.testing.assert_array_equal(np.argwhere(dense), idx)
  # Random round trip: sorted unique indices -> dense -> the same indices.
  rng = np.random.default_rng(0)
  rand = np.unique(np.stack([rng.integers(0, 10, 200), rng.integers(0, 6, 200),
                             rng.integers(0, 8, 200)], -1), axis=0).astype(np.int16)
  np.testing.assert_array_equal(np.argwhere(lidar_voxels.densify(rand, 10, 6, 8, np.uint8)), rand)
  with pytest.raises(ValidationError, match="lidar_indices"):
    lidar_voxels.densify(rand, 10, 6, 4)


def test_paper_grid_0p2m_voxels():
  d = paper.get_config().data
  assert d.cell_m == 0.2 and d.height_bin_m == 0.2
  grid = geometry.BevGrid(d.length_m, d.width_m, d.cell_m)
  assert grid.shape == (720, 400)
  nc = lidar_voxels.num_lidar_channels(d.lidar.num_sweeps, d.height_m, d.height_bin_m)
  assert nc == 250
  d.lidar.azimuth_steps = 720  # fewer azimuths keep the test fast; the grid is the point
  d.lidar.num_beams = 32
  poses = np.zeros((10, 3))
  boxes = [_box(20.0, 0.0)] * 10
  idx = lidar.lidar_bev(poses, boxes, np.zeros(3), d, 0)
  assert idx[:, 0].max() < 720 and idx[:, 1].max() < 400 and idx[:, 2].max() < 250
  # The near face at x = 18 m is cell i = (18 + 72) / 0.2 = 450 (or 449 with noise).
  face = idx[(idx[:, 2] % 25 >= 2) & (idx[:, 2] % 25 <= 6) & (np.abs(idx[:, 1] - 200) <= 4)]
  assert len(face) > 0 and set(np.unique(face[:, 0])) <= {449, 450}
  dense = lidar_voxels.densify(idx, 720, 400, nc, np.uint8)
  assert dense.shape == (720, 400, 250) and dense.sum() == len(idx)


def test_bad_input_errors_name_the_field():
  with pytest.raises(ValidationError, match="data.lidar.num_beams"):
    lidar.cast_sweep(np.zeros(2), 0.0, None, _lidar_cfg(num_beams=0), 0)
  with pytest.raises(ValidationError, match="data.lidar.dropout"):
    lidar.cast_sweep(np.zeros(2), 0.0, None, _lidar_cfg(dropout=1.5), 0)
  with pytest.raises(ValidationError, match="data.lidar.max_range_m"):
    lidar.cast_sweep(np.zeros(2), 0.0, None, ml_collections.ConfigDict(
        {k: v for k, v in _lidar_cfg().items() if k != "max_range_m"}), 0)
  with pytest.raises(ValidationError, match="boxes"):
    lidar.cast_sweep(np.zeros(2), 0.0, np.zeros((3, 6)), _lidar_cfg(), 0)
  with pytest.raises(ValidationError, match="boxes_per_sweep"):
    lidar.simulate_sweeps(np.zeros((2, 3)), [None], _lidar_cfg(), 0)
  with pytest.raises(ValidationError, match="data.height_bin_m"):
    lidar_voxels.num_lidar_channels(10, 5.0, 0.3)
  with pytest.raises(ValidationError, match="data.lidar.num_sweeps"):
    lidar.lidar_bev(np.zeros((3, 3)), [None] * 3, np.zeros(3), default.get_config().data, 0)


def test_speed_default_config_60_boxes():
  cfg = default.get_config().data.lidar
  rng = np.random.default_rng(0)
  k = 60
  boxes = np.stack([rng.uniform(-80, 80, k), rng.uniform(-80, 80, k), rng.uniform(-3, 3, k),
                    rng.uniform(4, 12, k), rng.uniform(1.8, 3, k), np.zeros(k),
                    rng.uniform(1.4, 3.5, k)], -1)
  boxes[:15, 3:5] = rng.uniform(10, 30, (15, 2))  # buildings
  boxes[:15, 6] = rng.uniform(5, 20, 15)
  lidar.cast_sweep(np.zeros(2), 0.0, boxes, cfg, 0)
  times = []
  for i in range(5):
    t0 = time.perf_counter()
    lidar.cast_sweep(np.zeros(2), 0.1 * i, boxes, cfg, i)
    times.append(time.perf_counter() - t0)
  # Budget 25 ms on an idle core; generous here because the test machine is shared.
  assert min(times) < 0.1, times
