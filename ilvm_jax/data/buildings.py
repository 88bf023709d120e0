"""Buildings for the simulated LiDAR: oriented boxes filling the city blocks of a SUMO network.

The paper's data are real cities; SUMO networks have no buildings, so we add them (our
choice) to give the LiDAR realistic occluders and returns beside the road:

1. the right-of-way (every lane of every kind, crossings, walking areas and junction
   shapes; `hdmap_net.road_geometries`) is unioned, closed morphologically by `close_m` (fills
   medians) and grown by `setback_m`;
2. its complement inside the network's bounding box (grown by `margin_m`) splits into block
   polygons;
3. each block is covered recursively: when its minimum rotated rectangle fits inside it and
   is at most `max_side_m` long, that rectangle is one building; a longer one is cut across
   its long axis at a random position (35-65 %) with a random gap (alley) of `gap_m`; a
   short one that does not fit is shrunk about its centre until it fits (down to half
   size) or, failing that, cut again; pieces narrower than `min_side_m` or smaller than
   `min_area_m2` are dropped;
4. heights are uniform in `height_m`.

Every box lies inside its block, so no box overlaps a lane, sidewalk or junction (the setback
keeps them `setback_m` away). Deterministic for a given rng state.
"""
from __future__ import annotations

import math

import numpy as np
import shapely
from shapely import affinity

from ilvm_jax.data import hdmap_net
from ilvm_jax.types import ValidationError

_MAX_DEPTH = 14


def _rect_params(rect):
  """Minimum rotated rectangle polygon -> (cx, cy, yaw of its long side, length, width)."""
  pts = np.asarray(rect.exterior.coords)[:4]
  e0, e1 = pts[1] - pts[0], pts[2] - pts[1]
  l0, l1 = float(np.hypot(*e0)), float(np.hypot(*e1))
  if l0 >= l1:
    yaw, length, width = math.atan2(e0[1], e0[0]), l0, l1
  else:
    yaw, length, width = math.atan2(e1[1], e1[0]), l1, l0
  yaw = (yaw + math.pi / 2) % math.pi - math.pi / 2  # a box's yaw is defined modulo pi
  c = pts.mean(0)
  return float(c[0]), float(c[1]), yaw, length, width


def _box(cx, cy, yaw, length, width):
  """Oriented rectangle polygon."""
  r = shapely.box(-length / 2, -width / 2, length / 2, width / 2)
  return affinity.translate(affinity.rotate(r, yaw, origin=(0, 0), use_radians=True), cx, cy)


def _parts(geom):
  return [g for g in getattr(geom, "geoms", [geom]) if g.geom_type == "Polygon" and not g.is_empty]


def _cover(poly, rng, out, depth, p):
  """Appends (cx, cy, yaw, length, width) rectangles inside `poly` to `out`."""
  if poly.area < p["min_area_m2"] or depth > _MAX_DEPTH:
    return
  rect = poly.minimum_rotated_rectangle
  if rect.geom_type != "Polygon":
    return
  cx, cy, yaw, length, width = _rect_params(rect)
  if width < p["min_side_m"]:
    return
  inside = poly.buffer(1e-6)
  if length <= p["max_side_m"]:
    if inside.contains(rect):
      out.append((cx, cy, yaw, length, width))
      return
    for s in (0.9, 0.8, 0.7, 0.6, 0.5):
      if length * s < p["min_side_m"] or width * s < p["min_side_m"]:
        break
      # Shrink about the block's centroid (usually deeper inside than the rectangle's).
      q = poly.centroid
      cand = _box(q.x, q.y, yaw, length * s, width * s)
      if inside.contains(cand) and width * s >= p["min_side_m"]:
        out.append((q.x, q.y, yaw, length * s, width * s))
        return
    if length < 2 * p["min_side_m"]:
      return
  # Cut across the long axis, leaving an alley.
  t = rng.uniform(0.35, 0.65)
  gap = rng.uniform(*p["gap_m"])
  ux, uy = math.cos(yaw), math.sin(yaw)
  big = 2 * (length + width)
  cut = -length / 2 + t * length  # along the long axis, from the rectangle's centre
  lo_len = cut + big / 2 - gap / 2
  hi_len = big / 2 - cut - gap / 2
  lo_c = cut - gap / 2 - lo_len / 2
  hi_c = cut + gap / 2 + hi_len / 2
  for c_along, l_along in ((lo_c, lo_len), (hi_c, hi_len)):
    if l_along <= 0:
      continue
    half = _box(cx + ux * c_along, cy + uy * c_along, yaw, l_along, big)
    for part in _parts(poly.intersection(half)):
      _cover(part, rng, out, depth + 1, p)


