"""Per-scene metric rows of an evaluation and their reduction over a split.

Rows (`ROW_NAMES`): the model's samples, and the reference rows `ground_truth` (the labels
as a single-sample forecast) and `constant_velocity` (`kinematics.constant_velocity` from
the detected centre), all scored on the same true-positive actors (`eval_lib` docstring:
the protocol and the choices where the paper is silent).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax import kinematics, metrics
from ilvm_jax.metrics import collision

ROW_NAMES = ("ilvm", "ground_truth", "constant_velocity")


@jax.jit
def _forecast_scene_metrics(pred, gt, mask, gt_heading, num_fp, num_fn, thresholds):
  """Jitted per-scene displacement, actor-level, track and hit-rate metrics (fixed shapes).

  pred (S, D, T, 2), gt (D, T, 2), mask (D, T) bool (TP and labelled), gt_heading (D, T).
  """
  out = dict(metrics.scene_displacement_errors(pred, gt, mask))
  out.update(metrics.actor_displacement_errors(pred, gt, mask))
  out.update(metrics.track_error_breakdown(pred, gt, gt_heading, mask))
  hits, total = metrics.hit_rate_counts(metrics.l2_errors(pred, gt), num_fp, num_fn,
                                        thresholds, valid=mask)
  return out, hits, total


def _gt_collision_counts(gt, gt_yaw, length, width, mask, iou_eps):
  num_t = gt.shape[1]
  first = collision.first_collision_step(gt[None], gt_yaw[None], length, width, mask[None],
                                         iou_eps)
  # An actor counts when any of its waypoints is labelled (as metrics.collision._rate).
  return collision.collision_counts(first, np.any(mask, -1), num_t)


def scene_rows(pred, boxes, tp, matched, actors, config, num_fp: int, num_fn: int) -> dict:
  """All rows' per-scene metrics of one scene.

  Args:
    pred: (S, D, T, 2) model samples (ego frame) for the D forecast boxes.
    boxes: (D, 5) forecast boxes [x, y, yaw, length, width] (detections, or GT in oracle
      mode). tp: (D,) bool; matched: (D,) index into the scene's actors (-1 if none).
    actors: the scene's padded `Actors` (numpy). num_fp, num_fn: detection errors.
  Returns:
    {row: (scene metric dict, hit counts (K, T), totals (T,), collision counts dict)}.
  """
  e, d = config.eval, config.data
  num_t = int(d.num_future)
  idx = np.where(tp, matched, 0)
  fut_valid = np.asarray(actors.future_valid)[idx] & tp[:, None]
  gt = np.where(fut_valid[..., None], np.asarray(actors.future_xy_m)[idx], 0.0)
  gt_yaw = np.where(fut_valid, np.asarray(actors.future_yaw_rad)[idx], 0.0)
  thresholds = metrics.default_thresholds()
  xy0, yaw0, length, width = boxes[:, :2], boxes[:, 2], boxes[:, 3], boxes[:, 4]
  iou_eps = float(e.collision_iou)
  chunk = int(e.scr_chunk)

  vel, _ = kinematics.last_step_velocity(np.asarray(actors.past_xy_m)[idx],
                                         np.asarray(actors.past_valid)[idx] & tp[:, None],
                                         float(d.sim.step_s))
  cv = kinematics.constant_velocity(xy0, vel, float(d.future_dt_s), num_t)[None]
  forecasts = {"ilvm": np.asarray(pred, np.float64), "ground_truth": gt[None],
               "constant_velocity": cv}
  rows = {}
  for name, p in forecasts.items():
    out, hits, total = _forecast_scene_metrics(
        jnp.asarray(p, jnp.float32), jnp.asarray(gt, jnp.float32), jnp.asarray(fut_valid),
        jnp.asarray(gt_yaw, jnp.float32), num_fp, num_fn, thresholds)
    out = {k: np.asarray(v) for k, v in out.items()}
    if name == "ground_truth":
      gl = np.asarray(actors.length_m)[idx]
      gw = np.asarray(actors.width_m)[idx]
      coll = _gt_collision_counts(gt, gt_yaw, gl, gw, fut_valid, iou_eps)
    else:
      first = collision.first_collisions(p, xy0, yaw0, length, width, tp, iou_eps, chunk)
      coll = collision.collision_counts(first, tp, num_t)
    rows[name] = (out, np.asarray(hits), np.asarray(total), coll)
  return rows


def reduce_rows(per_scene: list[dict], config) -> dict:
  """Dataset values of every row from the `scene_rows` dicts of all scenes."""
  d = config.data
  num_t = int(d.num_future)
  horizon_s = num_t * float(d.future_dt_s)
  thresholds = np.asarray(metrics.default_thresholds(), np.float64)
  out = {}
  for name in ROW_NAMES:
    scene_dicts = [r[name][0] for r in per_scene]
    red = metrics.reduce_scenes(scene_dicts)
    hits = np.sum([r[name][1] for r in per_scene], 0)
    total = np.sum([r[name][2] for r in per_scene], 0)
    hit_rate = np.where(total > 0, hits / np.maximum(total, 1), 0.0)
    colliding = np.sum([r[name][3]["colliding"] for r in per_scene], 0)
    samples = int(np.sum([r[name][3]["samples"] for r in per_scene]))
    scr = colliding / samples if samples else np.zeros(num_t)
    row = {k: (float(v) if np.ndim(v) == 0 else np.asarray(v).tolist())
           for k, v in red.items() if not k.startswith("num_")}
    row[f"scr_{horizon_s:g}s"] = 100.0 * float(scr[-1])
    row["scr_percent_by_horizon"] = (100.0 * np.asarray(scr, np.float64)).tolist()
    row["scr_num_colliding"] = int(colliding[-1])
    row["scr_num_actor_samples"] = samples
    row["hit_rate"] = dict(
        thresholds_m=thresholds.tolist(),
        horizons_s=(float(d.future_dt_s) * np.arange(1, num_t + 1)).tolist(),
        rate=hit_rate.tolist())  # (K thresholds, T horizons)
    row["num_actors"] = int(red.get("num_actors", 0))
    # Undefined without true positives: null, not a misleading 0 m / 0 %.
    undefined = [k for k in red if not k.startswith("num_")] if not row["num_actors"] else []
    if not samples:
      undefined += [f"scr_{horizon_s:g}s", "scr_percent_by_horizon"]
    for k in undefined:
      row[k] = None
    out[name] = row
  return out
