"""Detection metrics: greedy matching, precision-recall, average precision and the score
threshold of a recall operating point (paper supplementary "Detection": PR curves and mAP at
IoU 0.5 and 0.7; forecasting metrics on true positives at 90% recall).

Choices where the paper is silent:
- Matching: detections in decreasing score order; each takes the unmatched ground-truth box
  of highest rotated IoU, provided IoU > `iou_threshold` (strict, as the paper's hit-rate
  "IoU > 0.5"); otherwise it is a false positive. Exact IoU via shapely.
- AP: the VOC (2010+) all-point interpolated area under the PR curve: precision is made
  monotone from the right (p_interp(r) = max_{r' >= r} p(r')) and integrated over the recall
  steps. One class (vehicles) here, so mAP = AP.
- Ties in score are broken by the order of the input (stable sort).
Host-side numpy (variable numbers of detections per scene).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ilvm_jax.metrics.collision import box_iou_shapely


def match_detections(det_boxes, det_scores, det_valid, gt_boxes, gt_valid,
                     iou_threshold: float = 0.5):
  """Greedy score-ordered matching of one scene's detections to its ground truth.

  Args:
    det_boxes: (D, 5) [x_m, y_m, yaw_rad, length_m, width_m]. det_scores: (D,).
    det_valid: (D,) bool (padding False: never TP, never counted).
    gt_boxes: (G, 5). gt_valid: (G,) bool.
    iou_threshold: a match needs IoU > iou_threshold.
  Returns:
    is_tp: (D,) bool; matched_gt: (D,) int index into gt_boxes, -1 if none (and for
    invalid detections).
  """
  det_boxes = np.asarray(det_boxes, np.float64).reshape(-1, 5)
  gt_boxes = np.asarray(gt_boxes, np.float64).reshape(-1, 5)
  det_scores = np.asarray(det_scores, np.float64)
  det_valid = np.asarray(det_valid, bool)
  gt_valid = np.asarray(gt_valid, bool)
  num_d, num_g = det_boxes.shape[0], gt_boxes.shape[0]
  is_tp = np.zeros(num_d, bool)
  matched = np.full(num_d, -1, np.int64)
  if num_d == 0 or num_g == 0:
    return is_tp, matched
  iou = box_iou_shapely(det_boxes[:, None], gt_boxes[None])  # (D, G)
  iou = np.where(gt_valid[None], iou, -1.0)
  taken = np.zeros(num_g, bool)
  for d in np.argsort(-det_scores, kind="stable"):
    if not det_valid[d]:
      continue
    cand = np.where(taken, -1.0, iou[d])
    g = int(np.argmax(cand))
    if cand[g] > iou_threshold:
      is_tp[d], matched[d], taken[g] = True, g, True
  return is_tp, matched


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


def detection_ap(scenes: Sequence, iou_threshold: float = 0.5):
  """AP of detections accumulated over scenes.

  Args:
    scenes: list of ((det_boxes (D, 5), det_scores (D,), det_valid (D,)),
      (gt_boxes (G, 5), gt_valid (G,))) per scene; matching is within each scene.
    iou_threshold: e.g. 0.5 or 0.7.
  Returns:
    dict(ap, precision (D_all,), recall (D_all,), thresholds (D_all,), num_gt, num_det,
    scores (D_all,), is_tp (D_all,) in input order (for :func:`score_threshold_at_recall`)).
  """
  all_scores, all_tp, num_gt = [], [], 0
  for (det_boxes, det_scores, det_valid), (gt_boxes, gt_valid) in scenes:
    is_tp, _ = match_detections(det_boxes, det_scores, det_valid, gt_boxes, gt_valid,
                                iou_threshold)
    dv = np.asarray(det_valid, bool)
    all_scores.append(np.asarray(det_scores, np.float64)[dv])
    all_tp.append(is_tp[dv])
    num_gt += int(np.sum(np.asarray(gt_valid, bool)))
  scores = np.concatenate(all_scores) if all_scores else np.zeros(0)
  is_tp = np.concatenate(all_tp) if all_tp else np.zeros(0, bool)
  precision, recall, thresholds = precision_recall_curve(scores, is_tp, num_gt)
  return dict(ap=average_precision(scores, is_tp, num_gt), precision=precision, recall=recall,
              thresholds=thresholds, num_gt=num_gt, num_det=int(scores.size), scores=scores,
              is_tp=is_tp)
