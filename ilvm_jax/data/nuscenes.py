"""nuScenes -> scene files (format version 2), read with the official `nuscenes-devkit`.

    python -m ilvm_jax.data.nuscenes --dataroot DIR --version v1.0-mini --out_dir OUT \
        [--split all|train|val|mini_train|...|CUSTOM] [--workers K] \
        [--config configs/nuscenes.py] [--label_radius_m 50]

Every keyframe (nuScenes `sample`, 2 Hz) of the selected scenes with enough history becomes
one scene file, with the paper's nuScenes protocol (supplementary, "Datasets"); every read
goes through the devkit: the `NuScenes` tables (`nusc.get`, `box_velocity`), LiDAR files
through `LidarPointCloud.from_file`, sweeps through `sample_data.prev`, the transforms
through `transform_matrix` / `Quaternion`, yaw through `quaternion_yaw`, box point counts
through `points_in_box`, the map through `NuScenesMap` (`extract_polygon`, `extract_line`,
`discretize_lanes`, `connectivity`) and the splits through `get_scenes_of_split`.

Frames
------
The scene frame is the *flat* ego frame of the keyframe: the `ego_pose` of its LIDAR_TOP
sample_data (nuScenes' localisation is 2-D: z = 0, the rotation is a yaw), x forward,
z up from the ego pose's ground plane. The region is the config's BEV grid centred on the
ego pose (the rear axle in nuScenes), as for the SUMO data.

LiDAR
-----
The keyframe's LIDAR_TOP sweep and the `data.lidar.num_sweeps - 1` sweeps before it
(`sample_data.prev`; 10 sweeps = 0.5 s at nuScenes' 20 Hz), oldest first. Each is read with
`LidarPointCloud.from_file`, points within 1 m of the sensor removed (`remove_close`, the
devkit's multisweep default), and mapped sensor -> ego at its own time
(`calibrated_sensor`) -> global (`ego_pose`) -> flat ego frame of the keyframe, in float64.
They are voxelised like the SUMO LiDAR (`ilvm_jax.data.lidar.voxelize`: 0 <= z <
`data.height_m`, channel = sweep * height bins + bin); the height is not normalised by the
ground (nuScenes has no ground height). A keyframe with fewer sweeps is skipped and counted
(`too_few_sweeps`).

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

Ego: the ego pose of the keyframe; its past is interpolated in time from the LIDAR_TOP
ego poses (a keyframe whose pose history does not reach back `(num_past - 1) * 0.1 s` is
skipped: `short_ego_history`); speed from its last two poses; future from the ego poses
of the following keyframes (invalid past the end of the scene). nuScenes records no ego
size: `EGO_LENGTH_M` x `EGO_WIDTH_M` (the Renault Zoe of the data collection).

Map (`MAP_SOURCES`)
-------------------
The 16 channels of `ilvm_jax.data.hdmap.MAP_CHANNELS`, rasterised from `NuScenesMap`
geometry transformed into the BEV grid (polygon vertices snapped to the nearest cell
centre, cells covered boundary-inclusive, a hole's boundary cells kept; lines
`line_width_m` wide, at least one cell):

 drivable               drivable_area
 road                   drivable_area, road_segment, lane, lane_connector, walkway, ped_crossing
 intersection           road_segment with is_intersection
 lane_straight / left / right   lanes and lane connectors of lane_type CAR or BUS. A lane
                        connector turns left (right) when its centreline's signed heading
                        change exceeds +TURN_THRESHOLD_DEG (-...); a lane is a dedicated
                        left (right) lane when every outgoing connector towards a CAR / BUS
                        lane turns left (right); everything else is straight.
 lane_bike / lane_bus   lanes of lane_type BIKE / BUS; a connector takes the most
                        restrictive type of the lanes it joins (BIKE, then BUS, then CAR),
                        as a junction lane allows what both its lanes allow. nuScenes' own
                        maps only have CAR lanes.
 centerline             the discretised arcline paths of every lane and lane connector
 divider_crossable      lane_divider segments whose type is dashed (DOUBLE_DASHED_WHITE)
 divider_not_crossable  road_divider lines and solid lane_divider segments
                        (SINGLE_SOLID_WHITE, DOUBLE_SOLID_WHITE, SINGLE_SOLID_YELLOW)
 divider_might_cross    other lane_divider segments (NIL, SINGLE_ZIGZAG_WHITE)
 ped_crossing           ped_crossing
 tl_red / yellow / green  always 0: nuScenes maps have traffic-light positions, no states.

A channel without any source geometry in the whole map is listed in the scene meta
`map_channels_absent` (for nuScenes: lane_bike, lane_bus and the traffic lights).

Splits and ids
--------------
`--split` is `all`, a predefined split of `create_splits_scenes` (train, val, test,
mini_train, mini_val, train_detect, train_track) or a custom one of the version's
`splits.json` (`get_scenes_of_split`). `meta.network_id` is the scene's log index among
the version's logs sorted by `logfile`, so our loader's splits by network hold out whole
logs; the official split membership is in `meta.nuscenes_split`.

Output and resuming
-------------------
`OUT/<scene name>_<keyframe index>.npz` (`ilvm_jax.data.store.write_scene`, atomic), a
`<scene name>.done` marker with the scene's counts once all its keyframes are done, and
`manifest.json` (conversion settings; converting into a directory whose manifest
disagrees is refused, naming the key). A rerun converts only what is missing. Bad input
(missing dataroot, table directory, table file, map-expansion file or `.pcd.bin`) raises
one `ValidationError` naming the path; the files already written stay.
"""
from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import re
import sys
import time

