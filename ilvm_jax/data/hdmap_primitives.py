"""Vector primitives of the static HD-map channels of a SUMO network: per channel, the
polygons (drawn in order, fill 0 erases) and lines that `hdmap_raster` rasterises and
`export_nuscenes_map` turns into nuScenes map records. The channel rules are in `hdmap`.
"""
from __future__ import annotations

import shapely
import shapely.ops

from ilvm_jax.data.hdmap import CH, NUM_STATIC_CHANNELS
from ilvm_jax.data.hdmap_net import (change_attrs, internal_directions, is_intersection,
                                     junction_polygon, lane_kind, lane_polygon, read_net,
                                     turn_kind, vehicle_dirs)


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
  change = change_attrs(net_path) if net_path is not None else {}
  polys = {k: [] for k in range(NUM_STATIC_CHANNELS)}
  lines = {k: [] for k in range(NUM_STATIC_CHANNELS)}
  internal_dir = internal_directions(net)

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
      kind = lane_kind(l)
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
        turn = turn_kind({internal_dir[l.getID()]} if l.getID() in internal_dir else set())
      else:
        turn = turn_kind(vehicle_dirs(l))
      polys[CH[f"lane_{turn}"]].append((p, 1))
    if fn == "":
      _edge_dividers(e, lines, change, no_change_zone_m)

  tl = {}
  for t in net.getTrafficLights():
    for in_lane, _, _ in t.getConnections():
      if in_lane.getEdge().getFunction() == "" and lane_kind(in_lane) != "ped":
        tl[in_lane.getID()] = in_lane
  ids = tuple(sorted(tl))
  tl_polys = [lane_polygon(tl[i]) for i in ids]
  return polys, lines, (ids, tl_polys)


def _edge_dividers(edge, lines, change, zone_m):
  """Appends the lane dividers of one normal edge to `lines` (see module docstring)."""
  lanes = [l for l in sorted(edge.getLanes(), key=lambda l: l.getIndex())
           if lane_kind(l) != "ped"]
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
    ka, kb = lane_kind(a), lane_kind(b)
    turn_a, turn_b = turn_kind(vehicle_dirs(a)), turn_kind(vehicle_dirs(b))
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
