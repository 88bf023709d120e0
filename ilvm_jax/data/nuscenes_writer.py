"""Writes datasets in the nuScenes format: the v1.0 tables, `.pcd.bin` LiDAR files and a
map-expansion JSON (version 1.3), so that the official devkit's `NuScenes(...)` and
`NuScenesMap(...)` load them.

Used by `ilvm_jax.data.export_nuscenes` (the SUMO benchmark in nuScenes format) and by the
tests, which build small nuScenes-format datasets by hand (nuScenes itself cannot be
downloaded on these machines). This module only writes files; it does not import the
devkit. Layout of a written dataroot:

    DATAROOT/VERSION/{category, attribute, visibility, instance, sensor, calibrated_sensor,
                      ego_pose, log, scene, sample, sample_data, sample_annotation, map}.json
    DATAROOT/VERSION/splits.json            custom splits (optional, devkit >= 1.2 reads it)
    DATAROOT/samples/LIDAR_TOP/*.pcd.bin    keyframe sweeps, float32 (N, 5): x y z i ring
    DATAROOT/sweeps/LIDAR_TOP/*.pcd.bin     the other sweeps
    DATAROOT/maps/<token>.png               semantic prior (drivable + walkway), 10 px/m
    DATAROOT/maps/expansion/<location>.json map expansion

Conventions (those of nuScenes): quaternions are [w, x, y, z]; box `size` is
[width, length, height]; timestamps are integer microseconds; sample_annotation /
sample / sample_data records are linked through `prev` / `next` in the order they are
added (per instance, per scene, per scene and channel); a non-keyframe sample_data points
to the keyframe that follows it (the last keyframe of its scene if none follows). Tokens
are 32 hex digits derived from a prefix and a counter, so the same calls give the same
files.

The map expansion is built by `nuscenes_map_writer.MapBuilder`, the semantic prior by
`nuscenes_prior`, the shared constants and tokens are in `nuscenes_format`.
"""
from __future__ import annotations

import collections
import json
import math
import os

import numpy as np

from ilvm_jax.data.nuscenes_format import (ATTRIBUTES, CATEGORIES, LIDAR_CHANNEL, LOCATIONS,
                                           TABLES, VISIBILITY, Tokens)
from ilvm_jax.data.nuscenes_map_writer import MapBuilder
from ilvm_jax.data.nuscenes_prior import semantic_prior_png


def quaternion_from_yaw(yaw_rad: float) -> list[float]:
  """[w, x, y, z] of a rotation by `yaw_rad` about +z."""
  h = 0.5 * float(yaw_rad)
  return [math.cos(h), 0.0, 0.0, math.sin(h)]


def lidar_filename(stem: str, key_frame: bool) -> str:
  """Relative path of a sweep file: samples/ (keyframes) or sweeps/ LIDAR_TOP/STEM.pcd.bin."""
  return os.path.join("samples" if key_frame else "sweeps", LIDAR_CHANNEL,
                      f"{stem}__{LIDAR_CHANNEL}.pcd.bin")


def write_points(path: str, points) -> None:
  """(N, 3..5) points -> float32 (N, 5) x y z intensity ring `.pcd.bin` (missing columns 0)."""
  pts = np.asarray(points, np.float32)
  pts = pts.reshape(len(pts), -1) if len(pts) else np.zeros((0, 5), np.float32)
  if pts.shape[1] < 5:
    pts = np.concatenate([pts, np.zeros((len(pts), 5 - pts.shape[1]), np.float32)], 1)
  os.makedirs(os.path.dirname(path), exist_ok=True)
  np.ascontiguousarray(pts[:, :5], np.float32).tofile(path)


