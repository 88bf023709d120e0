"""Training: state, optimiser, the pure jitted train step, and the run's setup.

    state, metrics = train_step(state, batch, loss_fn=ModelLoss(model, cfg), config=cfg)  # pure
    step_fn = make_train_step(model, config)          # jitted, state donated

`train_step` is generic over the loss: the full model's (`ModelLoss`) and each forecasting
head's (`ilvm_jax.experiments.heads.HeadLoss`) go through the same step and the same loop
(`ilvm_jax.train_loop.fit`: checkpoints, logging, validation).
`make_mesh` builds the 1-D data-parallel mesh (axis 'data') that the loop shards batches
over (`distributed.shard_batch`); `setup_compilation_cache` / `setup_prng` configure jax for
a run.
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh

from ilvm_jax import augment, distributed, losses, schedules
from ilvm_jax.geometry import BevGrid
from ilvm_jax.model import backbone, ilvm
from ilvm_jax.model.detection import detection_targets

class NonFiniteError(FloatingPointError):
  """A NaN / inf loss or gradient; the message names the step and the terms."""


@struct.dataclass
class TrainState:
  """Everything a step needs, as one pytree (donated to the jitted step).

  Attributes:
    step: () int32, number of completed optimiser steps.
    params: the model's 'params' collection.
    opt_state: the optax state of `make_optimizer`.
    rng: (2,) uint32 base key; step s uses `jax.random.fold_in(rng, s)`.
    ema_params: exponential moving average of `params` (`update_ema`), or None when
      train.ema_decay is 0 (then the state and its checkpoints are the plain ones).
  """
  step: jax.Array
  params: Any
  opt_state: Any
  rng: jax.Array
  ema_params: Any = None


PERCEPTION_MODULES = ("backbone", "det_head")
REFINE_MODULES = ("box_refiner",)     # reads only the input raster: a network of its own


def clip_group(params):
  """The gradient-clipping group of each top-level parameter module: 'perception' for
  PERCEPTION_MODULES, 'refine' for REFINE_MODULES, 'forecast' for the rest (a pytree of
  labels for optax.multi_transform)."""
  def group(k):
    return ("perception" if k in PERCEPTION_MODULES else
            "refine" if k in REFINE_MODULES else "forecast")
  return {k: jax.tree.map(lambda _, g=group(k): g, v) for k, v in params.items()}


def make_optimizer(train_config) -> optax.GradientTransformation:
  """Adam (no weight decay, as in the paper) after gradient clipping by global norm, the
  perception modules (backbone, detection head), the box refiner and the forecasting ones
  clipped apart.

  Clipped apart because one global norm couples them: the forecasting gradient (Huber on
  10 waypoints, large spikes early in training) set the norm, so clipping shrank the
  detector's updates with it (docs/results.md). Reads train.learning_rate (the peak; paper
  1.25e-5 on GPUs) and train.grad_clip_norm (per group; <= 0 disables clipping; the paper is
  silent on clipping). The learning rate lives in the optimiser state
  (`optax.inject_hyperparams`); `train_step` sets it to `schedules.make_lr_schedule(train)(
  step)` before every update (`set_learning_rate`).
  """
  lr = float(train_config.learning_rate)
  if not lr > 0:
    raise ValueError(f"config key 'train.learning_rate' must be positive, got {lr}")
  clip = float(train_config.grad_clip_norm)
  clipping = optax.identity() if clip <= 0 else optax.multi_transform(
      {g: optax.clip_by_global_norm(clip) for g in ("perception", "refine", "forecast")},
      clip_group)
  return optax.chain(clipping, optax.inject_hyperparams(optax.adam)(learning_rate=lr))


def scale_perception_updates(updates, scale: float):
  """`updates` with the perception group's (`clip_group`) multiplied by `scale`: with Adam,
  the same as a learning rate `scale` times the schedule's for the backbone and detection
  head (config key train.perception_lr_scale; 1: one rate for all)."""
  if scale == 1.0:
    return updates
  return {k: jax.tree.map(lambda u: u * scale, v) if k in PERCEPTION_MODULES else v
          for k, v in updates.items()}


def ema_decay_at(step, decay: float):
  """The EMA decay used after optimiser step `step` (0-based): min(decay, (1 + step) /
  (10 + step)), the usual warm-up (TensorFlow's ExponentialMovingAverage with num_updates)
  so that the average is not dominated by the random initialisation in a short run."""
  step = jnp.asarray(step, jnp.float32)
  return jnp.minimum(decay, (1.0 + step) / (10.0 + step))


def update_ema(ema_params, params, step, decay: float):
  """One EMA update: decay_at(step) x ema + (1 - decay_at(step)) x params (f32 leaves)."""
  d = ema_decay_at(step, decay)
  return jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, ema_params, params)


def set_learning_rate(opt_state, learning_rate: float):
  """`make_optimizer`'s state with its learning rate replaced (e.g. after a restore)."""
  clip_state, adam_state = opt_state
  hp = dict(adam_state.hyperparams)
  hp["learning_rate"] = jnp.asarray(learning_rate, hp["learning_rate"].dtype)
  return (clip_state, adam_state._replace(hyperparams=hp))


def detection_grid(config) -> BevGrid:
  """The detection grid of a full config (`model.det_stride` over the input BEV grid)."""
  d = config.data
  return backbone.detection_grid(BevGrid(float(d.length_m), float(d.width_m), float(d.cell_m)),
                                 config.model.det_stride)


# Train-config keys that compute_loss reads itself (the loss weights: losses.TRAIN_KEYS).
LOSS_TRAIN_KEYS = ("det_heat_size_fraction", "prior_min_samples", "prior_sample_slots",
                   "prior_sample_decoder_grad")


def prior_samples(train_config) -> int:
  """How many prior samples the training forward pass decodes for the losses on them:
  `train.prior_min_samples` with the best-of-K term on, else 1 with the collision term
  on, else 0."""
  if float(train_config.prior_min_weight) > 0:
    return int(train_config.prior_min_samples)
  return 1 if float(train_config.collision_weight) > 0 else 0


def compute_loss(params, batch, key, *, model, config, beta, noise: bool = True):
  """(loss, terms) of the model on a batch, latents sampled with `key`.

  noise: perturb the forecasting graph (`augment.training_graph` with `augment.noise_key`);
  False for validation, which scores the clean labelled graph.
  """
  if noise:   # the identity at probability 0
    batch = augment.mirror_batch(key, batch, float(config.model.scene_mirror_prob))
  graph = ilvm.labelled_graph(batch.actors, int(config.data.min_points))
  if noise:   # the identity when every noise key is 0
    graph = augment.training_graph(augment.noise_key(key), graph, config.model, config.data)
  outputs = model.apply({"params": params}, batch, graph,
                        prior_samples=prior_samples(config.train),
                        prior_slots=int(config.train.prior_sample_slots),
                        prior_decoder_grad=bool(config.train.prior_sample_decoder_grad),
                        rngs={"latent": key})
  grid = detection_grid(config)
  cls_t, box_t, pos, ignore = detection_targets(
      batch.actors, grid, int(config.data.min_points),
      float(config.train.det_heat_size_fraction))
  return losses.ilvm_loss_from_config(outputs, cls_t, box_t, pos, ignore, beta=beta,
                                      train_config=config.train, det_cell_m=grid.cell_m)


@dataclasses.dataclass(frozen=True)
class ModelLoss:
  """`compute_loss` of `model` as a step's `loss_fn(params, batch, key, beta)`; hashable by
  value (model and frozen config), so equal runs share one compiled step."""
  model: Any
  config: ml_collections.FrozenConfigDict

  def __call__(self, params, batch, key, beta):
    return compute_loss(params, batch, key, model=self.model, config=self.config, beta=beta)


def train_step(state: TrainState, batch, *, loss_fn, config):
  """One optimiser step (pure; jit it with `make_step` / `make_train_step`).

  Args:
    state: TrainState.
    batch: the loss's batch (a batched `Scene` for the model; jax arrays, leading axis B).
    loss_fn: (params, batch, key, beta) -> (loss, terms): `ModelLoss` or a head's loss.
    config: reads train.* of the schedules (`schedules.TRAIN_KEYS`) and the optimiser
      (`OPTIMIZER_TRAIN_KEYS`).
  Returns:
    (new_state, metrics): metrics are scalars: 'loss' and every loss term, 'beta',
    'learning_rate' (`schedules.make_lr_schedule`), 'grad_norm' (before clipping),
    'param_norm' (after the update), 'update_norm', and 'finite' (1.0 when the loss and
    gradient are finite).
  """
  beta = schedules.make_beta_schedule(config.train)(state.step)
  key = jax.random.fold_in(state.rng, state.step)
  grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
  (loss, terms), grads = grad_fn(state.params, batch, key, beta)
  tx = make_optimizer(config.train)
  lr = schedules.make_lr_schedule(config.train)(state.step)
  updates, opt_state = tx.update(grads, set_learning_rate(state.opt_state, lr), state.params)
  updates = scale_perception_updates(updates, float(config.train.perception_lr_scale))
  params = optax.apply_updates(state.params, updates)
  ema = state.ema_params
  if float(config.train.ema_decay) > 0:
    ema = update_ema(ema, params, state.step, float(config.train.ema_decay))
  grad_norm = optax.tree.norm(grads)
  metrics = dict(terms)
  metrics.update(beta=beta, learning_rate=lr, grad_norm=grad_norm,
                 param_norm=optax.tree.norm(params), update_norm=optax.tree.norm(updates),
                 finite=(jnp.isfinite(loss) & jnp.isfinite(grad_norm)).astype(jnp.float32))
  new_state = state.replace(step=state.step + 1, params=params, opt_state=opt_state,
                            ema_params=ema)
  return new_state, metrics


# Train-config keys the optimiser reads (make_optimizer).
OPTIMIZER_TRAIN_KEYS = ("learning_rate", "grad_clip_norm", "perception_lr_scale", "ema_decay")
# Every train-config key a step reads, each declared next to the code that reads it; the
# rest only steer the loop.
STEP_TRAIN_KEYS = tuple(sorted(set(schedules.TRAIN_KEYS + OPTIMIZER_TRAIN_KEYS
                                   + losses.TRAIN_KEYS + LOSS_TRAIN_KEYS)))


def step_train_config(train_config, keys=STEP_TRAIN_KEYS) -> dict:
  """The `keys` of `config.train`, with lr_decay_steps resolved (-1: train.num_steps)."""
  out = {k: train_config[k] for k in keys if k != "lr_decay_steps"}
  out["lr_decay_steps"] = schedules.lr_decay_steps(train_config)
  return out


def step_config(config) -> ml_collections.FrozenConfigDict:
  """The part of `config` that the model's step functions read, frozen (hashable, a static
  jit arg).

  Loop-only keys (num_steps, log_every, paths, ...) are left out so that runs differing only
  in them reuse one traced and compiled step within a process.
  """
  d = config.data
  return ml_collections.FrozenConfigDict({
      "data": {k: d[k] for k in ("length_m", "width_m", "cell_m", "min_points")},
      "model": dict({k: config.model[k] for k in augment.KEYS},
                    det_stride=config.model.det_stride),
      "train": step_train_config(config.train)})


@functools.partial(jax.jit, static_argnames=("loss_fn", "config"), donate_argnums=0)
def _jit_train_step(state, batch, loss_fn, config):
  return train_step(state, batch, loss_fn=loss_fn, config=config)


def optimizer_config(train_config) -> ml_collections.FrozenConfigDict:
  """What `train_step` itself reads (schedules, optimiser) of `config.train`, frozen."""
  return ml_collections.FrozenConfigDict({"train": step_train_config(
      train_config, schedules.TRAIN_KEYS + OPTIMIZER_TRAIN_KEYS)})


def make_step(loss_fn, config):
  """`train_step` of `loss_fn` jitted with the state donated: `(state, batch) -> (state,
  metrics)`; `config` frozen (`optimizer_config`), a static argument with `loss_fn`."""
  return functools.partial(_jit_train_step, loss_fn=loss_fn, config=config)


@functools.partial(jax.jit, static_argnames=("model", "config"))
def _jit_eval_step(params, batch, key, beta, model, config):
  return compute_loss(params, batch, key, model=model, config=config, beta=beta,
                      noise=False)[1]


@functools.partial(jax.jit, static_argnames=("model",))
def _jit_init(rngs, batch, model):
  return model.init(rngs, batch)


def make_train_step(model, config):
  """The model's `train_step` jitted with the state donated: `(state, batch) -> (state,
  metrics)`."""
  return make_step(ModelLoss(model, step_config(config)), optimizer_config(config.train))


def make_eval_step(model, config):
  """Jitted `(params, batch, key, beta) -> terms` (posterior latents, no gradient)."""
  return functools.partial(_jit_eval_step, model=model, config=step_config(config))


def nonfinite_terms(metrics: dict) -> list[str]:
  """Names of the metrics that are NaN / inf (loss terms first, then gradient norms)."""
  order = ["loss", "det", "det_cls", "det_reg", "forecast", "huber", "kl", "grad_norm",
           "update_norm", "param_norm"]
  names = [k for k in order if k in metrics] + sorted(k for k in metrics if k not in order)
  return [k for k in names if k != "finite" and not np.all(np.isfinite(np.asarray(metrics[k])))]


def check_finite(metrics: dict, step: int) -> None:
  """Raises NonFiniteError naming the step and the non-finite terms."""
  bad = nonfinite_terms(metrics)
  if bad:
    raise NonFiniteError(
        f"non-finite value at step {step}: {', '.join(bad)} "
        f"(values: {', '.join(f'{k}={float(np.asarray(metrics[k]))}' for k in bad)}); "
        "stopping, the last good checkpoint is kept")


# ------------------------------------------------------------------------------ sharding


def make_mesh() -> Mesh:
  """1-D mesh over all (global) devices, axis 'data'."""
  return Mesh(np.array(jax.devices()), ("data",))


def check_batch_size(batch_size: int, num_devices: int) -> None:
  if batch_size % num_devices:
    raise ValueError(f"config key 'train.batch_size' ({batch_size}) must be divisible by the "
                     f"number of devices ({num_devices})")


# ------------------------------------------------------------------------------ setup


def setup_compilation_cache(cache_dir: str) -> str | None:
  """Turns on the persistent XLA compilation cache at `cache_dir` ("" or None: off)."""
  if not cache_dir:
    return None
  path = os.path.abspath(os.path.expanduser(cache_dir))
  os.makedirs(path, exist_ok=True)
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  return path


def setup_prng(train_config) -> None:
  """Selects jax's threefry variant from `train.threefry_partitionable`.

  jax's default, the partitionable one, compiles random-number generation far slower on
  XLA:CPU (docs/results.md, compile times); both are deterministic per seed, they draw
  different numbers.
  """
  jax.config.update("jax_threefry_partitionable", bool(train_config.threefry_partitionable))


def init_params(model, config, example_batch):
  """(params, rng): the model's parameters from config.seed (initialised on an example
  batch) and the base key of its step keys."""
  k_params, k_latent, k_train = jax.random.split(jax.random.PRNGKey(int(config.seed)), 3)
  variables = _jit_init({"params": k_params, "latent": k_latent}, example_batch, model=model)
  return variables["params"], k_train


def new_state(params, rng, train_config) -> TrainState:
  """TrainState at step 0: `params`, a fresh `make_optimizer` state, base key `rng`, and
  the EMA starting at `params` when train.ema_decay > 0."""
  ema = (jax.tree.map(jnp.array, params) if float(train_config.ema_decay) > 0 else None)
  return TrainState(step=jnp.asarray(0, jnp.int32), params=params,
                    opt_state=make_optimizer(train_config).init(params), rng=rng,
                    ema_params=ema)


def eval_params(state: TrainState, config):
  """The parameters evaluation reads from a state: the EMA when it exists and
  eval.use_ema is True, else the raw ones."""
  if state.ema_params is not None and bool(config.eval.use_ema):
    return state.ema_params
  return state.params


def init_state(model, config, example_batch) -> TrainState:
  """Fresh TrainState from config.seed (params from an example batch)."""
  return new_state(*init_params(model, config, example_batch), config.train)


def validate_train_config(config) -> None:
  t = config.train
  for key in ("batch_size", "num_steps", "log_every", "checkpoint_every", "keep_checkpoints"):
    v = t[key]
    if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
      raise ValueError(f"config key 'train.{key}' must be a positive int, got {v!r}")
  for key in ("val_eval_every", "val_eval_scenes"):
    v = t[key]
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
      raise ValueError(f"config key 'train.{key}' must be an int >= 0, got {v!r}")
  if not 0.0 <= float(t.ema_decay) < 1.0:
    raise ValueError(f"config key 'train.ema_decay' must be in [0, 1) (0: off), got {t.ema_decay!r}")
  for key in ("collision_weight", "prior_min_weight"):
    if not float(t[key]) >= 0:
      raise ValueError(f"config key 'train.{key}' must be >= 0 (0: off), got {t[key]!r}")
  for key, low in (("prior_min_samples", 1), ("prior_sample_slots", 0)):
    v = t[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
      raise ValueError(f"config key 'train.{key}' must be an int >= {low}, got {v!r}")
  if not isinstance(t.prior_sample_decoder_grad, bool):
    raise ValueError("config key 'train.prior_sample_decoder_grad' must be a bool, got "
                     f"{t.prior_sample_decoder_grad!r}")
  if not float(t.perception_lr_scale) > 0:
    raise ValueError("config key 'train.perception_lr_scale' must be positive, got "
                     f"{t.perception_lr_scale!r}")
  if t.det_cls_loss not in ("bce", "focal"):
    raise ValueError(f"config key 'train.det_cls_loss': {t.det_cls_loss!r}, want 'bce' or "
                     "'focal'")
  backbone.check_det_stride(config.model.det_stride)
  schedules.make_lr_schedule(t)    # raises naming the train.lr_* key
  schedules.make_beta_schedule(t)  # raises naming the train.beta_* key
  distributed.validate_config(t)   # raises naming the train.distributed / process keys
  augment.validate_config(config.model)
  v = config.model.motion_roi_size
  if isinstance(v, bool) or not isinstance(v, int) or v < 0:
    raise ValueError(f"config key 'model.motion_roi_size' must be an int >= 0 (0: off), got {v!r}")
  if not 0.0 <= float(config.model.decoder_base_teacher_prob) <= 1.0:
    raise ValueError("config key 'model.decoder_base_teacher_prob' must lie in [0, 1], got "
                     f"{config.model.decoder_base_teacher_prob}")
  if config.model.motion_corr and (v == 0 or int(config.data.lidar.num_sweeps) < 2):
    raise ValueError("config key 'model.motion_corr' needs the motion stream "
                     "(model.motion_roi_size > 0) and data.lidar.num_sweeps >= 2")
