"""One SUMO network re-simulated for `export_nuscenes`: the scenes of its scene files
recovered (same seeds, tracks, windows and LiDAR noise as `generate`, checked against each
file's ego and time), every sweep from the first keyframe to the horizon written as a
sensor-frame `.pcd.bin`, and the records (keyframes, sweeps, annotations, map primitives)
that the exporter then tabulates. Runs in a worker process (libsumo: one simulation per
process).
"""
from __future__ import annotations

import math
import os
import shutil
import tempfile

import numpy as np

from ilvm_jax import geometry
from ilvm_jax.data import buildings, generate, lidar, scenes
from ilvm_jax.data import nuscenes_writer as nw
from ilvm_jax.data.export_nuscenes_map import map_primitives, primitive_bounds
from ilvm_jax.data.sumo import simulate
from ilvm_jax.types import CLASS_NAMES, ValidationError

SENSOR_YAW_RAD = -math.pi / 2
BASE_TIMESTAMP_US = 1_600_000_000_000_000   # 2020-09-13; network j starts 10^4 s * j later
NETWORK_TIME_STRIDE_US = 10_000 * 1_000_000


def scene_name(net_index: int, scene_index: int) -> str:
  return f"sumo-net{net_index:04d}-s{scene_index:03d}"


def timestamp_us(net_index: int, time_s: float) -> int:
  return BASE_TIMESTAMP_US + net_index * NETWORK_TIME_STRIDE_US + int(round(time_s * 1e6))


def _ring_index(points_sensor, elevations_rad) -> np.ndarray:
  """Beam index of each return from its elevation in the sensor frame."""
  p = np.asarray(points_sensor, np.float64)
  elev = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
  return np.abs(elev[:, None] - np.asarray(elevations_rad)[None]).argmin(1)


