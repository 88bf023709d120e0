"""Rotated boxes: packing, corners, separating-axis overlap and rotated IoU.

A box is a centre, a heading and a size in a common frame (the ego frame), length along the
heading. Packed boxes are `(..., 5)` arrays in `BOX_COLUMNS` order
[x_m, y_m, yaw_rad, length_m, width_m], the one order of every module (detector, metrics,
planner); `ilvm_jax.types.Boxes` holds the same fields with a `valid` mask.

Every function takes numpy or jax.numpy arrays (jax.numpy when any input is a jax array) and
broadcasts its inputs. The computing functions (:func:`boxes_overlap`, :func:`box_iou`) work
in float64 on numpy inputs (the metrics) and keep the dtype of jax inputs (jittable;
:func:`box_iou` is differentiable, the detector's IoU loss).
"""
from __future__ import annotations

import numpy as np

from ilvm_jax.geometry.frames import array_module, rotation_matrix

BOX_COLUMNS = ("x_m", "y_m", "yaw_rad", "length_m", "width_m")


def pack_boxes(xy_m, yaw_rad, length_m, width_m):
  """(..., 2), (...), (...), (...) broadcast together -> (..., 5) boxes in BOX_COLUMNS order."""
  xp = array_module(xy_m, yaw_rad, length_m, width_m)
  xy_m, yaw_rad, length_m, width_m = (xp.asarray(a) for a in (xy_m, yaw_rad, length_m, width_m))
  lead = np.broadcast_shapes(xy_m.shape[:-1], yaw_rad.shape, length_m.shape, width_m.shape)
  col = lambda a: xp.broadcast_to(a, lead)[..., None]
  return xp.concatenate([xp.broadcast_to(xy_m, lead + (2,)), col(yaw_rad), col(length_m),
                         col(width_m)], -1)


def unpack_boxes(boxes):
  """(..., 5) boxes -> xy_m (..., 2), yaw_rad, length_m, width_m (...)."""
  return boxes[..., 0:2], boxes[..., 2], boxes[..., 3], boxes[..., 4]


def box_corners(xy, yaw, length, width):
  """Corners of rotated boxes.

  Args:
    xy: (..., 2) centres, metres. yaw: (...) rad. length (along heading), width: (...) m.
  Returns:
    (..., 4, 2) corners, counter-clockwise starting at front-left.
  """
  xp = array_module(xy, yaw, length, width)
  hl, hw = length / 2, width / 2
  local = xp.stack([
      xp.stack([hl, hw], -1), xp.stack([-hl, hw], -1),
      xp.stack([-hl, -hw], -1), xp.stack([hl, -hw], -1)], -2)  # (..., 4, 2)
  rot = rotation_matrix(yaw)  # (..., 2, 2)
  return xp.einsum("...ij,...kj->...ki", rot, local) + xy[..., None, :]


def separating_gap(a_xy, a_yaw, a_len, a_wid, b_xy, b_yaw, b_len, b_wid, a_cs=None, b_cs=None):
  """Separating-axis gap of rotated rectangles (broadcast together), metres.

  Args:
    a_xy, b_xy: (..., 2) centres; a_yaw, b_yaw: (...) rad; lengths (along the heading) and
      widths (...) m.
    a_cs, b_cs: optional precomputed (cos, sin) of the yaws (then the yaw may be None), so
      that a fused loop does not recompute them per broadcast pair.
  Returns:
    (...) the largest separation over the 4 box axes: > 0 where the boxes are apart (a
    lower bound of their Euclidean distance), <= 0 where they overlap or touch.
  """
  xp = array_module(a_xy, b_xy, a_len, a_wid, b_len, b_wid)
  dx, dy = b_xy[..., 0] - a_xy[..., 0], b_xy[..., 1] - a_xy[..., 1]
  ca, sa = (xp.cos(a_yaw), xp.sin(a_yaw)) if a_cs is None else a_cs
  cb, sb = (xp.cos(b_yaw), xp.sin(b_yaw)) if b_cs is None else b_cs
  cos_d = xp.abs(ca * cb + sa * sb)
  sin_d = xp.abs(sa * cb - ca * sb)
  hla, hwa, hlb, hwb = a_len / 2, a_wid / 2, b_len / 2, b_wid / 2
  g1 = xp.abs(dx * ca + dy * sa) - (hla + hlb * cos_d + hwb * sin_d)
  g2 = xp.abs(-dx * sa + dy * ca) - (hwa + hlb * sin_d + hwb * cos_d)
  g3 = xp.abs(dx * cb + dy * sb) - (hlb + hla * cos_d + hwa * sin_d)
  g4 = xp.abs(-dx * sb + dy * cb) - (hwb + hla * sin_d + hwa * cos_d)
  return xp.maximum(xp.maximum(g1, g2), xp.maximum(g3, g4))


def _arrays(boxes_a, boxes_b):
  """(xp, a, b, is_float64): numpy inputs as float64, jax ones as they are, broadcast."""
  xp = array_module(boxes_a, boxes_b)
  if xp is np:
    a, b = np.asarray(boxes_a, np.float64), np.asarray(boxes_b, np.float64)
  else:
    a, b = xp.asarray(boxes_a), xp.asarray(boxes_b)
  a, b = xp.broadcast_arrays(a, b)
  return xp, a, b, xp.result_type(a, b) == np.float64


