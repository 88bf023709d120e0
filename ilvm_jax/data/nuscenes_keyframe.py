"""One nuScenes keyframe -> one scene (Converter): the frame, the ego, the LiDAR
(`nuscenes_lidar`), the actors (`nuscenes_actors`), the map (`nuscenes_map`) and the meta;
ConvertOptions says what a converted scene looks like.

Frames
------
The scene frame is the *flat* ego frame of the keyframe: the `ego_pose` of its LIDAR_TOP
sample_data (nuScenes' localisation is 2-D: z = 0, the rotation is a yaw), x forward,
z up from the ego pose's ground plane. The region is the config's BEV grid centred on the
ego pose (the rear axle in nuScenes), as for the SUMO data.

Ego: the ego pose of the keyframe; its past is interpolated in time from the LIDAR_TOP
ego poses (a keyframe whose pose history does not reach back `(num_past - 1) * 0.1 s` is
skipped: `short_ego_history`); speed from its last two poses; future from the ego poses
of the following keyframes (invalid past the end of the scene). nuScenes records no ego
size: `EGO_LENGTH_M` x `EGO_WIDTH_M` (the Renault Zoe of the data collection).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ilvm_jax import geometry
from ilvm_jax.data import hdmap, lidar_voxels, nuscenes_lidar
from ilvm_jax.data.nuscenes_actors import interp_pose, keyframe_actors
from ilvm_jax.data.nuscenes_devkit import devkit, official_splits_of, open_map
from ilvm_jax.data.nuscenes_format import LIDAR_CHANNEL
from ilvm_jax.data.nuscenes_map import MapIndex
from ilvm_jax.types import Ego, Scene, ValidationError

EGO_LENGTH_M = 4.084   # Renault Zoe, nuScenes' data collection vehicle
EGO_WIDTH_M = 1.730
KEYFRAME_DT_S = 0.5


class SkipKeyframe(Exception):
  """A keyframe that cannot be converted; `reason` is counted in the summary."""

  def __init__(self, reason: str):
    super().__init__(reason)
    self.reason = reason


@dataclasses.dataclass(frozen=True)
class ConvertOptions:
  """What a converted scene looks like (from the `data` config section)."""
  grid: geometry.BevGrid
  height_m: float
  height_bin_m: float
  num_sweeps: int
  num_past: int
  past_dt_s: float
  num_future: int
  label_radius_m: float = 0.0       # > 0: only actors within this distance of the ego
  min_distance_m: float = 1.0       # LidarPointCloud.remove_close radius
  line_width_m: float = 0.3         # drawn width of centrelines and dividers
  centerline_resolution_m: float = 0.25

  def grid_meta(self) -> dict:
    return dict(length_m=self.grid.length_m, width_m=self.grid.width_m,
                cell_m=self.grid.cell_m, height_m=float(self.height_m),
                height_bin_m=float(self.height_bin_m), num_sweeps=int(self.num_sweeps))

  def manifest(self) -> dict:
    d = dataclasses.asdict(self)
    d["grid"] = self.grid_meta()
    return d


def options_from_config(data_config, label_radius_m: float = 0.0) -> ConvertOptions:
  """ConvertOptions from `config.data` (checks what nuScenes can provide)."""
  d = data_config
  if abs(float(d.future_dt_s) - KEYFRAME_DT_S) > 1e-9:
    raise ValidationError(f"config key 'data.future_dt_s': {d.future_dt_s}; nuScenes "
                          f"waypoints are its 2 Hz keyframes ({KEYFRAME_DT_S} s)")
  sim = d.get("sim", None)
  past_dt = float(sim.get("step_s", 0.1)) if sim is not None else 0.1
  if not float(label_radius_m) >= 0:
    raise ValidationError(f"field 'label_radius_m': {label_radius_m}, want >= 0")
  lidar_voxels.num_height_bins(float(d.height_m), float(d.height_bin_m))  # validates
  return ConvertOptions(
      grid=geometry.BevGrid(float(d.length_m), float(d.width_m), float(d.cell_m)),
      height_m=float(d.height_m), height_bin_m=float(d.height_bin_m),
      num_sweeps=int(d.lidar.num_sweeps), num_past=int(d.num_past), past_dt_s=past_dt,
      num_future=int(d.num_future), label_radius_m=float(label_radius_m))


class Converter:
  """Converts keyframes of one NuScenes instance (maps loaded once per location)."""

  def __init__(self, nusc, opts: ConvertOptions):
    self.dk = devkit()
    self.nusc = nusc
    self.opts = opts
    self.dataroot = nusc.dataroot
    self._maps: dict[str, MapIndex] = {}
    logs = sorted(nusc.log, key=lambda l: (l["logfile"], l["token"]))
    self.log_index = {l["token"]: i for i, l in enumerate(logs)}

  # ------------------------------------------------------------------ helpers
  def map_index(self, location: str) -> MapIndex:
    if location not in self._maps:
      self._maps[location] = MapIndex(open_map(self.dataroot, location),
                                      self.opts.centerline_resolution_m)
    return self._maps[location]

  def _flat(self, pose_rec):
    """(xy (2,), yaw, z) of an ego_pose record."""
    q = self.dk["Quaternion"](pose_rec["rotation"])
    t = pose_rec["translation"]
    return (np.asarray(t[:2], np.float64), float(self.dk["quaternion_yaw"](q)),
            float(t[2]) if len(t) > 2 else 0.0)

  def _sd(self, token):
    return self.nusc.get("sample_data", token)

  def scene_samples(self, scene) -> list[dict]:
    out, tok = [], scene["first_sample_token"]
    while tok:
      s = self.nusc.get("sample", tok)
      out.append(s)
      tok = s["next"]
    return out

  # ------------------------------------------------------------------ one keyframe
  def convert(self, scene, samples: list[dict], k: int):
    """(Scene with lidar=None, meta, (V, 3) int16 voxels) of keyframe `samples[k]` of
    `scene`; raises SkipKeyframe when it lacks history."""
    o, nusc = self.opts, self.nusc
    sample = samples[k]
    if LIDAR_CHANNEL not in sample["data"]:
      raise ValidationError(f"{self.dataroot}: field 'sample.data': sample {sample['token']} "
                            f"has no {LIDAR_CHANNEL} sample_data")
    key_sd = self._sd(sample["data"][LIDAR_CHANNEL])
    chain = nuscenes_lidar.sweep_chain(nusc, key_sd, o.num_sweeps)
    if chain is None:
      raise SkipKeyframe("too_few_sweeps")
    t_us = key_sd["timestamp"]
    ego_xy, ego_yaw, ego_z = self._flat(nusc.get("ego_pose", key_sd["ego_pose_token"]))

    # Ego pose history (LIDAR_TOP ego poses back to (num_past - 1) * dt before t).
    horizon_s = (o.num_past - 1) * o.past_dt_s
    hist, sd = [], key_sd
    while True:
      hist.append(sd)
      if (t_us - sd["timestamp"]) * 1e-6 >= horizon_s - 1e-6 or not sd["prev"]:
        break
      sd = self._sd(sd["prev"])
    if (t_us - hist[-1]["timestamp"]) * 1e-6 < horizon_s - 1e-6:
      raise SkipKeyframe("short_ego_history")
    hist = hist[::-1]
    h_t = np.asarray([(s["timestamp"] - t_us) * 1e-6 for s in hist])
    h_pose = [self._flat(nusc.get("ego_pose", s["ego_pose_token"])) for s in hist]
    h_xy = np.stack([geometry.to_frame(p[0], ego_xy, ego_yaw) for p in h_pose])
    h_yaw = np.unwrap(np.asarray([p[1] - ego_yaw for p in h_pose]))
    past_t = -o.past_dt_s * np.arange(o.num_past - 1, -1, -1)
    ones = np.ones(len(hist), bool)
    ep = [interp_pose(h_t, h_xy, h_yaw, ones, tau) for tau in past_t]
    e_past_xy = np.stack([p[0] for p in ep]).astype(np.float32)
    e_past_yaw = geometry.wrap_angle(np.asarray([p[1] for p in ep])).astype(np.float32)
    ego_speed = (float(np.hypot(*(h_xy[-1] - h_xy[-2])) / (h_t[-1] - h_t[-2]))
                 if len(hist) >= 2 and h_t[-1] > h_t[-2] else 0.0)

    sweeps, sweep_t, indices = nuscenes_lidar.keyframe_sweeps(
        nusc, self.dk, o, chain, t_us, ego_xy, ego_yaw, ego_z)

    # Ego future from the following keyframes.
    T = o.num_future
    e_fut_xy = np.zeros((T, 2), np.float32)
    e_fut_yaw = np.zeros((T,), np.float32)
    e_fut_valid = np.zeros((T,), bool)
    fut_offsets = []
    for j in range(1, T + 1):
      if k + j >= len(samples):
        break
      fsd = self._sd(samples[k + j]["data"][LIDAR_CHANNEL])
      fxy, fyaw, _ = self._flat(nusc.get("ego_pose", fsd["ego_pose_token"]))
      e_fut_xy[j - 1] = geometry.to_frame(fxy, ego_xy, ego_yaw)
      e_fut_yaw[j - 1] = geometry.wrap_angle(fyaw - ego_yaw)
      e_fut_valid[j - 1] = True
      fut_offsets.append(round((samples[k + j]["timestamp"] - sample["timestamp"]) * 1e-6, 6))

    actors = keyframe_actors(nusc, self.dk, o, samples, k, t_us, ego_xy, ego_yaw, ego_z,
                             sweeps, sweep_t)
    ego = Ego(length_m=np.float32(EGO_LENGTH_M), width_m=np.float32(EGO_WIDTH_M),
              speed_mps=np.float32(ego_speed), past_xy_m=e_past_xy, past_yaw_rad=e_past_yaw,
              future_xy_m=e_fut_xy, future_yaw_rad=e_fut_yaw, future_valid=e_fut_valid)

    log = nusc.get("log", scene["log_token"])
    mindex = self.map_index(log["location"])
    map_u8 = mindex.rasterize(ego_xy, ego_yaw, o.grid, o.line_width_m)
    meta = dict(
        network_id=int(self.log_index[log["token"]]),
        network_family=f"nuscenes:{log['location']}", scene_index=int(k), seed=0,
        time_s=float(t_us * 1e-6), ego_id=str(log.get("vehicle") or "ego"),
        grid=o.grid_meta(), map_channels=list(hdmap.MAP_CHANNELS),
        map_channels_absent=sorted(set(mindex.absent) | set(hdmap.TL_CHANNELS),
                                   key=hdmap.MAP_CHANNELS.index),
        num_past=int(o.num_past), num_future=int(T), past_dt_s=float(o.past_dt_s),
        source="nuscenes", nuscenes_version=nusc.version, nuscenes_scene=scene["name"],
        nuscenes_sample_token=sample["token"], nuscenes_logfile=log["logfile"],
        nuscenes_split=official_splits_of(scene["name"]), location=log["location"],
        sweep_offsets_s=[round(v, 6) for v in sweep_t], future_offsets_s=fut_offsets,
        label_radius_m=float(o.label_radius_m))
    return Scene(lidar=None, map=map_u8, actors=actors, ego=ego), meta, indices
