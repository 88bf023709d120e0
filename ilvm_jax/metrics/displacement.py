"""Scene-level and actor-level displacement errors (paper "Scene Level Motion Forecasting
Metrics"), and the reduction of per-scene metric dicts over a dataset.

A *scene sample* s is one joint future of all N actors of a scene. For one scene:

    SADE_s = mean over valid actors n and valid waypoints t of ||y_{n,s}^t - y_{n,GT}^t||_2
    minSADE = min_s SADE_s,    meanSADE = mean_s SADE_s
    SFDE_s, minSFDE, meanSFDE: the same at the final waypoint (5 s), over actors whose final
    waypoint is valid.

Errors are Euclidean distances in metres: the paper's formula shows a squared norm but its
tables report metres. The actor-level minADE / minFDE (the contrast the paper argues against)
take the best sample per actor independently.

All per-scene functions are pure jax.numpy (jittable, fixed shapes, masks); a scene without
valid actors returns 0 with count 0, never NaN.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import jax.numpy as jnp
import numpy as np


def _step_valid(valid, num_n, num_t):
  """(N,) or (N, T) mask -> (N, T) float mask."""
  valid = jnp.asarray(valid)
  if valid.ndim == 1:
    valid = jnp.broadcast_to(valid[:, None], (num_n, num_t))
  if valid.shape != (num_n, num_t):
    raise ValueError(f"displacement: valid has shape {valid.shape}, expected ({num_n},) or "
                     f"({num_n}, {num_t})")
  return valid.astype(jnp.float32)


def _safe_div(num, den):
  return jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)


def l2_errors(pred, gt):
  """(S, N, T, 2) samples, (N, T, 2) ground truth -> (S, N, T) Euclidean errors, metres."""
  d = jnp.asarray(pred) - jnp.asarray(gt)[None]
  return jnp.sqrt(jnp.sum(d * d, -1))


def scene_displacement_errors(pred, gt, valid):
  """minSADE / meanSADE / minSFDE / meanSFDE of ONE scene.

  Args:
    pred: (S, N, T, 2) scene samples, metres (any frame shared with gt).
    gt: (N, T, 2) ground-truth futures, metres.
    valid: (N,) actor mask or (N, T) waypoint mask (padding and missing labels False).
  Returns:
    dict of scalars: min_sade, mean_sade, min_sfde, mean_sfde (metres);
    num_actors (actors with any valid waypoint: the weight of the SADE terms) and
    num_final_actors (actors with a valid final waypoint: the weight of the SFDE terms).
  """
  err = l2_errors(pred, gt)  # (S, N, T)
  _, num_n, num_t = err.shape
  m = _step_valid(valid, num_n, num_t)
  sade = _safe_div(jnp.sum(err * m, (1, 2)), jnp.sum(m))  # (S,)
  mf = m[:, -1]
  sfde = _safe_div(jnp.sum(err[:, :, -1] * mf, 1), jnp.sum(mf))  # (S,)
  return dict(
      min_sade=jnp.min(sade), mean_sade=jnp.mean(sade),
      min_sfde=jnp.min(sfde), mean_sfde=jnp.mean(sfde),
      num_actors=jnp.sum(jnp.any(m > 0, -1)), num_final_actors=jnp.sum(mf > 0))


def actor_displacement_errors(pred, gt, valid):
  """Actor-level minADE / minFDE (best sample per actor independently) of one scene.

  ADE_{n,s} = mean over the valid waypoints of actor n; minADE = mean over valid actors of
  min_s ADE_{n,s}; minFDE likewise at the final waypoint (actors with it valid).

  Args: as :func:`scene_displacement_errors`.
  Returns:
    dict(min_ade, min_fde, num_actors, num_final_actors). Always min_ade <= min_sade.
  """
  err = l2_errors(pred, gt)
  _, num_n, num_t = err.shape
  m = _step_valid(valid, num_n, num_t)
  ade = _safe_div(jnp.sum(err * m, -1), jnp.sum(m, -1))  # (S, N)
  has = jnp.sum(m, -1) > 0
  mf = m[:, -1]
  return dict(
      min_ade=_safe_div(jnp.sum(jnp.min(ade, 0) * has), jnp.sum(has)),
      min_fde=_safe_div(jnp.sum(jnp.min(err[:, :, -1], 0) * mf), jnp.sum(mf)),
      num_actors=jnp.sum(has), num_final_actors=jnp.sum(mf > 0))


# Weight of each per-scene metric in :func:`reduce_scenes` (every metric of this package).
WEIGHT_KEYS = {
    # displacement.py
    "min_sade": "num_actors", "mean_sade": "num_actors",
    "min_sfde": "num_final_actors", "mean_sfde": "num_final_actors",
    "min_ade": "num_actors", "min_fde": "num_final_actors",
    # collision.py
    "scr": "num_actor_samples",
    # track_errors.py
    "min_along_sade": "num_actors", "mean_along_sade": "num_actors",
    "min_cross_sade": "num_actors", "mean_cross_sade": "num_actors",
    "min_along_sfde": "num_final_actors", "mean_along_sfde": "num_final_actors",
    "min_cross_sfde": "num_final_actors", "mean_cross_sfde": "num_final_actors",
    "along_per_step": "num_actors_per_step", "cross_per_step": "num_actors_per_step",
}


def reduce_scenes(scene_metrics: Sequence[Mapping], weight_keys: Mapping | None = None):
  """Dataset value of per-scene metric dicts.

  Weighting (our choice; the paper gives per-actor averages without saying how scenes are
  pooled): each scene's value is weighted by its number of valid actors (its `num_*` count:
  actors for SADE, actors with a valid final waypoint for SFDE, actor samples for SCR), so
  the result is a per-actor average over the dataset, as if all actors were pooled. For
  min-over-samples metrics the min is still taken per scene. A scene with weight 0
  contributes nothing; if every weight is 0 the value is 0.

  Args:
    scene_metrics: list of dicts returned by the per-scene functions of this package (keys
      may be mixed, e.g. displacement and collision dicts merged).
    weight_keys: optional {metric: count key} overriding / extending :data:`WEIGHT_KEYS`.
  Returns:
    dict: each metric -> weighted mean (float or array for per-step curves); each `num_*`
    count -> its sum over scenes.
  """
  if not scene_metrics:
    raise ValueError("reduce_scenes: empty list of scene metrics")
  table = dict(WEIGHT_KEYS)
  table.update(weight_keys or {})
  out = {}
  for key in scene_metrics[0]:
    vals = [np.asarray(m[key], np.float64) for m in scene_metrics]
    if key.startswith("num_"):
      total = np.sum(vals, 0)
      out[key] = int(total) if total.ndim == 0 else total
      continue
    if key not in table:
      raise ValueError(f"reduce_scenes: no weight known for metric '{key}'; pass "
                       f"weight_keys={{'{key}': 'num_...'}}")
    w = np.stack([np.asarray(m[table[key]], np.float64) for m in scene_metrics])
    v = np.stack(vals)
    den = np.sum(w, 0)
    num = np.sum(v * w, 0)
    res = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    out[key] = float(res) if res.ndim == 0 else res
  return out
