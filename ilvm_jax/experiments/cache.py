"""Stage cache: the frozen end-to-end ILVM's actor features, pooled once per scene.

`ActorFeatureCache` holds, for every scene of a split (leading axis M), the actors at their
GROUND-TRUTH boxes (features, poses, sizes, actor-frame targets, pasts and ego-frame
futures) and, for test, ALSO at the DETECTIONS above the calibrated score threshold with
their greedy IoU > 0.5 matching to ground truth (`metrics.match_detections`). On disk:
W/cache/{split}.npz, flat arrays under short keys (`ActorBoxes.save_keys`).
"""
from __future__ import annotations

import dataclasses
import os
import types as pytypes

import numpy as np

from ilvm_jax import eval_detection, inference
from ilvm_jax.data import loader
from ilvm_jax.experiments.e2e import e2e_config, e2e_model_and_params
from ilvm_jax.model.latent import ego_to_actor


@dataclasses.dataclass(frozen=True)
class ActorBoxes:
  """Actor boxes (ego frame) and the frozen model's features pooled at them: (M, N, ...)."""
  features: np.ndarray        # (M, N, F) float32
  xy_m: np.ndarray            # (M, N, 2)
  yaw_rad: np.ndarray         # (M, N)
  length_m: np.ndarray        # (M, N)
  width_m: np.ndarray         # (M, N)
  valid: np.ndarray           # (M, N) bool

  # field -> npz key (prefixed with "det_" for the detections).
  save_keys = dict(features="x", xy_m="xy", yaw_rad="yaw", length_m="length",
                   width_m="width", valid="valid")


@dataclasses.dataclass(frozen=True)
class GroundTruthMotion:
  """Pasts and futures of the ground-truth actors (padded like `ActorBoxes`)."""
  target_xy_m: np.ndarray     # (M, N, T, 2) future in each actor's frame at t = 0
  target_valid: np.ndarray    # (M, N, T) bool, only for visible actors
  past_xy_m: np.ndarray       # (M, N, P, 2) ego frame
  past_valid: np.ndarray      # (M, N, P) bool
  future_xy_m: np.ndarray     # (M, N, T, 2) ego frame
  future_yaw_rad: np.ndarray  # (M, N, T)
  future_valid: np.ndarray    # (M, N, T) bool (== target_valid)

  save_keys = dict(target_xy_m="target", target_valid="target_valid", past_xy_m="past_xy",
                   past_valid="past_valid", future_xy_m="future_xy",
                   future_yaw_rad="future_yaw", future_valid="future_valid")


@dataclasses.dataclass(frozen=True)
class DetectionMatches:
  """The detections' matching to the ground-truth actors (D detection slots)."""
  tp: np.ndarray              # (M, D) bool, true positive
  matched: np.ndarray         # (M, D) int32 ground-truth slot of a true positive, else -1
  num_fp: np.ndarray          # (M,) int32 false positives (not on an ignored actor)
  num_fn: np.ndarray          # (M,) int32 visible actors no detection matched

  save_keys = dict(tp="det_tp", matched="det_matched", num_fp="det_num_fp",
                   num_fn="det_num_fn")