import numpy as np

from ilvm_jax import geometry
from ilvm_jax.data import hdmap, lidar, store
from ilvm_jax.types import CLASS_NAMES, Actors, Ego, Scene, ValidationError

LIDAR_CHANNEL = "LIDAR_TOP"
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
          "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")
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
EGO_LENGTH_M = 4.084   # Renault Zoe, nuScenes' data collection vehicle
EGO_WIDTH_M = 1.730
TURN_THRESHOLD_DEG = 30.0
KEYFRAME_DT_S = 0.5
MANIFEST = "manifest.json"
DEVKIT_INSTALL = ('pip install -e ".[nuscenes]" && pip install --no-deps '
                  '"nuscenes-devkit==1.2.0"')

# channel -> (kind, sources) documented in the module docstring.
MAP_SOURCES = {
    "drivable": "drivable_area",
    "road": "drivable_area, road_segment, lane, lane_connector, walkway, ped_crossing",
    "intersection": "road_segment (is_intersection)",
    "lane_straight": "lane / lane_connector (CAR, BUS), not a turn",
    "lane_left": "lane_connector turning left; lane whose outgoing connectors all turn left",
    "lane_right": "lane_connector turning right; lane whose outgoing connectors all turn right",
    "lane_bike": "lane (lane_type BIKE)",
    "lane_bus": "lane (lane_type BUS)",
    "centerline": "arcline_path_3 of lanes and lane connectors",
    "divider_crossable": "lane_divider dashed segments",
    "divider_not_crossable": "road_divider; lane_divider solid segments",
    "divider_might_cross": "lane_divider NIL / zigzag segments",
    "ped_crossing": "ped_crossing",
    "tl_red": "(none: no traffic-light states)",
    "tl_yellow": "(none: no traffic-light states)",
    "tl_green": "(none: no traffic-light states)",
}
_LINE_CHANNELS = frozenset({"centerline", "divider_crossable", "divider_not_crossable",
                            "divider_might_cross"})
_VEHICLE_LANE_TYPES = frozenset({"CAR", "BUS"})


class DevkitMissingError(ImportError):
  """The official devkit is not importable (`what` / `where`: the command lines' one line)."""

  def __init__(self, err):
    self.where = "nuscenes-devkit"
    self.what = (f"not importable ({err}); install it with {DEVKIT_INSTALL} (--no-deps: the "
                 "devkit pins numpy<2, which jax does not allow; the parts used here run on "
                 "numpy 2)")
    super().__init__(f"{self.where}: {self.what}")


