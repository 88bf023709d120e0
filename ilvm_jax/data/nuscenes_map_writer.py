"""The nuScenes map expansion (version 1.3) that `NuScenesMap` loads, built from shapely
geometry: polygon and line layers, lanes with their `arcline_path_3` centrelines and the
lane `connectivity` (see MapBuilder).
"""
from __future__ import annotations

import math

import numpy as np

from ilvm_jax.data.nuscenes_format import Tokens

MAP_VERSION = "1.3"
MAP_POLYGON_LAYERS = ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
                      "walkway", "stop_line", "carpark_area", "lane_connector")
MAP_LINE_LAYERS = ("road_divider", "lane_divider", "traffic_light")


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
    self._tok = Tokens(token_prefix)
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