@dataclasses.dataclass(frozen=True)
class ActorFeatureCache:
  """One split's cached actor features (M scenes); `detections` / `matches` only for test."""
  paths: np.ndarray                          # (M,) str, the scene files
  actors: ActorBoxes                         # visible ground-truth actors
  motion: GroundTruthMotion
  detections: ActorBoxes | None = None       # (M, D, ...) above the score threshold
  matches: DetectionMatches | None = None

  @property
  def num_scenes(self) -> int:
    return int(self.actors.valid.shape[0])

  def boxes(self, mode: str) -> ActorBoxes:
    """The actors a perception mode forecasts: 'detections' or 'gt_boxes'."""
    return self.detections if mode == "detections" else self.actors

  def scene_truth(self, i: int):
    """The fields of scene i's padded ground truth that `eval_rows.scene_rows` reads."""
    a, m = self.actors, self.motion
    return pytypes.SimpleNamespace(
        future_valid=m.future_valid[i], future_xy_m=m.future_xy_m[i],
        future_yaw_rad=m.future_yaw_rad[i], past_xy_m=m.past_xy_m[i],
        past_valid=m.past_valid[i], length_m=a.length_m[i], width_m=a.width_m[i])

  def trimmed(self) -> "ActorFeatureCache":
    """Without the trailing actor (and detection) slots that are padding in EVERY scene.

    Heads and metrics are invariant to padding, and the SIM's cost grows with N^2, so this
    only saves time (real actors come first: `loader.pad_actors`; matched indices stay
    valid since only padding is dropped).
    """
    n = _num_used_slots(self.actors.valid)
    out = dataclasses.replace(self, actors=_take_slots(self.actors, n),
                              motion=_take_slots(self.motion, n))
    if self.detections is not None:
      d = _num_used_slots(self.detections.valid)
      out = dataclasses.replace(out, detections=_take_slots(self.detections, d),
                                matches=_take_slots(self.matches, d, ("num_fp", "num_fn")))
    return out

  def to_arrays(self) -> dict:
    """The flat arrays of the .npz file."""
    out = dict(_to_arrays(self.actors), **_to_arrays(self.motion))
    if self.detections is not None:
      out.update(_to_arrays(self.detections, "det_"), **_to_arrays(self.matches))
    out["paths"] = self.paths
    return out

  @classmethod
  def from_arrays(cls, arrays: dict) -> "ActorFeatureCache":
    det = "det_valid" in arrays
    return cls(paths=arrays["paths"], actors=_from_arrays(ActorBoxes, arrays),
               motion=_from_arrays(GroundTruthMotion, arrays),
               detections=_from_arrays(ActorBoxes, arrays, "det_") if det else None,
               matches=_from_arrays(DetectionMatches, arrays) if det else None)

  def save(self, path: str) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.savez(path + ".tmp.npz", **self.to_arrays())
    os.replace(path + ".tmp.npz", path)

  @classmethod
  def load(cls, path: str, trim: bool = True) -> "ActorFeatureCache":
    c = cls.from_arrays(dict(np.load(path)))
    return c.trimmed() if trim else c


def _to_arrays(obj, prefix: str = "") -> dict:
  return {prefix + key: getattr(obj, f) for f, key in obj.save_keys.items()}


def _from_arrays(cls, arrays: dict, prefix: str = ""):
  return cls(**{f: arrays[prefix + key] for f, key in cls.save_keys.items()})


def _take_slots(obj, n: int, keep=()):
  """`obj` with every field but `keep` cut to its first n slots (axis 1)."""
  return dataclasses.replace(obj, **{f.name: getattr(obj, f.name)[:, :n]
                                     for f in dataclasses.fields(obj) if f.name not in keep})


def _num_used_slots(valid) -> int:
  """1 + the last slot valid in any scene (>= 1): the padding all scenes share."""
  v = np.asarray(valid, bool).any(0)
  return max(1, int(np.nonzero(v)[0][-1]) + 1) if v.any() else 1


def cache_path(workdir: str, split: str) -> str:
  return os.path.join(workdir, "cache", f"{split}.npz")


def load_cache(workdir: str, split: str, trim: bool = True) -> ActorFeatureCache:
  """W/cache/{split}.npz (see `ActorFeatureCache.trimmed` for `trim`)."""
  path = cache_path(workdir, split)
  if not os.path.exists(path):
    raise FileNotFoundError(f"no feature cache {path} (stage 'cache' has not run)")
  return ActorFeatureCache.load(path, trim)


def _scene_truth_arrays(scene, min_points: int) -> tuple[dict, dict]:
  """(ActorBoxes fields but features, GroundTruthMotion fields) of one scene, padded to
  max_actors; `valid` marks the visible actors (`Actors.visible`), the ones the heads
  train and are scored on."""
  a = scene.actors
  valid = np.asarray(a.visible(min_points), bool)
  xy = np.where(valid[:, None], np.asarray(a.xy_m, np.float32), 0.0)
  yaw = np.where(valid, np.asarray(a.yaw_rad, np.float32), 0.0)
  tv = np.asarray(a.future_valid, bool) & valid[:, None]
  fut = np.where(tv[..., None], np.asarray(a.future_xy_m, np.float32), 0.0)
  target = np.where(tv[..., None], np.asarray(ego_to_actor(fut, xy, yaw)), 0.0)
  boxes = dict(xy_m=xy, yaw_rad=yaw, valid=valid, length_m=np.asarray(a.length_m, np.float32),
               width_m=np.asarray(a.width_m, np.float32))
  motion = dict(target_xy_m=target.astype(np.float32), target_valid=tv,
                past_xy_m=np.asarray(a.past_xy_m, np.float32),
                past_valid=np.asarray(a.past_valid, bool),
                future_xy_m=np.asarray(a.future_xy_m, np.float32),
                future_yaw_rad=np.asarray(a.future_yaw_rad, np.float32), future_valid=tv)
  return boxes, motion


