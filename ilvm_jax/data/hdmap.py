"""HD-map rasterisation of a SUMO network (supplementary, "HD Maps Parameterization").

Design
------
The whole network is rasterised ONCE in world (SUMO net) coordinates at the BEV cell size by
:class:`MapRasterizer`: the 13 static channels are packed as bits of one `uint16` world
raster, and a second `int32` raster stores, per cell, the index of the traffic-light
controlled lane covering it (-1: none). Per scene, :meth:`MapRasterizer.crop` samples those
world rasters at the rotated BEV cell centres (nearest neighbour) and paints the traffic-light
state at time t on the controlled lanes, giving `(nx, ny, NUM_MAP_CHANNELS)` uint8 in
{0, 255} (the store's quantisation of {0, 1}; `on_value=1` gives {0, 1}) in the
`ilvm_jax.geometry` grid convention. Cells outside the network's raster are zeros.

Channels (`MAP_CHANNELS`)
-------------------------
The paper lists 12 element types and says 13 channels; the 13th here is pedestrian
crossings. Three traffic-light channels are appended (the paper's raster "encodes traffic
lights" without saying how), 16 in all:

 0 drivable         vehicle lanes (normal and internal) + junction shapes of every node, minus
                    walking areas (sidewalk corners inside junction shapes).
 1 road             the full right-of-way: every lane of every kind (vehicle, bike, bus,
                    sidewalk, crossing, walking area) + junction shapes (lane polygons, not
                    edge outlines: lane-free medians SUMO leaves where turn lanes open are
                    not road).
 2 intersection     junction shapes of nodes with >= 3 road arms (edge directions more than
                    20 deg apart) or a traffic light; plain splits / bends are not intersections.
 3 lane_straight    vehicle lanes that are not dedicated turn lanes (shared / through lanes).
 4 lane_left        dedicated left lanes: every outgoing vehicle connection is 'l', 'L' or 't'
                    (right-hand traffic: a U-turn is a left manoeuvre).
 5 lane_right       dedicated right lanes: every outgoing vehicle connection is 'r' or 'R'.
                    Internal (junction) lanes go to 3 / 4 / 5 by the direction of the
                    connection they belong to ('s' / 'l','L','t' / 'r','R').
 6 lane_bike        lanes allowing bicycles and no motor-vehicle class (normal + internal).
 7 lane_bus         lanes allowing buses but neither passenger nor private cars.
 8 centerline       centre polylines of all vehicle, bike and bus lanes (normal + internal).
 9 divider_crossable       boundary between two adjacent same-direction lanes.
10 divider_not_crossable   outer boundaries of the carriageway of an edge (curb side and the
                    leftmost boundary, which faces the opposite direction or the road edge),
                    and boundaries where SUMO's lane attributes `changeLeft` / `changeRight`
                    forbid passenger cars both ways.
11 divider_might_cross     same-direction boundaries within the last `no_change_zone_m` before
                    an intersection, next to a dedicated turn lane (where it starts), between
                    a general lane and a bike / bus lane, or where SUMO forbids changing one
                    way only.
12 ped_crossing     pedestrian crossings (SUMO crossing edges, buffered by their width).
13 tl_red, 14 tl_yellow, 15 tl_green: the state at time t of the traffic light controlling a
                    lane, painted on that (incoming, normal) lane's polygon. Dividers and
                    centrelines are not drawn inside junctions (internal lanes have none).

Geometry: a lane polygon is its SUMO shape polyline buffered by width / 2 (flat caps, round
joins); walking areas are SUMO polygons; lines (centrelines, dividers) are drawn
`line_width_m` wide (at least one cell). PIL's polygon fill is conservative: a cell is set when
the polygon touches it, so boundaries are dilated by up to half a cell. Interior rings of
polygons (rare self-overlapping lanes) are filled.

Traffic-light states take codes `TL_OFF = 0, TL_RED = 1, TL_YELLOW = 2, TL_GREEN = 3`
(:func:`tl_code` maps SUMO state letters). A lane controlled by several links (e.g. straight
'G' and left 'g') shows the most permissive one (green > yellow > red > off), see
:meth:`MapRasterizer.lane_states_from_tls`.
"""
from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET

import numpy as np
import shapely
import shapely.ops
from PIL import Image, ImageDraw

from ilvm_jax import geometry
from ilvm_jax.types import ValidationError

