"""The nuScenes map records of SUMO networks, for `export_nuscenes`: each network's
drivable area, road segments, lanes and lane connectors (with connectivity), walkways,
crossings and lane dividers (`map_primitives`), and the tiling that lays the networks side
by side on one map canvas (`layout`, `add_map`). The mapping is described in
`export_nuscenes`.
"""
from __future__ import annotations

import math

import numpy as np
import shapely
import shapely.affinity

from ilvm_jax.data import hdmap, hdmap_net
from ilvm_jax.data.hdmap_primitives import collect_primitives
from ilvm_jax.data.nuscenes_map_writer import MapBuilder

TILE_MARGIN_M = 50.0
LANE_TYPE_OF_KIND = {"vehicle": "CAR", "bus": "BUS", "bike": "BIKE"}
SEGMENT_TYPE = {"divider_crossable": "DOUBLE_DASHED_WHITE",
                "divider_not_crossable": "SINGLE_SOLID_WHITE",
                "divider_might_cross": "NIL"}


def _ordered_union(items):
  """Geometry of [(polygon, fill)] drawn in order (fill 0 erases)."""
  acc, run, fill = None, [], None
  for p, f in list(items) + [(None, None)]:
    if f != fill and run:
      g = shapely.union_all(run)
      acc = (g if acc is None else acc.union(g)) if fill else (
          acc.difference(g) if acc is not None else None)
      run = []
    fill = f
    if p is not None:
      run.append(p)
  return acc


def map_primitives(net_file: str) -> list[tuple]:
  """The nuScenes map records of one SUMO network, in network coordinates (see the module
  docstring): a list of tuples (kind, ...)."""
  net = hdmap_net.read_net(net_file)
  polys, lines, _ = collect_primitives(net, net_file)
  out = []
  drivable = _ordered_union(polys[hdmap.CH["drivable"]])
  if drivable is not None and not drivable.is_empty:
    out.append(("drivable_area", drivable))
  for n in net.getNodes():
    p = hdmap_net.junction_polygon(n)
    if p is not None:
      out.append(("road_segment", p, bool(hdmap_net.is_intersection(n))))
  for e in net.getEdges(withInternal=True):
    fn = e.getFunction()
    lane_polys = [(l, hdmap_net.lane_polygon(l)) for l in e.getLanes()]
    lane_polys = [(l, p) for l, p in lane_polys if p is not None]
    if fn == "walkingarea":
      out += [("walkway", p) for _, p in lane_polys]
    elif fn == "crossing":
      out += [("ped_crossing", p) for _, p in lane_polys]
    elif fn == "":
      if lane_polys:
        out.append(("road_segment", shapely.union_all([p for _, p in lane_polys]), False))
      for l, p in lane_polys:
        kind = hdmap_net.lane_kind(l)
        if kind == "ped":
          out.append(("walkway", p))
        else:
          out.append(("lane", l.getID(), p, np.asarray(l.getShape())[:, :2],
                      LANE_TYPE_OF_KIND[kind]))
  for e in net.getEdges(withInternal=False):
    if e.getFunction() != "":
      continue
    for l in e.getLanes():
      if hdmap_net.lane_kind(l) == "ped":
        continue
      for c in l.getOutgoing():
        to = c.getToLane()
        if to.getEdge().getFunction() != "" or hdmap_net.lane_kind(to) == "ped":
          continue
        chain, via = [], c.getViaLaneID()
        while via and len(chain) < 16:
          lane = net.getLane(via)
          chain.append(lane)
          nxt = [k.getViaLaneID() for k in lane.getOutgoing()]
          via = nxt[0] if nxt else ""
        if not chain:
          out.append(("connect", l.getID(), to.getID()))
          continue
        parts = [hdmap_net.lane_polygon(v) for v in chain]
        parts = [p for p in parts if p is not None]
        shape = np.concatenate([np.asarray(v.getShape())[:, :2] for v in chain])
        keep = np.r_[True, np.any(np.abs(np.diff(shape, axis=0)) > 1e-6, axis=1)]
        shape = shape[keep]
        if not parts or len(shape) < 2:
          out.append(("connect", l.getID(), to.getID()))
          continue
        cid = chain[0].getID()
        out.append(("lane_connector", cid, shapely.union_all(parts), shape))
        out.append(("connect", l.getID(), cid))
        out.append(("connect", cid, to.getID()))
  for name, seg in SEGMENT_TYPE.items():
    out += [("lane_divider", g, seg) for g in lines[hdmap.CH[name]] if g.length > 0]
  return out


def primitive_bounds(prims) -> tuple[float, float, float, float]:
  geoms = [p[1] if p[0] in ("drivable_area", "road_segment", "walkway", "ped_crossing",
                            "lane_divider") else p[2] for p in prims if p[0] != "connect"]
  b = shapely.bounds(np.asarray(geoms, dtype=object))
  return float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max())


def add_map(builder: MapBuilder, prims, offset) -> None:
  """Adds one network's primitives, translated by `offset`, to a MapBuilder."""
  dx, dy = float(offset[0]), float(offset[1])

  def tr(g):
    return shapely.affinity.translate(g, dx, dy)

  ids = {}
  for p in prims:
    kind = p[0]
    if kind == "drivable_area":
      builder.add_drivable_area(tr(p[1]))
    elif kind == "road_segment":
      builder.add_road_segment(tr(p[1]), p[2])
    elif kind == "walkway":
      builder.add_walkway(tr(p[1]))
    elif kind == "ped_crossing":
      builder.add_ped_crossing(tr(p[1]))
    elif kind == "lane":
      ids[p[1]] = builder.add_lane(tr(p[2]), p[3] + (dx, dy), lane_type=p[4])
    elif kind == "lane_connector":
      ids[p[1]] = builder.add_lane_connector(tr(p[2]), p[3] + (dx, dy))
    elif kind == "lane_divider":
      builder.add_lane_divider(tr(p[1]), p[2])
  for p in prims:
    if p[0] == "connect" and ids.get(p[1]) and ids.get(p[2]):
      builder.connect(ids[p[1]], ids[p[2]])


def layout(bounds: dict) -> dict:
  """Tile offsets {net index: (dx, dy)} placing the networks on a square-ish grid of
  equal tiles, all coordinates positive."""
  nets = sorted(bounds)
  size = max(max(b[2] - b[0], b[3] - b[1]) for b in bounds.values()) + 2 * TILE_MARGIN_M
  cols = max(1, int(math.ceil(math.sqrt(len(nets)))))
  out = {}
  for i, j in enumerate(nets):
    b = bounds[j]
    out[j] = ((i % cols) * size + TILE_MARGIN_M - b[0], (i // cols) * size + TILE_MARGIN_M - b[1])
  return out