def export_network(task) -> dict:
  """Re-simulates one network and writes its sweeps; returns the records to tabulate.

  Runs in a worker process (libsumo: one simulation per process)."""
  out_dir, net_index, scene_list, d = task
  seed = generate.network_seed(d.generate_seed, net_index)
  family = generate.network_family(d.network, net_index)
  per = int(d.scenes_per_network)
  num_for_net = min(per, int(d.num_scenes) - net_index * per)
  grid = geometry.BevGrid(d.length_m, d.width_m, d.cell_m)
  params = lidar.lidar_params(d.lidar)
  elevations = params.elevations_rad
  h = float(params.sensor_height_m)
  cs_rot = np.array([[math.cos(SENSOR_YAW_RAD), -math.sin(SENSOR_YAW_RAD)],
                     [math.sin(SENSOR_YAW_RAD), math.cos(SENSOR_YAW_RAD)]])
  work = tempfile.mkdtemp(prefix=f"ilvm_export_net{net_index:04d}_")
  try:
    net_file, tracks = simulate.simulate_network(family, seed, work, d.sim)
    rng = np.random.default_rng([seed, 1])
    building_boxes = buildings.buildings_from_net(net_file, np.random.default_rng([seed, 2]))
    windows = scenes.candidate_windows(tracks, d, rng, max_windows=num_for_net)
    prims = map_primitives(net_file)
    xy, yaw = np.asarray(tracks.xy_m, np.float64), np.asarray(tracks.yaw_rad, np.float64)
    present = np.asarray(tracks.present)
    spw = scenes.steps_per_waypoint(d)
    num_sweeps = int(d.lidar.num_sweeps)
    out_scenes = []
    for scene_index, path, meta in scene_list:
      if scene_index >= len(windows):
        raise ValidationError(f"{path}: field 'meta.scene_index': re-simulating network "
                              f"{net_index} gives only {len(windows)} windows")
      w = windows[scene_index]
      k, e = w.t_index, w.ego
      if str(tracks.vehicle_ids[e]) != meta["ego_id"] or \
          abs(float(tracks.time_s[k]) - float(meta["time_s"])) > 1e-6:
        raise ValidationError(
            f"{path}: field 'meta.ego_id' / 'meta.time_s': re-simulation gives ego "
            f"{tracks.vehicle_ids[e]!r} at {tracks.time_s[k]:.1f} s, the file says "
            f"{meta['ego_id']!r} at {meta['time_s']} s (was the dataset made by other code?)")
      first = k
      for back in (2 * spw, spw):
        if k - back >= 0 and present[k - back:k + 1, e].all():
          first = k - back
          break
      last = k + spw * int(d.num_future)
      key_steps = list(range(first, last + 1, spw))
      name = scene_name(net_index, scene_index)
      gen_steps = list(range(k - num_sweeps + 1, k + 1))
      other_steps = [s for s in range(first, last + 1) if s not in gen_steps]

      def cast(steps, stream):
        poses = np.stack([[xy[s, e, 0], xy[s, e, 1], yaw[s, e]] for s in steps])
        boxes = [np.concatenate([scenes.vehicle_boxes(tracks, s, exclude=e), building_boxes])
                 for s in steps]
        return dict(zip(steps, lidar.simulate_sweeps_hits(poses, boxes, d.lidar, stream)))

      hits = cast(gen_steps, np.random.default_rng([seed, 3, scene_index]))
      hits.update(cast(other_steps, np.random.default_rng([seed, 4, scene_index])))
      sweeps = []
      key_counts = {}
      for s in range(first, last + 1):
        pts, box_index = hits[s]
        p = np.asarray(pts, np.float64)
        ego_p = np.concatenate([geometry.to_frame(p[:, :2], xy[s, e], yaw[s, e]), p[:, 2:]], 1)
        sensor = ego_p - np.array([0.0, 0.0, h])
        sensor[:, :2] = sensor[:, :2] @ cs_rot  # R^T v for each row v
        ring = _ring_index(sensor, elevations)
        ts = timestamp_us(net_index, float(tracks.time_s[s]))
        is_key = s in key_steps
        rel = nw.lidar_filename(f"{name}__{ts}", is_key)
        nw.write_points(os.path.join(out_dir, rel),
                        np.concatenate([sensor, np.zeros((len(sensor), 1)), ring[:, None]], 1))
        sweeps.append(dict(step=s, timestamp=ts, pose=(float(xy[s, e, 0]), float(xy[s, e, 1]),
                                                       float(yaw[s, e])), is_key=is_key))
        if is_key:
          cols = scenes.vehicle_columns(tracks, s, exclude=e)
          n = np.bincount(np.asarray(box_index)[np.asarray(box_index) >= 0],
                          minlength=len(cols) + len(building_boxes))[:len(cols)]
          key_counts[s] = dict(zip(cols.tolist(), n.tolist()))
      labelled = set()
      for s in key_steps:
        cols = np.flatnonzero(present[s])
        cols = cols[cols != e]
        inside = grid.contains(geometry.to_frame(xy[s, cols], xy[s, e], yaw[s, e]))
        labelled.update(cols[inside].tolist())
      annotations = {}
      for v in sorted(labelled):
        annotations[v] = [
            dict(key=m, x=float(xy[s, v, 0]), y=float(xy[s, v, 1]), yaw=float(yaw[s, v]),
                 speed=float(tracks.speed_mps[s, v]), num_lidar_pts=int(key_counts[s].get(v, 0)))
            for m, s in enumerate(key_steps) if present[s, v]]
      out_scenes.append(dict(
          name=name, source=os.path.basename(path), scene_index=int(scene_index),
          keyframe_at_t=key_steps.index(k), key_steps=key_steps, sweeps=sweeps,
          ego_id=str(tracks.vehicle_ids[e]), time_s=float(tracks.time_s[k]),
          classes={v: CLASS_NAMES[int(tracks.class_id[v])] for v in labelled},
          sizes={v: (float(tracks.width_m[v]), float(tracks.length_m[v]),
                     float(tracks.height_m[v])) for v in labelled},
          annotations=annotations))
    return dict(net_index=int(net_index), family=family, prims=prims,
                bounds=primitive_bounds(prims), scenes=out_scenes, sensor_height_m=h)
  finally:
    shutil.rmtree(work, ignore_errors=True)

