"""The LiDAR input of a nuScenes keyframe: its sweeps accumulated in the keyframe's flat ego
frame and voxelised like the SUMO LiDAR.

LiDAR
-----
The keyframe's LIDAR_TOP sweep and the `data.lidar.num_sweeps - 1` sweeps before it
(`sample_data.prev`; 10 sweeps = 0.5 s at nuScenes' 20 Hz), oldest first. Each is read with
`LidarPointCloud.from_file`, points within 1 m of the sensor removed (`remove_close`, the
devkit's multisweep default), and mapped sensor -> ego at its own time
(`calibrated_sensor`) -> global (`ego_pose`) -> flat ego frame of the keyframe, in float64.
They are voxelised like the SUMO LiDAR (`ilvm_jax.data.lidar_voxels.voxelize`: 0 <= z <
`data.height_m`, channel = sweep * height bins + bin); the height is not normalised by the
ground (nuScenes has no ground height). A keyframe with fewer sweeps is skipped and counted
(`too_few_sweeps`).
"""
from __future__ import annotations

import math
import os

import numpy as np

from ilvm_jax.data import lidar_voxels
from ilvm_jax.types import ValidationError


def sweep_chain(nusc, key_sd: dict, num_sweeps: int) -> list[dict] | None:
  """The keyframe's sample_data and the `num_sweeps - 1` before it, newest first; None when
  the chain of `prev` ends sooner."""
  chain = [key_sd]
  while len(chain) < num_sweeps:
    if not chain[-1]["prev"]:
      return None
    chain.append(nusc.get("sample_data", chain[-1]["prev"]))
  return chain


def flat_from_global(ego_xy, ego_yaw: float, ego_z: float) -> np.ndarray:
  """(4, 4) transform from global coordinates to the flat ego frame of a pose."""
  c, s = math.cos(ego_yaw), math.sin(ego_yaw)
  m = np.eye(4)
  m[:2, :2] = [[c, s], [-s, c]]
  m[:3, 3] = -m[:3, :3] @ np.array([ego_xy[0], ego_xy[1], ego_z])
  return m


def load_points(nusc, dk: dict, sd: dict, flat_from_global: np.ndarray,
                min_distance_m: float) -> np.ndarray:
  """(M, 3) float64 points of one sweep in the keyframe's flat ego frame."""
  path = os.path.join(nusc.dataroot, sd["filename"])
  if not os.path.isfile(path):
    raise ValidationError(f"{path}: field 'sample_data.filename': missing LiDAR file "
                          f"(sample_data {sd['token']})")
  try:
    pc = dk["LidarPointCloud"].from_file(path)
  except (ValueError, AssertionError) as err:
    raise ValidationError(f"{path}: field 'sample_data.filename': unreadable LiDAR file "
                          f"({type(err).__name__}: {err})") from None
  pc.remove_close(min_distance_m)
  Q, tm = dk["Quaternion"], dk["transform_matrix"]
  cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
  pose = nusc.get("ego_pose", sd["ego_pose_token"])
  m = (flat_from_global @ tm(pose["translation"], Q(pose["rotation"]))
       @ tm(cs["translation"], Q(cs["rotation"])))
  p = pc.points[:3].astype(np.float64)
  return (m[:3, :3] @ p + m[:3, 3:]).T


def keyframe_sweeps(nusc, dk: dict, opts, chain: list[dict], t_us: int, ego_xy,
                    ego_yaw: float, ego_z: float):
  """(sweeps, sweep_t, indices) of a sweep chain (newest first, from `sweep_chain`):
  per sweep, oldest first, its (M, 3) points in the flat ego frame of the pose
  (ego_xy, ego_yaw, ego_z) and its time relative to `t_us` in s; and the (V, 3) voxels."""
  to_flat = flat_from_global(ego_xy, ego_yaw, ego_z)
  chain = chain[::-1]
  sweeps = [load_points(nusc, dk, sd, to_flat, opts.min_distance_m) for sd in chain]
  sweep_t = [(sd["timestamp"] - t_us) * 1e-6 for sd in chain]
  indices = lidar_voxels.voxelize(sweeps, opts.grid, opts.height_m, opts.height_bin_m)
  return sweeps, sweep_t, indices
