"""Evaluation of a trained ILVM on a split: detection, scene-level forecasting metrics,
reference rows, metrics.json and figures.

    metrics = evaluate(config, workdir)     # WORKDIR/eval/metrics.json + PNGs

Pipeline (paper "Experimental Evaluation" and supplementary)
------------------------------------------------------------
1. Restore the latest checkpoint of WORKDIR/checkpoints and check its parameter shapes
   against the config (`check_params_match`).
2. Operating point: run the detector on the `eval.calibration_split` (default "val") split of
   `data.data_dir`, pool scores and true-positive flags (IoU > 0.5) over its scenes and take
   the highest score threshold reaching `eval.recall_point` (paper: 90%). When the detector
   cannot reach it (an undertrained model), the lowest score is used (every detection kept)
   and metrics.json reports the recall actually achieved, `recall_point_achieved`, and the
   precision there, `recall_point_precision`.
   `eval.score_threshold >= 0` skips the calibration and uses that threshold.
3. For every scene of the evaluated split: detections (NMS at `model.nms_iou`, score >=
   threshold), greedy matching to ground truth at IoU > 0.5, actor features pooled at the
   DETECTED boxes, S = `eval.num_samples` scene samples from the prior, ego frame.
   `eval.use_gt_boxes=True` is an oracle mode: forecasts from the visible ground-truth
   boxes, every one a true positive (the forecaster measured without detection errors);
   metrics.json names the mode ("detections" | "gt_boxes").
   Detection AP at IoU 0.5 / 0.7 over all scenes, and per distance band and return-count
   band (`metrics.detection.ap_by_distance` / `ap_by_return_count`).
4. Metrics on the true-positive actors against the matched ground-truth futures (masked by
   the label's future_valid): minSADE / meanSADE / minSFDE / meanSFDE, actor-level minADE /
   minFDE, along / cross-track breakdown, cumulative hit rate (0-5 m, per horizon; false
   positives and false negatives always miss, ignored detections are left out), SCR_T.

Choices where the paper is silent
---------------------------------
* Visibility: detection ground truth (matching, recall, AP, num_gt, num_fn) is the visible
  actors, `Actors.visible(data.min_points)`; the real actors without enough LiDAR returns are
  ignored: a detection that takes one in the matching is neither TP nor FP
  (`metrics.detection`), is not forecast-scored and is counted apart (`num_ignored`).
* SCR is computed among the true-positive actors of a scene sample (the actors the
  forecasting metrics are defined on): a TP sample collides when its box (detected size,
  heading by finite differences of the waypoints) overlaps another TP's box of the same
  sample with rotated IoU > `eval.collision_iou` at any waypoint up to T. Leaving out false
  positives keeps duplicate detections of one vehicle from counting as collisions.
* Reductions: scene metrics weighted by each scene's number of TP actors
  (`ilvm_jax.metrics.reduce_scenes`); SCR and hit rate are pooled counts.
* Reference rows on the same TP actors: `ground_truth` (the labels as a single-sample
  forecast: displacement 0, SCR = the labels' own overlap rate with the ground-truth sizes and
  headings) and `constant_velocity` (a deterministic S = 1 forecast: from the DETECTED centre,
  the matched actor's last ground-truth past displacement
  (past_xy_m[-1] - past_xy_m[-2]) / data.sim.step_s extrapolated; 0 velocity when either past
  step is missing; headings by finite differences, detected sizes). It uses the ground-truth
  past, which the model never sees: it is a kinematic reference, not a competitor.
* SCR for large S: the IoU of the last stage is the vectorised float64 closed form
  (`geometry.box_iou`) and samples are processed in chunks of `eval.scr_chunk`, so
  S = 1000 x N = 64 stays in memory.
  Nothing is subsampled.
* Without any true-positive actor (e.g. an undertrained detector) the forecasting metrics are
  undefined and written as null (the table prints n/a); the hit rate is then all misses.
* Figures use the first `eval.fan_samples` (50) samples of each figure scene (drawn
  separately when S is smaller); the two most distinct samples are the pair with the
  largest mean Euclidean distance over the forecast actors and waypoints, among them.
"""
from __future__ import annotations

