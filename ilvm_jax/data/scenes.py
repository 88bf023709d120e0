"""Ego-frame scene extraction from simulated tracks (the paper's scene definition).

A scene is an ego vehicle and a time t. Everything is expressed in the ego frame at t: the
region 144 m along the ego heading x 80 m across, centred on the ego (`BevGrid`); the actors
are the other vehicles whose box centre lies in the region at t; each has its past (1 s at
0.1 s, ending at t) and 10 future waypoints at 0.5 s, with per-step validity (vehicles that
enter or leave the simulation). The LiDAR input is 10 sweeps over the past second, ray-cast
from the ego's roof at each past pose and ego-motion compensated into the frame at t; the
map raster is cropped around the ego with the traffic-light states at t.

Choices where the paper is silent (ATG4D is real data):
* The ego is drawn uniformly among vehicles present over the whole window [t - 0.9 s,
  t + 5 s] (it needs a logged future for planning); times are taken every
  `data.sim.scene_stride_s` seconds.
* Windows containing a simulated collision (any step in [t - 0.9 s, t + 5 s]) are dropped.
* The ego's own box is not ray-cast (the sensor sits inside it).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ilvm_jax import geometry
from ilvm_jax import types


@dataclasses.dataclass(frozen=True)
class Window:
  """A candidate scene: simulation step index `t_index` of the current time, the ego column."""
  t_index: int
  ego: int


def steps_per_waypoint(data_config) -> int:
  return int(round(data_config.future_dt_s / data_config.sim.step_s))


def candidate_windows(tracks, data_config, rng: np.random.Generator, max_windows: int,
                      grid: geometry.BevGrid | None = None, max_actors: int | None = None):
  """Picks up to `max_windows` (time, ego) pairs, collision-free, ego present throughout.

  Args:
    tracks: `ilvm_jax.data.sumo.simulate.Tracks`.
    grid, max_actors: when given, a window whose ego region holds more than `max_actors`
      other vehicles at t is dropped (after its ego is drawn, so the other windows keep
      theirs), so that every scene fits the padding budget `data.max_actors`.
  Returns:
    list of Window, in time order.
  """
  num_past = data_config.num_past
  horizon = steps_per_waypoint(data_config) * data_config.num_future
  stride = max(1, int(round(data_config.sim.scene_stride_s / data_config.sim.step_s)))
  present = np.asarray(tracks.present)
  collision = np.asarray(tracks.collision)
  num_steps = present.shape[0]
  windows = []
  for k in range(num_past - 1, num_steps - horizon, stride):
    lo, hi = k - num_past + 1, k + horizon + 1
    if collision[lo:hi].any():
      continue
    always = np.flatnonzero(present[lo:hi].all(axis=0))
    if always.size == 0:
      continue
    ego = int(rng.choice(always))
    if max_actors is not None and _num_in_region(tracks, k, ego, grid) > max_actors:
      continue
    windows.append(Window(int(k), ego))
  if len(windows) > max_windows:
    keep = np.sort(rng.choice(len(windows), size=max_windows, replace=False))
    windows = [windows[i] for i in keep]
  return windows


def _num_in_region(tracks, k: int, ego: int, grid: geometry.BevGrid) -> int:
  """Vehicles other than the ego inside the ego's region at step k (as `extract_actors`)."""
  xy = np.asarray(tracks.xy_m[k], np.float64)
  rel = geometry.to_frame(xy, xy[ego], float(tracks.yaw_rad[k, ego])).astype(np.float32)
  inside = np.asarray(tracks.present[k]) & grid.contains(rel)
  inside[ego] = False
  return int(inside.sum())