STATIC_CHANNELS: tuple[str, ...] = (
    "drivable", "road", "intersection", "lane_straight", "lane_left", "lane_right",
    "lane_bike", "lane_bus", "centerline", "divider_crossable", "divider_not_crossable",
    "divider_might_cross", "ped_crossing")
TL_CHANNELS: tuple[str, ...] = ("tl_red", "tl_yellow", "tl_green")
MAP_CHANNELS: tuple[str, ...] = STATIC_CHANNELS + TL_CHANNELS
NUM_STATIC_CHANNELS = len(STATIC_CHANNELS)
NUM_MAP_CHANNELS = len(MAP_CHANNELS)
CH = {name: k for k, name in enumerate(MAP_CHANNELS)}

TL_OFF, TL_RED, TL_YELLOW, TL_GREEN = 0, 1, 2, 3
# SUMO signal letters (traci getRedYellowGreenState) -> code, as in data/sumo/simulate.py:
# 'u' is red+yellow (about to turn green): still red; 's' is SUMO's green right-turn arrow.
_SUMO_TL = {"r": TL_RED, "R": TL_RED, "u": TL_RED, "s": TL_GREEN, "y": TL_YELLOW,
            "Y": TL_YELLOW, "g": TL_GREEN, "G": TL_GREEN, "o": TL_OFF, "O": TL_OFF}

# Motor-vehicle classes of car size or larger: a lane allowing one of them is "drivable".
VEHICLE_CLASSES = frozenset({
    "passenger", "private", "taxi", "bus", "coach", "delivery", "truck", "trailer",
    "emergency", "authority", "army", "vip", "evehicle", "hov", "custom1", "custom2"})
# Code -> bit of its channel in the packed uint16 (off: none).
_TL_BITS = np.array([0] + [1 << (NUM_STATIC_CHANNELS + k) for k in range(3)], np.uint16)
assert NUM_MAP_CHANNELS == 16  # crop() unpacks exactly the 16 bits of a uint16
_LEFT_DIRS = frozenset("lLt")
_RIGHT_DIRS = frozenset("rR")
_ARM_TOL_RAD = math.radians(20.0)


def tl_code(state) -> int:
  """A traffic-light state (SUMO letter or code 0..3) -> code 0..3 (TL_OFF..TL_GREEN)."""
  if isinstance(state, (int, np.integer)) and 0 <= int(state) <= 3:
    return int(state)
  if isinstance(state, str) and state in _SUMO_TL:
    return _SUMO_TL[state]
  raise ValidationError(
      f"field 'tls_state': state {state!r} is neither a SUMO signal letter "
      f"({''.join(sorted(_SUMO_TL))}) nor a code 0..3")


# ---------------------------------------------------------------------------- network access
def read_net(net):
  """A sumolib Net (returned as is) or a .net.xml path, read with internal lanes and
  pedestrian connections. Raises ValidationError naming the file when it cannot be read."""
  if not isinstance(net, (str, os.PathLike)):
    return net
  import sumolib
  path = os.fspath(net)
  if not os.path.isfile(path):
    raise ValidationError(f"{path}: SUMO network file not found")
  try:
    return sumolib.net.readNet(path, withInternal=True, withPedestrianConnections=True)
  except Exception as e:  # sumolib raises assorted XML / attribute errors
    raise ValidationError(f"{path}: cannot read SUMO network ({type(e).__name__}: {e})") from e


def _perms(lane) -> frozenset:
  return frozenset(lane.getPermissions())


def is_vehicle_lane(lane) -> bool:
  """Allows at least one car-size motor-vehicle class (see VEHICLE_CLASSES)."""
  return bool(_perms(lane) & VEHICLE_CLASSES)


def is_bike_lane(lane) -> bool:
  """Allows bicycles and no motor-vehicle class."""
  return "bicycle" in _perms(lane) and not is_vehicle_lane(lane)


def is_bus_lane(lane) -> bool:
  """Allows buses but neither passenger nor private cars."""
  p = _perms(lane)
  return "bus" in p and "passenger" not in p and "private" not in p


def is_sidewalk(lane) -> bool:
  """Pedestrian-only lane of a normal edge (neither vehicles nor bicycles)."""
  return "pedestrian" in _perms(lane) and not is_vehicle_lane(lane) and not is_bike_lane(lane)


