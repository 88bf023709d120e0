"""Simulated spinning LiDAR: ray casting with occlusion, ego-motion compensation, voxels
(`lidar_voxels`).

World model
-----------
The ground plane z = 0 plus oriented 3D boxes, a float array (K, 7) in the world frame:

    [x_m, y_m, yaw_rad, length_m, width_m, z_bottom_m, height_m]

(vehicles, and buildings approximated as boxes). z is measured from the ground.

Sensor
------
A spinning LiDAR on the ego roof at `sensor_height_m`, at the ego's (x, y) (the caller passes
the roof position as the sensor position). `num_beams` beams evenly spaced in elevation over
[`min_elevation_deg`, `max_elevation_deg`] (both included), `azimuth_steps` azimuths evenly
spaced over 360 deg starting at the sensor heading. Each ray returns its first hit among the
boxes (side faces, roofs and bottoms) and the ground, or nothing when that hit is beyond
`max_range_m` (3D range) or when there is none (rays into the sky). The measured range gets
gaussian noise of std `range_noise_m` (along the ray) and each return is dropped with
probability `dropout`.

Choices where the paper is silent (it uses a real sensor):
* The motion of the ego and of the other actors *during* one sweep (0.1 s) is ignored: a sweep
  is an instantaneous snapshot at the sweep's time stamp (no rolling-shutter distortion).
* Boxes whose footprint contains the sensor (the ego's own body, should the caller pass it)
  are ignored, so the sensor never sees its own roof.
* Ground returns whose noisy height falls below z = 0 are dropped by the voxelisation
  (`lidar_voxels.voxelize`: the height range is [0, height_m)); with the default noise these
  are about half of the ground returns, which carry little information anyway.
* The ground is flat (z = 0): the paper's ground-height normalisation is the identity here.

Voxels
------
:func:`lidar_bev` compensates the ego motion of the sweeps (:func:`to_ego_frame`) and
voxelises them into the BEV grid with `ilvm_jax.data.lidar_voxels.voxelize`.

All of this is numpy on the host (it runs in the data generator, not in the model).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ilvm_jax import geometry
from ilvm_jax.data.lidar_voxels import voxelize
from ilvm_jax.types import ValidationError

# Pair x beam elements processed at once in the per-beam step (bounds temporary memory).
_CHUNK_ELEMENTS = 1 << 19
_TINY = 1e-12


@dataclasses.dataclass(frozen=True)
class LidarParams:
  """The validated `data.lidar.*` values used by :func:`cast_sweep` (see module docstring)."""
  num_beams: int
  azimuth_steps: int
  min_elevation_deg: float
  max_elevation_deg: float
  max_range_m: float
  sensor_height_m: float
  range_noise_m: float
  dropout: float

  @property
  def elevations_rad(self) -> np.ndarray:
    """(num_beams,) float64 beam elevations, evenly spaced, both ends included."""
    return np.deg2rad(np.linspace(self.min_elevation_deg, self.max_elevation_deg,
                                  self.num_beams, dtype=np.float64))


def _config_value(cfg, key: str, prefix: str):
  try:
    return cfg[key]
  except (KeyError, AttributeError, TypeError):
    raise ValidationError(f"config key '{prefix}.{key}' is missing") from None


def lidar_params(lidar_config) -> LidarParams:
  """Reads and validates `data.lidar.*` (a ConfigDict, a dict or a LidarParams).

  Raises:
    ValidationError naming the config key of the first bad value.
  """
  if isinstance(lidar_config, LidarParams):
    return lidar_config
  pre = "data.lidar"
  vals = {f.name: _config_value(lidar_config, f.name, pre) for f in dataclasses.fields(LidarParams)}
  for k in ("num_beams", "azimuth_steps"):
    v = vals[k]
    if isinstance(v, bool) or not float(v).is_integer() or int(v) < 1:
      raise ValidationError(f"config key '{pre}.{k}': {v!r}, want an integer >= 1")
    vals[k] = int(v)
  for k in ("min_elevation_deg", "max_elevation_deg", "max_range_m", "sensor_height_m",
            "range_noise_m", "dropout"):
    try:
      vals[k] = float(vals[k])
    except (TypeError, ValueError):
      raise ValidationError(f"config key '{pre}.{k}': {vals[k]!r}, want a number") from None
    if not math.isfinite(vals[k]):
      raise ValidationError(f"config key '{pre}.{k}': {vals[k]!r}, want a finite number")
  checks = (
      ("min_elevation_deg", -90.0 < vals["min_elevation_deg"] < 90.0, "want in (-90, 90)"),
      ("max_elevation_deg", -90.0 < vals["max_elevation_deg"] < 90.0, "want in (-90, 90)"),
      ("max_elevation_deg", vals["max_elevation_deg"] >= vals["min_elevation_deg"],
       "want >= data.lidar.min_elevation_deg"),
      ("max_range_m", vals["max_range_m"] > 0, "want > 0"),
      ("sensor_height_m", vals["sensor_height_m"] > 0, "want > 0"),
      ("range_noise_m", vals["range_noise_m"] >= 0, "want >= 0"),
      ("dropout", 0.0 <= vals["dropout"] < 1.0, "want in [0, 1)"),
  )
  for k, ok, msg in checks:
    if not ok:
      raise ValidationError(f"config key '{pre}.{k}': {vals[k]!r}, {msg}")
  return LidarParams(**vals)


def check_boxes(boxes, field: str = "boxes") -> np.ndarray:
  """(K, 7) world boxes (None: no boxes) -> float64 array; raises ValidationError naming
  `field`."""
  if boxes is None:
    return np.zeros((0, 7), np.float64)
  b = np.asarray(boxes, dtype=np.float64)
  if b.size == 0:
    return np.zeros((0, 7), np.float64)
  if b.ndim != 2 or b.shape[1] != 7:
    raise ValidationError(f"field '{field}': shape {b.shape}, want (K, 7) as "
                          "[x_m, y_m, yaw_rad, length_m, width_m, z_bottom_m, height_m]")
  if not np.isfinite(b).all():
    raise ValidationError(f"field '{field}': non-finite (NaN/inf) value")
  if (b[:, 3:5] <= 0).any() or (b[:, 6] <= 0).any():
    raise ValidationError(f"field '{field}': non-positive length, width or height")
  return b


def _slab_2d(sensor_xy, az_dir, boxes, max_range_m):
  """2D slab test of every azimuth ray against every box footprint.

  Args:
    sensor_xy: (2,) world, metres. az_dir: (A, 2) unit ray directions in the world.
    boxes: (K, 7) boxes already culled. max_range_m: horizontal distances beyond are dropped.
  Returns:
    pair_a, pair_k: (P,) int azimuth and box index of each ray/footprint crossing, sorted by
      azimuth; s0, s1: (P,) horizontal distances (m) along the ray where it enters (>= 0)
      and leaves the footprint.
  """
  c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
  d = sensor_xy[None, :] - boxes[:, :2]
  ox = c * d[:, 0] + s * d[:, 1]  # (K,) sensor in each box frame
  oy = -s * d[:, 0] + c * d[:, 1]
  hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
  dxl = az_dir[:, :1] * c + az_dir[:, 1:] * s  # (A, K) ray direction in each box frame
  dyl = -az_dir[:, :1] * s + az_dir[:, 1:] * c
  dxl = np.where(np.abs(dxl) < _TINY, _TINY, dxl)
  dyl = np.where(np.abs(dyl) < _TINY, _TINY, dyl)
  tx1, tx2 = (-hl - ox) / dxl, (hl - ox) / dxl
  ty1, ty2 = (-hw - oy) / dyl, (hw - oy) / dyl
  t0 = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
  t1 = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
  hit = (t0 <= t1) & (t1 > 0) & (t0 <= max_range_m)
  pair_a, pair_k = np.nonzero(hit)  # row-major: sorted by azimuth
  return pair_a, pair_k, np.maximum(t0[pair_a, pair_k], 0.0), t1[pair_a, pair_k]


def _cull_boxes(sensor_xy, boxes, max_range_m):
  """Indices (K',) of the boxes not entirely beyond `max_range_m` (horizontally) and not
  containing the sensor."""
  d = sensor_xy[None, :] - boxes[:, :2]
  half_diag = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
  near = np.hypot(d[:, 0], d[:, 1]) - half_diag <= max_range_m
  c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
  ox = c * d[:, 0] + s * d[:, 1]
  oy = -s * d[:, 0] + c * d[:, 1]
  inside = (np.abs(ox) < boxes[:, 3] / 2) & (np.abs(oy) < boxes[:, 4] / 2)
  return np.flatnonzero(near & ~inside)


def first_hits(sensor_xy, sensor_yaw, boxes, params: LidarParams):
  """Noise-free first hit of every ray (no range limit applied): its distance and its box.

  Args:
    sensor_xy: (2,) world, metres; sensor_yaw: rad (azimuth 0 points along it).
    boxes: (K, 7) world boxes. params: LidarParams.
  Returns:
    s_best: (A, B) float64 horizontal distance (m) from the sensor to the first hit of the
      ray of azimuth a and beam b, inf where the ray hits nothing;
    hit_box: (A, B) int64 index into `boxes` of the box hit first, -1 for the ground or
      nothing (a box and the ground at exactly the same distance count as the ground);
    az: (A,) azimuths (rad, world).
  """
  sensor_xy = np.asarray(sensor_xy, np.float64).reshape(2)
  h = params.sensor_height_m
  elev = params.elevations_rad
  tan_e = np.tan(elev)  # (B,)
  num_a = params.azimuth_steps
  az = float(sensor_yaw) + 2.0 * math.pi * np.arange(num_a, dtype=np.float64) / num_a
  # Ground (z = 0): only beams pointing down.
  with np.errstate(divide="ignore"):
    s_ground = np.where(tan_e < 0, -h / np.where(tan_e < 0, tan_e, -1.0), np.inf)
  s_best = np.broadcast_to(s_ground, (num_a, params.num_beams)).copy()
  hit_box = np.full((num_a, params.num_beams), -1, np.int64)
  boxes = check_boxes(boxes)
  kept = _cull_boxes(sensor_xy, boxes, params.max_range_m)
  boxes = boxes[kept]
  if len(boxes) == 0:
    return s_best, hit_box, az
  az_dir = np.stack([np.cos(az), np.sin(az)], -1)
  pair_a, pair_k, s0, s1 = _slab_2d(sensor_xy, az_dir, boxes, params.max_range_m)
  # Height interval of each box as an interval of horizontal distance along each beam:
  # z(s) = h + s * tan_e in [zb, zt]. Flat beams (tan_e == 0) are inside for all s or none.
  flat = tan_e == 0
  inv_tan = np.where(flat, 0.0, 1.0 / np.where(flat, 1.0, tan_e))  # (B,)
  chunk = max(1, _CHUNK_ELEMENTS // params.num_beams)
  for start in range(0, len(pair_a), chunk):
    sl = slice(start, start + chunk)
    a_c, k_c = pair_a[sl], pair_k[sl]
    zb = boxes[k_c, 5][:, None] - h  # (P, 1) relative to the sensor
    zt = zb + boxes[k_c, 6][:, None]
    u, v = zb * inv_tan, zt * inv_tan  # (P, B)
    lo, hi = np.minimum(u, v), np.maximum(u, v)
    if flat.any():
      inside = (zb <= 0) & (zt >= 0)  # (P, 1): the sensor height is within the box's
      lo = np.where(flat, np.where(inside, -np.inf, np.inf), lo)
      hi = np.where(flat, np.where(inside, np.inf, -np.inf), hi)
    s_enter = np.maximum(s0[sl][:, None], lo)  # enters through a side, the roof or bottom
    s_exit = np.minimum(s1[sl][:, None], hi)
    s_hit = np.where(s_enter <= s_exit, s_enter, np.inf)
    first = np.r_[True, a_c[1:] != a_c[:-1]]
    starts = np.flatnonzero(first)
    group = np.cumsum(first) - 1                                   # (P,) row -> azimuth group
    per_az = np.minimum.reduceat(s_hit, starts, axis=0)  # first hit over boxes per azimuth
    # The box of that first hit (the last row attaining the minimum wins exact ties).
    rows, beams = np.nonzero((s_hit == per_az[group]) & np.isfinite(s_hit))
    per_box = np.full(per_az.shape, -1, np.int64)
    per_box[group[rows], beams] = kept[k_c[rows]]
    ua = a_c[starts]
    closer = per_az < s_best[ua]
    s_best[ua] = np.where(closer, per_az, s_best[ua])
    hit_box[ua] = np.where(closer, per_box, hit_box[ua])
  return s_best, hit_box, az


def first_hit_distances(sensor_xy, sensor_yaw, boxes, params: LidarParams):
  """`first_hits` without the box indices: (s_best (A, B), az (A,))."""
  s_best, _, az = first_hits(sensor_xy, sensor_yaw, boxes, params)
  return s_best, az


def cast_sweep(sensor_xy, sensor_yaw, boxes, lidar_config, rng) -> np.ndarray:
  """One LiDAR sweep by ray casting with occlusion: the points of `cast_sweep_hits`."""
  return cast_sweep_hits(sensor_xy, sensor_yaw, boxes, lidar_config, rng)[0]


def cast_sweep_hits(sensor_xy, sensor_yaw, boxes, lidar_config, rng):
  """One LiDAR sweep by ray casting with occlusion, with the box each return lies on.

  Args:
    sensor_xy: (2,) sensor position in the world, metres (its height is
      `data.lidar.sensor_height_m` above the ground).
    sensor_yaw: sensor heading in the world, rad.
    boxes: (K, 7) world boxes [x_m, y_m, yaw_rad, length_m, width_m, z_bottom_m, height_m].
    lidar_config: `data.lidar` ConfigDict (or LidarParams).
    rng: np.random.Generator or a seed (range noise and dropout).
  Returns:
    points: (M, 3) float32 returned points [x_m, y_m, z_m] in the WORLD frame (z above the
      ground), ordered by azimuth then beam;
    box_index: (M,) int64 index into `boxes` of the box each return lies on (its ray's
      first hit), -1 for ground returns. Returns lost to the range limit or to dropout are in
      neither.
  """
  params = lidar_params(lidar_config)
  rng = np.random.default_rng(rng)
  s_best, hit_box, az = first_hits(sensor_xy, sensor_yaw, boxes, params)
  elev = params.elevations_rad
  cos_e, sin_e = np.cos(elev), np.sin(elev)
  r_best = s_best / cos_e  # 3D range
  ai, bi = np.nonzero(r_best <= params.max_range_m)
  r = r_best[ai, bi]
  r = np.maximum(r + rng.normal(0.0, params.range_noise_m, r.shape), 0.0)
  keep = rng.random(r.shape) >= params.dropout
  ai, bi, r = ai[keep], bi[keep], r[keep]
  horiz = r * cos_e[bi]
  sx, sy = np.asarray(sensor_xy, np.float64).reshape(2)
  pts = np.stack([sx + horiz * np.cos(az[ai]), sy + horiz * np.sin(az[ai]),
                  params.sensor_height_m + r * sin_e[bi]], -1)
  return pts.astype(np.float32), hit_box[ai, bi]


def simulate_sweeps(sensor_poses, boxes_per_sweep, lidar_config, rng) -> list[np.ndarray]:
  """Sweeps at the past times: the points of `simulate_sweeps_hits`."""
  return [p for p, _ in simulate_sweeps_hits(sensor_poses, boxes_per_sweep, lidar_config, rng)]


def simulate_sweeps_hits(sensor_poses, boxes_per_sweep, lidar_config, rng):
  """Sweeps at the past times (e.g. 10 at 0.1 s over the past second), oldest first.

  Each sweep is an instantaneous snapshot (motion during a sweep is ignored).

  Args:
    sensor_poses: (S, 3) world sensor poses [x_m, y_m, yaw_rad], one per sweep, oldest first.
    boxes_per_sweep: S arrays (K_s, 7) of world boxes at each sweep's time.
    lidar_config: `data.lidar` ConfigDict. rng: np.random.Generator or seed.
  Returns:
    S pairs (points (M_s, 3) float32 world, box_index (M_s,) int64 into boxes_per_sweep[s],
    -1 for the ground), as `cast_sweep_hits`.
  """
  poses = np.asarray(sensor_poses, np.float64)
  if poses.ndim != 2 or poses.shape[1] != 3 or not np.isfinite(poses).all():
    raise ValidationError(f"field 'sensor_poses': shape {poses.shape} or values invalid, "
                          "want finite (S, 3) as [x_m, y_m, yaw_rad]")
  if len(boxes_per_sweep) != len(poses):
    raise ValidationError(f"field 'boxes_per_sweep': {len(boxes_per_sweep)} sweeps, "
                          f"want {len(poses)} (one per sensor pose)")
  params = lidar_params(lidar_config)
  rng = np.random.default_rng(rng)
  return [cast_sweep_hits(p[:2], p[2], check_boxes(b, f"boxes_per_sweep[{s}]"), params, rng)
          for s, (p, b) in enumerate(zip(poses, boxes_per_sweep))]


def box_return_counts(box_index, num_boxes: int) -> np.ndarray:
  """(M,) box index of each return (-1: ground) -> (num_boxes,) int32 returns per box."""
  idx = np.asarray(box_index, np.int64).reshape(-1)
  return np.bincount(idx[idx >= 0], minlength=int(num_boxes)).astype(np.int32)


def to_ego_frame(points_world, ego_xy, ego_yaw) -> np.ndarray:
  """Ego-motion compensation: world points -> the ego frame at time t (z unchanged).

  Args:
    points_world: (M, 3) world points. ego_xy: (2,) ego position at t; ego_yaw: rad.
  Returns:
    (M, 3) float32 points in the ego frame at t.
  """
  p = np.asarray(points_world, np.float64).reshape(-1, 3)
  xy = geometry.to_frame(p[:, :2], np.asarray(ego_xy, np.float64).reshape(2), float(ego_yaw))
  return np.concatenate([xy, p[:, 2:]], -1).astype(np.float32)


def lidar_bev(sensor_poses_world, boxes_per_sweep, ego_pose_at_t, data_config,
              rng) -> np.ndarray:
  """The sparse voxels of `lidar_bev_counts` (what most callers need)."""
  return lidar_bev_counts(sensor_poses_world, boxes_per_sweep, ego_pose_at_t, data_config,
                          rng)[0]


def lidar_bev_counts(sensor_poses_world, boxes_per_sweep, ego_pose_at_t, data_config, rng):
  """Sweeps -> ego-motion compensation -> sparse voxels, plus returns per box and sweep.

  Args:
    sensor_poses_world: (S, 3) [x_m, y_m, yaw_rad] sensor (ego roof) pose at each sweep,
      oldest first; S must equal `data.lidar.num_sweeps`.
    boxes_per_sweep: S arrays (K_s, 7) world boxes at each sweep's time.
    ego_pose_at_t: (3,) [x_m, y_m, yaw_rad] ego pose at the current time t.
    data_config: the `data` ConfigDict (uses lidar.*, length_m, width_m, cell_m, height_m,
      height_bin_m).
    rng: np.random.Generator or seed.
  Returns:
    indices: (V, 3) int16 sparse occupied (i, j, c); see `lidar_voxels.voxelize`;
    counts: S arrays (K_s,) int32, the returns on each box of each sweep (after the range
      limit and dropout; whether they fall inside the BEV region or not).
  """
  lidar_cfg = _config_value(data_config, "lidar", "data")
  num_sweeps = _config_value(lidar_cfg, "num_sweeps", "data.lidar")
  poses = np.asarray(sensor_poses_world, np.float64)
  if poses.ndim != 2 or len(poses) != num_sweeps:
    raise ValidationError(f"field 'sensor_poses_world': shape {poses.shape}, want "
                          f"({num_sweeps}, 3) (config key 'data.lidar.num_sweeps')")
  ego = np.asarray(ego_pose_at_t, np.float64).reshape(-1)
  if ego.shape != (3,) or not np.isfinite(ego).all():
    raise ValidationError(f"field 'ego_pose_at_t': {ego_pose_at_t!r}, want finite (3,)")
  sweeps = simulate_sweeps_hits(poses, boxes_per_sweep, lidar_cfg, rng)
  grid = geometry.BevGrid(float(_config_value(data_config, "length_m", "data")),
                          float(_config_value(data_config, "width_m", "data")),
                          float(_config_value(data_config, "cell_m", "data")))
  indices = voxelize([to_ego_frame(p, ego[:2], ego[2]) for p, _ in sweeps], grid,
                     float(_config_value(data_config, "height_m", "data")),
                     float(_config_value(data_config, "height_bin_m", "data")))
  counts = [box_return_counts(k, len(check_boxes(b)))
            for (_, k), b in zip(sweeps, boxes_per_sweep)]
  return indices, counts
