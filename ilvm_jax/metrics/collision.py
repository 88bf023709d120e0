"""The scene collision rate (SCR_T, paper "Scene Level Motion Forecasting Metrics").

SCR_T (paper): the fraction of actor trajectory samples whose future box overlaps (IoU >
eps_IOU) the box of another actor of the *same* scene sample at any of the first T waypoints.
The paper's formula sums over j > i only, which would count a colliding pair for the lower
index only; the text ("percentage of trajectory samples that collide with any other
trajectory") counts both actors of the pair, and so do we (symmetric, j != i).
Box sizes are those of the detections (constant over the future); future headings follow the
waypoints within a car's turning radius (:func:`future_headings`). Box geometry (the
separating-axis test, the rotated IoU, float64 on the host) is `ilvm_jax.geometry.boxes`.
"""
from __future__ import annotations

import numpy as np

from ilvm_jax import geometry

# --------------------------------------------------------------------------- headings


MIN_TURN_RADIUS_M = 5.0  # a passenger car's tightest turn, at the box centre


def future_headings(traj, xy0, yaw0, min_turn_radius_m: float = MIN_TURN_RADIUS_M):
  """Headings of future waypoints that a car could have driven: kinematically bounded.

  Each step d_t = waypoint_t - waypoint_{t-1} (waypoint_{-1} = the current centre `xy0`)
  turns the heading toward its direction (toward -d_t when d_t points backwards: a reversing
  car does not spin round), by at most |d_t| / `min_turn_radius_m` rad, as a vehicle cannot
  turn tighter than its minimum radius. So a parked car whose forecast jitters by centimetres
  keeps its detected heading, while a forecast that drives through a bend follows it.
  Plain finite differences (the earlier rule, up to a 5 cm hold) let a 0.2 m sideways
  jitter rotate a 5 m box by 90 degrees into its queued neighbours (docs/results.md,
  "Why the samples collide").

  Args:
    traj: (..., N, T, 2) waypoints in the ego frame, metres (e.g. (S, N, T, 2) samples).
    xy0: (N, 2) current centres, metres (broadcast against traj[..., 0, :]).
    yaw0: (N,) current headings, rad.
    min_turn_radius_m: the bound on turning; <= 0 follows every step's direction exactly
      (steps shorter than 1 mm keep the heading).
  Returns:
    (..., N, T) headings, rad (numpy or jax.numpy like `traj`).
  """
  xp = geometry.array_module(traj)
  traj = xp.asarray(traj)
  prev = xp.broadcast_to(xp.asarray(xy0, traj.dtype), traj[..., 0, :].shape)
  h = xp.broadcast_to(xp.asarray(yaw0, traj.dtype), traj.shape[:-2])
  out = []
  for t in range(traj.shape[-2]):
    d = traj[..., t, :] - prev
    ds = xp.sqrt(xp.sum(d * d, -1))
    diff = geometry.wrap_angle(xp.arctan2(d[..., 1], d[..., 0]) - h)
    diff = xp.where(xp.abs(diff) > np.pi / 2, geometry.wrap_angle(diff + np.pi), diff)
    if min_turn_radius_m > 0:
      lim = ds / min_turn_radius_m
      diff = xp.clip(diff, -lim, lim)
    h = h + xp.where(ds > 1e-3, diff, 0.0)
    out.append(h)
    prev = traj[..., t, :]
  return geometry.wrap_angle(xp.stack(out, -1))


# --------------------------------------------------------------------------- collisions


