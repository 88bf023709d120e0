"""Along-track / cross-track breakdown of the displacement error (paper supplementary,
"Sample Quality -- Breakdown").

The error of each predicted waypoint, e = y_{n,s}^t - y_{n,GT}^t, is projected on the
ground-truth trajectory's heading at that waypoint (along-track, longitudinal) and on its
left normal (cross-track, lateral), so along^2 + cross^2 = ||e||^2 exactly.

Scene-level reductions mirror SADE / SFDE: per scene sample the mean absolute along (cross)
error over valid actors and waypoints (final waypoint for SFDE). Our reading of "min": the
breakdown of minSADE / minSFDE, i.e. the along and cross errors *of the scene sample selected
by minSADE* (resp. minSFDE), not an independent min of each component; "mean" averages over
all samples. Pure jax.numpy, jittable.
"""
from __future__ import annotations

import jax.numpy as jnp

from ilvm_jax.metrics import collision
from ilvm_jax.metrics.displacement import _safe_div, _step_valid, l2_errors


def ground_truth_headings(gt, xy0, yaw0):
  """(N, T, 2) future, (N, 2) current centre, (N,) yaw -> (N, T) headings, rad, from the
  waypoints (:func:`ilvm_jax.metrics.collision.future_headings`). Prefer the labelled
  future yaw when the data has it."""
  return collision.future_headings(jnp.asarray(gt), xy0, yaw0)


def along_cross_errors(pred, gt, gt_heading):
  """Signed along-track and cross-track errors.

  Args:
    pred: (S, N, T, 2) samples, metres. gt: (N, T, 2) metres.
    gt_heading: (N, T) heading of the ground-truth trajectory at each waypoint, rad.
  Returns:
    along, cross: (S, N, T) metres; along > 0 is ahead of the true position, cross > 0 to its
    left.
  """
  e = jnp.asarray(pred) - jnp.asarray(gt)[None]
  c, s = jnp.cos(gt_heading)[None], jnp.sin(gt_heading)[None]
  along = c * e[..., 0] + s * e[..., 1]
  cross = -s * e[..., 0] + c * e[..., 1]
  return along, cross


def track_error_breakdown(pred, gt, gt_heading, valid):
  """Along / cross breakdown of one scene's SADE and SFDE.

  Args:
    pred: (S, N, T, 2), gt: (N, T, 2) metres; gt_heading: (N, T) rad;
    valid: (N,) or (N, T) mask.
  Returns:
    dict: min_along_sade, mean_along_sade, min_cross_sade, mean_cross_sade,
      min_along_sfde, mean_along_sfde, min_cross_sfde, mean_cross_sfde (metres, mean absolute
      values; "min" = of the minSADE / minSFDE sample); along_per_step, cross_per_step (T,):
      mean absolute error at each waypoint over samples and valid actors; counts num_actors,
      num_final_actors, num_actors_per_step (T,) (the weights for
      :func:`ilvm_jax.metrics.displacement.reduce_scenes`).
  """
  along, cross = along_cross_errors(pred, gt, gt_heading)
  err = l2_errors(pred, gt)
  _, num_n, num_t = err.shape
  m = _step_valid(valid, num_n, num_t)
  den = jnp.sum(m)
  mf = m[:, -1]
  den_f = jnp.sum(mf)

  def per_sample(x):
    return _safe_div(jnp.sum(jnp.abs(x) * m, (1, 2)), den)

  def per_sample_final(x):
    return _safe_div(jnp.sum(jnp.abs(x[:, :, -1]) * mf, 1), den_f)

  best = jnp.argmin(per_sample(err))
  best_f = jnp.argmin(per_sample_final(err))
  out = {}
  for name, x in (("along", along), ("cross", cross)):
    a, f = per_sample(x), per_sample_final(x)
    out[f"min_{name}_sade"] = a[best]
    out[f"mean_{name}_sade"] = jnp.mean(a)
    out[f"min_{name}_sfde"] = f[best_f]
    out[f"mean_{name}_sfde"] = jnp.mean(f)
    n_t = jnp.sum(m, 0)  # (T,)
    out[f"{name}_per_step"] = _safe_div(jnp.mean(jnp.sum(jnp.abs(x) * m, 1), 0), n_t)
  out["num_actors"] = jnp.sum(jnp.any(m > 0, -1))
  out["num_final_actors"] = jnp.sum(mf > 0)
  out["num_actors_per_step"] = jnp.sum(m, 0)
  return out
