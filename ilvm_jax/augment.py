"""Training-time noise on the forecasting graph: pure functions of a key, applied by the
train step (`train_lib.compute_loss`) before the model runs.

The paper trains forecasting on ground-truth boxes and evaluates on detections. A CPU-sized
detector's boxes are off by a fraction of a metre and a few degrees, it misses actors and
adds false positives; a decoder and SIM trained only on clean label sets never see any of
that (docs/results.md "What changed the detection-mode numbers"). So the boxes the model
pools at, and the actor set it forecasts, are the labelled ones perturbed like detections:

* `perturb_poses`: Gaussian centre and heading offsets (model.pose_noise_xy_m,
  model.pose_noise_yaw_deg); the targets are the same future seen from the noisy frame.
* `perturb_actor_set`: labelled actors leave the graph (model.graph_drop_prob) and padded
  slots receive distractor boxes (model.graph_distractor_prob, graph_distractor_offset_m)
  that are pooled and exchange messages but are in no loss.

The noise has its own key (`noise_key`), folded from the step key, so switching it on or off
leaves the posterior sample of the model's 'latent' stream unchanged.

`mirror_batch` mirrors whole scenes (model.scene_mirror_prob): the rasters, every actor's
and the ego's poses, past and future, across the ego's x axis, so the detector and the
forecaster also see the mirror images of the training networks (left-hand traffic).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax.model.detection import mirror_inputs
from ilvm_jax.types import ForecastGraph, Scene

# config.model keys: probabilities in [0, 1] and scales >= 0 (`validate_config`).
PROBABILITY_KEYS = ("graph_drop_prob", "graph_distractor_prob", "scene_mirror_prob")
SCALE_KEYS = ("pose_noise_xy_m", "pose_noise_yaw_deg", "graph_distractor_offset_m")
KEYS = PROBABILITY_KEYS + SCALE_KEYS

# fold_in constant of the noise key (any fixed value other than flax's own stream folds).
_NOISE_STREAM = 0x6E6F6973
_MIRROR_STREAM = 0x6D697272


def noise_key(step_key: jax.Array) -> jax.Array:
  """The key of the training-time noise, independent of the model's rng streams."""
  return jax.random.fold_in(step_key, _NOISE_STREAM)


def mirror_scene(scene: Scene) -> Scene:
  """The batched scene (B, ...) mirrored across the ego's x axis: y -> -y, yaw -> -yaw for
  every actor and the ego (at t, past and future), rasters by `detection.mirror_inputs`."""
  flip_xy = lambda a: a * jnp.asarray([1.0, -1.0], a.dtype)
  lidar, map_ = mirror_inputs(scene.lidar, scene.map)
  a, e = scene.actors, scene.ego
  actors = a.replace(xy_m=flip_xy(a.xy_m), yaw_rad=-a.yaw_rad, past_xy_m=flip_xy(a.past_xy_m),
                     past_yaw_rad=-a.past_yaw_rad, future_xy_m=flip_xy(a.future_xy_m),
                     future_yaw_rad=-a.future_yaw_rad)
  ego = e.replace(past_xy_m=flip_xy(e.past_xy_m), past_yaw_rad=-e.past_yaw_rad,
                  future_xy_m=flip_xy(e.future_xy_m), future_yaw_rad=-e.future_yaw_rad)
  return Scene(lidar=lidar, map=map_, actors=actors, ego=ego)


def mirror_batch(step_key, scene: Scene, prob: float) -> Scene:
  """Each scene of the batch mirrored (`mirror_scene`) with probability `prob`, drawn from
  its own fold of the step key; the identity (no work) at prob 0."""
  if prob <= 0:
    return scene
  b = scene.lidar.shape[0]
  flip = jax.random.bernoulli(jax.random.fold_in(step_key, _MIRROR_STREAM), prob, (b,))
  pick = lambda m, o: jnp.where(flip.reshape((b,) + (1,) * (o.ndim - 1)), m, o)
  return jax.tree_util.tree_map(pick, mirror_scene(scene), scene)


def perturb_poses(key, xy_m, yaw_rad, valid, *, xy_std_m: float, yaw_std_deg: float):
  """Centre offsets ~ N(0, xy_std_m^2) per axis and heading offsets ~ N(0, yaw_std_deg^2)
  (wrapped to (-pi, pi]) on valid actors; padded actors untouched.
  xy_m (..., N, 2), yaw_rad (..., N), valid (..., N) -> (xy_m, yaw_rad)."""
  if xy_std_m <= 0 and yaw_std_deg <= 0:
    return xy_m, yaw_rad
  k_xy, k_yaw = jax.random.split(key)
  d_xy = xy_std_m * jax.random.normal(k_xy, xy_m.shape, xy_m.dtype)
  d_yaw = math.radians(yaw_std_deg) * jax.random.normal(k_yaw, yaw_rad.shape, yaw_rad.dtype)
  new_yaw = jnp.arctan2(jnp.sin(yaw_rad + d_yaw), jnp.cos(yaw_rad + d_yaw))
  return (jnp.where(valid[..., None], xy_m + d_xy, xy_m), jnp.where(valid, new_yaw, yaw_rad))