def first_collision_step(xy, yaw, length, width, box_valid, iou_eps: float = 1e-3):
  """Earliest waypoint at which each actor sample overlaps another actor of its sample.

  Pairs are pruned in three stages so that dense scenes stay cheap: centre distance below
  the sum of the half diagonals (numpy broadcasting), then the separating-axis test
  (`geometry.boxes_overlap`), then the rotated IoU (`geometry.box_iou`, float64) only on the
  overlapping pairs.

  Args:
    xy: (S, N, T, 2) box centres, metres. yaw: (S, N, T) rad.
    length, width: (N,) box size, metres (the detection's size, constant in time).
    box_valid: (S, N, T) bool; invalid boxes collide with nothing.
    iou_eps: a pair collides at t when IoU > iou_eps.
  Returns:
    (S, N) int: first colliding step in [0, T), or T where the sample never collides.
  """
  xy = np.asarray(xy, np.float64)
  yaw = np.asarray(yaw, np.float64)
  length = np.asarray(length, np.float64)
  width = np.asarray(width, np.float64)
  box_valid = np.asarray(box_valid, bool)
  num_s, num_n, num_t = yaw.shape
  first = np.full((num_s, num_n), num_t, np.int64)
  if num_n < 2:
    return first
  half_diag = 0.5 * np.sqrt(length ** 2 + width ** 2)  # (N,)
  # (S, T, N, N) centre-distance test in float32 with a 1 cm margin (a superset of the
  # overlapping pairs), upper triangle only.
  xy32 = np.moveaxis(xy, 2, 1).astype(np.float32)  # (S, T, N, 2)
  dx = xy32[..., :, None, 0] - xy32[..., None, :, 0]
  dy = xy32[..., :, None, 1] - xy32[..., None, :, 1]
  reach = (half_diag[:, None] + half_diag[None, :] + 0.01).astype(np.float32) ** 2
  v_t = np.moveaxis(box_valid, 2, 1)
  near = ((dx * dx + dy * dy) < reach) & v_t[..., :, None] & v_t[..., None, :]
  near &= np.triu(np.ones((num_n, num_n), bool), 1)
  s_idx, t_idx, i_idx, j_idx = np.nonzero(near)
  if s_idx.size == 0:
    return first
  ba = geometry.pack_boxes(xy[s_idx, i_idx, t_idx], yaw[s_idx, i_idx, t_idx], length[i_idx],
                           width[i_idx])
  bb = geometry.pack_boxes(xy[s_idx, j_idx, t_idx], yaw[s_idx, j_idx, t_idx], length[j_idx],
                           width[j_idx])
  overlap = geometry.boxes_overlap(ba, bb)
  iou = np.zeros(s_idx.shape, np.float64)
  if np.any(overlap):
    iou[overlap] = geometry.box_iou(ba[overlap], bb[overlap])
  hit = iou > iou_eps
  s_h, t_h, i_h, j_h = s_idx[hit], t_idx[hit], i_idx[hit], j_idx[hit]
  np.minimum.at(first, (s_h, i_h), t_h)
  np.minimum.at(first, (s_h, j_h), t_h)
  return first


def _actor_step_valid(valid, num_t):
  valid = np.asarray(valid, bool)
  if valid.ndim == 1:
    valid = np.broadcast_to(valid[:, None], (valid.shape[0], num_t))
  return valid


def _rate(first, step_valid, num_s, horizon_steps):
  """SCR within the first `horizon_steps` waypoints from first-collision steps."""
  num_t = step_valid.shape[-1]
  k = num_t if horizon_steps is None else int(horizon_steps)
  if not 1 <= k <= num_t:
    raise ValueError(f"collision: horizon_steps must be in [1, {num_t}], got {horizon_steps}")
  counted = np.any(step_valid[:, :k], -1)  # (N,)
  num_samples = int(np.sum(counted)) * num_s
  colliding = int(np.sum((first < k) & counted[None]))
  scr = colliding / num_samples if num_samples else 0.0
  return dict(scr=scr, num_colliding=colliding, num_actor_samples=num_samples)


def scene_collision_rate(traj, xy0, yaw0, length, width, valid, iou_eps: float = 1e-3,
                         horizon_steps: int | None = None,
                         min_turn_radius_m: float = MIN_TURN_RADIUS_M):
  """SCR_T of one scene's forecast samples.

  Args:
    traj: (S, N, T, 2) sampled waypoints in the ego frame, metres.
    xy0: (N, 2) current (detected) centres, metres. yaw0: (N,) current headings, rad.
    length, width: (N,) detected box sizes, metres.
    valid: (N,) actor mask or (N, T) waypoint mask; invalid actors / waypoints neither
      collide nor count.
    iou_eps: collision when IoU > iou_eps (config eval.collision_iou).
    horizon_steps: T of SCR_T: only the first `horizon_steps` waypoints; None = all
      (SCR_5s with 10 waypoints at 0.5 s).
    min_turn_radius_m: see :func:`future_headings`.
  Returns:
    dict(scr: fraction of valid actor samples that collide, num_colliding,
         num_actor_samples: S x number of actors valid within the horizon). A scene without
    valid actors gives scr 0 and weight 0.
  """
  traj = np.asarray(traj, np.float64)
  num_s, num_n, num_t, _ = traj.shape
  step_valid = _actor_step_valid(valid, num_t)
  if step_valid.shape != (num_n, num_t):
    raise ValueError(f"scene_collision_rate: valid has shape {np.shape(valid)}, expected "
                     f"({num_n},) or ({num_n}, {num_t})")
  yaw = future_headings(traj, np.asarray(xy0, np.float64), np.asarray(yaw0, np.float64),
                        min_turn_radius_m)
  first = first_collision_step(traj, yaw, length, width,
                               np.broadcast_to(step_valid, (num_s, num_n, num_t)), iou_eps)
  return _rate(first, step_valid, num_s, horizon_steps)


