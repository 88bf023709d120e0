"""Losses on decoded prior samples (ours; the paper trains the prior by the KL alone).

`ILVM.__call__(..., prior_samples=K)` decodes K prior samples with the decoder frozen, so
these terms train the prior and what it reads, never the decoder; `losses.ilvm_loss` adds
them inside the forecasting loss (train.prior_min_weight, train.collision_weight). Same
conventions as `ilvm_jax.losses`: pure, jittable, padding replaced before any arithmetic.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ilvm_jax import geometry
from ilvm_jax.losses import smooth_l1
from ilvm_jax.metrics import collision


def prior_best_of_k_loss(prior_traj, target, target_valid, actor_valid, *,
                         huber_delta: float):
  """Best of K decoded prior samples, scene by scene: what minSFDE scores, made a loss.

  The reconstruction (`forecast_loss`) trains the decoder on posterior latents only and the
  prior only through beta KL(q || p), so nothing checks what the prior's own samples decode
  to. This is the Huber error of each scene sample (summed over its valid actors and steps,
  as the reconstruction's) at the sample with the least error, per valid actor: each
  scene's truth must be near one of the K samples the prior draws.

  Args:
    prior_traj: (B, K, N, T, 2) decoded prior samples, actor frame, metres.
    target: (B, N, T, 2); target_valid: (B, N, T) bool; actor_valid: (B, N) bool.
    huber_delta: Huber threshold, metres.
  Returns:
    () the summed best-sample error per valid actor; 0 without actors.
  """
  actor_valid = jnp.asarray(actor_valid, bool)
  mask = (jnp.asarray(target_valid, bool) & actor_valid[..., None])[:, None, ..., None]
  err = jnp.where(mask, smooth_l1(jnp.where(mask, prior_traj - target[:, None], 0.0),
                                  huber_delta), 0.0)
  per_scene = jnp.sum(err, (-1, -2, -3))                       # (B, K)
  return jnp.sum(jnp.min(per_scene, -1)) / jnp.maximum(jnp.sum(actor_valid), 1)


def scene_collision_loss(traj_ego, xy_m, yaw_rad, length_m, width_m, valid, gt_xy_m,
                         gt_yaw_rad, gt_valid):
  """Overlap of the boxes of one decoded scene sample: what SCR counts, made a loss.

  For every pair of actors (i != j) and future step t, relu(-gap) with gap the
  separating-axis gap of their boxes (`geometry.separating_gap`; < 0 where they overlap, its
  magnitude the penetration along the best axis). Box headings follow the waypoints within a
  car's turning radius (`metrics.collision.future_headings`, as SCR; no gradient through
  them). Only pairs whose labelled futures are both known and apart at t count, so the loss
  never pushes apart what the ground truth itself overlaps.

  Args:
    traj_ego: (B, N, T, 2) decoded waypoints (a prior sample), ego frame, metres.
    xy_m: (B, N, 2), yaw_rad: (B, N) boxes at t (the graph's); length_m, width_m: (B, N).
    valid: (B, N) bool, actors in the loss.
    gt_xy_m: (B, N, T, 2), gt_yaw_rad: (B, N, T) labelled future boxes, ego frame;
      gt_valid: (B, N, T) bool.
  Returns:
    () the sum over pairs and steps of the overlap depth (m), per valid actor (each
    colliding pair counts for both actors); 0 without actors.
  """
  valid = jnp.asarray(valid, bool)
  gt_valid = jnp.asarray(gt_valid, bool) & valid[..., None]
  sane = lambda a, m: jnp.where(m, a, 0.0)
  traj = sane(traj_ego, valid[..., None, None])
  xy0, yaw0 = sane(xy_m, valid[..., None]), sane(yaw_rad, valid)
  size = [sane(jnp.maximum(a, 0.1), valid)[..., None] for a in (length_m, width_m)]
  yaw = jax.lax.stop_gradient(collision.future_headings(traj, xy0, yaw0))

  def gaps(p, h):   # (B, N, T, 2), (B, N, T) -> (B, N, N, T)
    return geometry.separating_gap(p[:, :, None], h[:, :, None], size[0][:, :, None],
                                   size[1][:, :, None], p[:, None], h[:, None],
                                   size[0][:, None], size[1][:, None])

  n = valid.shape[-1]
  pair = gt_valid[:, :, None] & gt_valid[:, None] & ~jnp.eye(n, dtype=bool)[None, :, :, None]
  gt_apart = gaps(sane(gt_xy_m, gt_valid[..., None]), sane(gt_yaw_rad, gt_valid)) > 0.0
  depth = jnp.where(pair & gt_apart, jax.nn.relu(-gaps(traj, yaw)), 0.0)
  return jnp.sum(depth) / jnp.maximum(jnp.sum(valid), 1)