def lane_polygon(lane):
  """The lane's area: its shape buffered by width / 2 (flat caps), or None if degenerate.

  Walking areas (SUMO stores their outline as the shape) are returned as that polygon.
  """
  shape = lane.getShape()
  if lane.getEdge().getFunction() == "walkingarea":
    if len(shape) < 3:
      return None
    poly = shapely.Polygon(shape).buffer(0)
    return None if poly.is_empty else poly
  if len(shape) < 2:
    return None
  line = shapely.LineString(shape)
  if line.length < 1e-3:
    return None
  poly = line.buffer(lane.getWidth() / 2, cap_style="flat", join_style="round")
  return None if poly.is_empty else poly


def junction_polygon(node):
  """The node's junction shape as a shapely Polygon, or None (internal / degenerate)."""
  if node.getType() == "internal":
    return None
  shape = node.getShape()
  if shape is None or len(shape) < 3:
    return None
  poly = shapely.Polygon([p[:2] for p in shape]).buffer(0)
  return None if poly.is_empty else poly


def is_intersection(node) -> bool:
  """>= 3 road arms (incident normal edges whose directions at the node differ by more than
  20 deg) or a traffic light."""
  if node.getType() == "traffic_light":
    return True
  angles = []
  for e in node.getIncoming():
    s = e.getShape()
    if e.getFunction() == "" and len(s) >= 2:
      angles.append(math.atan2(s[-2][1] - s[-1][1], s[-2][0] - s[-1][0]))
  for e in node.getOutgoing():
    s = e.getShape()
    if e.getFunction() == "" and len(s) >= 2:
      angles.append(math.atan2(s[1][1] - s[0][1], s[1][0] - s[0][0]))
  arms = []
  for a in angles:
    if not any(abs(geometry.wrap_angle(a - b)) < _ARM_TOL_RAD for b in arms):
      arms.append(a)
  return len(arms) >= 3


def road_geometries(net) -> list:
  """Polygons of the whole right-of-way (every lane of every edge + junction shapes): the
  'road' channel, and what buildings keep clear of."""
  net = read_net(net)
  polys = [lane_polygon(l) for e in net.getEdges(withInternal=True) for l in e.getLanes()]
  polys += [junction_polygon(n) for n in net.getNodes()]
  return [p for p in polys if p is not None]


def _internal_directions(net) -> dict:
  """{internal lane id: direction letter of the connection it belongs to}."""
  out = {}
  for e in net.getEdges(withInternal=False):
    for lane in e.getLanes():
      for c in lane.getOutgoing():
        via, seen = c.getViaLaneID(), 0
        while via and via not in out and seen < 16:
          out[via] = c.getDirection()
          nxt = [k.getViaLaneID() for k in net.getLane(via).getOutgoing()]
          via, seen = (nxt[0] if nxt else ""), seen + 1
  return out


def _change_attrs(path) -> dict:
  """{lane id: (may change left, may change right)} for passenger cars, from the optional
  SUMO lane attributes changeLeft / changeRight (absent: allowed). sumolib does not parse
  them, so the XML is scanned once."""
  out = {}
  if not isinstance(path, (str, os.PathLike)):
    return out

  def allowed(v):
    if v is None:
      return True
    toks = set(v.split())
    return bool(toks & {"all", "passenger"})

  for _, el in ET.iterparse(os.fspath(path), events=("end",)):
    if el.tag == "lane":
      cl, cr = el.get("changeLeft"), el.get("changeRight")
      if cl is not None or cr is not None:
        out[el.get("id")] = (allowed(cl), allowed(cr))
    elif el.tag in ("edge", "connection", "junction"):
      el.clear()
  return out


def _lane_kind(lane) -> str:
  if is_bus_lane(lane):
    return "bus"
  if is_vehicle_lane(lane):
    return "vehicle"
  if is_bike_lane(lane):
    return "bike"
  return "ped"


def _vehicle_dirs(lane) -> set:
  return {c.getDirection() for c in lane.getOutgoing() if is_vehicle_lane(c.getToLane())}


def _turn_kind(dirs) -> str:
  """'left' | 'right' | 'straight' from a set of connection direction letters."""
  if dirs and dirs <= _LEFT_DIRS:
    return "left"
  if dirs and dirs <= _RIGHT_DIRS:
    return "right"
  return "straight"