def extract_actors(tracks, window: Window, data_config, grid: geometry.BevGrid,
                   points_last, points_all):
  """Actors (unpadded) and ego of one scene, in the ego frame at t.

  Args:
    tracks, window, data_config, grid: the simulation, the scene, `config.data`, the region.
    points_last, points_all: (V,) int LiDAR returns on each vehicle (track column) in the
      latest sweep and over all sweeps (`lidar_counts_by_column`).
  Returns:
    (types.Actors with N real actors, types.Ego)
  """
  k, e = window.t_index, window.ego
  num_past, num_future = data_config.num_past, data_config.num_future
  spw = steps_per_waypoint(data_config)
  xy = np.asarray(tracks.xy_m, np.float64)
  yaw = np.asarray(tracks.yaw_rad, np.float64)
  present = np.asarray(tracks.present)
  ego_xy, ego_yaw = xy[k, e], yaw[k, e]

  past_idx = np.arange(k - num_past + 1, k + 1)
  fut_idx = k + spw * np.arange(1, num_future + 1)

  def ego_frame(p_xy, p_yaw):
    return (geometry.to_frame(p_xy, ego_xy, ego_yaw).astype(np.float32),
            geometry.wrap_angle(p_yaw - ego_yaw).astype(np.float32))

  cur_xy, _ = ego_frame(xy[k], yaw[k])
  inside = present[k] & grid.contains(cur_xy)
  inside[e] = False
  cols = np.flatnonzero(inside)

  a_xy, a_yaw = ego_frame(xy[k, cols], yaw[k, cols])
  p_xy, p_yaw = ego_frame(xy[past_idx][:, cols], yaw[past_idx][:, cols])
  f_xy, f_yaw = ego_frame(xy[fut_idx][:, cols], yaw[fut_idx][:, cols])
  p_valid = present[past_idx][:, cols].T
  f_valid = present[fut_idx][:, cols].T
  # Zero out invalid steps so no stale coordinates are stored.
  p_xy = np.where(p_valid[..., None], p_xy.transpose(1, 0, 2), 0).astype(np.float32)
  f_xy = np.where(f_valid[..., None], f_xy.transpose(1, 0, 2), 0).astype(np.float32)
  p_yaw = np.where(p_valid, p_yaw.T, 0).astype(np.float32)
  f_yaw = np.where(f_valid, f_yaw.T, 0).astype(np.float32)

  actors = types.Actors(
      xy_m=a_xy.reshape(-1, 2),
      yaw_rad=a_yaw.reshape(-1),
      length_m=np.asarray(tracks.length_m, np.float32)[cols],
      width_m=np.asarray(tracks.width_m, np.float32)[cols],
      speed_mps=np.asarray(tracks.speed_mps, np.float32)[k, cols],
      class_id=np.asarray(tracks.class_id, np.int32)[cols],
      track_id=cols.astype(np.int32),
      valid=np.ones(cols.shape, bool),
      past_xy_m=p_xy.reshape(-1, num_past, 2),
      past_yaw_rad=p_yaw.reshape(-1, num_past),
      past_valid=p_valid.reshape(-1, num_past),
      future_xy_m=f_xy.reshape(-1, num_future, 2),
      future_yaw_rad=f_yaw.reshape(-1, num_future),
      future_valid=f_valid.reshape(-1, num_future),
      num_points_last=np.asarray(points_last, np.int32)[cols],
      num_points_all=np.asarray(points_all, np.int32)[cols],
  )
  ep_xy, ep_yaw = ego_frame(xy[past_idx, e], yaw[past_idx, e])
  ef_xy, ef_yaw = ego_frame(xy[fut_idx, e], yaw[fut_idx, e])
  ego = types.Ego(
      length_m=np.float32(tracks.length_m[e]),
      width_m=np.float32(tracks.width_m[e]),
      speed_mps=np.float32(tracks.speed_mps[k, e]),
      past_xy_m=ep_xy, past_yaw_rad=ep_yaw,
      future_xy_m=ef_xy, future_yaw_rad=ef_yaw,
      future_valid=np.ones((num_future,), bool),
  )
  return actors, ego


def vehicle_columns(tracks, step: int, exclude: int) -> np.ndarray:
  """(K,) track columns of the vehicles present at `step`, `exclude` (the ego) left out, in
  the order of `vehicle_boxes`."""
  cols = np.flatnonzero(np.asarray(tracks.present[step]))
  return cols[cols != exclude]


def lidar_counts_by_column(tracks, steps, exclude: int, counts_per_sweep):
  """Returns per box and sweep (`lidar.lidar_bev_counts`, vehicles first) -> per vehicle.

  Args:
    steps: the sweep steps, oldest first; counts_per_sweep: one (K_s,) array per sweep whose
      first entries are the vehicles of `vehicle_boxes(tracks, step, exclude)`.
  Returns:
    (points_last, points_all): (V,) int32 returns on each vehicle in the latest sweep and
    summed over all sweeps.
  """
  num_vehicles = np.asarray(tracks.present).shape[1]
  per = np.zeros((len(steps), num_vehicles), np.int32)
  for i, (step, counts) in enumerate(zip(steps, counts_per_sweep)):
    cols = vehicle_columns(tracks, step, exclude)
    per[i, cols] = np.asarray(counts)[:len(cols)]
  return per[-1], per.sum(0).astype(np.int32)


def vehicle_boxes(tracks, step: int, exclude: int) -> np.ndarray:
  """(K, 7) [x, y, yaw, length, width, z_bottom, height] world boxes of vehicles at `step`."""
  cols = vehicle_columns(tracks, step, exclude)
  return np.stack([
      tracks.xy_m[step, cols, 0], tracks.xy_m[step, cols, 1], tracks.yaw_rad[step, cols],
      tracks.length_m[cols], tracks.width_m[cols], np.zeros(cols.shape),
      tracks.height_m[cols]], -1).astype(np.float32).reshape(-1, 7)


def tls_state_at(tracks, step: int) -> dict:
  """{lane_id: state code} of the traffic lights at `step` (codes from simulate.py)."""
  return {lane: int(s) for lane, s in zip(tracks.tls_lane_ids, tracks.tls_state[step])}
