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
"""
from __future__ import annotations

import collections
import hashlib
import json
import math
import os
import struct
import zlib

import numpy as np

LIDAR_CHANNEL = "LIDAR_TOP"
# NuScenesMap accepts only these map names (nuscenes.map_expansion.map_api.locations).
LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown",
             "boston-seaport")
MAP_VERSION = "1.3"
MAP_RESOLUTION_M = 0.1   # the semantic-prior PNG's scale (NuScenes(map_resolution=0.1))

# The 23 object categories of nuScenes v1.0 (descriptions are ours, abridged).
CATEGORIES = (
    ("animal", "All animals."),
    ("human.pedestrian.adult", "Adult pedestrian."),
    ("human.pedestrian.child", "Child pedestrian."),
    ("human.pedestrian.construction_worker", "Construction worker."),
    ("human.pedestrian.personal_mobility", "Person on a personal mobility device."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.stroller", "Stroller."),
    ("human.pedestrian.wheelchair", "Wheelchair."),
    ("movable_object.barrier", "Temporary road barrier."),
    ("movable_object.debris", "Debris or movable object on the road."),
    ("movable_object.pushable_pullable", "Object pushed or pulled by a pedestrian."),
    ("movable_object.trafficcone", "Traffic cone."),
    ("static_object.bicycle_rack", "Bicycle rack."),
    ("vehicle.bicycle", "Bicycle."),
    ("vehicle.bus.bendy", "Articulated bus."),
    ("vehicle.bus.rigid", "Rigid bus."),
    ("vehicle.car", "Vehicle for personal use: sedans, hatchbacks, wagons, vans, SUVs."),
    ("vehicle.construction", "Construction vehicle."),
    ("vehicle.emergency.ambulance", "Ambulance."),
    ("vehicle.emergency.police", "Police vehicle."),
    ("vehicle.motorcycle", "Motorcycle or scooter."),
    ("vehicle.trailer", "Trailer pulled by a vehicle."),
    ("vehicle.truck", "Vehicle for moving cargo: pickups, lorries, vans for goods."),
)
ATTRIBUTES = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle with a driver, not moving (e.g. waiting at a light)."),
    ("vehicle.parked", "Vehicle without a driver, not moving."),
    ("cycle.with_rider", "Bicycle or motorcycle with a rider."),
    ("cycle.without_rider", "Bicycle or motorcycle without a rider."),
    ("pedestrian.sitting_lying_down", "Pedestrian sitting or lying down."),
    ("pedestrian.standing", "Pedestrian standing."),
    ("pedestrian.moving", "Pedestrian moving."),
)
VISIBILITY = (("1", "v0-40", "0-40% of the object visible in the camera images."),
              ("2", "v40-60", "40-60% visible."), ("3", "v60-80", "60-80% visible."),
              ("4", "v80-100", "80-100% visible."))
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
          "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")
MAP_POLYGON_LAYERS = ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
                      "walkway", "stop_line", "carpark_area", "lane_connector")
MAP_LINE_LAYERS = ("road_divider", "lane_divider", "traffic_light")


def quaternion_from_yaw(yaw_rad: float) -> list[float]:
  """[w, x, y, z] of a rotation by `yaw_rad` about +z."""
  h = 0.5 * float(yaw_rad)
  return [math.cos(h), 0.0, 0.0, math.sin(h)]


def _token(prefix: str, kind: str, n: int) -> str:
  return hashlib.md5(f"{prefix}/{kind}/{n}".encode()).hexdigest()


class _Tokens:
  def __init__(self, prefix: str):
    self.prefix = prefix
    self.count = collections.Counter()

  def __call__(self, kind: str) -> str:
    self.count[kind] += 1
    return _token(self.prefix, kind, self.count[kind])


# ------------------------------------------------------------------------------ map


def arcline_path(xy) -> list[dict]:
  """A polyline (K, 2) as a list of straight arcline paths (one per segment), the
  `arcline_path_3` representation the devkit discretises (`discretize_lane`).

  A straight segment is shape 'LSL' with segment lengths [0, L, 0] (the curved parts have
  zero length, so the radius, which must be positive, is irrelevant)."""
  p = np.asarray(xy, np.float64).reshape(-1, 2)
  out = []
  for a, b in zip(p[:-1], p[1:]):
    d = b - a
    length = float(np.hypot(d[0], d[1]))
    if length < 1e-6:
      continue
    yaw = float(math.atan2(d[1], d[0]))
    out.append({"start_pose": [float(a[0]), float(a[1]), yaw],
                "end_pose": [float(b[0]), float(b[1]), yaw],
                "shape": "LSL", "radius": 1000.0, "segment_length": [0.0, length, 0.0]})
  return out


def _polygon_parts(geom) -> list:
  if geom is None or geom.is_empty:
    return []
  if geom.geom_type == "Polygon":
    return [geom]
  if hasattr(geom, "geoms"):
    return [p for g in geom.geoms for p in _polygon_parts(g)]
  return []


class MapBuilder:
  """Builds a nuScenes map-expansion JSON (version 1.3) from shapely geometry.

  Every polygon layer record points to a `polygon` record (exterior and hole node tokens),
  every line layer record to a `line`; `drivable_area` records hold a list of polygons.
  Lanes and lane connectors get an `arcline_path_3` entry (from their centre polyline)
  and a `connectivity` entry ({incoming, outgoing} lane / connector tokens).
  """

  def __init__(self, token_prefix: str = "map"):
    self._tok = _Tokens(token_prefix)
    self.layers = {name: [] for name in ("polygon", "line", "node") + MAP_POLYGON_LAYERS
                   + MAP_LINE_LAYERS}
    self.arcline_path_3: dict[str, list] = {}
    self.connectivity: dict[str, dict] = {}
    self._bounds = [math.inf, math.inf, -math.inf, -math.inf]

  # ------------------------------------------------------------------ geometry records
  def _node(self, x, y) -> str:
    t = self._tok("node")
    self.layers["node"].append({"token": t, "x": float(x), "y": float(y)})
    b = self._bounds
    b[0], b[1], b[2], b[3] = min(b[0], x), min(b[1], y), max(b[2], x), max(b[3], y)
    return t

  def _ring(self, coords) -> list[str]:
    c = np.asarray(coords, np.float64)[:, :2]
    if len(c) > 1 and np.allclose(c[0], c[-1]):
      c = c[:-1]
    return [self._node(x, y) for x, y in c]

  def polygon(self, poly) -> str:
    """A `polygon` record of one shapely Polygon; returns its token."""
    t = self._tok("polygon")
    self.layers["polygon"].append({
        "token": t, "exterior_node_tokens": self._ring(poly.exterior.coords),
        "holes": [{"node_tokens": self._ring(r.coords)} for r in poly.interiors]})
    return t

  def line(self, line) -> tuple[str, list[str]]:
    """A `line` record of a LineString (or (K, 2) array): (token, node tokens)."""
    coords = np.asarray(getattr(line, "coords", line), np.float64)[:, :2]
    nodes = [self._node(x, y) for x, y in coords]
    t = self._tok("line")
    self.layers["line"].append({"token": t, "node_tokens": nodes})
    return t, nodes

  # ------------------------------------------------------------------ semantic layers
  def add_drivable_area(self, geom) -> str | None:
    parts = _polygon_parts(geom)
    if not parts:
      return None
    t = self._tok("drivable_area")
    self.layers["drivable_area"].append(
        {"token": t, "polygon_tokens": [self.polygon(p) for p in parts]})
    return t

  def _polygon_records(self, layer, geom, **fields) -> list[str]:
    out = []
    for p in _polygon_parts(geom):
      t = self._tok(layer)
      self.layers[layer].append({"token": t, "polygon_token": self.polygon(p), **fields})
      out.append(t)
    return out

  def add_road_segment(self, geom, is_intersection: bool) -> list[str]:
    return self._polygon_records("road_segment", geom, is_intersection=bool(is_intersection),
                                 drivable_area_token="")

  def add_ped_crossing(self, geom) -> list[str]:
    return self._polygon_records("ped_crossing", geom, road_segment_token="")

  def add_walkway(self, geom) -> list[str]:
    return self._polygon_records("walkway", geom)

  def _lane_like(self, layer, geom, centerline, **fields) -> str | None:
    parts = _polygon_parts(geom)
    if not parts:
      return None
    poly = max(parts, key=lambda p: p.area)  # a lane record has one polygon
    t = self._tok(layer)
    self.layers[layer].append({"token": t, "polygon_token": self.polygon(poly), **fields})
    self.arcline_path_3[t] = arcline_path(centerline)
    self.connectivity[t] = {"incoming": [], "outgoing": []}
    return t

  def add_lane(self, geom, centerline, lane_type: str = "CAR") -> str | None:
    """A `lane` (polygon, lane_type, empty edge / divider references) with its arcline."""
    return self._lane_like("lane", geom, centerline, lane_type=str(lane_type),
                           from_edge_line_token="", to_edge_line_token="",
                           left_lane_divider_segments=[], right_lane_divider_segments=[])

  def add_lane_connector(self, geom, centerline) -> str | None:
    return self._lane_like("lane_connector", geom, centerline)

  def connect(self, from_token: str, to_token: str) -> None:
    """from -> to in `connectivity` (outgoing of from, incoming of to)."""
    if from_token not in self.connectivity or to_token not in self.connectivity:
      raise KeyError(f"connect: unknown lane token {from_token!r} or {to_token!r}")
    if to_token not in self.connectivity[from_token]["outgoing"]:
      self.connectivity[from_token]["outgoing"].append(to_token)
    if from_token not in self.connectivity[to_token]["incoming"]:
      self.connectivity[to_token]["incoming"].append(from_token)

  def add_lane_divider(self, line, segment_type: str) -> str:
    """A `lane_divider` whose every segment has `segment_type` (nuScenes values: NIL,
    DOUBLE_DASHED_WHITE, SINGLE_SOLID_WHITE, SINGLE_SOLID_YELLOW, SINGLE_ZIGZAG_WHITE,
    DOUBLE_SOLID_WHITE)."""
    lt, nodes = self.line(line)
    t = self._tok("lane_divider")
    self.layers["lane_divider"].append({
        "token": t, "line_token": lt,
        "lane_divider_segments": [{"node_token": n, "segment_type": str(segment_type)}
                                  for n in nodes]})
    return t

  def add_road_divider(self, line) -> str:
    lt, _ = self.line(line)
    t = self._tok("road_divider")
    self.layers["road_divider"].append({"token": t, "line_token": lt, "road_segment_token": ""})
    return t

  def canvas_edge(self, margin_m: float = 10.0) -> list[float]:
    """[width, height] of the map canvas: from the origin to the largest coordinate."""
    if not math.isfinite(self._bounds[2]):
      return [margin_m, margin_m]
    return [float(self._bounds[2] + margin_m), float(self._bounds[3] + margin_m)]

  def min_coordinate(self) -> tuple[float, float]:
    return (self._bounds[0], self._bounds[1])

  def to_json(self, canvas_edge=None) -> dict:
    out = {"version": MAP_VERSION,
           "canvas_edge": list(canvas_edge) if canvas_edge is not None else self.canvas_edge()}
    out.update({k: v for k, v in self.layers.items()})
    out["arcline_path_3"] = self.arcline_path_3
    out["connectivity"] = self.connectivity
    return out


def _png_chunk(kind: bytes, data: bytes) -> bytes:
  return (struct.pack(">I", len(data)) + kind + data
          + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))


def semantic_prior_png(map_json: dict, path: str, resolution_m: float = MAP_RESOLUTION_M,
                       band_rows: int = 2048):
  """The `map` table's PNG: drivable_area and walkway polygons (255) on 0, at
  `resolution_m` per pixel, row 0 at the top of the canvas (nuScenes' MapMask convention:
  pixel (px, py) = (x / res, height - y / res)). Written in bands of rows (a city-sized
  canvas at 10 px/m does not fit in memory at once)."""
  from PIL import Image, ImageDraw
  w_m, h_m = map_json["canvas_edge"]
  w, h = max(1, int(math.ceil(w_m / resolution_m))), max(1, int(math.ceil(h_m / resolution_m)))
  nodes = {n["token"]: (n["x"], n["y"]) for n in map_json["node"]}
  polys = {p["token"]: p for p in map_json["polygon"]}

  def px(tokens):
    a = np.asarray([nodes[t] for t in tokens], np.float64).reshape(-1, 2)
    return np.stack([a[:, 0] / resolution_m, h - a[:, 1] / resolution_m], -1)

  shapes = []  # (row min, row max, exterior px, [hole px])
  tokens = [t for rec in map_json["drivable_area"] for t in rec["polygon_tokens"]]
  tokens += [rec["polygon_token"] for rec in map_json["walkway"]]
  for t in tokens:
    p = polys[t]
    if len(p["exterior_node_tokens"]) < 3:
      continue
    ext = px(p["exterior_node_tokens"])
    holes = [px(hh["node_tokens"]) for hh in p["holes"] if len(hh["node_tokens"]) >= 3]
    shapes.append((ext[:, 1].min(), ext[:, 1].max(), ext, holes))
  os.makedirs(os.path.dirname(path), exist_ok=True)
  comp = zlib.compressobj(level=1)
  tmp = path + ".tmp"
  with open(tmp, "wb") as f:
    f.write(b"\x89PNG\r\n\x1a\n")
    f.write(_png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)))
    for r0 in range(0, h, band_rows):
      r1 = min(h, r0 + band_rows)
      band = Image.new("L", (w, r1 - r0), 0)
      draw = ImageDraw.Draw(band)
      extra = []
      for lo, hi, ext, holes in shapes:
        if hi < r0 - 1 or lo > r1 + 1:
          continue
        shift = np.array([0.0, r0])
        if not holes:
          draw.polygon([tuple(q) for q in ext - shift], fill=255)
          continue
        sub = Image.new("L", (w, r1 - r0), 0)
        sd = ImageDraw.Draw(sub)
        sd.polygon([tuple(q) for q in ext - shift], fill=255)
        for hole in holes:
          sd.polygon([tuple(q) for q in hole - shift], fill=0)
        extra.append(np.asarray(sub))
      a = np.asarray(band)
      for e in extra:
        a = np.maximum(a, e)
      rows = np.concatenate([np.zeros((len(a), 1), np.uint8), a], 1)  # filter byte 0
      data = comp.compress(rows.tobytes())
      if data:
        f.write(_png_chunk(b"IDAT", data))
    f.write(_png_chunk(b"IDAT", comp.flush()))
    f.write(_png_chunk(b"IEND", b""))
  os.replace(tmp, path)


# ------------------------------------------------------------------------------ tables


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
    self._tok = _Tokens(token_prefix)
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