class SkipKeyframe(Exception):
  """A keyframe that cannot be converted; `reason` is counted in the summary."""

  def __init__(self, reason: str):
    super().__init__(reason)
    self.reason = reason


def devkit():
  """The devkit modules used here; ImportError saying how to install it when missing."""
  try:
    from nuscenes.eval.common.utils import quaternion_yaw
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils import splits
    from nuscenes.utils.data_classes import Box, LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box, transform_matrix
    from pyquaternion import Quaternion
  except ImportError as err:
    raise DevkitMissingError(err) from err
  return dict(NuScenes=NuScenes, NuScenesMap=NuScenesMap, LidarPointCloud=LidarPointCloud,
              Box=Box, points_in_box=points_in_box, transform_matrix=transform_matrix,
              Quaternion=Quaternion, quaternion_yaw=quaternion_yaw, splits=splits)


# ------------------------------------------------------------------------------ options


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
  lidar.num_height_bins(float(d.height_m), float(d.height_bin_m))  # validates
  return ConvertOptions(
      grid=geometry.BevGrid(float(d.length_m), float(d.width_m), float(d.cell_m)),
      height_m=float(d.height_m), height_bin_m=float(d.height_bin_m),
      num_sweeps=int(d.lidar.num_sweeps), num_past=int(d.num_past), past_dt_s=past_dt,
      num_future=int(d.num_future), label_radius_m=float(label_radius_m))


# ------------------------------------------------------------------------------ opening


def open_nuscenes(dataroot: str, version: str):
  """`NuScenes(version, dataroot)`, with one ValidationError naming the missing path."""
  dk = devkit()
  dataroot = os.fspath(dataroot)
  if not os.path.isdir(dataroot):
    raise ValidationError(f"{dataroot}: field 'dataroot': no such directory")
  table_dir = os.path.join(dataroot, version)
  if not os.path.isdir(table_dir):
    found = sorted(f for f in os.listdir(dataroot)
                   if os.path.isfile(os.path.join(dataroot, f, "scene.json")))
    raise ValidationError(f"{table_dir}: field 'version': no table directory {version!r} "
                          f"in the dataroot (versions there: {found or 'none'})")
  for name in TABLES:
    path = os.path.join(table_dir, name + ".json")
    if not os.path.isfile(path):
      raise ValidationError(f"{path}: field 'table': missing nuScenes table {name!r}")
  try:
    return dk["NuScenes"](version=version, dataroot=dataroot, verbose=False)
  except (AssertionError, KeyError, ValueError, IndexError, OSError) as err:
    raise ValidationError(f"{table_dir}: field 'table': the devkit cannot load this version "
                          f"({type(err).__name__}: {err})") from None


def open_map(dataroot: str, location: str):
  """`NuScenesMap(dataroot, location)`; ValidationError naming a missing expansion file."""
  dk = devkit()
  path = os.path.join(os.fspath(dataroot), "maps", "expansion", location + ".json")
  if not os.path.isfile(path):
    raise ValidationError(f"{path}: field 'map': missing map expansion of location "
                          f"{location!r} (nuScenes-map-expansion v1.3)")
  try:
    return dk["NuScenesMap"](dataroot=os.fspath(dataroot), map_name=location)
  except (AssertionError, KeyError, ValueError) as err:
    raise ValidationError(f"{path}: field 'map': the devkit cannot load it "
                          f"({type(err).__name__}: {err})") from None


def scenes_of_split(nusc, split: str) -> list[dict]:
  """Scene records of `split` ('all', predefined or custom), in table order."""
  if split == "all":
    return list(nusc.scene)
  dk = devkit()
  try:
    names = set(dk["splits"].get_scenes_of_split(split, nusc))
  except ValueError as err:
    raise ValidationError(f"{nusc.dataroot}: field 'split': {err}") from None
  out = [s for s in nusc.scene if s["name"] in names]
  if not out:
    raise ValidationError(
        f"{os.path.join(nusc.dataroot, nusc.version)}: field 'split': none of the "
        f"{len(nusc.scene)} scenes belongs to split {split!r} (use --split all, or a split of "
        "the version's splits.json)")
  return out