import json
import math
import os
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax import checkpoints, inference, kinematics, metrics
from ilvm_jax.eval_detection import (MATCH_IOU, calibrate_threshold, dataset_records,
                                     det_boxes, detection_metrics, gt_record,
                                     threshold_at_recall, unbatch)
from ilvm_jax.metrics import collision
from ilvm_jax.types import ValidationError

ROW_NAMES = ("ilvm", "ground_truth", "constant_velocity")
TABLE_COLUMNS = ("scr_5s", "min_sade", "mean_sade", "min_sfde", "mean_sfde", "min_ade",
                 "min_fde")


class CheckpointMismatchError(ValueError):
  """The checkpoint's parameter tree differs from the one the config builds."""


# ------------------------------------------------------------------------------ checkpoint


def _path_str(path) -> str:
  return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)


def _shapes(tree) -> dict[str, tuple]:
  leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
  return {_path_str(p): tuple(np.shape(v)) for p, v in leaves}


def check_params_match(expected, restored, source: str = "checkpoint") -> None:
  """Raises CheckpointMismatchError naming the first parameter whose presence or shape
  differs between `expected` (e.g. the abstract tree of `model.init`) and `restored`."""
  want, got = _shapes(expected), _shapes(restored)
  for path in list(want) + [p for p in got if p not in want]:
    if path not in got:
      msg = f"parameter '{path}' {want[path]} of the config is missing from it"
    elif path not in want:
      msg = f"it has parameter '{path}' {got[path]} that the config does not build"
    elif want[path] != got[path]:
      msg = (f"parameter '{path}' has shape {got[path]} in the checkpoint but "
             f"{want[path]} for the config")
    else:
      continue
    raise CheckpointMismatchError(
        f"{source}: the checkpoint's parameter shapes differ from the config: {msg}; "
        "evaluate with the config (config.model / config.data) the model was trained with")


def checkpoint_dir(workdir: str) -> str:
  return os.path.join(os.path.abspath(workdir), "checkpoints")


def restore_params(model, config, workdir: str, example_batch):
  """The latest checkpoint's params, checked against `model.init` on `example_batch`.

  Raises:
    FileNotFoundError naming WORKDIR/checkpoints when there is no checkpoint;
    CheckpointMismatchError when its parameter shapes differ from the config's.
  Returns:
    (params pytree of jax arrays, step).
  """
  ckpt = checkpoint_dir(workdir)
  if not os.path.isdir(ckpt):
    raise FileNotFoundError(f"no checkpoint under {ckpt} (train first: python train.py "
                            f"--workdir {workdir})")
  mngr = checkpoints.manager(workdir, config.train)
  step = mngr.latest_step()
  mngr.close()
  if step is None:
    raise FileNotFoundError(f"no checkpoint under {ckpt} (the directory holds no step)")
  params = checkpoints.load_params(workdir, config.train, step)
  key = jax.random.PRNGKey(0)
  abstract = jax.eval_shape(lambda b: model.init({"params": key, "latent": key}, b),
                            example_batch)["params"]
  check_params_match(abstract, params, source=f"{ckpt} step {step}")
  return jax.tree.map(jnp.asarray, params), int(step)


# ------------------------------------------------------------------------------ data


def eval_paths(config) -> tuple[str, list[str]]:
  """(directory, scene paths) evaluated: `eval.split` of `eval.data_dir` (empty: the
  `data.data_dir` dataset); `eval.split = "all"` takes every scene of the directory.
  At most `eval.max_scenes` (>= 0) scenes.
  Raises ValidationError naming the directory when it holds no scene (or the split none)."""
  from ilvm_jax.data import loader
  e = config.eval
  data_dir = e.data_dir or config.data.data_dir
  if e.split == "all":
    paths = loader.list_scenes(data_dir)
  else:
    paths = loader.scenes_for_split(data_dir, e.split, config.data)
  limit = int(e.get("max_scenes", -1))
  if limit >= 0:
    paths = paths[:limit]
  if not paths:
    raise ValidationError(f"{data_dir}: field 'eval.max_scenes': no scene left to evaluate")
  return data_dir, paths


