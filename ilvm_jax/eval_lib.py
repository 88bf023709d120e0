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
import numpy as np

from ilvm_jax import checkpoints, inference
from ilvm_jax.eval_detection import (calibrate_threshold, dataset_records, det_boxes,
                                     detect_and_match, detection_metrics, gt_record,
                                     threshold_at_recall, unbatch)
from ilvm_jax.eval_rows import ROW_NAMES, reduce_rows, scene_rows
from ilvm_jax.types import ValidationError

TABLE_COLUMNS = ("scr_5s", "min_sade", "mean_sade", "min_sfde", "mean_sfde", "min_ade",
                 "min_fde")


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
  limit = int(e.max_scenes)
  if limit >= 0:
    paths = paths[:limit]
  if not paths:
    raise ValidationError(f"{data_dir}: field 'eval.max_scenes': no scene left to evaluate")
  return data_dir, paths


def batch_of_one(scene):
  """A host Scene as a batch of one (leading axis 1)."""
  return jax.tree.map(lambda a: np.asarray(a)[None], scene)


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
  tau = config.model.sample_temperature
  if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not 0 < tau < float("inf"):
    raise ValueError(f"config key 'model.sample_temperature' must be a number > 0, got {tau!r}")
  rho, ell = config.model.sample_correlation, config.model.sample_correlation_m
  if isinstance(rho, bool) or not isinstance(rho, (int, float)) or not 0 <= rho < 1:
    raise ValueError(f"config key 'model.sample_correlation' must be a number in [0, 1), got "
                     f"{rho!r}")
  if isinstance(ell, bool) or not isinstance(ell, (int, float)) or not ell > 0:
    raise ValueError(f"config key 'model.sample_correlation_m' must be a number > 0, got "
                     f"{ell!r}")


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
  use_gt = bool(e.use_gt_boxes)
  thr = score_threshold
  num_s = int(e.num_samples)
  chunk = int(config.model.sample_chunk)
  fan_s = int(e.fan_samples)
  num_fig = int(e.num_figures) if figure_paths is not None else 0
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
      n_fp, n_fn = 0, 0
    else:
      sd = detect_and_match(det_all, a, thr, min_points)
      xy, yaw, valid = sd.det["xy_m"], sd.det["yaw_rad"], sd.det["valid"]
      boxes, tp, matched, ignored = sd.boxes, sd.tp, sd.matched, sd.ignored
      n_fp, n_fn = sd.num_fp, sd.num_fn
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
  train_lib.setup_prng(config.train)
  e = config.eval
  if not os.path.isdir(checkpoints.checkpoint_dir(workdir)):
    raise FileNotFoundError(f"no checkpoint under {checkpoints.checkpoint_dir(workdir)} (train first: "
                            f"python train.py --workdir {workdir})")
  data_dir, paths = eval_paths(config)
  ds = loader.SceneDataset(paths, config.data, 1, int(config.seed), shuffle=False)
  model = build_model(config)
  first = ds.scene(0)
  params, step = checkpoints.restore_params(model, config, workdir, batch_of_one(first))
  variables = {"params": params}

  if bool(e.detection_only):
    return _evaluate_detection(model, variables, config, ds, step, data_dir, len(paths),
                               workdir, progress)
  use_gt = bool(e.use_gt_boxes)
  if use_gt:
    calib = dict(score_threshold=None, recall_point_achieved=None,
                 recall_point_precision=None, calibration_scenes=0, calibration_split=None)
  elif float(e.score_threshold) >= 0:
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