class NuScenesWriter:
  """Accumulates nuScenes records and writes them (see the module docstring).

  Args:
    dataroot: output directory (created).
    version: table folder name, e.g. "v1.0-sumo" (any name `NuScenes(version=...)` takes).
    token_prefix: makes tokens unique across writers.
  """

  def __init__(self, dataroot: str, version: str, token_prefix: str = "ilvm"):
    self.dataroot = os.fspath(dataroot)
    self.version = version
    self._tok = Tokens(token_prefix)
    self.t = {name: [] for name in TABLES}
    for name, desc in CATEGORIES:
      self.t["category"].append({"token": self._tok("category"), "name": name,
                                 "description": desc})
    for name, desc in ATTRIBUTES:
      self.t["attribute"].append({"token": self._tok("attribute"), "name": name,
                                  "description": desc})
    for tok, level, desc in VISIBILITY:
      self.t["visibility"].append({"token": tok, "level": level, "description": desc})
    self._category = {c["name"]: c["token"] for c in self.t["category"]}
    self._attribute = {a["name"]: a["token"] for a in self.t["attribute"]}
    self._sensor: dict[str, str] = {}
    self._last_sample: dict[str, dict] = {}      # scene -> last sample record
    self._last_sd: dict[tuple, dict] = {}       # (scene, channel) -> last sample_data
    self._last_ann: dict[str, dict] = {}        # instance -> last annotation
    self._instances: dict[str, dict] = {}
    self._scenes: dict[str, dict] = {}
    self._samples_of: dict[str, list] = collections.defaultdict(list)
    self._sweeps_of: dict[str, list] = collections.defaultdict(list)
    self._maps: dict[str, dict] = {}
    self._splits: dict | None = None
    self.num_points_written = 0

  # ------------------------------------------------------------------ static records
  def sensor(self, channel: str = LIDAR_CHANNEL, modality: str = "lidar") -> str:
    if channel not in self._sensor:
      tok = self._tok("sensor")
      self.t["sensor"].append({"token": tok, "channel": channel, "modality": modality})
      self._sensor[channel] = tok
    return self._sensor[channel]

  def add_calibrated_sensor(self, translation, rotation, channel: str = LIDAR_CHANNEL) -> str:
    """Sensor extrinsics in the ego frame: translation [x, y, z], rotation [w, x, y, z]."""
    tok = self._tok("calibrated_sensor")
    self.t["calibrated_sensor"].append({
        "token": tok, "sensor_token": self.sensor(channel),
        "translation": [float(v) for v in translation],
        "rotation": [float(v) for v in rotation], "camera_intrinsic": []})
    return tok

  def add_log(self, logfile: str, location: str, vehicle: str = "",
              date_captured: str = "2020-01-01") -> str:
    if location not in LOCATIONS:
      raise ValueError(f"field 'location': {location!r}; NuScenesMap only accepts {LOCATIONS}")
    tok = self._tok("log")
    self.t["log"].append({"token": tok, "logfile": logfile, "vehicle": vehicle,
                          "date_captured": date_captured, "location": location})
    return tok

  def add_scene(self, name: str, log_token: str, description: str = "") -> str:
    tok = self._tok("scene")
    rec = {"token": tok, "name": name, "description": description, "log_token": log_token,
           "nbr_samples": 0, "first_sample_token": "", "last_sample_token": ""}
    self.t["scene"].append(rec)
    self._scenes[tok] = rec
    return tok

  def category_token(self, name: str) -> str:
    if name not in self._category:
      raise ValueError(f"field 'category': {name!r} is not a nuScenes v1.0 category")
    return self._category[name]

  # ------------------------------------------------------------------ samples and data
  def add_sample(self, scene_token: str, timestamp_us: int) -> str:
    """A keyframe of `scene_token` (call in time order)."""
    tok = self._tok("sample")
    rec = {"token": tok, "timestamp": int(timestamp_us), "scene_token": scene_token,
           "prev": "", "next": ""}
    prev = self._last_sample.get(scene_token)
    if prev is not None:
      if rec["timestamp"] <= prev["timestamp"]:
        raise ValueError(f"field 'timestamp': sample at {timestamp_us} not after {prev['timestamp']}")
      prev["next"], rec["prev"] = tok, prev["token"]
    self._last_sample[scene_token] = rec
    self.t["sample"].append(rec)
    self._samples_of[scene_token].append(rec)
    return tok

  def add_ego_pose(self, timestamp_us: int, translation, rotation) -> str:
    tok = self._tok("ego_pose")
    self.t["ego_pose"].append({"token": tok, "timestamp": int(timestamp_us),
                               "translation": [float(v) for v in translation],
                               "rotation": [float(v) for v in rotation]})
    return tok

  def add_lidar(self, scene_token: str, timestamp_us: int, ego_translation, ego_rotation,
                calibrated_sensor_token: str, points, sample_token: str | None = None,
                filename_stem: str | None = None) -> str:
    """One LiDAR sweep: writes `points` ((N, 5) x y z intensity ring in the sensor frame,
    or (N, 3) / (N, 4), padded with zeros) as float32 `.pcd.bin` (`points=None`: the file
    `lidar_filename(...)` was already written, e.g. by a worker process), its ego pose and
    its sample_data record (a keyframe when `sample_token` is given). Call in time order."""
    key = sample_token is not None
    rel = lidar_filename(filename_stem or f"{scene_token[:8]}__{int(timestamp_us)}", key)
    path = os.path.join(self.dataroot, rel)
    if points is None:
      if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: LiDAR file to register does not exist")
    else:
      write_points(path, points)
      self.num_points_written += len(points)
    tok = self._tok("sample_data")
    rec = {"token": tok, "sample_token": sample_token or "",
           "ego_pose_token": self.add_ego_pose(timestamp_us, ego_translation, ego_rotation),
           "calibrated_sensor_token": calibrated_sensor_token, "filename": rel,
           "fileformat": "pcd", "width": 0, "height": 0, "timestamp": int(timestamp_us),
           "is_key_frame": key, "prev": "", "next": ""}
    prev = self._last_sd.get((scene_token, LIDAR_CHANNEL))
    if prev is not None:
      if rec["timestamp"] <= prev["timestamp"]:
        raise ValueError(f"field 'timestamp': sweep at {timestamp_us} not after {prev['timestamp']}")
      prev["next"], rec["prev"] = tok, prev["token"]
    self._last_sd[(scene_token, LIDAR_CHANNEL)] = rec
    self.t["sample_data"].append(rec)
    if not key:
      self._sweeps_of[scene_token].append(rec)
    return tok

  # ------------------------------------------------------------------ annotations
  def add_instance(self, category_name: str) -> str:
    tok = self._tok("instance")
    rec = {"token": tok, "category_token": self.category_token(category_name),
           "nbr_annotations": 0, "first_annotation_token": "", "last_annotation_token": ""}
    self.t["instance"].append(rec)
    self._instances[tok] = rec
    return tok

  def add_annotation(self, sample_token: str, instance_token: str, translation, size_wlh,
                     rotation, num_lidar_pts: int, num_radar_pts: int = 0,
                     attribute_names=(), visibility_token: str = "") -> str:
    """A box of `instance_token` at a keyframe (call in time order per instance: the chain
    prev / next follows the calls, so skipping a keyframe makes a gap, as in nuScenes)."""
    tok = self._tok("sample_annotation")
    rec = {"token": tok, "sample_token": sample_token, "instance_token": instance_token,
           "visibility_token": visibility_token,
           "attribute_tokens": [self._attribute[a] for a in attribute_names],
           "translation": [float(v) for v in translation],
           "size": [float(v) for v in size_wlh], "rotation": [float(v) for v in rotation],
           "prev": "", "next": "", "num_lidar_pts": int(num_lidar_pts),
           "num_radar_pts": int(num_radar_pts)}
    prev = self._last_ann.get(instance_token)
    if prev is not None:
      prev["next"], rec["prev"] = tok, prev["token"]
    self._last_ann[instance_token] = rec
    inst = self._instances[instance_token]
    inst["nbr_annotations"] += 1
    inst["first_annotation_token"] = inst["first_annotation_token"] or tok
    inst["last_annotation_token"] = tok
    self.t["sample_annotation"].append(rec)
    return tok

  # ------------------------------------------------------------------ maps and splits
  def set_map(self, location: str, map_json: dict) -> None:
    """The map-expansion JSON of `location` (a MapBuilder's `to_json()`)."""
    if location not in LOCATIONS:
      raise ValueError(f"field 'location': {location!r}; NuScenesMap only accepts {LOCATIONS}")
    self._maps[location] = map_json

  def set_splits(self, splits: dict) -> None:
    """Custom splits {name: [scene names]} for `splits.json` (names must not be nuScenes'
    predefined ones: train, val, test, mini_train, mini_val, train_detect, train_track)."""
    self._splits = {k: list(v) for k, v in splits.items()}

  # ------------------------------------------------------------------ output
  def close(self) -> str:
    """Fills the derived fields and writes every table, map and split file. Returns the
    table directory."""
    for tok, scene in self._scenes.items():
      samples = self._samples_of.get(tok, [])
      if not samples:
        raise ValueError(f"scene {scene['name']!r} has no sample")
      scene["nbr_samples"] = len(samples)
      scene["first_sample_token"] = samples[0]["token"]
      scene["last_sample_token"] = samples[-1]["token"]
      times = np.asarray([s["timestamp"] for s in samples])
      for sd in self._sweeps_of.get(tok, []):
        k = int(np.searchsorted(times, sd["timestamp"], side="left"))
        sd["sample_token"] = samples[min(k, len(samples) - 1)]["token"]
    locations = sorted({log["location"] for log in self.t["log"]})
    maps_dir = os.path.join(self.dataroot, "maps")
    for loc in locations:
      tok = self._tok("map")
      rel = os.path.join("maps", tok + ".png")
      self.t["map"].append({"token": tok, "category": "semantic_prior", "filename": rel,
                            "log_tokens": [l["token"] for l in self.t["log"]
                                           if l["location"] == loc]})
      map_json = self._maps.get(loc) or MapBuilder(f"empty/{loc}").to_json()
      semantic_prior_png(map_json, os.path.join(self.dataroot, rel))
      if loc in self._maps:
        os.makedirs(os.path.join(maps_dir, "expansion"), exist_ok=True)
        with open(os.path.join(maps_dir, "expansion", loc + ".json"), "w") as f:
          f.write(json.dumps(self._maps[loc]))  # dumps: the C encoder (dump is pure Python)
    table_dir = os.path.join(self.dataroot, self.version)
    os.makedirs(table_dir, exist_ok=True)
    for name in TABLES:
      with open(os.path.join(table_dir, name + ".json"), "w") as f:
        f.write(json.dumps(self.t[name]))
    if self._splits is not None:
      with open(os.path.join(table_dir, "splits.json"), "w") as f:
        json.dump(self._splits, f, indent=1)
    return table_dir