def _batch1(scene):
  return jax.tree.map(lambda a: np.asarray(a)[None], scene)


# ------------------------------------------------------------------------------ metrics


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


def first_collisions(traj, xy0, yaw0, length, width, actor_valid, iou_eps: float,
                     chunk: int = 100):
  """First colliding waypoint of each actor sample, processed in chunks of samples.

  Args:
    traj: (S, N, T, 2) ego-frame waypoints. xy0 (N, 2), yaw0 (N,): current boxes;
    length, width (N,); actor_valid (N,) bool (others neither collide nor count).
  Returns:
    (S, N) int, T where the sample never collides (`collision.first_collision_step`).
  """
  traj = np.asarray(traj, np.float64)
  num_s, num_n, num_t, _ = traj.shape
  out = []
  for s0 in range(0, num_s, max(1, int(chunk))):
    t = traj[s0:s0 + chunk]
    yaw = collision.future_headings(t, np.asarray(xy0, np.float64),
                                    np.asarray(yaw0, np.float64))
    bv = np.broadcast_to(np.asarray(actor_valid, bool)[None, :, None], t.shape[:3])
    out.append(collision.first_collision_step(t, yaw, length, width, bv, iou_eps))
  return np.concatenate(out, 0)


def collision_counts(first, actor_valid, num_t: int) -> dict:
  """(S, N) first-collision steps -> colliding counts for every horizon k = 1..T (T,) and
  the number of counted actor samples (S x valid actors)."""
  v = np.asarray(actor_valid, bool)
  colliding = np.asarray([int(np.sum((first < k) & v[None])) for k in range(1, num_t + 1)])
  return dict(colliding=colliding, samples=int(first.shape[0] * np.sum(v)))


def _gt_collision_counts(gt, gt_yaw, length, width, mask, iou_eps):
  num_t = gt.shape[1]
  first = collision.first_collision_step(gt[None], gt_yaw[None], length, width, mask[None],
                                         iou_eps)
  # An actor counts when any of its waypoints is labelled (as metrics.collision._rate).
  return collision_counts(first, np.any(mask, -1), num_t)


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
  chunk = int(e.get("scr_chunk", 100))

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
      first = first_collisions(p, xy0, yaw0, length, width, tp, iou_eps, chunk)
      coll = collision_counts(first, tp, num_t)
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


# ------------------------------------------------------------------------------ figures


def most_distinct_pair(samples, valid) -> tuple[int, int]:
  """The two samples with the largest mean pairwise Euclidean distance (paper supp.).

  samples: (S, N, T, 2); valid: (N,) actors averaged over. Returns (a, b), a < b; (0, 0)
  when S < 2.
  """
  s = np.asarray(samples, np.float64)[:, np.asarray(valid, bool)]
  if s.shape[0] < 2 or s.shape[1] == 0:
    return 0, min(1, s.shape[0] - 1)
  dist = np.sqrt(np.sum((s[:, None] - s[None]) ** 2, -1)).mean((-1, -2))  # (S, S)
  a, b = np.unravel_index(np.argmax(np.triu(dist, 1)), dist.shape)
  return int(min(a, b)), int(max(a, b))


# ------------------------------------------------------------------------------ main


def validate_eval_config(config) -> None:
  e = config.eval
  s = e.num_samples
  if not isinstance(s, int) or isinstance(s, bool) or s < 1:
    raise ValueError(f"config key 'eval.num_samples' must be an int >= 1, got {s!r}")
  if not 0 < float(e.recall_point) <= 1:
    raise ValueError(f"config key 'eval.recall_point' must be in (0, 1], got {e.recall_point}")
  if e.split not in ("train", "val", "test", "all"):
    raise ValueError(f"config key 'eval.split' {e.split!r}, want train | val | test | all")
  if int(config.model.sample_chunk) < 0:
    raise ValueError("config key 'model.sample_chunk' must be >= 1, or 0 for auto")