def collision_rate_by_horizon(traj, xy0, yaw0, length, width, valid, iou_eps: float = 1e-3,
                              min_turn_radius_m: float = MIN_TURN_RADIUS_M):
  """SCR_T for every horizon T = 1..num_steps at the cost of one evaluation.

  Returns:
    dict(scr: (T,) float, num_colliding: (T,) int, num_actor_samples: (T,) int).
  """
  traj = np.asarray(traj, np.float64)
  num_s, num_n, num_t, _ = traj.shape
  step_valid = _actor_step_valid(valid, num_t)
  yaw = future_headings(traj, np.asarray(xy0, np.float64), np.asarray(yaw0, np.float64),
                        min_turn_radius_m)
  first = first_collision_step(traj, yaw, length, width,
                               np.broadcast_to(step_valid, (num_s, num_n, num_t)), iou_eps)
  rows = [_rate(first, step_valid, num_s, k) for k in range(1, num_t + 1)]
  return {key: np.asarray([r[key] for r in rows]) for key in rows[0]}


def ground_truth_overlap_rate(gt, gt_yaw, length, width, valid, iou_eps: float = 1e-3,
                              horizon_steps: int | None = None):
  """The SCR of the ground-truth futures (S = 1, true headings): the reference row.

  Non-zero values come from label noise / box sizes (real traffic never overlaps) and bound
  what a perfect forecaster can reach.

  Args:
    gt: (N, T, 2) future centres, metres. gt_yaw: (N, T) future headings, rad.
    length, width: (N,) metres. valid: (N, T) or (N,) mask.
  Returns:
    dict as :func:`scene_collision_rate`.
  """
  gt = np.asarray(gt, np.float64)
  num_n, num_t, _ = gt.shape
  step_valid = _actor_step_valid(valid, num_t)
  first = first_collision_step(gt[None], np.asarray(gt_yaw, np.float64)[None], length, width,
                               step_valid[None], iou_eps)
  return _rate(first, step_valid, 1, horizon_steps)


def first_collisions(traj, xy0, yaw0, length, width, actor_valid, iou_eps: float,
                     chunk: int = 100):
  """First colliding waypoint of each actor sample, processed in chunks of samples.

  Args:
    traj: (S, N, T, 2) ego-frame waypoints. xy0 (N, 2), yaw0 (N,): current boxes;
    length, width (N,); actor_valid (N,) bool (others neither collide nor count).
  Returns:
    (S, N) int, T where the sample never collides (`first_collision_step`).
  """
  traj = np.asarray(traj, np.float64)
  num_s, num_n, num_t, _ = traj.shape
  out = []
  for s0 in range(0, num_s, max(1, int(chunk))):
    t = traj[s0:s0 + chunk]
    yaw = future_headings(t, np.asarray(xy0, np.float64),
                                    np.asarray(yaw0, np.float64))
    bv = np.broadcast_to(np.asarray(actor_valid, bool)[None, :, None], t.shape[:3])
    out.append(first_collision_step(t, yaw, length, width, bv, iou_eps))
  return np.concatenate(out, 0)


def collision_counts(first, actor_valid, num_t: int) -> dict:
  """(S, N) first-collision steps -> colliding counts for every horizon k = 1..T (T,) and
  the number of counted actor samples (S x valid actors)."""
  v = np.asarray(actor_valid, bool)
  colliding = np.asarray([int(np.sum((first < k) & v[None])) for k in range(1, num_t + 1)])
  return dict(colliding=colliding, samples=int(first.shape[0] * np.sum(v)))
