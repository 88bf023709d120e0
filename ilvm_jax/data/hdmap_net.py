"""Reading a SUMO network and classifying its parts for the HD map (`hdmap`): lane kinds
(vehicle, bus, bike, pedestrian), turn lanes, lane and junction polygons, intersections,
and the lane-change restrictions sumolib does not parse.

A lane polygon is its SUMO shape polyline buffered by width / 2 (flat caps, round joins);
walking areas are SUMO polygons.
"""
from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET

import shapely

from ilvm_jax import geometry
from ilvm_jax.types import ValidationError

# Motor-vehicle classes of car size or larger: a lane allowing one of them is "drivable".
VEHICLE_CLASSES = frozenset({
    "passenger", "private", "taxi", "bus", "coach", "delivery", "truck", "trailer",
    "emergency", "authority", "army", "vip", "evehicle", "hov", "custom1", "custom2"})
_LEFT_DIRS = frozenset("lLt")
_RIGHT_DIRS = frozenset("rR")
_ARM_TOL_RAD = math.radians(20.0)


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


def internal_directions(net) -> dict:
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


def change_attrs(path) -> dict:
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


def lane_kind(lane) -> str:
  """'bus' | 'vehicle' | 'bike' | 'ped' (the first that applies, in that order)."""
  if is_bus_lane(lane):
    return "bus"
  if is_vehicle_lane(lane):
    return "vehicle"
  if is_bike_lane(lane):
    return "bike"
  return "ped"


def vehicle_dirs(lane) -> set:
  """Direction letters of the lane's outgoing connections to vehicle lanes."""
  return {c.getDirection() for c in lane.getOutgoing() if is_vehicle_lane(c.getToLane())}


def turn_kind(dirs) -> str:
  """'left' | 'right' | 'straight' from a set of connection direction letters."""
  if dirs and dirs <= _LEFT_DIRS:
    return "left"
  if dirs and dirs <= _RIGHT_DIRS:
    return "right"
  return "straight"