def _scene_detections(scene, det_all, score_threshold: float, min_points: int):
  """(ActorBoxes fields but features, DetectionMatches fields) of one scene's detections
  above `score_threshold` (`eval_detection.detect_and_match`)."""
  sd = eval_detection.detect_and_match(eval_detection.unbatch(det_all), scene.actors,
                                       score_threshold, min_points)
  det, dv = sd.det, sd.det["valid"]
  boxes = dict(xy_m=np.where(dv[:, None], det["xy_m"], 0.0).astype(np.float32),
               yaw_rad=np.where(dv, det["yaw_rad"], 0.0).astype(np.float32), valid=dv,
               length_m=np.where(dv, det["length_m"], 0.0).astype(np.float32),
               width_m=np.where(dv, det["width_m"], 0.0).astype(np.float32))
  matches = dict(tp=sd.tp, matched=sd.matched.astype(np.int32), num_fp=np.int32(sd.num_fp),
                 num_fn=np.int32(sd.num_fn))
  return boxes, matches


def _pool(model, variables, feats, boxes: dict) -> np.ndarray:
  return np.asarray(inference.pool_actor_features(
      model, variables, feats, boxes["xy_m"][None], boxes["yaw_rad"][None],
      boxes["valid"][None]))[0]


def build_cache(config, model, variables, split: str,
                score_threshold: float | None = None) -> ActorFeatureCache:
  """Actor features of the frozen model for every scene of `split`; with `score_threshold`
  also at the detections above it."""
  paths = loader.scenes_for_split(config.data.data_dir, split, config.data)
  ds = loader.SceneDataset(paths, config.data, 1, 0, shuffle=False, cache_bytes=0)
  min_points = int(config.data.min_points)
  rows: dict[str, list] = {k: [] for k in ("actors", "motion", "detections", "matches")}
  for i in range(len(ds)):
    scene = ds.scene(i)
    boxes, motion = _scene_truth_arrays(scene, min_points)
    det_all, feats = inference.perceive(model, variables, scene.lidar[None], scene.map[None])
    rows["actors"].append(dict(boxes, features=_pool(model, variables, feats, boxes)))
    rows["motion"].append(motion)
    if score_threshold is not None:
      det, matches = _scene_detections(scene, det_all, score_threshold, min_points)
      rows["detections"].append(dict(det, features=_pool(model, variables, feats, det)))
      rows["matches"].append(matches)

  def stack(cls, per_scene):
    return cls(**{k: np.stack([r[k] for r in per_scene]) for k in per_scene[0]})
  det = score_threshold is not None
  return ActorFeatureCache(
      paths=np.asarray(paths), actors=stack(ActorBoxes, rows["actors"]),
      motion=stack(GroundTruthMotion, rows["motion"]),
      detections=stack(ActorBoxes, rows["detections"]) if det else None,
      matches=stack(DetectionMatches, rows["matches"]) if det else None)


def cache_stats(cache: ActorFeatureCache) -> dict:
  """Scene, actor and (test) detection counts of a split's cache."""
  s = dict(num_scenes=cache.num_scenes, num_actors=int(cache.actors.valid.sum()),
           num_actors_with_future=int(cache.motion.target_valid.any(-1).sum()))
  if cache.detections is not None:
    m = cache.matches
    s.update(num_detections=int(cache.detections.valid.sum()), num_tp=int(m.tp.sum()),
             num_fp=int(m.num_fp.sum()), num_fn=int(m.num_fn.sum()))
  return s


def stage_cache(config, workdir: str) -> dict:
  """W/cache/{train,val,test}.npz (a split whose file exists is kept); the detection
  threshold is `eval.score_threshold` when >= 0, else calibrated on val at
  `eval.recall_point` (`eval_detection.calibrate_threshold`)."""
  model, variables, step = e2e_model_and_params(config, workdir)
  c = e2e_config(config)
  if float(c.eval.score_threshold) >= 0:
    calib = dict(score_threshold=float(c.eval.score_threshold), recall_point_achieved=None)
  else:
    calib = eval_detection.calibrate_threshold(model, variables, c, progress=False)
  info = dict(checkpoint_step=step, calibration=calib, splits={})
  for split in ("train", "val", "test"):
    path = cache_path(workdir, split)
    if os.path.exists(path):
      cache = ActorFeatureCache.load(path, trim=False)
    else:
      cache = build_cache(config, model, variables, split,
                          calib["score_threshold"] if split == "test" else None)
      cache.save(path)
    info["splits"][split] = cache_stats(cache)
  return info
