"""Cumulative hit rate (paper supplementary, "Sample Quality -- Cumulative Hit Rate").

    HitRate(t, eps) = 1 / (N S) sum_n sum_s Hit(n, s, t, eps),
    Hit = 1 if the actor's detection has IoU > 0.5 with its ground-truth box
          and ||y_n^{t,s} - y_GT,n^t||_2 < eps, else 0.

Our reading of N (the paper: "false positive and false negative detections always have error
higher than the threshold"): N counts every actor of the joint perception-and-prediction
problem, i.e. the true-positive detections (matched to a ground-truth box), the false
positive detections (no ground-truth box) and the false negatives (ground-truth boxes with
no detection): N = N_tp + N_fp + N_fn = (all ground-truth actors) + (false positives). Each
of them has S samples; FP and FN samples never hit. Hence the curve is monotone in eps,
starts at 0 (strict "<" at eps = 0) and is bounded by N_tp / N. The detector's operating
point (recall) decides N_fp and N_fn. eps sweeps 0 to 5 m; errors above 5 m are misses.

Per-scene counts (:func:`hit_rate_counts`) add up over a dataset; the rate is the sum of hits
over the sum of denominators. jax.numpy, jittable.
"""
from __future__ import annotations

import jax.numpy as jnp


def default_thresholds(max_m: float = 5.0, num: int = 51):
  """(num,) L2 thresholds eps from 0 to `max_m` metres (0.1 m apart by default)."""
  return jnp.linspace(0.0, max_m, num)


def hit_rate_counts(errors, num_fp, num_fn, thresholds, valid=None):
  """Hits and denominators of one scene (sum these over scenes).

  Args:
    errors: (S, N_tp, T) L2 errors of the true-positive actors' samples, metres
      (e.g. :func:`ilvm_jax.metrics.displacement.l2_errors` on the matched ground truth).
    num_fp: number of false-positive detections (scalar int).
    num_fn: number of unmatched ground-truth actors (scalar int).
    thresholds: (K,) eps values, metres.
    valid: optional (N_tp, T) mask of labelled waypoints; an unlabelled waypoint of a true
      positive is left out of numerator and denominator at that t.
  Returns:
    hits: (K, T) number of hitting samples; total: (T,) number of samples
    S * (N_tp valid at t + num_fp + num_fn).
  """
  errors = jnp.asarray(errors)
  num_s, num_tp, num_t = errors.shape
  m = (jnp.ones((num_tp, num_t), bool) if valid is None else jnp.asarray(valid, bool))
  thr = jnp.asarray(thresholds, errors.dtype)
  below = (errors[None] < thr[:, None, None, None]) & m[None, None]  # (K, S, N, T)
  hits = jnp.sum(below, (1, 2))
  total = num_s * (jnp.sum(m, 0) + num_fp + num_fn)
  return hits, total


def cumulative_hit_rate(errors, num_fp, num_fn, thresholds, valid=None):
  """Cumulative hit rate of one scene (or of pooled actors).

  Args: as :func:`hit_rate_counts`.
  Returns:
    (K, T) hit rate in [0, N_tp / N]; 0 where the denominator is 0.
  """
  hits, total = hit_rate_counts(errors, num_fp, num_fn, thresholds, valid)
  return jnp.where(total > 0, hits / jnp.maximum(total, 1), 0.0)


def reduce_hit_rate(counts):
  """[(hits (K, T), total (T,)), ...] over scenes -> (K, T) dataset hit rate."""
  hits = sum(jnp.asarray(h) for h, _ in counts)
  total = sum(jnp.asarray(t) for _, t in counts)
  return jnp.where(total > 0, hits / jnp.maximum(total, 1), 0.0)