def official_splits_of(name: str) -> list[str]:
  """The predefined nuScenes splits a scene name belongs to."""
  return sorted(k for k, v in _official_splits().items() if name in v)


_SPLITS_CACHE: dict = {}


def _official_splits() -> dict:
  if not _SPLITS_CACHE:
    _SPLITS_CACHE.update({k: set(v) for k, v in
                          devkit()["splits"].create_splits_scenes().items()})
  return _SPLITS_CACHE


# ------------------------------------------------------------------------------ map


def _wrap(a):
  return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def signed_turn_rad(poses) -> float:
  """Signed heading change along a discretised path (sum of wrapped yaw increments)."""
  yaw = np.asarray([p[2] for p in poses], np.float64)
  return float(np.sum(_wrap(np.diff(yaw)))) if len(yaw) > 1 else 0.0


def turn_of(poses, threshold_deg: float = TURN_THRESHOLD_DEG) -> str:
  """'left' | 'right' | 'straight' of a lane connector's centreline."""
  t = math.degrees(signed_turn_rad(poses))
  return "left" if t > threshold_deg else "right" if t < -threshold_deg else "straight"


def divider_channel(segment_type: str) -> str:
  """lane_divider segment type -> divider channel (see the module docstring)."""
  t = str(segment_type).upper()
  if "SOLID" in t:
    return "divider_not_crossable"
  if "DASHED" in t:
    return "divider_crossable"
  return "divider_might_cross"


def _valid(poly):
  return poly if poly.is_valid else poly.buffer(0)


