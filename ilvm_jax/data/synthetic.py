"""Synthetic scenes for tests: valid `Scene`s with plausible values, no simulator needed.

The scene is a straight multi-lane road along ego x: lanes 3.5 m apart, the ego in lane 0
driving +x, lanes at y <= 0 drive +x and lanes at y > 0 drive -x (right-hand traffic).
Actors in one lane share one speed, start at least a box length apart and keep a constant
heading (plus a tiny noise), so their boxes do not overlap, now or in the future, unless
more actors are asked for than the road holds (then they are placed anyway). Past and
future are constant-velocity; some actors enter late (invalid early past steps) or leave
early (invalid late future waypoints), with coordinates 0 at invalid steps.

LiDAR marks the cells under each actor's box in the height bins below its height, for each
sweep at the actor's past position (sweep 0 the oldest, 0.1 s apart), plus a sparse ground
return; the map has a drivable / lane-marking / lane-direction pattern.
"""
from __future__ import annotations

import numpy as np

from ilvm_jax.geometry import BevGrid, to_frame
from ilvm_jax.types import Actors, Ego, Scene

# Class -> (length_m, width_m, height_m), in the order of types.CLASS_NAMES.
CLASS_SIZES = ((4.5, 1.9, 1.5), (5.2, 2.0, 2.2), (8.0, 2.5, 3.2), (12.0, 2.55, 3.2))
LANE_WIDTH_M = 3.5