def _split_tail(line, zone_m):
  """(head, tail) of a LineString: tail = the last `zone_m` metres (head may be None)."""
  if zone_m <= 0:
    return line, None
  if line.length <= zone_m:
    return None, line
  cut = line.length - zone_m
  return (shapely.ops.substring(line, 0.0, cut), shapely.ops.substring(line, cut, line.length))


def collect_primitives(net, net_path=None, no_change_zone_m: float = 20.0):
  """Vector primitives of every static channel.

  Returns:
    polys: {channel index: list of (polygon, fill)} drawn in order (fill 0 erases);
    lines: {channel index: list of LineString};
    tl_lanes: (lane ids, polygons) of the traffic-light controlled lanes, sorted by id.
  """
  net = read_net(net)
  change = _change_attrs(net_path) if net_path is not None else {}
  polys = {k: [] for k in range(NUM_STATIC_CHANNELS)}
  lines = {k: [] for k in range(NUM_STATIC_CHANNELS)}
  internal_dir = _internal_directions(net)

  # Junctions: drivable, road, intersection.
  for n in net.getNodes():
    p = junction_polygon(n)
    if p is None:
      continue
    polys[CH["drivable"]].append((p, 1))
    polys[CH["road"]].append((p, 1))
    if is_intersection(n):
      polys[CH["intersection"]].append((p, 1))
  # Walking areas are cut out of the drivable junction surface before lanes are drawn.
  for e in net.getEdges(withInternal=True):
    if e.getFunction() == "walkingarea":
      for l in e.getLanes():
        p = lane_polygon(l)
        if p is not None:
          polys[CH["drivable"]].append((p, 0))
          polys[CH["road"]].append((p, 1))

  for e in net.getEdges(withInternal=True):
    fn = e.getFunction()
    if fn == "walkingarea":
      continue
    if fn == "crossing":
      for l in e.getLanes():
        p = lane_polygon(l)
        if p is not None:
          polys[CH["ped_crossing"]].append((p, 1))
          polys[CH["road"]].append((p, 1))
      continue
    for l in e.getLanes():
      p = lane_polygon(l)
      if p is None:
        continue
      polys[CH["road"]].append((p, 1))
      kind = _lane_kind(l)
      if kind == "ped":
        continue
      lines[CH["centerline"]].append(shapely.LineString(l.getShape()))
      if kind == "bike":
        polys[CH["lane_bike"]].append((p, 1))
        continue
      polys[CH["drivable"]].append((p, 1))
      if kind == "bus":
        polys[CH["lane_bus"]].append((p, 1))
      if fn == "internal":
        turn = _turn_kind({internal_dir[l.getID()]} if l.getID() in internal_dir else set())
      else:
        turn = _turn_kind(_vehicle_dirs(l))
      polys[CH[f"lane_{turn}"]].append((p, 1))
    if fn == "":
      _edge_dividers(e, lines, change, no_change_zone_m)

  tl = {}
  for t in net.getTrafficLights():
    for in_lane, _, _ in t.getConnections():
      if in_lane.getEdge().getFunction() == "" and _lane_kind(in_lane) != "ped":
        tl[in_lane.getID()] = in_lane
  ids = tuple(sorted(tl))
  tl_polys = [lane_polygon(tl[i]) for i in ids]
  return polys, lines, (ids, tl_polys)


def _edge_dividers(edge, lines, change, zone_m):
  """Appends the lane dividers of one normal edge to `lines` (see module docstring)."""
  lanes = [l for l in sorted(edge.getLanes(), key=lambda l: l.getIndex())
           if _lane_kind(l) != "ped"]
  if not lanes:
    return
  nc, cr, mi = CH["divider_not_crossable"], CH["divider_crossable"], CH["divider_might_cross"]
  ends_at_intersection = is_intersection(edge.getToNode())

  def offset(lane, side):
    line = shapely.LineString(lane.getShape())
    if line.length < 1e-3:
      return None
    off = line.offset_curve(side * lane.getWidth() / 2, join_style="round")
    if off.is_empty:
      return None
    if off.geom_type != "LineString":  # offset of a sharply bent lane may split
      return None
    return off

  right = offset(lanes[0], -1.0)
  if right is not None:
    lines[nc].append(right)
  left = offset(lanes[-1], +1.0)
  if left is not None:
    lines[nc].append(left)
  for a, b in zip(lanes[:-1], lanes[1:]):  # a on the right, b on its left
    bound = offset(a, +1.0)
    if bound is None:
      continue
    a_left_ok = change.get(a.getID(), (True, True))[0]
    b_right_ok = change.get(b.getID(), (True, True))[1]
    if not a_left_ok and not b_right_ok:
      lines[nc].append(bound)
      continue
    ka, kb = _lane_kind(a), _lane_kind(b)
    turn_a, turn_b = _turn_kind(_vehicle_dirs(a)), _turn_kind(_vehicle_dirs(b))
    might_all = (not a_left_ok or not b_right_ok or ka != kb
                 or (ka == "vehicle" and (turn_a != "straight" or turn_b != "straight")))
    if might_all:
      lines[mi].append(bound)
      continue
    head, tail = _split_tail(bound, zone_m if ends_at_intersection else 0.0)
    if head is not None and head.length > 0:
      lines[cr].append(head)
    if tail is not None and tail.length > 0:
      lines[mi].append(tail)