def boxes_overlap(boxes_a, boxes_b, eps: float | None = None):
  """Separating-axis test: (..., 5) boxes broadcast together -> (...) bool, True where the
  two rotated rectangles intersect (touching within `eps` metres counts; default 1e-9 in
  float64, 1e-6 otherwise)."""
  xp, a, b, f64 = _arrays(boxes_a, boxes_b)
  if eps is None:
    eps = 1e-9 if f64 else 1e-6
  return separating_gap(*unpack_boxes(a), *unpack_boxes(b)) <= eps


def _cross(u, v):
  return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _inside(pts, quad, eps, xp):
  """(..., K, 2) points inside the CCW quads (..., 4, 2), within `eps` metres -> (..., K)."""
  e = xp.roll(quad, -1, axis=-2) - quad                                     # (..., 4, 2)
  rel = pts[..., :, None, :] - quad[..., None, :, :]                        # (..., K, 4, 2)
  scale = xp.sqrt(xp.sum(e * e, -1))[..., None, :]
  return xp.all(_cross(e[..., None, :, :], rel) >= -eps * scale, axis=-1)


def _intersection_area(ca, cb, eps, par_tol, xp):
  """Intersection area of convex CCW quads ca, cb (..., 4, 2), coordinates near the origin.

  The intersection polygon's vertices are among the corners of each quad inside the other
  and the 16 edge-edge crossings (within `eps` metres); these 24 masked candidates are sorted
  by angle around their mean and summed with the shoelace formula (masked points repeat the
  first vertex, adding zero area). Edges closer to parallel than `par_tol` (relative) have
  no crossing.
  """
  a_in_b = _inside(ca, cb, eps, xp)
  b_in_a = _inside(cb, ca, eps, xp)
  p = ca[..., :, None, :]                                                   # edge i of a: p + t r
  r = (xp.roll(ca, -1, axis=-2) - ca)[..., :, None, :]
  q = cb[..., None, :, :]                                                   # edge j of b: q + u s
  s = (xp.roll(cb, -1, axis=-2) - cb)[..., None, :, :]
  len_r, len_s = xp.sqrt(xp.sum(r * r, -1)), xp.sqrt(xp.sum(s * s, -1))     # (..., 4, 4)
  den = _cross(r, s)
  parallel = xp.abs(den) <= par_tol * len_r * len_s
  safe = xp.where(parallel, 1.0, den)
  qp = q - p
  t = _cross(qp, s) / safe
  u = _cross(qp, r) / safe
  tol_t = eps / xp.maximum(len_r, 1e-12)
  tol_u = eps / xp.maximum(len_s, 1e-12)
  hit = ~parallel & (t >= -tol_t) & (t <= 1 + tol_t) & (u >= -tol_u) & (u <= 1 + tol_u)
  crossings = p + t[..., None] * r                                          # (..., 4, 4, 2)
  lead = crossings.shape[:-3]
  pts = xp.concatenate([ca, cb, crossings.reshape(lead + (16, 2))], -2)     # (..., 24, 2)
  mask = xp.concatenate([a_in_b, b_in_a, hit.reshape(lead + (16,))], -1)
  m = mask.astype(pts.dtype)
  count = xp.sum(m, -1)
  centre = xp.sum(pts * m[..., None], -2) / xp.maximum(count, 1.0)[..., None]
  rel = pts - centre[..., None, :]
  ang = xp.where(mask, xp.arctan2(rel[..., 1], rel[..., 0]), 10.0)           # masked last
  order = xp.argsort(ang, axis=-1)
  rel = xp.take_along_axis(rel, order[..., None], axis=-2)
  msort = xp.take_along_axis(mask, order, axis=-1)
  rel = xp.where(msort[..., None], rel, rel[..., :1, :])
  area = 0.5 * xp.sum(_cross(rel, xp.roll(rel, -1, axis=-2)), -1)
  return xp.where(count >= 3, xp.maximum(area, 0.0), 0.0)


def box_iou(boxes_a, boxes_b, eps: float | None = None):
  """IoU of corresponding rotated boxes: (..., 5) x (..., 5) broadcast together -> (...).

  Coordinates are taken relative to box a's centre, so that far-away boxes keep their
  float32 accuracy. Agrees with exact polygon clipping (shapely, tested) to ~1e-9 in float64
  and ~1e-5 in float32.

  Args:
    boxes_a, boxes_b: (..., 5) BOX_COLUMNS.
    eps: tolerance (metres) of the inside / on-edge tests (float rounding on shared corners
      and edges); default 1e-9 in float64, 1e-5 otherwise.
  Returns:
    (...) IoU in [0, 1]; 0 where the union has zero area.
  """
  xp, a, b, f64 = _arrays(boxes_a, boxes_b)
  if eps is None:
    eps = 1e-9 if f64 else 1e-5
  par_tol = 1e-12 if f64 else 1e-6
  origin = a[..., :2]
  ca = box_corners(a[..., :2] - origin, a[..., 2], a[..., 3], a[..., 4])
  cb = box_corners(b[..., :2] - origin, b[..., 2], b[..., 3], b[..., 4])
  inter = _intersection_area(ca, cb, eps, par_tol, xp)
  union = a[..., 3] * a[..., 4] + b[..., 3] * b[..., 4] - inter
  ok = union > 0
  return xp.clip(xp.where(ok, inter / xp.where(ok, union, 1.0), 0.0), 0.0, 1.0)


def box_iou_matrix(boxes_a, boxes_b):
  """IoU of every pair: (..., N, 5) x (..., M, 5) -> (..., N, M) (see :func:`box_iou`)."""
  return box_iou(boxes_a[..., :, None, :], boxes_b[..., None, :, :])
