"""The labelled actors of a nuScenes keyframe: boxes, past (interpolated between keyframes),
future waypoints (the following keyframes) and LiDAR point counts.

Actors
------
Annotations of the keyframe whose category maps to a class (`CLASS_OF_CATEGORY`; vans are
`vehicle.car` in nuScenes, so class "van" never occurs) and whose centre is in the region
(and, with `--label_radius_m R`, within R of the ego: the paper's 50 m evaluation circle).
Box: `translation`, `size` = (width, length, height), yaw from `rotation`. Waypoint k
(k = 1..10) is the instance's annotation at the k-th following keyframe of the scene (2 Hz:
t + 0.5 k s); it is invalid where the instance has no annotation there (the chain ends, or
has a gap: nuScenes links the annotations on both sides of an unannotated keyframe, so
gaps are found through the keyframe index, not through `next`) or the scene ends. The past
(`data.num_past` steps every `data.sim.step_s` = 0.1 s, ending at t) is linearly
interpolated (yaw along the shorter arc) between annotations of consecutive keyframes;
steps not bracketed by two such annotations are invalid. `speed_mps` is the norm of the
devkit's `box_velocity` (centred difference over the neighbouring keyframes; 0 when it is
undefined). `num_points_last` = `num_lidar_pts` (points in the box in the keyframe sweep);
`num_points_all` adds, for each earlier input sweep, the points of that sweep inside the
instance's box interpolated to the sweep's time (0 where it cannot be interpolated).
`track_id` is the instance's index in the instance table.
"""
from __future__ import annotations

import math

import numpy as np

from ilvm_jax import geometry
from ilvm_jax.types import CLASS_NAMES, Actors

# nuScenes category -> our class (ilvm_jax.types.CLASS_NAMES). Other categories (people,
# bicycles, motorcycles, emergency vehicles, objects) are not labelled; their points stay
# in the LiDAR input.
CLASS_OF_CATEGORY = {
    "vehicle.car": "car",
    "vehicle.truck": "truck",
    "vehicle.construction": "truck",
    "vehicle.trailer": "truck",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
}


def interp_pose(times, xy, yaw, consecutive, t):
  """Pose at time t from samples (ascending `times`), linear between two samples whose
  `consecutive[i]` (sample i and i + 1 adjacent) holds; None when not bracketed."""
  times = np.asarray(times, np.float64)
  if not len(times) or t < times[0] - 1e-6 or t > times[-1] + 1e-6:
    return None
  i = int(np.searchsorted(times, t, side="right")) - 1
  i = min(max(i, 0), len(times) - 1)
  if abs(times[i] - t) <= 1e-6:
    return xy[i], yaw[i]
  if i + 1 >= len(times) or not consecutive[i]:
    return None
  w = (t - times[i]) / (times[i + 1] - times[i])
  p = xy[i] + w * (xy[i + 1] - xy[i])
  return p, float(geometry.wrap_angle(yaw[i] + w * geometry.wrap_angle(yaw[i + 1] - yaw[i])))