class MapIndex:
  """Map geometry of one NuScenesMap, per channel, with an STRtree for region queries.

  Built once per location: every record's geometry is read with the devkit
  (`extract_polygon`, `extract_line`, `discretize_lanes`) and assigned to the channels of
  `MAP_SOURCES`.
  """

  def __init__(self, nmap, centerline_resolution_m: float = 0.25):
    import shapely
    self.location = nmap.map_name
    geoms = {c: [] for c in hdmap.MAP_CHANNELS}

    def poly(token):
      return _valid(nmap.extract_polygon(token))

    for rec in nmap.drivable_area:
      for t in rec["polygon_tokens"]:
        p = poly(t)
        geoms["drivable"].append(p)
        geoms["road"].append(p)
    for rec in nmap.road_segment:
      p = poly(rec["polygon_token"])
      geoms["road"].append(p)
      if rec.get("is_intersection", False):
        geoms["intersection"].append(p)
    for layer in ("walkway", "ped_crossing"):
      for rec in getattr(nmap, layer):
        p = poly(rec["polygon_token"])
        geoms["road"].append(p)
        if layer == "ped_crossing":
          geoms["ped_crossing"].append(p)

    lanes = {r["token"]: r for r in nmap.lane}
    connectors = {r["token"]: r for r in nmap.lane_connector}
    paths = nmap.discretize_lanes(list(lanes) + list(connectors), centerline_resolution_m)
    lane_type = {t: str(r.get("lane_type", "CAR") or "CAR").upper() for t, r in lanes.items()}

    def neighbours(token, key):
      return nmap.connectivity.get(token, {}).get(key, [])

    for t in connectors:  # the most restrictive type of the lanes it joins (BIKE, BUS, CAR)
      types = {lane_type[n] for n in neighbours(t, "incoming") + neighbours(t, "outgoing")
               if n in lane_type}
      lane_type[t] = "BIKE" if "BIKE" in types else "BUS" if "BUS" in types else "CAR"
    turn = {t: turn_of(paths.get(t, [])) for t in connectors}
    for t in lanes:
      outs = {turn[n] for n in neighbours(t, "outgoing") if n in connectors
              and any(lane_type.get(m) in _VEHICLE_LANE_TYPES for m in neighbours(n, "outgoing"))}
      turn[t] = next(iter(outs)) if len(outs) == 1 else "straight"
    for t, rec in list(lanes.items()) + list(connectors.items()):
      p = poly(rec["polygon_token"])
      geoms["road"].append(p)
      kind = lane_type[t]
      if kind in _VEHICLE_LANE_TYPES:
        geoms[f"lane_{turn[t]}"].append(p)
      if kind == "BIKE":
        geoms["lane_bike"].append(p)
      if kind == "BUS":
        geoms["lane_bus"].append(p)
      xy = np.asarray(paths.get(t, []), np.float64).reshape(-1, 3)[:, :2]
      if len(xy) >= 2:
        geoms["centerline"].append(shapely.LineString(xy))

    for rec in nmap.road_divider:
      line = nmap.extract_line(rec["line_token"])
      if not line.is_empty and len(line.coords) >= 2:
        geoms["divider_not_crossable"].append(line)
    for rec in nmap.lane_divider:
      line_nodes = nmap.get("line", rec["line_token"])["node_tokens"]
      xy = np.asarray([(nmap.get("node", n)["x"], nmap.get("node", n)["y"]) for n in line_nodes],
                      np.float64).reshape(-1, 2)
      if len(xy) < 2:
        continue
      pos = {n: i for i, n in enumerate(line_nodes)}
      marks = sorted((pos[s["node_token"]], divider_channel(s["segment_type"]))
                     for s in rec.get("lane_divider_segments", []) if s["node_token"] in pos)
      if not marks or marks[0][0] != 0:
        marks = [(0, marks[0][1] if marks else "divider_might_cross")] + marks
      cuts = [(i, ch) for k, (i, ch) in enumerate(marks) if k == 0 or ch != marks[k - 1][1]]
      for k, (i, ch) in enumerate(cuts):
        j = cuts[k + 1][0] if k + 1 < len(cuts) else len(xy) - 1
        if j > i:
          geoms[ch].append(shapely.LineString(xy[i:j + 1]))

    self.geoms = {c: np.asarray(g, dtype=object) for c, g in geoms.items()}
    self.trees = {c: shapely.STRtree(g) for c, g in self.geoms.items() if len(g)}
    self.absent = [c for c in hdmap.MAP_CHANNELS if not len(self.geoms[c])]

  def rasterize(self, ego_xy, ego_yaw: float, grid: geometry.BevGrid,
                line_width_m: float = 0.3) -> np.ndarray:
    """(nx, ny, 16) uint8 in {0, 255}: the channels in the BEV grid of an ego pose."""
    import shapely
    from PIL import Image, ImageDraw
    nx, ny = grid.shape
    out = np.zeros((nx, ny, hdmap.NUM_MAP_CHANNELS), np.uint8)
    pad = 2 * grid.cell_m
    hl, hw = grid.length_m / 2 + pad, grid.width_m / 2 + pad
    corners = geometry.from_frame(np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]]),
                                  np.asarray(ego_xy, np.float64), float(ego_yaw))
    region = shapely.Polygon(corners)
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    ex, ey = float(ego_xy[0]), float(ego_xy[1])
    off_x, off_y = grid.length_m / 2, grid.width_m / 2
    inv = 1.0 / grid.cell_m
    lw = max(1, int(round(line_width_m / grid.cell_m)))

    def to_px(coords):
      a = np.asarray(coords, np.float64)[:, :2]
      dx, dy = a[:, 0] - ex, a[:, 1] - ey
      u = (c * dx + s * dy + off_x) * inv - 0.5   # cell i's centre is PIL pixel i
      v = (-s * dx + c * dy + off_y) * inv - 0.5
      return list(zip(u.tolist(), v.tolist()))

    for k, name in enumerate(hdmap.MAP_CHANNELS):
      tree = self.trees.get(name)
      if tree is None:
        continue
      hits = tree.query(region)
      if not len(hits):
        continue
      img = Image.new("L", (nx, ny), 0)
      draw = ImageDraw.Draw(img)
      extra = []
      for g in self.geoms[name][hits]:
        g = g.intersection(region)
        if g.is_empty:
          continue
        parts = getattr(g, "geoms", [g])
        for part in parts:
          if part.geom_type == "LineString" and name in _LINE_CHANNELS:
            if len(part.coords) >= 2:
              draw.line(to_px(part.coords), fill=1, width=lw)
          elif part.geom_type == "Polygon" and name not in _LINE_CHANNELS:
            if not part.interiors:
              draw.polygon(to_px(part.exterior.coords), fill=1)
            else:  # holes drawn on their own image, so they erase only their polygon;
              sub = Image.new("L", (nx, ny), 0)  # a hole's boundary cells stay set (cells
              sd = ImageDraw.Draw(sub)           # on a boundary belong to the polygon), so
              sd.polygon(to_px(part.exterior.coords), fill=1)  # slivers erase nothing
              for ring in part.interiors:
                px = to_px(ring.coords)
                sd.polygon(px, fill=0)
                sd.line(px, fill=1, width=1)
              extra.append(np.asarray(sub))
      a = np.asarray(img)
      for e in extra:
        a = np.maximum(a, e)
      out[..., k] = a.T * np.uint8(255)
    return out