def format_table(result: dict) -> str:
  """The rows of `result['rows']` as a fixed-width text table."""
  cols = [c for c in TABLE_COLUMNS if c in result["rows"]["ilvm"]]
  head = f"{'row':<18}" + "".join(f"{c + (' %' if c.startswith('scr') else ' m'):>12}"
                                  for c in cols)
  lines = [head, "-" * len(head)]
  for name in ROW_NAMES:
    r = result["rows"][name]
    lines.append(f"{name:<18}" + "".join(f"{r[c]:>12.3f}" if r[c] is not None
                                         else f"{'n/a':>12}" for c in cols))
  lines.append(
      f"mode={result['mode']} scenes={result['num_scenes']} samples={result['num_samples']} "
      f"tp_actors={result['num_tp_actors']} fp={result['num_fp']} fn={result['num_fn']} "
      f"ignored={result['num_ignored']} (min_points {result['min_points']}) "
      f"det AP@0.5={result['det_ap_iou05']:.3f} AP@0.7={result['det_ap_iou07']:.3f} "
      f"recall {result['recall_point']:.2f} (achieved {result['recall_point_achieved']}, "
      f"precision {result['recall_point_precision']})")
  return "\n".join(lines)


def forecast_scenes(model, variables, config, ds, score_threshold, base_key, *,
                    progress: bool = False, figure_paths=None) -> dict:
  """Detect, match, pool and sample every scene of `ds` (the loop of `evaluate`).

  Args:
    ds: a batch-1 `SceneDataset`. score_threshold: the detection threshold (unused with
      eval.use_gt_boxes, which forecasts the visible ground-truth boxes instead).
    base_key: scene i samples with fold_in(base_key, i) (eval.num_samples samples).
    figure_paths: the scene paths, to keep the first eval.num_figures scenes for figures
      (None: no figures).
  Returns:
    dict(det_records, det_points (the return counts of each scene's actors), per_scene
    (`scene_rows` of each scene), figures (figure scene dicts), counts (num_tp, num_fp,
    num_fn, num_ignored, num_ignored_gt)).
  """
  from tqdm import tqdm
  e = config.eval
  use_gt = bool(e.get("use_gt_boxes", False))
  thr = score_threshold
  num_s = int(e.num_samples)
  chunk = int(config.model.sample_chunk)
  fan_s = int(e.get("fan_samples", 50))
  num_fig = int(e.get("num_figures", 3)) if figure_paths is not None else 0
  min_points = int(config.data.min_points)
  det_records, det_points, per_scene, fig_scenes = [], [], [], []
  num_tp = num_fp = num_fn = num_ignored = num_ignored_gt = 0
  for i in tqdm(range(len(ds)), desc=f"evaluate ({e.split}, S={num_s})", unit="scene",
                disable=not progress, file=sys.stderr, dynamic_ncols=True):
    scene = ds.scene(i)
    a = scene.actors
    gt_boxes, gt_valid, gt_ignore = gt_record(a, min_points)
    visible = gt_valid & ~gt_ignore
    lidar, map_ = scene.lidar[None], scene.map[None]
    det_all, feats = inference.perceive(model, variables, lidar, map_)
    det_all = unbatch(det_all)
    det_records.append(((det_boxes(det_all), det_all["score"], det_all["valid"]),
                        (gt_boxes, gt_valid, gt_ignore)))
    det_points.append(np.asarray(a.num_points_last))
    if use_gt:
      xy, yaw, valid = np.asarray(a.xy_m), np.asarray(a.yaw_rad), visible
      boxes = gt_boxes
      tp, matched = visible.copy(), np.where(visible, np.arange(visible.size), -1)
      ignored = np.zeros_like(visible)
    else:
      det = inference.apply_score_threshold(det_all, thr)
      xy, yaw, valid = det["xy_m"], det["yaw_rad"], det["valid"]
      boxes = det_boxes(det)
      tp, matched, ignored = metrics.match_detections(boxes, det["score"], valid, gt_boxes,
                                                      gt_valid, MATCH_IOU, gt_ignore=gt_ignore)
    n_fp = int(np.sum(valid & ~tp & ~ignored))  # real false positives only
    n_fn = int(np.sum(visible)) - int(np.sum(tp))
    num_tp, num_fp, num_fn = num_tp + int(np.sum(tp)), num_fp + n_fp, num_fn + n_fn
    num_ignored += int(np.sum(valid & ignored))
    num_ignored_gt += int(np.sum(gt_ignore))
    key = jax.random.fold_in(base_key, i)
    x = inference.pool_actor_features(model, variables, feats, xy[None], yaw[None],
                                      valid[None])
    pred = np.asarray(inference.sample_ego_trajectories(
        model, variables, x, xy[None], yaw[None], valid[None], key, num_s, chunk))[:, 0]
    per_scene.append(scene_rows(pred, boxes, tp, matched, a, config, n_fp, n_fn))
    if len(fig_scenes) < num_fig and np.any(valid):
      if num_s >= fan_s:
        fan = pred[:fan_s]
      else:
        fan = np.asarray(inference.sample_ego_trajectories(
            model, variables, x, xy[None], yaw[None], valid[None],
            jax.random.fold_in(key, 1), fan_s, chunk))[:, 0]
      fig_scenes.append(dict(path=figure_paths[i], lidar=np.asarray(scene.lidar),
                             map=np.asarray(scene.map), boxes=boxes, valid=valid, tp=tp,
                             ignored=ignored,
                             gt_boxes=gt_boxes, gt_valid=gt_valid,
                             gt_future=np.asarray(a.future_xy_m),
                             gt_future_valid=np.asarray(a.future_valid), fan=fan,
                             pair=most_distinct_pair(fan, valid)))

  counts = dict(num_tp=num_tp, num_fp=num_fp, num_fn=num_fn, num_ignored=num_ignored,
                num_ignored_gt=num_ignored_gt)
  return dict(det_records=det_records, det_points=det_points, per_scene=per_scene,
              figures=fig_scenes, counts=counts)


