"""Detection evaluation against the visible actors: records, AP, the recall operating point.

Ground truth is the visible actors (`Actors.visible(data.min_points)`); real actors without
enough returns are ignored: a detection that takes one in the matching is neither a true
nor a false positive (`ilvm_jax.metrics.detection`). Used by `eval_lib.evaluate`, the
training loop's validation AP (`train_lib`) and the experiments' feature cache.
"""
from __future__ import annotations

import dataclasses
import sys

import numpy as np

from ilvm_jax import inference, metrics
from ilvm_jax.metrics import detection
from ilvm_jax.types import Boxes, ValidationError

# A detection matches a ground-truth box at IoU > 0.5 (the paper's forecasting protocol).
MATCH_IOU = 0.5


def gt_boxes(actors) -> np.ndarray:
  """(N, 5) float64 packed (`geometry.BOX_COLUMNS`) boxes at t of `types.Actors`."""
  return np.asarray(actors.boxes().packed(), np.float64)


def gt_record(actors, min_points: int):
  """(gt_boxes (N, 5), valid (N,), ignore (N,)) of a `metrics.detection_ap` record: every
  real actor is matched over; the real but invisible ones are ignored."""
  valid = np.asarray(actors.valid)
  return gt_boxes(actors), valid, valid & ~np.asarray(actors.visible(min_points))


def det_boxes(det: dict) -> np.ndarray:
  """(D, 5) float64 packed (`geometry.BOX_COLUMNS`) boxes of an `inference.perceive` dict."""
  return np.asarray(Boxes(det["xy_m"], det["yaw_rad"], det["length_m"], det["width_m"],
                          det["valid"]).packed(), np.float64)


def unbatch(det: dict) -> dict:
  return {k: np.asarray(v)[0] for k, v in det.items()}


@dataclasses.dataclass(frozen=True)
class SceneDetections:
  """One scene's detections above the operating threshold, matched to its visible actors.

  Attributes:
    det: the thresholded `inference.perceive` dict of the scene (D slots; `valid` marks the
      detections kept): xy_m (D, 2), yaw_rad, length_m, width_m, score (D,).
    boxes: (D, 5) float64 packed boxes (`geometry.BOX_COLUMNS`).
    tp: (D,) bool, matched to a visible actor at IoU > MATCH_IOU.
    matched: (D,) int, index of that actor in the scene's padded actors, -1 if none.
    ignored: (D,) bool, took an invisible (ignored) actor in the matching.
    num_fp: detections that are neither true positives nor ignored.
    num_fn: visible actors left unmatched.
  """
  det: dict
  boxes: np.ndarray
  tp: np.ndarray
  matched: np.ndarray
  ignored: np.ndarray
  num_fp: int
  num_fn: int


def detect_and_match(det_all: dict, actors, score_threshold: float,
                     min_points: int) -> SceneDetections:
  """Threshold one scene's detections (`det_all`: unbatched `perceive` dict, every score)
  and match them greedily by score to the scene's actors (`metrics.match_detections`)."""
  det = inference.apply_score_threshold(det_all, score_threshold)
  valid = det["valid"]
  gt, gt_valid, gt_ignore = gt_record(actors, min_points)
  boxes = det_boxes(det)
  tp, matched, ignored = metrics.match_detections(boxes, det["score"], valid, gt, gt_valid,
                                                  MATCH_IOU, gt_ignore=gt_ignore)
  return SceneDetections(det=det, boxes=boxes, tp=tp, matched=matched, ignored=ignored,
                         num_fp=int(np.sum(valid & ~tp & ~ignored)),
                         num_fn=int(np.sum(gt_valid & ~gt_ignore)) - int(np.sum(tp)))


def detection_records(model, params, config, data_dir: str, split: str, *,
                      max_scenes: int = -1, progress: bool = True) -> list:
  """`metrics.detection_ap` records (every detection, score >= 0; visible ground truth with
  the invisible actors ignored) of the first `max_scenes` (-1: all) scenes of a split.

  Raises:
    ValidationError naming the directory when the split has no scene.
  """
  from ilvm_jax.data import loader
  paths = loader.scenes_for_split(data_dir, split, config.data)
  if max_scenes >= 0:
    paths = paths[:max_scenes]
  ds = loader.SceneDataset(paths, config.data, 1, int(config.seed), shuffle=False)
  return dataset_records(model, params, ds, int(config.data.min_points), split,
                         progress=progress)[0]


def dataset_records(model, params, ds, min_points: int, name: str = "", *,
                    progress: bool = True) -> tuple[list, list]:
  """(records, return counts (N,) per scene) of every scene of a batch-1 `SceneDataset`."""
  from tqdm import tqdm
  records, points = [], []
  for i in tqdm(range(len(ds)), desc=f"detect ({name})", unit="scene",
                disable=not progress, file=sys.stderr, dynamic_ncols=True):
    scene = ds.scene(i)
    det, _ = inference.perceive(model, params, scene.lidar[None], scene.map[None])
    det = unbatch(det)
    records.append(((det_boxes(det), det["score"], det["valid"]),
                    gt_record(scene.actors, min_points)))
    points.append(np.asarray(scene.actors.num_points_last))
  return records, points


