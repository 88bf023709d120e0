"""Candidate ego trajectories: paths from the map raster x speed profiles (host numpy).

The paper's planner (Sadat et al., "PLT") picks from "a predefined set of SDV trajectories
given the map and high-level route". Our scene files hold the map only as a raster
(`ilvm_jax.data.hdmap.MAP_CHANNELS`), not SUMO lane polylines, so the lane graph is
approximated on the raster (an honest simplification, chosen here):

Paths (all start at the ego pose at t: origin, heading +x, in the ego frame)
------------------------------------------------------------------------------
* lane following: a pure-pursuit tracker steps forward by `path_step_m`; at
  `track_lookahead_m` ahead it looks for 'centerline' cells within `track_window_m` to each
  side (one lane: the window is below half a lane width), steers towards their mean
  lateral offset (curvature 2 * offset / lookahead^2, limited to `max_curvature_1pm`) and
  goes straight where it sees none (beyond the raster, or where no centerline is drawn).
  Inside junctions the raster also holds the crossing internal lanes; their cells spread
  across the window and average out, so the tracker mostly keeps its heading there. The
  traced positions are smoothed (a `track_smooth_m` moving average, twice, reflected at the
  start so that the path still leaves the ego pose tangentially) and resampled at uniform
  arc length, so raster quantisation does not show up as lateral acceleration or jerk.
* lane changes: the lane-following path shifted along its normal by +-`lane_width_m`,
  with a quintic smoothstep over max(`lane_change_s` * v0, `lane_change_min_m`) metres.
  Whether the target lane exists is left to the costs (drivable area, route).
* turns: for each start distance in `turn_start_m`, radius in `turn_radii_m` and side,
  the tracker is overridden by a constant-curvature arc of `turn_angle_rad` heading change
  starting that far along, then resumes tracking (so a turn into a road with centerlines
  settles onto its lane).

M = 3 + 2 * len(turn_start_m) * len(turn_radii_m) paths.

Speed profiles
--------------
For each acceleration in `accels_mps2`, the commanded acceleration ramps linearly from the
ego's current acceleration a0 (estimated from its past) to the target over `accel_ramp_s`
(bounded jerk), then holds. It is softened near the limits: never below -v / speed_tau_s
(a smooth stop instead of a jump to 0 at v = 0) and never above
(max_speed_mps - v) / speed_tau_s. Speeds are integrated at the fine step
dt = future_dt_s / fine_steps_per_waypoint.

K = M * len(accels_mps2) candidates; row k is path k // A, profile k % A.
"""
from __future__ import annotations

import math

import numpy as np
from flax import struct

from ilvm_jax import geometry
from ilvm_jax.data import hdmap
from ilvm_jax.types import Scene, ValidationError


@struct.dataclass
class Candidates:
  """K candidate ego trajectories at the fine time steps t + dt * (1 .. Tf).

  Attributes:
    xy_m: (K, Tf, 2) box centres, ego frame at t.
    yaw_rad: (K, Tf) headings (path tangent).
    speed_mps: (K, Tf).
    accel_mps2: (K, Tf) longitudinal acceleration over the step ending at each time.
    lat_accel_mps2: (K, Tf) signed lateral acceleration v^2 * curvature.
    jerk_mps3: (K, Tf) magnitude of (longitudinal, lateral) jerk by finite differences
      (the first step differences against the ego's current accelerations).
    progress_m: (K, Tf) distance travelled along the path.
    path_id, profile_id: (K,) int32.
    dt_s: fine step (static). waypoint_stride: fine steps per waypoint (static).
  """
  xy_m: np.ndarray
  yaw_rad: np.ndarray
  speed_mps: np.ndarray
  accel_mps2: np.ndarray
  lat_accel_mps2: np.ndarray
  jerk_mps3: np.ndarray
  progress_m: np.ndarray
  path_id: np.ndarray
  profile_id: np.ndarray
  dt_s: float = struct.field(pytree_node=False, default=0.125)
  waypoint_stride: int = struct.field(pytree_node=False, default=4)

  @property
  def num_candidates(self) -> int:
    return self.xy_m.shape[0]

  def waypoints(self):
    """(K, T, 2) positions and (K, T) headings at the waypoint times (0.5 s ... 5 s)."""
    w = self.waypoint_stride
    return self.xy_m[:, w - 1::w], self.yaw_rad[:, w - 1::w]

  def take(self, k) -> "Candidates":
    """Candidate(s) k (int or index array) with the leading axis kept for arrays."""
    k = np.atleast_1d(np.asarray(k))
    return self.replace(**{f: np.asarray(getattr(self, f))[k] for f in (
        "xy_m", "yaw_rad", "speed_mps", "accel_mps2", "lat_accel_mps2", "jerk_mps3",
        "progress_m", "path_id", "profile_id")})