def evaluate(config, workdir: str, progress: bool = True) -> dict:
  """Evaluates the latest checkpoint of `workdir` (see module docstring).

  Writes WORKDIR/eval/metrics.json and the figures (WORKDIR/eval/*.png), prints the table.
  Returns:
    The metrics.json dict.
  Raises:
    FileNotFoundError (no checkpoint), ValidationError (no scenes), CheckpointMismatchError.
  """
  from ilvm_jax import train_lib, viz
  from ilvm_jax.data import loader
  from ilvm_jax.model.ilvm import build_model

  validate_eval_config(config)
  train_lib.setup_compilation_cache(config.train.get("compilation_cache_dir", ""))
  train_lib.setup_prng(config.train)
  e = config.eval
  if not os.path.isdir(checkpoint_dir(workdir)):
    raise FileNotFoundError(f"no checkpoint under {checkpoint_dir(workdir)} (train first: "
                            f"python train.py --workdir {workdir})")
  data_dir, paths = eval_paths(config)
  ds = loader.SceneDataset(paths, config.data, 1, int(config.seed), shuffle=False)
  model = build_model(config)
  first = ds.scene(0)
  params, step = restore_params(model, config, workdir, _batch1(first))
  variables = {"params": params}

  if bool(e.detection_only):
    return _evaluate_detection(model, variables, config, ds, step, data_dir, len(paths),
                               workdir, progress)
  use_gt = bool(e.get("use_gt_boxes", False))
  if use_gt:
    calib = dict(score_threshold=None, recall_point_achieved=None,
                 recall_point_precision=None, calibration_scenes=0, calibration_split=None)
  elif float(e.get("score_threshold", -1.0)) >= 0:
    calib = dict(score_threshold=float(e.score_threshold), recall_point_achieved=None,
                 recall_point_precision=None, calibration_scenes=0, calibration_split=None)
  else:
    calib = calibrate_threshold(model, variables, config, progress)
  thr = calib["score_threshold"]
  if thr is not None and not math.isfinite(thr):  # no detection at all in calibration
    calib["score_threshold"] = None

  run = forecast_scenes(model, variables, config, ds, thr,
                        jax.random.PRNGKey(int(config.seed) + 2), progress=progress,
                        figure_paths=paths)
  det_records, det_points, per_scene = run["det_records"], run["det_points"], run["per_scene"]
  fig_scenes, c = run["figures"], run["counts"]
  num_tp, num_fp, num_fn = c["num_tp"], c["num_fp"], c["num_fn"]
  num_ignored, num_ignored_gt = c["num_ignored"], c["num_ignored_gt"]
  num_s = int(e.num_samples)
  det_metrics, curves = detection_metrics(det_records, det_points)
  rows = reduce_rows(per_scene, config)
  result: dict[str, Any] = dict(rows["ilvm"])
  result.pop("hit_rate")
  kept = num_tp + num_fp
  result.update(
      mode="gt_boxes" if use_gt else "detections", checkpoint_step=step, data_dir=data_dir,
      split=e.split, num_scenes=len(paths), num_samples=num_s, num_tp_actors=num_tp,
      num_fp=num_fp, num_fn=num_fn, num_ignored=num_ignored,
      num_ignored_gt=num_ignored_gt, min_points=int(config.data.min_points), **det_metrics,
      det_precision=num_tp / kept if kept else None,
      det_recall=num_tp / (num_tp + num_fn) if num_tp + num_fn else None,
      recall_point=float(e.recall_point), **calib, rows=rows,
      hit_rate=rows["ilvm"]["hit_rate"])
  out_dir = os.path.join(workdir, "eval")
  os.makedirs(out_dir, exist_ok=True)
  result["figures"] = viz.write_figures(out_dir, fig_scenes, curves["iou05"], curves["iou07"],
                                        result, config, band_curves=curves["bands"])
  with open(os.path.join(out_dir, "metrics.json"), "w") as f:
    json.dump(result, f, indent=1, default=json_default)
  print(format_table(result), flush=True)
  return result