def make_synthetic_scene(rng: np.random.Generator, num_actors: int,
                         grid_shape: tuple[int, int] = (32, 16), *, cell_m: float = 1.0,
                         num_past: int = 10, num_future: int = 10, num_sweeps: int = 2,
                         num_height_bins: int = 2, height_bin_m: float = 1.0,
                         num_map_channels: int = 3, past_dt_s: float = 0.1,
                         future_dt_s: float = 0.5, ground_density: float = 0.02) -> Scene:
  """A valid, unpadded Scene (all `num_actors` actors valid).

  Args:
    rng: numpy Generator (the scene is a pure function of its state and the arguments).
    num_actors: N >= 0.
    grid_shape: (nx, ny); the region is nx * cell_m along x by ny * cell_m along y.
    num_sweeps, num_height_bins: C_lidar = num_sweeps * num_height_bins.
  Returns:
    Scene with lidar (nx, ny, C_lidar) float32 in {0, 1}, map (nx, ny, C_map) float32 in
    [0, 1], actors of N, ego.
  """
  nx, ny = grid_shape
  grid = BevGrid(nx * cell_m, ny * cell_m, cell_m)
  half_l, half_w = grid.length_m / 2, grid.width_m / 2
  p, t = num_past, num_future

  # Lanes inside the region (at least the ego lane and one more).
  k_max = max(1, int((half_w - 1.0) // LANE_WIDTH_M))
  lanes = np.arange(-k_max, k_max + 1)
  lane_speed = {int(k): float(rng.uniform(2.0, 14.0)) for k in lanes}
  ego_speed = float(rng.uniform(2.0, 14.0))
  lane_speed[0] = ego_speed

  cls = rng.integers(0, len(CLASS_SIZES), size=num_actors)
  sizes = np.asarray([CLASS_SIZES[c] for c in cls], np.float32).reshape(num_actors, 3)
  xy = np.zeros((num_actors, 2), np.float32)
  lane_of = rng.choice(lanes, size=num_actors)
  occupied = {int(k): [(-3.5, 3.5)] if k == 0 else [] for k in lanes}  # x-intervals taken
  for a in range(num_actors):
    ln = sizes[a, 0]
    for _ in range(50):
      k = int(rng.choice(lanes))
      x = float(rng.uniform(-half_l + ln / 2, half_l - ln / 2))
      if all(x + ln / 2 + 1.0 < lo or x - ln / 2 - 1.0 > hi for lo, hi in occupied[k]):
        break
    lane_of[a] = k
    occupied[k].append((x - ln / 2, x + ln / 2))
    xy[a] = (x, k * LANE_WIDTH_M)
  direction = np.where(lane_of > 0, -1.0, 1.0)
  yaw = np.where(direction > 0, 0.0, np.pi) + rng.normal(0.0, 0.002, num_actors)
  speed = np.asarray([lane_speed[int(k)] for k in lane_of], np.float32).reshape(num_actors)
  vel = np.stack([np.cos(yaw), np.sin(yaw)], -1) * speed[:, None]

  past_t = (np.arange(p) - (p - 1)) * past_dt_s            # (P,) ..., -0.1, 0
  fut_t = (np.arange(t) + 1) * future_dt_s                 # (T,) 0.5 ... 5
  past_xy = xy[:, None] + vel[:, None] * past_t[None, :, None]
  fut_xy = xy[:, None] + vel[:, None] * fut_t[None, :, None]
  first_seen = np.where(rng.random(num_actors) < 0.2, rng.integers(0, p, num_actors), 0)
  last_seen = np.where(rng.random(num_actors) < 0.2, rng.integers(0, t, num_actors), t)
  past_valid = np.arange(p)[None] >= first_seen[:, None]
  future_valid = np.arange(t)[None] < last_seen[:, None]
  past_yaw = np.broadcast_to(yaw[:, None], (num_actors, p))
  fut_yaw = np.broadcast_to(yaw[:, None], (num_actors, t))

  track_id = rng.permutation(10 * num_actors + 1)[:num_actors].astype(np.int32)

  # LiDAR: ground returns plus actor boxes per sweep.
  lidar = np.zeros((nx, ny, num_sweeps * num_height_bins), np.float32)
  ground = rng.random((nx, ny, num_sweeps)) < ground_density
  lidar[..., ::num_height_bins] = ground
  centres = grid.cell_centres()  # (nx, ny, 2)
  # Returns on each actor per sweep: its occupied footprint cells (one per cell).
  points = np.zeros((num_actors, num_sweeps), np.int32)
  for a in range(num_actors):
    bins = max(1, min(num_height_bins, int(np.ceil(sizes[a, 2] / height_bin_m))))
    for s in range(num_sweeps):
      dt = (s - (num_sweeps - 1)) * past_dt_s
      c = xy[a] + vel[a] * dt
      r = 0.5 * float(np.hypot(sizes[a, 0], sizes[a, 1])) + cell_m
      lo = np.floor(grid.xy_to_ij(np.asarray(c - r, np.float32))).astype(int)
      hi = np.ceil(grid.xy_to_ij(np.asarray(c + r, np.float32))).astype(int)
      i0, j0 = np.maximum(lo, 0)
      i1, j1 = np.minimum(hi, (nx, ny))
      if i0 >= i1 or j0 >= j1:
        continue
      local = to_frame(centres[i0:i1, j0:j1], c, yaw[a])
      inside = ((np.abs(local[..., 0]) <= sizes[a, 0] / 2)
                & (np.abs(local[..., 1]) <= sizes[a, 1] / 2))
      points[a, s] = int(inside.sum())
      lidar[i0:i1, j0:j1, s * num_height_bins:s * num_height_bins + bins] = np.maximum(
          lidar[i0:i1, j0:j1, s * num_height_bins:s * num_height_bins + bins],
          inside[..., None])

  f32 = lambda a: np.asarray(a, np.float32)
  actors = Actors(
      xy_m=f32(xy), yaw_rad=f32(yaw), length_m=f32(sizes[:, 0]), width_m=f32(sizes[:, 1]),
      speed_mps=f32(speed), class_id=cls.astype(np.int32),
      track_id=track_id, valid=np.ones((num_actors,), bool),
      past_xy_m=f32(np.where(past_valid[..., None], past_xy, 0)),
      past_yaw_rad=f32(np.where(past_valid, past_yaw, 0)), past_valid=past_valid,
      future_xy_m=f32(np.where(future_valid[..., None], fut_xy, 0)),
      future_yaw_rad=f32(np.where(future_valid, fut_yaw, 0)), future_valid=future_valid,
      num_points_last=points[:, -1].copy(), num_points_all=points.sum(1).astype(np.int32))
  ego = Ego(
      length_m=np.float32(4.5), width_m=np.float32(1.9), speed_mps=np.float32(ego_speed),
      past_xy_m=f32(np.stack([past_t * ego_speed, np.zeros(p)], -1)),
      past_yaw_rad=np.zeros((p,), np.float32),
      future_xy_m=f32(np.stack([fut_t * ego_speed, np.zeros(t)], -1)),
      future_yaw_rad=np.zeros((t,), np.float32), future_valid=np.ones((t,), bool))

  # Map: drivable surface, lane markings, lane direction (a continuous channel), then
  # smooth noise for any further channels.
  y = centres[..., 1]
  road_half = (k_max + 0.5) * LANE_WIDTH_M
  layers = [np.abs(y) <= road_half,
            np.abs(np.mod(y + LANE_WIDTH_M / 2, LANE_WIDTH_M) - LANE_WIDTH_M / 2) >
            LANE_WIDTH_M / 2 - 0.5 * cell_m,
            np.where(np.abs(y) <= road_half, np.where(y > LANE_WIDTH_M / 2, 0.25, 0.75), 0.0)]
  for c in range(3, num_map_channels):
    phase = rng.uniform(0, 2 * np.pi, 2)
    layers.append(0.5 + 0.5 * np.sin(centres[..., 0] / 7.0 + phase[0])
                  * np.cos(centres[..., 1] / 5.0 + phase[1]))
  map_ = np.stack([np.asarray(l, np.float32) for l in layers[:num_map_channels]], -1)
  return Scene(lidar=lidar, map=np.clip(map_, 0, 1), actors=actors, ego=ego)


def make_synthetic_meta(scene: Scene, *, cell_m: float = 1.0, num_sweeps: int = 2,
                        height_bin_m: float = 1.0, network_id: int = 0,
                        network_family: str = "synthetic", scene_index: int = 0,
                        seed: int = 0, time_s: float = 0.0, **extra) -> dict:
  """A valid `store` meta dict for a `make_synthetic_scene` scene (same grid arguments)."""
  nx, ny, c = np.asarray(scene.lidar).shape
  bins = c // num_sweeps
  meta = dict(network_id=int(network_id), network_family=network_family,
              scene_index=int(scene_index), seed=int(seed), time_s=float(time_s),
              ego_id="ego", num_past=int(np.asarray(scene.ego.past_yaw_rad).shape[-1]),
              num_future=int(np.asarray(scene.ego.future_valid).shape[-1]),
              grid=dict(length_m=nx * cell_m, width_m=ny * cell_m, cell_m=cell_m,
                        height_m=bins * height_bin_m, height_bin_m=height_bin_m,
                        num_sweeps=num_sweeps))
  meta.update(extra)
  return meta