# --------------------------------------------------------------------------- raster


def map_layer(map_, name: str, source: str | None = None) -> np.ndarray:
  """(nx, ny) float32 channel `name` of a (nx, ny, C) map in the hdmap channel layout."""
  map_ = np.asarray(map_)
  if map_.ndim != 3 or map_.shape[-1] < hdmap.NUM_MAP_CHANNELS:
    where = f"{source}: " if source else ""
    raise ValidationError(
        f"{where}field 'map': shape {map_.shape}, the planner needs (nx, ny, "
        f"{hdmap.NUM_MAP_CHANNELS}) channels of hdmap.MAP_CHANNELS (channel '{name}')")
  return map_[..., hdmap.CH[name]].astype(np.float32)


def lookup(layer, grid: geometry.BevGrid, xy):
  """Nearest-cell values of a (nx, ny) raster at (..., 2) points; 0 outside the grid."""
  nx, ny = layer.shape
  ij = np.floor(grid.xy_to_ij(np.asarray(xy, np.float32))).astype(np.int64)
  inside = (ij[..., 0] >= 0) & (ij[..., 0] < nx) & (ij[..., 1] >= 0) & (ij[..., 1] < ny)
  i = np.clip(ij[..., 0], 0, nx - 1)
  j = np.clip(ij[..., 1], 0, ny - 1)
  return np.where(inside, layer[i, j], 0.0)


def make_road_map(grid: geometry.BevGrid, lane_width_m: float = 3.2, lanes_right: int = 1,
                  lanes_left: int = 1) -> np.ndarray:
  """A hand-built straight road along ego x in the hdmap channel layout (tests, benchmark).

  Lane centres at y = k * lane_width_m for k in [-lanes_right, lanes_left] (lane 0 is the
  ego's), 'drivable' / 'road' / 'lane_straight' over the carriageway, one-cell-wide
  'centerline' at the centres and dividers between lanes (crossable) and at the edges.
  Returns:
    (nx, ny, NUM_MAP_CHANNELS) float32 in {0, 1}.
  """
  nx, ny = grid.shape
  y = grid.cell_centres()[..., 1]
  out = np.zeros((nx, ny, hdmap.NUM_MAP_CHANNELS), np.float32)
  lo = (-lanes_right - 0.5) * lane_width_m
  hi = (lanes_left + 0.5) * lane_width_m
  road = (y >= lo) & (y <= hi)
  for name in ("drivable", "road", "lane_straight"):
    out[..., hdmap.CH[name]] = road
  half = grid.cell_m / 2 + 1e-6
  for k in range(-lanes_right, lanes_left + 1):
    out[..., hdmap.CH["centerline"]] += np.abs(y - k * lane_width_m) <= half
  for k in range(-lanes_right, lanes_left):
    out[..., hdmap.CH["divider_crossable"]] += np.abs(y - (k + 0.5) * lane_width_m) <= half
  out[..., hdmap.CH["divider_not_crossable"]] = (np.abs(y - lo) <= half) | (np.abs(y - hi) <= half)
  return np.clip(out, 0, 1)


# --------------------------------------------------------------------------- paths


def _smooth_polyline(xy, window: int):
  """Moving average (twice) of (M, L, 2) polylines along L, with odd reflection about the
  end points (which keeps the first point and the initial tangent: a line stays a line)."""
  if window <= 1:
    return xy
  pad = window // 2
  for _ in range(2):
    head = 2 * xy[:, :1] - xy[:, pad:0:-1]
    tail = 2 * xy[:, -1:] - xy[:, -2:-pad - 2:-1]
    z = np.concatenate([head, xy, tail], 1)
    c = np.cumsum(np.concatenate([np.zeros_like(z[:, :1]), z], 1), 1)
    xy = (c[:, window:] - c[:, :-window]) / window
  return xy


