"""The HD-map channels of a nuScenes scene, from `NuScenesMap` geometry (MapIndex: built
once per location, rasterised per keyframe).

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
"""
from __future__ import annotations

import math

import numpy as np
import shapely
from PIL import Image, ImageDraw

from ilvm_jax import geometry
from ilvm_jax.data import hdmap

TURN_THRESHOLD_DEG = 30.0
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


def signed_turn_rad(poses) -> float:
  """Signed heading change along a discretised path (sum of wrapped yaw increments)."""
  yaw = np.asarray([p[2] for p in poses], np.float64)
  return float(np.sum(geometry.wrap_angle(np.diff(yaw)))) if len(yaw) > 1 else 0.0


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