def buildings_from_net(net, rng, *, setback_m: float = 3.0, margin_m: float = 0.0,
                       max_side_m: float = 40.0, min_side_m: float = 5.0,
                       min_area_m2: float = 40.0, gap_m: tuple[float, float] = (2.0, 6.0),
                       height_m: tuple[float, float] = (4.0, 30.0),
                       close_m: float = 4.0) -> np.ndarray:
  """Building boxes filling the blocks between the roads of a SUMO network.

  Args:
    net: .net.xml path or a sumolib Net (read with internal lanes, see hdmap_net.read_net).
    rng: np.random.Generator (or an int seed).
    setback_m: clearance between the right-of-way (sidewalks included) and buildings.
    margin_m: how far beyond the network's bounding box blocks extend.
    max_side_m: longest building side; longer blocks are subdivided.
    min_side_m, min_area_m2: smaller pieces are left empty.
    gap_m: (low, high) alley width between subdivided buildings.
    height_m: (low, high) uniform building height.
    close_m: gaps in the right-of-way narrower than 2 (setback_m + close_m) stay empty.
  Returns:
    (K, 7) float32 boxes [x_m, y_m, yaw_rad, length_m, width_m, z_bottom_m (= 0), height_m]
    in world (net) coordinates; yaw in [-pi/2, pi/2) along the long side.
  """
  if not (0 <= height_m[0] <= height_m[1]):
    raise ValidationError(f"field 'height_m': want 0 <= low <= high, got {height_m}")
  if not (0 < min_side_m <= max_side_m):
    raise ValidationError(
        f"fields 'min_side_m' / 'max_side_m': want 0 < min <= max, got {min_side_m}, {max_side_m}")
  rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
  net = hdmap_net.read_net(net)
  road = shapely.union_all(hdmap_net.road_geometries(net))
  if road.is_empty:
    return np.zeros((0, 7), np.float32)
  # Closing (grow by setback + close, shrink by close) also fills lane-free medians that
  # SUMO leaves between opposite directions where turn lanes open.
  clear = road.buffer(setback_m + close_m, quad_segs=4).buffer(-close_m, quad_segs=4)
  (x0, y0), (x1, y1) = net.getBBoxXY()
  area = shapely.box(x0 - margin_m, y0 - margin_m, x1 + margin_m, y1 + margin_m)
  blocks = _parts(area.difference(clear))
  # Deterministic order independent of GEOS internals: sort by a rounded centroid.
  blocks.sort(key=lambda b: (round(b.centroid.x, 3), round(b.centroid.y, 3)))
  p = dict(max_side_m=max_side_m, min_side_m=min_side_m, min_area_m2=min_area_m2,
           gap_m=gap_m)
  rects = []
  for b in blocks:
    _cover(b, rng, rects, 0, p)
  if not rects:
    return np.zeros((0, 7), np.float32)
  r = np.asarray(rects, np.float64)
  h = rng.uniform(height_m[0], height_m[1], len(r))
  return np.stack([r[:, 0], r[:, 1], r[:, 2], r[:, 3], r[:, 4], np.zeros(len(r)), h],
                  -1).astype(np.float32)