def detection_metrics(records, gt_num_points) -> tuple[dict, dict]:
  """The detection part of metrics.json: AP at IoU 0.5 / 0.7, the curve's highest recall
  (IoU 0.5), num_gt, AP and num_gt per distance and return-count band; and the curves
  ({'iou05', 'iou07'} -> detection_ap dict, 'bands' -> `band_aps` at IoU 0.5) for figures."""
  ap05, ap07 = detection_ap(records, 0.5), detection_ap(records, 0.7)
  bands = band_aps(records, gt_num_points)
  out = dict(num_gt=int(ap05["num_gt"]), **_summary(ap05, ap07),
             det_num_ignored_iou05=int(ap05["num_ignored"]),
             det_num_ignored_iou07=int(ap07["num_ignored"]))
  for kind, by_iou in bands.items():
    for iou, per_band in by_iou.items():
      out[f"det_ap_{iou}_by_{kind}"] = {b: r["ap"] for b, r in per_band.items()}
    out[f"det_num_gt_by_{kind}"] = {b: int(r["num_gt"]) for b, r in by_iou["iou05"].items()}
  curves = dict(iou05=ap05, iou07=ap07, bands={k: v["iou05"] for k, v in bands.items()})
  return out, curves


def _summary(ap05, ap07) -> dict:
  return dict(det_ap_iou05=float(ap05["ap"]), det_ap_iou07=float(ap07["ap"]),
              det_max_recall_iou05=float(ap05["recall"][-1]) if ap05["recall"].size else 0.0)


def detection_summary(records) -> dict:
  """AP at IoU 0.5 / 0.7 and the highest recall reached (IoU 0.5) of detection records."""
  return _summary(detection_ap(records, 0.5), detection_ap(records, 0.7))


def calibrate_threshold(model, params, config, progress: bool = True) -> dict:
  """The score threshold of the recall operating point on `eval.calibration_split`.

  Ground truth: the visible actors (see the module docstring).
  Returns:
    dict(score_threshold, recall_point_achieved, recall_point_precision (precision of the
    detections kept at the threshold), calibration_scenes, calibration_split).
  """
  e = config.eval
  split = e.calibration_split
  try:
    records = detection_records(model, params, config, config.data.data_dir, split,
                                progress=progress)
  except ValidationError as err:
    raise ValidationError(f"recall-point calibration on split {split!r} of data.data_dir "
                          f"(config key 'eval.calibration_split'; or set "
                          f"'eval.score_threshold' >= 0): {err}") from None
  return dict(threshold_at_recall(records, float(e.recall_point)),
              calibration_scenes=len(records), calibration_split=split)


def threshold_at_recall(records, recall_point: float) -> dict:
  """The score threshold of the recall operating point (IoU `MATCH_IOU`) of detection
  records: dict(score_threshold, recall_point_achieved, recall_point_precision)."""
  res = detection_ap(records, MATCH_IOU)
  if res["num_gt"] == 0:
    thr, achieved, precision = 0.0, 0.0, 0.0
  else:
    thr, achieved = metrics.score_threshold_at_recall(res["scores"], res["is_tp"],
                                                      res["num_gt"], recall_point)
    precision, _ = detection.precision_recall_at(res["scores"], res["is_tp"], res["num_gt"],
                                                 thr)
  return dict(score_threshold=float(thr), recall_point_achieved=float(achieved),
              recall_point_precision=float(precision))


def detection_ap(records, iou):
  """`metrics.detection_ap`, with AP 0 (not an error) when there is no visible actor."""
  num_gt = sum(int(np.sum(np.asarray(g[1]) & ~np.asarray(g[2]))) for _, g in records)
  if num_gt == 0:
    num_ignored = sum(int(np.sum(np.asarray(d[2]))) for d, _ in records)
    return dict(ap=0.0, precision=np.zeros(0), recall=np.zeros(0), thresholds=np.zeros(0),
                num_gt=0, num_det=0, num_ignored=num_ignored, scores=np.zeros(0),
                is_tp=np.zeros(0, bool))
  return metrics.detection_ap(records, iou)


def band_aps(records, gt_num_points) -> dict:
  """AP by distance band and by return-count band at IoU 0.5 and 0.7.

  Args:
    records: `metrics.detection_ap` records with the ignore mask (`gt_record`).
    gt_num_points: per record (G,) `Actors.num_points_last`.
  Returns:
    {"distance" | "return_count": {"iou05" | "iou07": {band: detection_ap dict}}}.
  """
  return {
      "distance": {f"iou{10 * iou:02.0f}": detection.ap_by_distance(records, iou)
                   for iou in (0.5, 0.7)},
      "return_count": {f"iou{10 * iou:02.0f}": detection.ap_by_return_count(
          records, gt_num_points, iou) for iou in (0.5, 0.7)}}