def _evaluate_detection(model, variables, config, ds, step, data_dir, num_scenes, workdir,
                        progress) -> dict:
  """`eval.detection_only`: detection metrics of the split and its own recall point, no
  forecasting (minutes less); WORKDIR/eval/metrics.json, one printed line."""
  e = config.eval
  records, points = dataset_records(model, variables, ds, int(config.data.min_points), e.split,
                                    progress=progress)
  result, _ = detection_metrics(records, points)
  result.update(mode="detection_only", checkpoint_step=step, data_dir=data_dir, split=e.split,
                num_scenes=num_scenes, min_points=int(config.data.min_points),
                recall_point=float(e.recall_point),
                **threshold_at_recall(records, float(e.recall_point)))
  out_dir = os.path.join(workdir, "eval")
  os.makedirs(out_dir, exist_ok=True)
  with open(os.path.join(out_dir, "metrics.json"), "w") as f:
    json.dump(result, f, indent=1, default=json_default)
  print(f"{e.split}: {num_scenes} scenes, {result['num_gt']} visible vehicles, "
        f"AP@0.5 {result['det_ap_iou05']:.4f}, AP@0.7 {result['det_ap_iou07']:.4f}, "
        f"highest recall {result['det_max_recall_iou05']:.4f}; at the {e.recall_point} "
        f"recall point (this split): recall {result['recall_point_achieved']:.4f}, "
        f"precision {result['recall_point_precision']:.4f}", flush=True)
  return result


def json_default(o):
  """The `default` of json.dump for the project's results: numpy scalars and arrays as
  python values."""
  if isinstance(o, np.generic):
    return o.item()
  if isinstance(o, np.ndarray):
    return o.tolist()
  if isinstance(o, float) and not math.isfinite(o):
    return None
  raise TypeError(f"not JSON serialisable: {type(o)}")
