"""Costs of K candidate ego trajectories against S forecast scene samples (jax, jittable).

The paper's planner minimises an expected cost over S = 50 samples of the other actors'
futures, measuring "safety and comfort"; its cost terms and weights are learned (PLT,
Sadat et al.) and not given. Ours are hand-weighted (`config.planning.weights`); each term
is a (K,) array, and the total is their weighted sum:

  collision   expected collision: the fraction of the S samples in which the ego box
              overlaps any valid actor box at any collision step (0 .. 1). Collision steps
              are every `collision_stride` fine steps (0.25 s by default); actor boxes
              between the 0.5 s waypoints are interpolated linearly, with the heading of
              the segment ending at the next waypoint. Overlap is an exact separating-axis
              test of the two rotated rectangles (`geometry.separating_gap`).
  collision_steps  the mean over samples of the fraction of collision steps in overlap
              (0 .. 1): grades candidates that all collide in some sample (a collision
              late in the horizon beats one at once), which expected collision alone ties.
  proximity   mean over samples of the sum over actors of the time-mean of
              relu(proximity_margin_m - gap)^2, m^2, where gap is the separation along the
              best separating axis (a lower bound of the box distance, negative when
              overlapping).
  lat_accel   mean over the fine steps of (v^2 curvature)^2, (m/s^2)^2.
  jerk        mean over the fine steps of |(longitudinal, lateral) jerk|^2, (m/s^3)^2.
  progress    minus the distance travelled along the path at the horizon, m (a reward).
  drivable    the fraction of footprint points (centre and 4 corners, every fine step)
              on cells that are not 'drivable'; points outside the raster count as
              drivable (unknown).
  red_light   1 if the ego's centre is at t on a cell with 'tl_red' and the candidate's
              centre enters an 'intersection' cell (not itself painted red) within the
              horizon, else 0 (`open_loop.scene_maps`). (The map is the state at t: open loop, a light
              turning green later is not known.)
  route       mean over the fine steps of relu(distance to the route polyline -
              route_tolerance_m), m; 0 without a route. The paper's candidate set is built
              "given the map and high-level route"; our route (`open_loop`) is the logged
              ego PATH extended straight beyond its end (geometry only, no timing).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ilvm_jax import geometry

COST_TERMS = ("collision", "collision_steps", "proximity", "lat_accel", "jerk", "progress", "drivable",
              "red_light", "route")


def interpolate_boxes(traj, yaw, xy0, substeps: int):
  """(numpy or jnp) Actor waypoints at 0.5 s -> positions and headings at `substeps` times per waypoint.

  Args:
    traj: (..., N, T, 2) waypoints; yaw: (..., N, T) headings at the waypoints.
    xy0: (N, 2) current centres (the segment before the first waypoint starts there).
    substeps: times per waypoint interval (1: the waypoints themselves).
  Returns:
    xy (..., N, T * substeps, 2) linearly interpolated, yaw (..., N, T * substeps): the
    heading of the waypoint ending each interval.
  """
  if substeps == 1:
    return traj, yaw
  xp = geometry.array_module(traj)
  prev = xp.concatenate([xp.broadcast_to(xy0[..., None, :], traj[..., :1, :].shape),
                         traj[..., :-1, :]], -2)
  f = (xp.arange(1, substeps + 1, dtype=traj.dtype) / substeps)[:, None]  # (U, 1)
  xy = prev[..., :, None, :] + (traj - prev)[..., :, None, :] * f  # (..., T, U, 2)
  shape = traj.shape[:-2] + (traj.shape[-2] * substeps,)
  return xy.reshape(shape + (2,)), xp.repeat(yaw, substeps, axis=-1)


def _lookup(layer, xy, grid):
  """Nearest-cell values of (nx, ny) `layer` at (..., 2) points and an inside mask."""
  length_m, width_m, cell_m = grid
  nx, ny = layer.shape
  i = jnp.floor((xy[..., 0] + length_m / 2) / cell_m).astype(jnp.int32)
  j = jnp.floor((xy[..., 1] + width_m / 2) / cell_m).astype(jnp.int32)
  inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
  v = layer[jnp.clip(i, 0, nx - 1), jnp.clip(j, 0, ny - 1)]
  return jnp.where(inside, v, 0.0), inside


def _route_distance(xy, route_xy, route_valid):
  """(..., 2) points -> (...) distance to the polyline of valid consecutive route points
  (a large constant when the route has no valid segment)."""
  a, b = route_xy[:-1], route_xy[1:]
  seg_ok = route_valid[:-1] & route_valid[1:]
  ab = b - a
  t = jnp.sum((xy[..., None, :] - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-9)
  p = a + jnp.clip(t, 0.0, 1.0)[..., None] * ab
  d = jnp.sqrt(jnp.sum((xy[..., None, :] - p) ** 2, -1) + 1e-12)
  return jnp.min(jnp.where(seg_ok, d, 1e6), -1)


def footprint_points(xy, yaw, length_m, width_m):
  """(..., 2), (...) -> (..., 5, 2): centre and the 4 corners of the ego box."""
  return jnp.concatenate([xy[..., None, :], geometry.box_corners(xy, yaw, length_m, width_m)],
                         -2)


@functools.partial(jax.jit, static_argnames=("grid", "collision_stride"))
def candidate_costs(cand, ego_size, actors, maps, route, weights, params, *, grid,
                    collision_stride: int):
  """Cost terms and total of K candidates (module docstring).

  Args:
    cand: dict of (K, Tf) arrays 'yaw_rad', 'lat_accel_mps2', 'jerk_mps3', 'progress_m' and
      'xy_m' (K, Tf, 2), fine steps t + dt * (1 .. Tf).
    ego_size: (2,) ego [length_m, width_m].
    actors: dict 'xy_m' (S, N, Tc, 2) and 'yaw_rad' (S, N, Tc) at the collision times
      (`interpolate_boxes`), 'size_m' (N, 2) [length, width], 'valid' (N,) bool.
    maps: dict 'drivable', 'intersection' (nx, ny) float and 'red' () bool (the ego starts
      on a red-light lane).
    route: dict 'xy_m' (R, 2), 'valid' (R,) bool (all False: no route cost).
    weights: dict term -> () weight (COST_TERMS).
    params: dict 'proximity_margin_m', 'route_tolerance_m' () floats.
    grid: static (length_m, width_m, cell_m) of the map raster.
    collision_stride: static, fine steps per collision step (Tf = Tc * stride).
  Returns:
    dict term -> (K,) float32 plus 'total' (K,).
  """
  xy, yaw = cand["xy_m"], cand["yaw_rad"]
  e_len, e_wid = ego_size[0], ego_size[1]
  # ---- collision / proximity over (K, S, N, Tc)
  exy = xy[:, collision_stride - 1::collision_stride]  # (K, Tc, 2)
  eyaw = yaw[:, collision_stride - 1::collision_stride]
  a_len, a_wid = actors["size_m"][:, 0], actors["size_m"][:, 1]

  e_cs = (jnp.cos(eyaw)[:, None], jnp.sin(eyaw)[:, None])  # (K, 1, Tc) each, once
  a_cos, a_sin = jnp.cos(actors["yaw_rad"]), jnp.sin(actors["yaw_rad"])  # (S, N, Tc)

  def per_sample(axy, acos, asin):  # (N, Tc, 2), (N, Tc) x 2 -> (K,) x 3
    gap = geometry.separating_gap(exy[:, None], None, e_len, e_wid, axy[None], None,
                                  a_len[None, :, None], a_wid[None, :, None], a_cs=e_cs,
                                  b_cs=(acos[None], asin[None]))  # (K, N, Tc)
    ok = actors["valid"][None, :, None]
    over = jnp.any((gap <= 1e-6) & ok, axis=1)  # (K, Tc)
    prox = jnp.where(ok, jax.nn.relu(params["proximity_margin_m"] - gap) ** 2, 0.0)
    return (jnp.any(over, -1).astype(jnp.float32), jnp.mean(over.astype(jnp.float32), -1),
            jnp.sum(jnp.mean(prox, -1), -1))

  hit, steps, prox = jax.lax.map(lambda z: per_sample(*z), (actors["xy_m"], a_cos, a_sin))
  terms = {"collision": jnp.mean(hit, 0), "collision_steps": jnp.mean(steps, 0),
           "proximity": jnp.mean(prox, 0)}
  # ---- comfort and progress
  terms["lat_accel"] = jnp.mean(cand["lat_accel_mps2"] ** 2, -1)
  terms["jerk"] = jnp.mean(cand["jerk_mps3"] ** 2, -1)
  terms["progress"] = -cand["progress_m"][:, -1]
  # ---- map
  pts = footprint_points(xy, yaw, e_len, e_wid)  # (K, Tf, 5, 2)
  drv, inside = _lookup(maps["drivable"], pts, grid)
  terms["drivable"] = jnp.mean(jnp.where(inside, drv < 0.5, False).astype(jnp.float32), (1, 2))
  inter, _ = _lookup(maps["intersection"], xy, grid)
  terms["red_light"] = jnp.where(maps["red"], jnp.any(inter > 0.5, -1), False).astype(jnp.float32)
  dist = _route_distance(xy, route["xy_m"], route["valid"])
  has_route = jnp.any(route["valid"][:-1] & route["valid"][1:])
  terms["route"] = jnp.where(
      has_route, jnp.mean(jax.nn.relu(dist - params["route_tolerance_m"]), -1), 0.0)
  terms["total"] = sum(weights[k] * terms[k] for k in COST_TERMS)
  return terms