def keyframe_actors(nusc, dk: dict, opts, samples, k, t_us, ego_xy, ego_yaw, ego_z, sweeps,
                    sweep_t) -> Actors:
  """The Actors of keyframe `samples[k]` in the flat ego frame of the pose (ego_xy, ego_yaw,
  ego_z) at `t_us`; `sweeps` / `sweep_t` (from `nuscenes_lidar.keyframe_sweeps`) give
  `num_points_all`."""
  o = opts
  index_of = {s["token"]: i for i, s in enumerate(samples)}
  P, T = o.num_past, o.num_future
  rows = []
  for ann_tok in samples[k]["anns"]:
    ann = nusc.get("sample_annotation", ann_tok)
    cls = CLASS_OF_CATEGORY.get(ann["category_name"])
    if cls is None:
      continue
    xy_g = np.asarray(ann["translation"][:2], np.float64)
    xy = geometry.to_frame(xy_g, ego_xy, ego_yaw)
    if not o.grid.contains(xy[None])[0]:
      continue
    if o.label_radius_m > 0 and float(np.hypot(*xy)) > o.label_radius_m:
      continue
    # The instance's chain: back until the past is covered, forward to the horizon.
    chain, a = [ann], ann
    while a["prev"]:
      a = nusc.get("sample_annotation", a["prev"])
      chain.insert(0, a)
      if (t_us - nusc.get("sample", a["sample_token"])["timestamp"]) * 1e-6 \
          >= (P - 1) * o.past_dt_s + 1e-6:
        break
    a = ann
    while a["next"]:
      a = nusc.get("sample_annotation", a["next"])
      if index_of.get(a["sample_token"], 10**9) > k + T:
        break
      chain.append(a)
    idx = np.asarray([index_of.get(x["sample_token"], -1) for x in chain])
    times = np.asarray([(nusc.get("sample", x["sample_token"])["timestamp"]
                         - samples[k]["timestamp"]) * 1e-6 for x in chain])
    g_xy = np.asarray([x["translation"][:2] for x in chain], np.float64)
    c_xy = geometry.to_frame(g_xy, ego_xy, ego_yaw)
    c_yaw = np.unwrap(np.asarray(
        [dk["quaternion_yaw"](dk["Quaternion"](x["rotation"])) - ego_yaw for x in chain]))
    consecutive = np.r_[idx[1:] - idx[:-1] == 1, False]
    past = idx <= k
    p_xy = np.zeros((P, 2), np.float32)
    p_yaw = np.zeros((P,), np.float32)
    p_valid = np.zeros((P,), bool)
    for i in range(P):
      tau = -o.past_dt_s * (P - 1 - i)
      r = interp_pose(times[past], c_xy[past], c_yaw[past], consecutive[past], tau)
      if r is not None:
        p_xy[i], p_yaw[i], p_valid[i] = r[0], geometry.wrap_angle(r[1]), True
    f_xy = np.zeros((T, 2), np.float32)
    f_yaw = np.zeros((T,), np.float32)
    f_valid = np.zeros((T,), bool)
    for i, ki in enumerate(idx):
      j = ki - k
      if 1 <= j <= T:
        f_xy[j - 1], f_yaw[j - 1], f_valid[j - 1] = c_xy[i], geometry.wrap_angle(c_yaw[i]), True
    cur = int(np.flatnonzero(idx == k)[0])
    vel = nusc.box_velocity(ann_tok)
    speed = float(np.hypot(vel[0], vel[1])) if np.all(np.isfinite(vel[:2])) else 0.0
    w, l, h = (float(v) for v in ann["size"])
    n_all = int(ann["num_lidar_pts"])
    for pts, ts in zip(sweeps[:-1], sweep_t[:-1]):
      r = interp_pose(times[past], c_xy[past], c_yaw[past], consecutive[past], ts)
      if r is None or not len(pts):
        continue
      near = pts[np.sum((pts[:, :2] - r[0]) ** 2, -1) <= (0.5 * math.hypot(w, l) + 0.5) ** 2]
      if not len(near):
        continue
      box = dk["Box"]([float(r[0][0]), float(r[0][1]), float(ann["translation"][2]) - ego_z],
                      [w, l, h], dk["Quaternion"](axis=[0, 0, 1], angle=float(r[1])))
      n_all += int(dk["points_in_box"](box, near.T).sum())
    rows.append(dict(
        xy_m=c_xy[cur], yaw_rad=geometry.wrap_angle(c_yaw[cur]), length_m=l, width_m=w,
        speed_mps=speed,
        class_id=CLASS_NAMES.index(cls), track_id=nusc.getind("instance", ann["instance_token"]),
        past_xy_m=p_xy, past_yaw_rad=p_yaw, past_valid=p_valid, future_xy_m=f_xy,
        future_yaw_rad=f_yaw, future_valid=f_valid,
        num_points_last=int(ann["num_lidar_pts"]), num_points_all=n_all))
  n = len(rows)

  def col(name, dtype, shape):
    if not n:
      return np.zeros((0,) + shape, dtype)
    return np.stack([np.asarray(r[name], dtype) for r in rows]).reshape((n,) + shape)

  return Actors(
      xy_m=col("xy_m", np.float32, (2,)), yaw_rad=col("yaw_rad", np.float32, ()),
      length_m=col("length_m", np.float32, ()), width_m=col("width_m", np.float32, ()),
      speed_mps=col("speed_mps", np.float32, ()), class_id=col("class_id", np.int32, ()),
      track_id=col("track_id", np.int32, ()), valid=np.ones((n,), bool),
      past_xy_m=col("past_xy_m", np.float32, (P, 2)),
      past_yaw_rad=col("past_yaw_rad", np.float32, (P,)),
      past_valid=col("past_valid", bool, (P,)),
      future_xy_m=col("future_xy_m", np.float32, (T, 2)),
      future_yaw_rad=col("future_yaw_rad", np.float32, (T,)),
      future_valid=col("future_valid", bool, (T,)),
      num_points_last=col("num_points_last", np.int32, ()),
      num_points_all=col("num_points_all", np.int32, ()))
