"""Detection metrics: greedy matching, precision-recall, average precision and the score
threshold of a recall operating point (paper supplementary "Detection": PR curves and mAP at
IoU 0.5 and 0.7; forecasting metrics on true positives at 90% recall).

Choices where the paper is silent:
- Matching: detections in decreasing score order; each takes the unmatched ground-truth box
  of highest rotated IoU, provided IoU > `iou_threshold` (strict, as the paper's hit-rate
  "IoU > 0.5"); otherwise it is a false positive. Rotated IoU in float64
  (`geometry.box_iou`, equal to exact polygon clipping to ~1e-15).
- Ignored ground truth (`gt_ignore`: real actors that are not visible, `Actors.visible`):
  they take part in the matching like the others, but a detection that takes one is
  *ignored*, neither TP nor FP, and they do not count in num_gt. A detection of an invisible
  actor therefore changes neither precision nor recall (KITTI's DontCare, COCO's iscrowd).
- AP: the VOC (2010+) all-point interpolated area under the PR curve: precision is made
  monotone from the right (p_interp(r) = max_{r' >= r} p(r')) and integrated over the recall
  steps. One class (vehicles) here, so mAP = AP.
- AP by band (KITTI / Waymo breakdowns): ground truth outside the band becomes ignored (a
  detection that takes it is left out); a false positive (a detection that took no ground
  truth) is left out when its own attribute lies outside the band. Distance bands
  (`DISTANCE_BANDS_M`, Euclidean distance of the box centre from the ego-frame origin) use
  the detection's centre. Return-count bands (`RETURN_COUNT_BANDS`, the ground truth's
  `num_points_last`) have no detection-side attribute, so every false positive counts in
  every return-count band (as Waymo's LEVEL_1 / LEVEL_2 and KITTI's difficulties without a
  detection-side attribute): those APs are lower bounds. Bands are half-open [lo, hi).
- Ties in score are broken by the order of the input (stable sort).
Host-side numpy (variable numbers of detections per scene).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ilvm_jax.geometry import box_iou_matrix

# Half-open [lo, hi) bands; the data statistics (`ilvm_jax.data.stats`) use the same ones.
DISTANCE_BANDS_M = {"0-30m": (0.0, 30.0), "30-50m": (30.0, 50.0), ">50m": (50.0, math.inf)}
RETURN_COUNT_BANDS = {"1-4": (1, 5), "5-19": (5, 20), ">=20": (20, math.inf)}


def in_band(values, band) -> np.ndarray:
  """(...) bool: lo <= values < hi for band = (lo, hi)."""
  v = np.asarray(values, np.float64)
  return (v >= band[0]) & (v < band[1])


def match_detections(det_boxes, det_scores, det_valid, gt_boxes, gt_valid,
                     iou_threshold: float = 0.5, gt_ignore=None):
  """Greedy score-ordered matching of one scene's detections to its ground truth.

  Args:
    det_boxes: (D, 5) [x_m, y_m, yaw_rad, length_m, width_m]. det_scores: (D,).
    det_valid: (D,) bool (padding False: never TP, never counted).
    gt_boxes: (G, 5). gt_valid: (G,) bool, every real actor (matched over, ignored or not).
    iou_threshold: a match needs IoU > iou_threshold.
    gt_ignore: (G,) bool or None: real but ignored ground truth (e.g. valid & ~visible).
  Returns:
    is_tp: (D,) bool; matched_gt: (D,) int index of the ground truth a detection took (a
    true positive's, or an ignored detection's), -1 if none (and for invalid detections);
    is_ignored: (D,) bool, detections that took an ignored ground truth.
  """
  det_boxes = np.asarray(det_boxes, np.float64).reshape(-1, 5)
  gt_boxes = np.asarray(gt_boxes, np.float64).reshape(-1, 5)
  det_scores = np.asarray(det_scores, np.float64)
  det_valid = np.asarray(det_valid, bool)
  gt_valid = np.asarray(gt_valid, bool)
  num_d, num_g = det_boxes.shape[0], gt_boxes.shape[0]
  gt_ignore = (np.zeros(num_g, bool) if gt_ignore is None
               else np.asarray(gt_ignore, bool).reshape(num_g))
  is_tp = np.zeros(num_d, bool)
  is_ignored = np.zeros(num_d, bool)
  matched = np.full(num_d, -1, np.int64)
  if num_d == 0 or num_g == 0:
    return is_tp, matched, is_ignored
  iou = box_iou_matrix(det_boxes, gt_boxes)  # (D, G) float64
  iou = np.where(gt_valid[None], iou, -1.0)
  taken = np.zeros(num_g, bool)
  for d in np.argsort(-det_scores, kind="stable"):
    if not det_valid[d]:
      continue
    cand = np.where(taken, -1.0, iou[d])
    g = int(np.argmax(cand))
    if cand[g] > iou_threshold:
      matched[d], taken[g] = g, True
      is_ignored[d] = gt_ignore[g]
      is_tp[d] = not gt_ignore[g]
  return is_tp, matched, is_ignored


def precision_recall_curve(scores, is_tp, num_gt: int):
  """Precision and recall after each detection in decreasing score order.

  Args:
    scores: (D,) scores of (valid) detections, pooled over scenes. is_tp: (D,) bool.
    num_gt: number of ground-truth boxes (> 0).
  Returns:
    precision (D,), recall (D,), thresholds (D,): keeping the detections with score >=
    thresholds[k] gives precision[k], recall[k] (exactly so without ties).
  """
  if num_gt <= 0:
    raise ValueError(f"detection: num_gt must be > 0 to define recall, got {num_gt}")
  scores = np.asarray(scores, np.float64)
  order = np.argsort(-scores, kind="stable")
  tp = np.asarray(is_tp, bool)[order]
  ctp = np.cumsum(tp)
  precision = ctp / np.arange(1, len(tp) + 1)
  recall = ctp / num_gt
  return precision, recall, scores[order]


def average_precision(scores, is_tp, num_gt: int) -> float:
  """VOC all-point interpolated AP (see module docstring) in [0, 1]."""
  precision, recall, _ = precision_recall_curve(scores, is_tp, num_gt)
  mrec = np.concatenate([[0.0], recall, [1.0]])
  mpre = np.concatenate([[0.0], precision, [0.0]])
  mpre = np.maximum.accumulate(mpre[::-1])[::-1]
  step = np.nonzero(mrec[1:] != mrec[:-1])[0]
  return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


def score_threshold_at_recall(scores, is_tp, num_gt: int, target_recall: float):
  """The detector operating point: the highest score threshold whose recall >= target.

  Returns:
    (threshold, achieved_recall). Keep detections with score >= threshold. If the target is
    unreachable, the lowest score and the maximum recall are returned (check achieved_recall).
  """
  precision, recall, thr = precision_recall_curve(scores, is_tp, num_gt)
  del precision
  if thr.size == 0:
    return float("inf"), 0.0
  ok = np.nonzero(recall >= target_recall)[0]
  k = int(ok[0]) if ok.size else len(thr) - 1
  return float(thr[k]), float(recall[k])


def precision_recall_at(scores, is_tp, num_gt: int, threshold: float):
  """(precision, recall) of the detections with score >= threshold; precision is 0 when
  none is kept. scores, is_tp: (D,) as for `precision_recall_curve`."""
  keep = np.asarray(scores, np.float64) >= threshold
  tp = int(np.sum(np.asarray(is_tp, bool) & keep))
  kept = int(np.sum(keep))
  return (tp / kept if kept else 0.0), (tp / num_gt if num_gt > 0 else 0.0)


def _pool(scenes: Sequence, iou_threshold: float, gt_in_band=None, det_in_band=None):
  """Matches every scene; (scores (K,), is_tp (K,), num_gt, num_ignored) of the K valid
  detections kept on the curve (see `detection_ap`)."""
  all_scores, all_tp, num_gt, num_ignored = [], [], 0, 0
  for s, ((det_boxes, det_scores, det_valid), gt) in enumerate(scenes):
    gt_boxes, gt_valid = gt[0], np.asarray(gt[1], bool)
    ignore = (np.asarray(gt[2], bool) if len(gt) > 2 and gt[2] is not None
              else np.zeros_like(gt_valid))
    ignore = ignore & gt_valid
    if gt_in_band is not None:
      ignore = ignore | (gt_valid & ~np.asarray(gt_in_band[s], bool))
    is_tp, _, is_ign = match_detections(det_boxes, det_scores, det_valid, gt_boxes, gt_valid,
                                        iou_threshold, gt_ignore=ignore)
    dv = np.asarray(det_valid, bool)
    drop = is_ign.copy()
    if det_in_band is not None:
      drop |= ~is_tp & ~np.asarray(det_in_band[s], bool)
    keep = dv & ~drop
    all_scores.append(np.asarray(det_scores, np.float64)[keep])
    all_tp.append(is_tp[keep])
    num_gt += int(np.sum(gt_valid & ~ignore))
    num_ignored += int(np.sum(dv & drop))
  scores = np.concatenate(all_scores) if all_scores else np.zeros(0)
  is_tp = np.concatenate(all_tp) if all_tp else np.zeros(0, bool)
  return scores, is_tp, num_gt, num_ignored


def _result(scores, is_tp, num_gt, num_ignored) -> dict:
  if num_gt == 0:  # recall undefined (e.g. an empty band)
    empty = np.zeros(0)
    return dict(ap=None, precision=empty, recall=empty, thresholds=empty, num_gt=0,
                num_det=int(scores.size), num_ignored=num_ignored, scores=scores, is_tp=is_tp)
  precision, recall, thresholds = precision_recall_curve(scores, is_tp, num_gt)
  return dict(ap=average_precision(scores, is_tp, num_gt), precision=precision, recall=recall,
              thresholds=thresholds, num_gt=num_gt, num_det=int(scores.size),
              num_ignored=num_ignored, scores=scores, is_tp=is_tp)


def detection_ap(scenes: Sequence, iou_threshold: float = 0.5, gt_in_band=None,
                 det_in_band=None):
  """AP of detections accumulated over scenes.

  Args:
    scenes: list of ((det_boxes (D, 5), det_scores (D,), det_valid (D,)),
      (gt_boxes (G, 5), gt_valid (G,)[, gt_ignore (G,)])) per scene; matching is within each
      scene (see `match_detections`); detections that took an ignored ground truth are left
      out of the curve and ignored ground truth out of num_gt.
    iou_threshold: e.g. 0.5 or 0.7.
    gt_in_band: None or per scene (G,) bool: ground truth outside it is ignored as well.
    det_in_band: None or per scene (D,) bool: false positives outside it are left out.
  Returns:
    dict(ap, precision (K,), recall (K,), thresholds (K,), num_gt, num_det (K, detections on
    the curve), num_ignored (valid detections left out), scores (K,), is_tp (K,) in input
    order (for :func:`score_threshold_at_recall`)). Raises ValueError when num_gt is 0.
  """
  scores, is_tp, num_gt, num_ignored = _pool(scenes, iou_threshold, gt_in_band, det_in_band)
  if num_gt <= 0:
    raise ValueError(f"detection: num_gt must be > 0 to define recall, got {num_gt}")
  return _result(scores, is_tp, num_gt, num_ignored)


def ap_by_distance(scenes: Sequence, iou_threshold: float = 0.5,
                   bands: dict = DISTANCE_BANDS_M) -> dict:
  """`detection_ap` per distance band of the box centre from the ego (module docstring).

  Returns:
    {band name: detection_ap dict}; ap is None for a band without ground truth.
  """
  out = {}
  for name, band in bands.items():
    gt_in = [in_band(np.hypot(*np.asarray(g[0], np.float64).reshape(-1, 5)[:, :2].T), band)
             for _, g in scenes]
    det_in = [in_band(np.hypot(*np.asarray(d[0], np.float64).reshape(-1, 5)[:, :2].T), band)
              for d, _ in scenes]
    out[name] = _result(*_pool(scenes, iou_threshold, gt_in, det_in))
  return out


def ap_by_return_count(scenes: Sequence, gt_num_points: Sequence, iou_threshold: float = 0.5,
                       bands: dict = RETURN_COUNT_BANDS) -> dict:
  """`detection_ap` per band of the ground truth's LiDAR return count (module docstring).

  Args:
    scenes: as for `detection_ap`. gt_num_points: per scene (G,) returns in the latest sweep
      (`Actors.num_points_last`).
  Returns:
    {band name: detection_ap dict}; ap is None for a band without ground truth.
  """
  return {name: _result(*_pool(scenes, iou_threshold,
                               [in_band(p, band) for p in gt_num_points], None))
          for name, band in bands.items()}