def _resample(xy, ds: float, n: int):
  """(M, L, 2) polylines -> (M, n, 2) at uniform arc length ds (extrapolated straight)."""
  out = np.zeros((xy.shape[0], n, 2))
  s_new = np.arange(n) * ds
  for m in range(xy.shape[0]):
    seg = np.linalg.norm(np.diff(xy[m], axis=0), axis=-1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    for d in range(2):
      out[m, :, d] = np.interp(s_new, s, xy[m, :, d])
    beyond = s_new > s[-1]
    if beyond.any():
      tang = (xy[m, -1] - xy[m, -2]) / max(seg[-1], 1e-9)
      out[m, beyond] = xy[m, -1] + (s_new[beyond] - s[-1])[:, None] * tang
  return out


def _integrate(curv, ds: float):
  """(M, L) curvature at samples 0..L-1 -> xy (M, L, 2), yaw (M, L) from the origin."""
  yaw = np.concatenate([np.zeros(curv.shape[:-1] + (1,)), np.cumsum(curv[..., :-1] * ds, -1)], -1)
  mid = yaw[..., :-1] + 0.5 * curv[..., :-1] * ds
  step = np.stack([np.cos(mid), np.sin(mid)], -1) * ds
  xy = np.concatenate([np.zeros(curv.shape[:-1] + (1, 2)), np.cumsum(step, -2)], -2)
  return xy, yaw


def trace_paths(centerline, grid: geometry.BevGrid, length_m: float, cfg, v0_mps: float = 0.0):
  """Candidate paths from the ego pose, sampled every `cfg.path_step_m` of arc length.

  Args:
    centerline: (nx, ny) 'centerline' raster.
    grid: its BevGrid.
    length_m: path length (at least the farthest distance any profile travels).
    cfg: the planning ConfigDict (module docstring lists the keys used).
    v0_mps: current speed (sets the lane-change length).
  Returns:
    xy (M, L, 2), yaw (M, L), curvature (M, L) 1/m; path 0 follows the lane, 1 / 2 change
    to the left / right lane, the rest are turns.
  """
  ds = float(cfg.path_step_m)
  n = int(math.ceil(length_m / ds)) + 1
  turns = [(d0, sign / r) for d0 in cfg.turn_start_m for r in cfg.turn_radii_m
           for sign in (1.0, -1.0)]
  arc_start = np.asarray([np.inf] + [t[0] for t in turns])
  arc_curv = np.asarray([0.0] + [t[1] for t in turns])
  arc_len = np.asarray([0.0] + [cfg.turn_angle_rad / abs(t[1]) for t in turns])
  m = arc_start.size
  la = float(cfg.track_lookahead_m)
  n_off = int(math.ceil(cfg.track_window_m / (grid.cell_m / 2)))
  offs = np.linspace(-cfg.track_window_m, cfg.track_window_m, 2 * n_off + 1)  # symmetric
  kmax = float(cfg.max_curvature_1pm)
  x, y, h = np.zeros(m), np.zeros(m), np.zeros(m)
  curv = np.zeros((m, n))
  for i in range(n - 1):
    s = i * ds
    nxv, nyv = -np.sin(h), np.cos(h)
    px = (x + la * np.cos(h))[:, None] + offs[None] * nxv[:, None]
    py = (y + la * np.sin(h))[:, None] + offs[None] * nyv[:, None]
    w = lookup(centerline, grid, np.stack([px, py], -1))  # (M, O)
    tot = w.sum(-1)
    off = (w * offs).sum(-1) / np.maximum(tot, 1e-9)
    k_track = np.where(tot > 0, np.clip(2.0 * off / (la * la + off * off), -kmax, kmax), 0.0)
    in_arc = (s >= arc_start) & (s < arc_start + arc_len)
    k = np.where(in_arc, arc_curv, k_track)
    curv[:, i] = k
    hm = h + 0.5 * k * ds
    x, y, h = x + ds * np.cos(hm), y + ds * np.sin(hm), h + k * ds
  # Smooth the traced positions (raster quantisation would otherwise show up as curvature
  # noise), resample at uniform arc length, take headings / curvature from the polyline.
  xy, _ = _integrate(curv, ds)
  win = max(1, int(round(cfg.track_smooth_m / ds)) | 1)
  xy = _resample(_smooth_polyline(xy, win), ds, n)
  yaw, curv = _heading_curvature(xy, ds)
  s_all = np.arange(n) * ds
  # Lane changes: shift the lane-following path along its normal.
  change_m = max(cfg.lane_change_s * max(v0_mps, 0.0), cfg.lane_change_min_m)
  u = np.clip(s_all / change_m, 0.0, 1.0)
  blend = u ** 3 * (10 - 15 * u + 6 * u * u)  # quintic smoothstep
  normal = np.stack([-np.sin(yaw[0]), np.cos(yaw[0])], -1)
  shifted = [xy[0] + sign * cfg.lane_width_m * blend[:, None] * normal for sign in (1.0, -1.0)]
  lc_xy = np.stack(shifted)  # (2, L, 2)
  lc_yaw, lc_curv = _heading_curvature(lc_xy, ds)
  xy = np.concatenate([xy[:1], lc_xy, xy[1:]])
  yaw = np.concatenate([yaw[:1], lc_yaw, yaw[1:]])
  curv = np.concatenate([curv[:1], lc_curv, curv[1:]])
  return xy.astype(np.float64), yaw, curv


def _heading_curvature(xy, ds: float):
  """(M, L, 2) polylines -> tangent headings (M, L) and curvature (M, L) per unit length."""
  d = np.gradient(xy, axis=-2)
  yaw = np.unwrap(np.arctan2(d[..., 1], d[..., 0]), axis=-1)
  seg = np.maximum(np.linalg.norm(d, axis=-1), 1e-9)
  curv = np.gradient(yaw, axis=-1) / seg
  return yaw, curv


# --------------------------------------------------------------------------- speed


def speed_profiles(v0_mps: float, a0_mps2: float, cfg, num_steps: int, dt_s: float):
  """Speed profiles at times dt * (1 .. num_steps) (module docstring).

  Returns:
    progress_m, speed_mps, accel_mps2: (A, num_steps) each (accel over the step ending at
    each time).
  """
  a_tgt = np.asarray(cfg.accels_mps2, np.float64)[:, None]
  t = np.arange(num_steps) * dt_s  # start of each step
  ramp = np.clip((t[None] + 0.5 * dt_s) / max(cfg.accel_ramp_s, 1e-6), 0.0, 1.0)
  a_cmd = a0_mps2 + (a_tgt - a0_mps2) * ramp  # (A, Tf)
  v = np.full(a_tgt.shape[0], max(float(v0_mps), 0.0))
  s = np.zeros_like(v)
  tau, vmax = float(cfg.speed_tau_s), float(cfg.max_speed_mps)
  prog, speed, acc = [], [], []
  for k in range(num_steps):
    a = np.maximum(a_cmd[:, k], -v / tau)
    a = np.minimum(a, np.maximum((vmax - v) / tau, -v / tau))
    v_new = np.maximum(v + a * dt_s, 0.0)
    s = s + 0.5 * (v + v_new) * dt_s
    acc.append((v_new - v) / dt_s)
    v = v_new
    prog.append(s)
    speed.append(v)
  return np.stack(prog, -1), np.stack(speed, -1), np.stack(acc, -1)


def ego_state(scene: Scene, past_dt_s: float = 0.1):
  """(v0 m/s, a0 m/s^2, lateral accel m/s^2) of the ego at t from its speed and past."""
  v0 = float(np.asarray(scene.ego.speed_mps))
  past = np.asarray(scene.ego.past_xy_m, np.float64)
  yaw = np.asarray(scene.ego.past_yaw_rad, np.float64)
  a0, lat0 = 0.0, 0.0
  if past.shape[0] >= 6:
    v_then = np.linalg.norm(past[-5] - past[-6]) / past_dt_s  # speed around t - 0.45 s
    a0 = float(np.clip((v0 - v_then) / (4.5 * past_dt_s), -5.0, 3.0))
  if yaw.shape[0] >= 3:
    rate = float(geometry.wrap_angle(yaw[-1] - yaw[-3])) / (2 * past_dt_s)
    lat0 = float(np.clip(v0 * rate, -5.0, 5.0))
  return v0, a0, lat0


# --------------------------------------------------------------------------- candidates


def fine_dt_s(cfg, future_dt_s: float) -> float:
  return float(future_dt_s) / int(cfg.fine_steps_per_waypoint)


def num_fine_steps(cfg, future_dt_s: float) -> int:
  return int(round(cfg.horizon_s / fine_dt_s(cfg, future_dt_s)))


def build_candidates(scene: Scene, grid: geometry.BevGrid, cfg, future_dt_s: float = 0.5,
                     source: str | None = None) -> Candidates:
  """All path x speed-profile candidates of one (unbatched) scene.

  Args:
    scene: its `map` must have the hdmap channels; the ego's speed and past give the
      initial state.
    grid: the map's BevGrid (`BevGrid(data.length_m, data.width_m, data.cell_m)`).
    cfg: the planning ConfigDict.
    future_dt_s: waypoint spacing (data.future_dt_s).
  Returns:
    Candidates with K = M * A rows (numpy arrays).
  """
  if tuple(np.asarray(scene.map).shape[:2]) != grid.shape:
    where = f"{source}: " if source else ""
    raise ValidationError(f"{where}field 'map': grid {np.asarray(scene.map).shape[:2]} differs "
                          f"from the data config grid {grid.shape}")
  centerline = map_layer(scene.map, "centerline", source)
  dt = fine_dt_s(cfg, future_dt_s)
  tf = num_fine_steps(cfg, future_dt_s)
  v0, a0, lat0 = ego_state(scene)
  prog, speed, acc = speed_profiles(v0, a0, cfg, tf, dt)  # (A, Tf)
  length = float(prog.max()) + 2 * cfg.path_step_m + 1.0
  xy, yaw, curv = trace_paths(centerline, grid, length, cfg, v0)  # (M, L, ...)
  m, a = xy.shape[0], prog.shape[0]
  ds = float(cfg.path_step_m)
  pos = prog / ds  # (A, Tf) fractional sample index
  i0 = np.clip(np.floor(pos).astype(int), 0, xy.shape[1] - 2)
  f = np.clip(pos - i0, 0.0, 1.0)

  def at(arr):  # (M, L, ...) -> (M, A, Tf, ...)
    lo, hi = arr[:, i0], arr[:, i0 + 1]
    ff = f.reshape(f.shape + (1,) * (arr.ndim - 2))
    return lo + (hi - lo) * ff

  c_xy, c_yaw, c_curv = at(xy), at(yaw), at(curv)
  v = np.broadcast_to(speed, (m, a, tf))
  lat = v * v * c_curv
  lon = np.broadcast_to(acc, (m, a, tf))
  prev_lon = np.concatenate([np.full((m, a, 1), a0), lon[..., :-1]], -1)
  prev_lat = np.concatenate([np.full((m, a, 1), lat0), lat[..., :-1]], -1)
  jerk = np.hypot(lon - prev_lon, lat - prev_lat) / dt
  k = m * a
  f32 = lambda z, *shape: np.ascontiguousarray(z, np.float32).reshape((k,) + shape)
  return Candidates(
      xy_m=f32(c_xy, tf, 2), yaw_rad=f32(geometry.wrap_angle(c_yaw), tf), speed_mps=f32(v, tf),
      accel_mps2=f32(lon, tf), lat_accel_mps2=f32(lat, tf), jerk_mps3=f32(jerk, tf),
      progress_m=f32(np.broadcast_to(prog, (m, a, tf)), tf),
      path_id=np.repeat(np.arange(m, dtype=np.int32), a),
      profile_id=np.tile(np.arange(a, dtype=np.int32), m),
      dt_s=dt, waypoint_stride=int(cfg.fine_steps_per_waypoint))