def perturb_actor_set(key, xy_m, yaw_rad, valid, *, drop_prob: float, distractor_prob: float,
                      distractor_offset_m: float, half_extent_m: tuple[float, float]):
  """Missed detections and false positives on a labelled actor set.

  Each labelled actor leaves the graph and the losses with probability drop_prob. Each free
  (padded) slot holds a distractor with a per-scene probability drawn uniformly in
  [0, distractor_prob], so training sees clean and crowded graphs. Even slots copy a random
  labelled actor of the scene moved by N(0, distractor_offset_m^2) (duplicates, offset
  detections), odd slots (and scenes without labels) are uniform over the BEV region
  (half_extent_m = (length / 2, width / 2)); all get a uniform random heading.

  Args: xy_m (B, N, 2), yaw_rad (B, N), valid (B, N) bool labelled actors.
  Returns: ForecastGraph (graph members `valid`, actors in the losses `loss_valid`).
  """
  if drop_prob <= 0 and distractor_prob <= 0:
    return ForecastGraph(xy_m, yaw_rad, valid, valid)
  k = jax.random.split(key, 7)
  loss_valid = valid & ~jax.random.bernoulli(k[0], drop_prob, valid.shape)
  if distractor_prob <= 0:
    return ForecastGraph(xy_m, yaw_rad, loss_valid, loss_valid)
  b, n = valid.shape
  rate = distractor_prob * jax.random.uniform(k[1], (b, 1))
  add = ~valid & jax.random.bernoulli(k[2], jnp.broadcast_to(rate, (b, n)))
  half = jnp.asarray(half_extent_m, xy_m.dtype)
  uniform_xy = jax.random.uniform(k[3], xy_m.shape, xy_m.dtype, -1.0, 1.0) * half
  logits = jnp.where(valid, 0.0, -jnp.inf)
  src = jax.random.categorical(k[4], logits[:, None, :], axis=-1, shape=(b, n))   # (B, N)
  src_xy = jnp.take_along_axis(xy_m, src[..., None], axis=1)
  near_xy = src_xy + distractor_offset_m * jax.random.normal(k[5], xy_m.shape, xy_m.dtype)
  has_any = jnp.any(valid, axis=-1, keepdims=True)
  use_near = has_any & (jnp.arange(n) % 2 == 0)[None]
  new_xy = jnp.clip(jnp.where(use_near[..., None], near_xy, uniform_xy), -half, half)
  new_yaw = jax.random.uniform(k[6], yaw_rad.shape, yaw_rad.dtype, -jnp.pi, jnp.pi)
  return ForecastGraph(xy_m=jnp.where(add[..., None], new_xy, xy_m),
                       yaw_rad=jnp.where(add, new_yaw, yaw_rad),
                       valid=loss_valid | add, loss_valid=loss_valid)


def training_graph(key, graph: ForecastGraph, model_config, data_config) -> ForecastGraph:
  """`graph` (clean: `model.ilvm.labelled_graph`) with the pose noise, then the actor-set
  noise of `config.model`; the identity when both are off. Batched (B, N)."""
  m = model_config
  k_pose, k_set = jax.random.split(key)
  xy, yaw = perturb_poses(k_pose, graph.xy_m, graph.yaw_rad, graph.valid,
                          xy_std_m=float(m.pose_noise_xy_m),
                          yaw_std_deg=float(m.pose_noise_yaw_deg))
  half = (float(data_config.length_m) / 2, float(data_config.width_m) / 2)
  return perturb_actor_set(k_set, xy, yaw, graph.valid, drop_prob=float(m.graph_drop_prob),
                           distractor_prob=float(m.graph_distractor_prob),
                           distractor_offset_m=float(m.graph_distractor_offset_m),
                           half_extent_m=half)


def validate_config(model_config) -> None:
  """The noise keys of `config.model`; raises ValueError naming the key."""
  for key in KEYS:
    v = model_config[key]
    ok = not isinstance(v, bool) and isinstance(v, (int, float)) and np.isfinite(v)
    if key in PROBABILITY_KEYS and not (ok and 0.0 <= v <= 1.0):
      raise ValueError(f"config key 'model.{key}' must be a probability in [0, 1], got {v!r}")
    if key in SCALE_KEYS and not (ok and v >= 0.0):
      raise ValueError(f"config key 'model.{key}' must be a number >= 0, got {v!r}")
