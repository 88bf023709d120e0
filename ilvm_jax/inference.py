"""Inference: LiDAR + map -> detections -> actor features at the DETECTED boxes -> prior ->
S scene latents -> decoded trajectories in the ego frame (paper Sec. 3, Alg. 2).

    det, feats = perceive(model, params, lidar, map, score_threshold=0.0)
    x = pool_actor_features(model, params, feats, det["xy_m"], det["yaw_rad"], det["valid"])
    traj = sample_ego_trajectories(model, params, x, det["xy_m"], det["yaw_rad"],
                                   det["valid"], rng, num_samples, chunk)   # (S, B, D, T, 2)

or, in one call, `forecast_detections(model, params, lidar, map, xy_m, yaw_rad, valid, rng,
num_samples, chunk)`.

The backbone runs once per scene however large S is: `perceive` returns the feature map,
RoI features are pooled from it, and only the prior / decoder see the S latent samples
(chunked vmap, `ilvm_jax.model.ilvm.sample_scenes`, peak memory set by `chunk`).

Score threshold and NMS: greedy NMS keeps a box iff no kept box of higher score overlaps
it, so the detections kept at a threshold `thr` are exactly the prefix (scores sorted in
decreasing order) with score >= thr of the detections kept at any lower threshold.
`perceive(..., score_threshold=0.0)` therefore gives every detection needed for the PR
curve, and `apply_score_threshold` the detections at the recall operating point, without
running the network twice (up to `model.max_detections`, a cap applied in both cases).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax.model import detection as det_lib
from ilvm_jax.model import refine as refine_lib
from ilvm_jax.model.ilvm import ILVM
from ilvm_jax.model.sampling import sample_scenes
from ilvm_jax.model.latent import actor_to_ego


def _backbone_and_head(module: ILVM, lidar, map):  # noqa: A002
  feats, (logits, box) = module.perceive(lidar, map)
  return feats, logits, box


def _refine(module: ILVM, lidar, xy_m, yaw_rad, valid):
  return module.refine(lidar, xy_m, yaw_rad, valid)


def _pool(module: ILVM, feats, xy_m, yaw_rad, valid):
  return module.pool(feats, xy_m, yaw_rad, valid)


@functools.partial(jax.jit, static_argnames=("model",))
def perceive(model: ILVM, params, lidar, map, score_threshold=0.0):  # noqa: A002
  """Backbone, detection head, box decoding, score threshold and rotated NMS.

  Args:
    model: the ILVM module (static). params: {'params': ...}.
    lidar: (B, nx, ny, C_lidar), map: (B, nx, ny, C_map) BEV rasters.
    score_threshold: keep detections with sigmoid score >= this (a traced scalar, so
      changing it does not recompile).
  Returns:
    det: dict of xy_m (B, D, 2), yaw_rad (B, D), length_m, width_m, score (B, D), valid
      (B, D) bool, D = model.max_detections, sorted by decreasing score (NMS at
      model.nms_iou; with model.det_flip_tta the head's outputs are the mean of the scene's
      and its mirror image's, `detection.merge_mirrored`); with model.box_refine the kept
      boxes re-placed by the refiner (`refine.apply_refinement`; with model.box_refine_size
      also resized), the scores unchanged;
    feats: what `pool_actor_features` reads (`model.ilvm.PerceptionFeatures`).
  """
  m = model.model_config
  feats, logits, box = model.apply(params, lidar, map, method=_backbone_and_head)
  if bool(m.det_flip_tta):
    _, logits_f, box_f = model.apply(params, *det_lib.mirror_inputs(lidar, map),
                                     method=_backbone_and_head)
    logits, box = det_lib.merge_mirrored(logits, box, logits_f, box_f)
  det = det_lib.detect(logits, box, model.detection_grid(), max_detections=int(m.max_detections),
                       nms_iou=float(m.nms_iou), score_threshold=score_threshold,
                       vote_iou=float(m.det_vote_iou))
  if model.box_refine:
    out = model.apply(params, lidar, det["xy_m"], det["yaw_rad"], det["valid"], method=_refine)
    xy, yaw, length, width = refine_lib.apply_refinement(
        det["xy_m"], det["yaw_rad"], det["length_m"], det["width_m"], out,
        size=bool(m.box_refine_size))
    v = det["valid"]
    det = dict(det, xy_m=jnp.where(v[..., None], xy, det["xy_m"]),
               yaw_rad=jnp.where(v, yaw, det["yaw_rad"]),
               length_m=jnp.where(v, length, det["length_m"]),
               width_m=jnp.where(v, width, det["width_m"]))
  return det, feats


@functools.partial(jax.jit, static_argnames=("model",))
def pool_actor_features(model: ILVM, params, feats, xy_m, yaw_rad, valid):
  """Rotated RoI Align + actor CNN at given boxes: (B, N, actor_feature_dim), 0 if invalid.

  Args:
    feats: PerceptionFeatures from `perceive`. xy_m (B, N, 2), yaw_rad (B, N): boxes (ego
      frame), e.g. detections; valid (B, N) bool.
  """
  valid = jnp.asarray(valid, bool)
  xy = jnp.where(valid[..., None], jnp.asarray(xy_m, jnp.float32), 0.0)
  yaw = jnp.where(valid, jnp.asarray(yaw_rad, jnp.float32), 0.0)
  return model.apply(params, feats, xy, yaw, valid, method=_pool)


def sample_ego_trajectories(model: ILVM, params, x, xy_m, yaw_rad, valid, rng,
                            num_samples: int, chunk: int):
  """S scene samples from the prior, mapped from each actor's frame to the ego frame.

  Args:
    x: (B, N, D_feat) actor features; xy_m (B, N, 2), yaw_rad (B, N) the boxes the
      features were pooled at (ego frame); valid (B, N) bool.
    rng: PRNG key; num_samples S, chunk: as `ilvm_jax.model.ilvm.sample_scenes` (0: auto).
  Returns:
    (S, B, N, T, 2) waypoints in the ego frame, metres (the box centre for padded actors).
  """
  valid = jnp.asarray(valid, bool)
  xy = jnp.where(valid[..., None], jnp.asarray(xy_m, jnp.float32), 0.0)
  yaw = jnp.where(valid, jnp.asarray(yaw_rad, jnp.float32), 0.0)
  traj = sample_scenes(model, params, x, xy, yaw, valid, rng, int(num_samples), int(chunk))
  return actor_to_ego(traj, xy, yaw)


def forecast_detections(model: ILVM, params, lidar, map, xy_m, yaw_rad, valid, rng,  # noqa: A002
                        num_samples: int, chunk: int):
  """Forecasts from boxes (detections, or ground truth for an oracle): features pooled at
  the given boxes, S scene samples, ego frame.

  Args:
    lidar, map: (B, nx, ny, C) rasters; xy_m (B, D, 2), yaw_rad (B, D), valid (B, D): the
      boxes (ego frame). rng, num_samples, chunk: as `sample_ego_trajectories`.
  Returns:
    (S, B, D, T, 2) ego-frame waypoints, metres.
  """
  _, feats = perceive(model, params, lidar, map)
  x = pool_actor_features(model, params, feats, xy_m, yaw_rad, valid)
  return sample_ego_trajectories(model, params, x, xy_m, yaw_rad, valid, rng, num_samples,
                                 chunk)


def apply_score_threshold(det: dict, threshold: float) -> dict:
  """Host-side: detections with score >= `threshold` (the rest marked invalid).

  Args:
    det: dict from `perceive` (numpy or jax arrays), any leading shape.
  Returns:
    numpy dict of the same arrays with `valid &= score >= threshold`.
  """
  out = {k: np.asarray(v) for k, v in det.items()}
  out["valid"] = out["valid"] & (out["score"] >= threshold)
  return out