# ------------------------------------------------------------------------------ keyframes


def _interp_pose(times, xy, yaw, consecutive, t):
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
  return p, float(_wrap(yaw[i] + w * _wrap(yaw[i + 1] - yaw[i])))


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

  def _load_points(self, sd, flat_from_global) -> np.ndarray:
    """(M, 3) float64 points of one sweep in the keyframe's flat ego frame."""
    path = os.path.join(self.dataroot, sd["filename"])
    if not os.path.isfile(path):
      raise ValidationError(f"{path}: field 'sample_data.filename': missing LiDAR file "
                            f"(sample_data {sd['token']})")
    try:
      pc = self.dk["LidarPointCloud"].from_file(path)
    except (ValueError, AssertionError) as err:
      raise ValidationError(f"{path}: field 'sample_data.filename': unreadable LiDAR file "
                            f"({type(err).__name__}: {err})") from None
    pc.remove_close(self.opts.min_distance_m)
    Q, tm = self.dk["Quaternion"], self.dk["transform_matrix"]
    cs = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
    m = (flat_from_global @ tm(pose["translation"], Q(pose["rotation"]))
         @ tm(cs["translation"], Q(cs["rotation"])))
    p = pc.points[:3].astype(np.float64)
    return (m[:3, :3] @ p + m[:3, 3:]).T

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
    chain = [key_sd]
    while len(chain) < o.num_sweeps:
      if not chain[-1]["prev"]:
        raise SkipKeyframe("too_few_sweeps")
      chain.append(self._sd(chain[-1]["prev"]))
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
    ep = [_interp_pose(h_t, h_xy, h_yaw, ones, tau) for tau in past_t]
    e_past_xy = np.stack([p[0] for p in ep]).astype(np.float32)
    e_past_yaw = _wrap(np.asarray([p[1] for p in ep])).astype(np.float32)
    ego_speed = (float(np.hypot(*(h_xy[-1] - h_xy[-2])) / (h_t[-1] - h_t[-2]))
                 if len(hist) >= 2 and h_t[-1] > h_t[-2] else 0.0)

    # LiDAR.
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    flat_from_global = np.eye(4)
    flat_from_global[:2, :2] = [[c, s], [-s, c]]
    flat_from_global[:3, 3] = -flat_from_global[:3, :3] @ np.array([ego_xy[0], ego_xy[1], ego_z])
    chain = chain[::-1]
    sweeps = [self._load_points(sd, flat_from_global) for sd in chain]
    sweep_t = [(sd["timestamp"] - t_us) * 1e-6 for sd in chain]
    indices = lidar.voxelize(sweeps, o.grid, o.height_m, o.height_bin_m)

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
      e_fut_yaw[j - 1] = _wrap(fyaw - ego_yaw)
      e_fut_valid[j - 1] = True
      fut_offsets.append(round((samples[k + j]["timestamp"] - sample["timestamp"]) * 1e-6, 6))

    actors = self._actors(samples, k, t_us, ego_xy, ego_yaw, ego_z, sweeps, sweep_t)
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

  def _actors(self, samples, k, t_us, ego_xy, ego_yaw, ego_z, sweeps, sweep_t) -> Actors:
    o, nusc, dk = self.opts, self.nusc, self.dk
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
        r = _interp_pose(times[past], c_xy[past], c_yaw[past], consecutive[past], tau)
        if r is not None:
          p_xy[i], p_yaw[i], p_valid[i] = r[0], _wrap(r[1]), True
      f_xy = np.zeros((T, 2), np.float32)
      f_yaw = np.zeros((T,), np.float32)
      f_valid = np.zeros((T,), bool)
      for i, ki in enumerate(idx):
        j = ki - k
        if 1 <= j <= T:
          f_xy[j - 1], f_yaw[j - 1], f_valid[j - 1] = c_xy[i], _wrap(c_yaw[i]), True
      cur = int(np.flatnonzero(idx == k)[0])
      vel = nusc.box_velocity(ann_tok)
      speed = float(np.hypot(vel[0], vel[1])) if np.all(np.isfinite(vel[:2])) else 0.0
      w, l, h = (float(v) for v in ann["size"])
      n_all = int(ann["num_lidar_pts"])
      for pts, ts in zip(sweeps[:-1], sweep_t[:-1]):
        r = _interp_pose(times[past], c_xy[past], c_yaw[past], consecutive[past], ts)
        if r is None or not len(pts):
          continue
        near = pts[np.sum((pts[:, :2] - r[0]) ** 2, -1) <= (0.5 * math.hypot(w, l) + 0.5) ** 2]
        if not len(near):
          continue
        box = dk["Box"]([float(r[0][0]), float(r[0][1]), float(ann["translation"][2]) - ego_z],
                        [w, l, h], dk["Quaternion"](axis=[0, 0, 1], angle=float(r[1])))
        n_all += int(dk["points_in_box"](box, near.T).sum())
      rows.append(dict(
          xy_m=c_xy[cur], yaw_rad=_wrap(c_yaw[cur]), length_m=l, width_m=w, speed_mps=speed,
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


# ------------------------------------------------------------------------------ dataset


def _safe(name: str) -> str:
  return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def scene_file(out_dir: str, scene_name: str, k: int) -> str:
  return os.path.join(out_dir, f"{_safe(scene_name)}_{k:03d}.npz")


def _done_marker(out_dir: str, scene_name: str) -> str:
  return os.path.join(out_dir, f"{_safe(scene_name)}.done")


def check_manifest(out_dir: str, want: dict) -> None:
  """Writes OUT/manifest.json, or refuses when an existing one disagrees (naming the key)."""
  path = os.path.join(out_dir, MANIFEST)
  if os.path.exists(path):
    try:
      with open(path) as f:
        have = json.load(f)
    except (OSError, json.JSONDecodeError) as err:
      raise ValidationError(f"{path}: field 'manifest': unreadable ({err})") from None
    for key in sorted(set(want) | set(have)):
      if json.dumps(have.get(key), sort_keys=True) != json.dumps(want.get(key), sort_keys=True):
        raise ValidationError(
            f"{path}: field '{key}': the directory was converted with {have.get(key)!r}, "
            f"this run asks for {want.get(key)!r}; use another --out_dir")
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    json.dump(want, f, indent=1, sort_keys=True)
  os.replace(tmp, path)


def convert_scene(converter: Converter, scene: dict, out_dir: str) -> dict:
  """Converts the keyframes of one scene that are not on disk yet. Returns its counts."""
  marker = _done_marker(out_dir, scene["name"])
  if os.path.exists(marker):
    with open(marker) as f:
      return dict(json.load(f), resumed=True)
  samples = converter.scene_samples(scene)
  counts = {"scene": scene["name"], "keyframes": len(samples), "converted": 0, "skipped": {}}
  for k in range(len(samples)):
    path = scene_file(out_dir, scene["name"], k)
    if os.path.exists(path):
      counts["converted"] += 1
      continue
    try:
      sc, meta, indices = converter.convert(scene, samples, k)
    except SkipKeyframe as skip:
      counts["skipped"][skip.reason] = counts["skipped"].get(skip.reason, 0) + 1
      continue
    store.write_scene(path, sc, meta, lidar_indices=indices)
    counts["converted"] += 1
  tmp = marker + ".tmp"
  with open(tmp, "w") as f:
    json.dump(counts, f, sort_keys=True)
  os.replace(tmp, marker)
  return counts


_WORKER: dict = {}


def _worker_scene(args):
  token, out_dir = args
  conv = _WORKER["converter"]
  return convert_scene(conv, conv.nusc.get("scene", token), out_dir)


def convert_dataset(dataroot: str, version: str, out_dir: str, data_config, *,
                    split: str = "all", workers: int = 1, label_radius_m: float = 0.0,
                    progress: bool = True) -> dict:
  """Converts the keyframes of `split` into `out_dir` (resumable). Returns the summary:
  {scenes, keyframes, converted, skipped: {reason: n}, seconds, ...}."""
  opts = options_from_config(data_config, label_radius_m)
  start = time.time()
  nusc = open_nuscenes(dataroot, version)
  scenes = scenes_of_split(nusc, split)
  os.makedirs(out_dir, exist_ok=True)
  want = dict(format="ilvm_jax.data.store", format_version=store.FORMAT_VERSION,
              source="nuscenes", version=version, split=split, **opts.manifest())
  check_manifest(out_dir, want)
  converter = Converter(nusc, opts)
  for loc in sorted({nusc.get("log", s["log_token"])["location"] for s in scenes}):
    converter.map_index(loc)  # once, before forking; a missing map fails here
  from tqdm import tqdm
  bar = tqdm(total=len(scenes), desc="nuScenes scenes", unit="scene", disable=not progress,
             file=sys.stderr)
  results = []
  tasks = [(s["token"], out_dir) for s in scenes]
  if workers <= 1 or len(tasks) <= 1:
    for s in scenes:
      results.append(convert_scene(converter, s, out_dir))
      bar.update(1)
  else:
    # fork: the workers share the loaded tables and map indices (loading the trainval
    # tables takes long and much memory; spawn would repeat it per worker).
    _WORKER["converter"] = converter
    ctx = multiprocessing.get_context("fork")
    try:
      with ctx.Pool(int(workers)) as pool:
        for r in pool.imap_unordered(_worker_scene, tasks):
          results.append(r)
          bar.update(1)
    finally:
      _WORKER.clear()
  bar.close()
  skipped: dict = {}
  for r in results:
    for reason, n in r["skipped"].items():
      skipped[reason] = skipped.get(reason, 0) + n
  seconds = time.time() - start
  converted = sum(r["converted"] for r in results)
  return dict(out_dir=out_dir, version=version, split=split, scenes=len(scenes),
              keyframes=sum(r["keyframes"] for r in results), converted=converted,
              skipped=skipped, resumed_scenes=sum(1 for r in results if r.get("resumed")),
              seconds=round(seconds, 3))


def main(argv=None) -> int:
  from ilvm_jax import cli
  p = cli.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--dataroot", required=True,
                 help="nuScenes dataroot (holds VERSION/, samples/, sweeps/, maps/)")
  p.add_argument("--version", required=True, help="table folder: v1.0-mini, v1.0-trainval, ...")
  p.add_argument("--out_dir", required=True)
  p.add_argument("--split", default="all",
                 help="all | train | val | test | mini_train | mini_val | train_detect | "
                      "train_track | a split of VERSION/splits.json")
  p.add_argument("--workers", type=int, default=1)
  p.add_argument("--config", default=os.path.join(os.path.dirname(__file__), "..", "..",
                                                   "configs", "nuscenes.py"),
                 help="configs/*.py[:ARG] whose data section sets the grid and sweeps")
  p.add_argument("--label_radius_m", type=float, default=0.0,
                 help="> 0: label only actors within this distance (paper: 50)")
  return cli.argparse_main("ilvm_jax.data.nuscenes", p, argv, _main)


def _main(args) -> int:
  from ilvm_jax import cli
  summary = convert_dataset(args.dataroot, args.version, args.out_dir,
                            cli.load_config(os.path.abspath(args.config)).data,
                            split=args.split, workers=args.workers,
                            label_radius_m=args.label_radius_m)
  summary["keyframes_per_s"] = round(summary["converted"] / max(summary["seconds"], 1e-9), 3)
  print(json.dumps(summary, sort_keys=True))
  return 0


if __name__ == "__main__":
  sys.exit(main())