# ------------------------------------------------------------------------------ rasteriser
class MapRasterizer:
  """World rasters of one SUMO network, cropped per scene into the BEV grid.

  Args:
    net: .net.xml path (or a sumolib Net read with internal lanes; SUMO change
      restrictions are then not read).
    cell_m: raster cell size, metres (the BEV grid's cell_m).
    line_width_m: drawn width of centrelines and dividers (>= 1 cell).
    no_change_zone_m: length before an intersection where same-direction dividers become
      "might be allowed to cross".
    margin_m: free border around the network's geometry.

  Attributes:
    origin_xy: (2,) world coordinates of the raster's lower-left corner; world cell (u, v)
      covers [x0 + u cell, x0 + (u + 1) cell) x [y0 + v cell, ...).
    shape: (nu, nv) world raster size (u along world x, v along world y).
    packed_vu: (nv + 1, nu + 1) uint16, bit k = static channel k, stored TRANSPOSED (row v
      along world y, column u along world x, as PIL draws); the last row / column are a
      zero sentinel for out-of-bounds samples. Use :meth:`world_static` for (u, v) arrays.
    tl_index_vu: (nv + 1, nu + 1) int16 (int32 if needed) index into `tl_lane_ids`, same
      layout (-1: no controlled lane).
    tl_lane_ids: sorted ids of the traffic-light controlled lanes.
  """

  def __init__(self, net, cell_m: float, *, line_width_m: float = 0.3,
               no_change_zone_m: float = 20.0, margin_m: float = 2.0):
    if not cell_m > 0:
      raise ValidationError(f"config key 'data.cell_m': must be positive, got {cell_m}")
    path = net if isinstance(net, (str, os.PathLike)) else None
    net = read_net(net)
    self.cell_m = float(cell_m)
    polys, lines, (ids, tl_polys) = collect_primitives(net, path, no_change_zone_m)
    all_geoms = [p for v in polys.values() for p, _ in v] + [g for v in lines.values() for g in v]
    if not all_geoms:
      raise ValidationError(f"{path or 'net'}: network has no lanes or junctions to rasterise")
    b = shapely.bounds(np.array(all_geoms, dtype=object))
    x0, y0 = b[:, 0].min() - margin_m, b[:, 1].min() - margin_m
    x1, y1 = b[:, 2].max() + margin_m, b[:, 3].max() + margin_m
    self.origin_xy = np.array([x0, y0], np.float64)
    nu = int(math.ceil((x1 - x0) / cell_m))
    nv = int(math.ceil((y1 - y0) / cell_m))
    self.shape = (nu, nv)
    lw_px = max(1, int(round(line_width_m / cell_m)))

    # Stored as (v, u): PIL rows run along world y, so no transpose is needed.
    packed = np.zeros((nv + 1, nu + 1), np.uint16)
    body = packed[:nv, :nu]
    for k in range(NUM_STATIC_CHANNELS):
      img = Image.new("L", (nu, nv), 0)
      draw = ImageDraw.Draw(img)
      for p, fill in polys[k]:
        self._draw_polygon(draw, p, 1 << (k % 8) if fill else 0)
      for g in lines[k]:
        draw.line(self._px(np.asarray(g.coords)[:, :2]), fill=1 << (k % 8), width=lw_px,
                  joint="curve")
      a = np.asarray(img)
      if k >= 8:
        body |= a.astype(np.uint16) << np.uint16(8)
      else:
        body |= a
    self.packed_vu = packed

    self.tl_lane_ids = ids
    self._tl_pos = {lid: i for i, lid in enumerate(ids)}
    img = Image.new("I", (nu, nv), 0)
    draw = ImageDraw.Draw(img)
    for i, p in enumerate(tl_polys):
      if p is not None:
        self._draw_polygon(draw, p, i + 1)
    dtype = np.int16 if len(ids) < 2**15 - 1 else np.int32
    tl_index = np.full((nv + 1, nu + 1), -1, dtype)
    tl_index[:nv, :nu] = np.asarray(img, dtype=np.int32) - 1
    del img
    self.tl_index_vu = tl_index
    self._tl_links = {}
    # Controlled but not painted (pedestrian links from walking areas): states are ignored.
    self._tl_unpainted = {c[0].getID() for t in net.getTrafficLights()
                          for c in t.getConnections()} - set(ids)
    for t in net.getTrafficLights():
      for in_lane, _, link in t.getConnections():
        if in_lane.getID() in self._tl_pos:
          self._tl_links.setdefault(in_lane.getID(), []).append((t.getID(), int(link)))
    self._centres = {}

  # -------------------------------------------------------------------------- drawing
  def _px(self, xy):
    """(K, 2) world metres -> list of PIL pixel coordinates (PIL x = u, PIL y = v)."""
    p = (np.asarray(xy, np.float64) - self.origin_xy) / self.cell_m
    return [tuple(q) for q in p]

  def _draw_polygon(self, draw, poly, fill):
    for part in getattr(poly, "geoms", [poly]):
      coords = np.asarray(part.exterior.coords)[:, :2]
      if len(coords) >= 3:
        draw.polygon(self._px(coords), fill=fill)

  # -------------------------------------------------------------------------- queries
  def world_static(self) -> np.ndarray:
    """(nu, nv, 13) uint8 unpacked static world raster (for tests / plots; large)."""
    nu, nv = self.shape
    p = self.packed_vu[:nv, :nu].T[..., None]
    return ((p >> np.arange(NUM_STATIC_CHANNELS, dtype=np.uint16)) & 1).astype(np.uint8)

  def world_channel(self, name: str) -> np.ndarray:
    """(nu, nv) bool world raster of one static channel."""
    nu, nv = self.shape
    return ((self.packed_vu[:nv, :nu].T >> np.uint16(CH[name])) & 1).astype(bool)

  def world_uv(self, xy) -> np.ndarray:
    """(..., 2) world metres -> (..., 2) int64 world cell indices (may be out of range)."""
    return np.floor((np.asarray(xy, np.float64) - self.origin_xy) / self.cell_m).astype(np.int64)

  def lane_states_from_tls(self, tls_states: dict) -> np.ndarray:
    """Per-lane codes from whole-junction signal strings.

    Args:
      tls_states: {tls id: SUMO state string} (traci.trafficlight.getRedYellowGreenState),
        one letter per link index.
    Returns:
      (len(tl_lane_ids),) uint8 codes; a lane with several links shows the most permissive
      state (green > yellow > red > off); lanes of unlisted lights are off.
    """
    codes = np.zeros(len(self.tl_lane_ids), np.uint8)
    for lid, links in self._tl_links.items():
      best = TL_OFF
      for tls_id, link in links:
        s = tls_states.get(tls_id)
        if s is None:
          continue
        if link >= len(s):
          raise ValidationError(
              f"field 'tls_states[{tls_id!r}]': state {s!r} has no link index {link}")
        best = max(best, tl_code(s[link]))
      codes[self._tl_pos[lid]] = best
    return codes

  def _tl_codes(self, tls_state) -> np.ndarray:
    """tls_state (None | {lane id: letter or code} | (L,) codes) -> (L + 1,) uint8, the last
    entry 0 so that index -1 (no lane) reads as off."""
    out = np.zeros(len(self.tl_lane_ids) + 1, np.uint8)
    if tls_state is None:
      return out
    if isinstance(tls_state, dict):
      for lid, s in tls_state.items():
        pos = self._tl_pos.get(lid)
        if pos is None and lid in self._tl_unpainted:
          tl_code(s)
          continue
        if pos is None:
          raise ValidationError(
              f"field 'tls_state': lane {lid!r} is not controlled by a traffic light in "
              "this network")
        out[pos] = tl_code(s)
      return out
    a = np.asarray(tls_state)
    if a.shape != (len(self.tl_lane_ids),) or not np.issubdtype(a.dtype, np.integer):
      raise ValidationError(
          f"field 'tls_state': want a dict or ({len(self.tl_lane_ids)},) integer codes, got "
          f"{a.dtype} {a.shape}")
    if a.size and (a.min() < 0 or a.max() > 3):
      raise ValidationError("field 'tls_state': codes must be in 0..3")
    out[:-1] = a
    return out

  def crop(self, ego_xy, ego_yaw, grid: geometry.BevGrid, tls_state=None, *,
           on_value: int = 255) -> np.ndarray:
    """The map raster of one scene.

    Args:
      ego_xy: (2,) ego position in world (net) coordinates, metres.
      ego_yaw: ego heading in the world frame, rad.
      grid: the BEV grid (its cell_m should equal this rasteriser's).
      tls_state: None (all lights off), {lane id: 'r'|'y'|'g'|'o' or SUMO letter or code},
        or (len(tl_lane_ids),) integer codes aligned with `tl_lane_ids`. Dict keys may be
        any traffic-light controlled lane (traci getControlledLanes); pedestrian ones
        (walking areas) are not painted. A lane no light controls is an error.
      on_value: the uint8 value of a set cell. The default 255 is the quantised form
        round(255 * v) of v = 1 that `ilvm_jax.data.store` expects of a uint8 map (it stores
        uint8 maps as is and reads them back as value / 255); pass 1 for a {0, 1} raster.
    Returns:
      (nx, ny, NUM_MAP_CHANNELS) uint8 in {0, on_value}; nearest-neighbour samples of the
      world rasters at the grid's cell centres; zeros outside the network raster.
    """
    if not 1 <= int(on_value) <= 255:
      raise ValidationError(f"field 'on_value': want 1..255, got {on_value}")
    key = (grid.length_m, grid.width_m, grid.cell_m)
    axes = self._centres.get(key)
    if axes is None:
      c = grid.cell_centres().astype(np.float64)  # (nx, ny, 2)
      zx, zy = np.zeros_like(c[:, 0, 0]), np.zeros_like(c[0, :, 1])
      axes = self._centres[key] = (np.stack([c[:, 0, 0], zx], -1),   # (nx, 2): (x_i, 0)
                                   np.stack([zy, c[0, :, 1]], -1))   # (ny, 2): (0, y_j)
    # The map is affine in the cell centres: world(x_i, y_j) = from_frame((x_i, 0)) +
    # R (0, y_j), so two 1-D transforms replace one over all nx * ny centres.
    ego_xy = np.asarray(ego_xy, np.float64)
    if ego_xy.shape != (2,) or not np.all(np.isfinite(ego_xy)) or not np.isfinite(ego_yaw):
      raise ValidationError(
          f"field 'ego_xy' / 'ego_yaw': want finite (2,) and scalar, got {ego_xy} {ego_yaw}")
    a = geometry.from_frame(axes[0], ego_xy, float(ego_yaw))
    b = geometry.from_frame(axes[1], np.zeros(2), float(ego_yaw))
    inv = 1.0 / self.cell_m
    au, av = (a - self.origin_xy) * inv, b * inv
    u = np.floor(au[:, None, 0] + av[None, :, 0]).astype(np.int32)
    v = np.floor(au[:, None, 1] + av[None, :, 1]).astype(np.int32)
    nu, nv = self.shape
    out_of = (u < 0) | (u >= nu) | (v < 0) | (v >= nv)
    u[out_of] = nu  # the zero sentinel row / column
    v[out_of] = nv
    if (nu + 1) * (nv + 1) >= 2**31:
      u, v = u.astype(np.int64), v.astype(np.int64)
    flat = v * (nu + 1) + u
    bits = self.packed_vu.ravel()[flat]
    # Traffic-light state as bits 13..15, then all 16 bits unpacked in one pass.
    code = self._tl_codes(tls_state)[self.tl_index_vu.ravel()[flat]]
    bits |= _TL_BITS[code]
    out = np.unpackbits(bits.astype("<u2").view(np.uint8).reshape(bits.shape + (2,)),
                        axis=-1, bitorder="little")
    if on_value != 1:
      out *= np.uint8(on_value)
    return out
