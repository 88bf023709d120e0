"""Training: state, optimiser, a pure jitted train step, and the loop with checkpoints.

    state, metrics = train_step(state, batch, model=model, config=config)   # pure
    final = train_and_evaluate(config, workdir)                             # the loop

Loop (`train_and_evaluate`)
---------------------------
* Data: the SUMO dataset at `config.data.data_dir` is generated once (`ensure_dataset`) unless
  the directory already holds scenes. Batches are `SceneDataset.batch(step)`, a pure function
  of (seed, step), so a resumed run sees exactly the batches it would have seen.
* Checkpoints: an orbax `CheckpointManager` in `WORKDIR/checkpoints`, saving every
  `train.checkpoint_every` steps and at the end, keeping `train.keep_checkpoints`. When a
  checkpoint exists the latest one is restored (against the abstract state, so optax states
  come back as their named tuples) and the run continues from its step: a killed run resumes
  by itself and ends with the same parameters, bitwise on CPU, as an uninterrupted one.
  A newest checkpoint that cannot be read (truncated by a crash or a full disk) is moved
  aside with one warning line and the run resumes from the newest intact one
  (`ilvm_jax.checkpoints`).
* One writer per workdir: WORKDIR/LOCK (`ilvm_jax.workdir_lock`) makes a second run on a
  workdir that a live process is training fail at once, naming the owner's pid; a lock left
  by a killed run is taken over. Every scene file of the train and val splits is checked
  (headers and meta, `ilvm_jax.data.preflight`) before step 1.
* Logging: every `train.log_every` steps one JSON object per line to `WORKDIR/metrics.jsonl`
  (step, loss, every loss term, beta, KL, gradient / parameter / update norms, steps_per_s),
  the same scalars as TensorBoard events in WORKDIR/tensorboard (`train.tensorboard`,
  `ilvm_jax.metric_writer`), and a tqdm progress bar on stderr. Every `train.val_eval_every`
  steps and at the end, `validation.validation_summary` on the first `train.val_eval_scenes`
  val scenes: detection AP and, at the recall point, ILVM's and constant velocity's
  minSFDE and SCR_5s (keys `val_*`; `python -m ilvm_jax.curves` plots them).
* Health: a non-finite loss or gradient stops the run with `NonFiniteError` naming the step
  and the offending terms; the non-finite state is never saved, the last good checkpoint stays.
* At the end the mean loss terms on the val split are printed and returned.
* Compilation cache: XLA executables are cached on disk under `train.compilation_cache_dir`
  (default `~/.cache/ilvm_jax/jax_cache`, every compilation cached: min compile time 0 s);
  an empty string disables it. Restarts and repeated test runs then skip most compilation.

Parallelism
-----------
Data parallel with `jax.sharding`: a 1-D `Mesh` over all devices with axis 'data'; the batch is
sharded along its leading axis (`NamedSharding(mesh, P('data'))`), parameters and optimiser
state are replicated, and XLA inserts the gradient all-reduce. The same code runs on one CPU,
on `XLA_FLAGS=--xla_force_host_platform_device_count=2`, and on accelerators;
`train.batch_size` must be divisible by the device count. Multi-process: set
`train.distributed=True` to call `jax.distributed.initialize` first (coordinator, process count
and id from `train.coordinator_address / num_processes / process_id`, the environment or
SLURM: `ilvm_jax.distributed`); every process then reads only the rows of the global batch that
its devices hold (`SceneDataset(rows=...)`, still a pure function of the step) and
`shard_batch` assembles the global array, so single- and multi-process share one code path.
Orbax writes one checkpoint cooperatively; only process 0 prints, writes metrics.jsonl and
shows the progress bar.
"""
from __future__ import annotations

import concurrent.futures
import functools
import os
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh

from ilvm_jax import (augment, checkpoints, distributed, losses, metric_writer, schedules,
                      validation, workdir_lock)
from ilvm_jax.geometry import BevGrid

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
  """
  step: jax.Array
  params: Any
  opt_state: Any
  rng: jax.Array


PERCEPTION_MODULES = ("backbone", "det_head")


def clip_group(params):
  """The gradient-clipping group of each top-level parameter module: 'perception' for
  PERCEPTION_MODULES, 'forecast' for the rest (a pytree of labels for optax.multi_transform)."""
  return {k: jax.tree.map(lambda _, g="perception" if k in PERCEPTION_MODULES else "forecast": g,
                          v) for k, v in params.items()}


def make_optimizer(train_config) -> optax.GradientTransformation:
  """Adam (no weight decay, as in the paper) after gradient clipping by global norm, the
  perception modules (backbone, detection head) and the forecasting ones clipped apart.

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
      {"perception": optax.clip_by_global_norm(clip), "forecast": optax.clip_by_global_norm(clip)},
      clip_group)
  return optax.chain(clipping, optax.inject_hyperparams(optax.adam)(learning_rate=lr))


def set_learning_rate(opt_state, learning_rate: float):
  """`make_optimizer`'s state with its learning rate replaced (e.g. after a restore)."""
  clip_state, adam_state = opt_state
  hp = dict(adam_state.hyperparams)
  hp["learning_rate"] = jnp.asarray(learning_rate, hp["learning_rate"].dtype)
  return (clip_state, adam_state._replace(hyperparams=hp))


def detection_grid(config) -> BevGrid:
  """The detection grid of a full config (`model.det_stride` over the input BEV grid)."""
  from ilvm_jax.model import backbone
  d = config.data
  return backbone.detection_grid(BevGrid(float(d.length_m), float(d.width_m), float(d.cell_m)),
                                 config.model.det_stride)


def compute_loss(params, batch, key, *, model, config, beta, noise: bool = True):
  """(loss, terms) of the model on a batch, latents sampled with `key`.

  noise: perturb the forecasting graph (`augment.training_graph` with `augment.noise_key`);
  False for validation, which scores the clean labelled graph.
  """
  from ilvm_jax.model.detection import detection_targets
  graph = augment.labelled_graph(batch.actors, int(config.data.min_points))
  if noise and augment.is_noisy(config.model):
    graph = augment.training_graph(augment.noise_key(key), graph, config.model, config.data)
  outputs = model.apply({"params": params}, batch, graph, rngs={"latent": key})
  grid = detection_grid(config)
  cls_t, box_t, pos, ignore = detection_targets(
      batch.actors, grid, int(config.data.min_points),
      float(config.train.det_heat_size_fraction))
  return losses.ilvm_loss_from_config(outputs, cls_t, box_t, pos, ignore, beta=beta,
                                      train_config=config.train, det_cell_m=grid.cell_m)


def train_step(state: TrainState, batch, *, model, config):
  """One optimiser step (pure; jit it with `make_train_step`).

  Args:
    state: TrainState.
    batch: a batched `Scene` (jax arrays, leading axis B).
    model: the flax module; config: the full ConfigDict.
  Returns:
    (new_state, metrics): metrics are scalars: 'loss' and every loss term, 'beta', 'kl',
    'learning_rate' (`schedules.make_lr_schedule`), 'grad_norm' (before clipping), 'param_norm' (after the update), 'update_norm', and
    'finite' (1.0 when the loss and gradient are finite).
  """
  beta = schedules.make_beta_schedule(config.train)(state.step)
  key = jax.random.fold_in(state.rng, state.step)
  grad_fn = jax.value_and_grad(
      functools.partial(compute_loss, model=model, config=config, beta=beta), has_aux=True)
  (loss, terms), grads = grad_fn(state.params, batch, key)
  tx = make_optimizer(config.train)
  lr = schedules.make_lr_schedule(config.train)(state.step)
  updates, opt_state = tx.update(grads, set_learning_rate(state.opt_state, lr), state.params)
  params = optax.apply_updates(state.params, updates)
  grad_norm = optax.tree.norm(grads)
  metrics = dict(terms)
  metrics.update(learning_rate=lr, grad_norm=grad_norm, param_norm=optax.tree.norm(params),
                 update_norm=optax.tree.norm(updates),
                 finite=(jnp.isfinite(loss) & jnp.isfinite(grad_norm)).astype(jnp.float32))
  new_state = state.replace(step=state.step + 1, params=params, opt_state=opt_state)
  return new_state, metrics


# Train-config keys the jitted step depends on (the rest only steer the loop).
STEP_TRAIN_KEYS = ("alpha", "lam", "beta", "beta_cycle_steps", "beta_warmup_steps",
                   "beta_ramp_fraction", "huber_delta", "hard_negative_ratio",
                   "min_hard_negatives", "grad_clip_norm", "learning_rate",
                   "lr_warmup_steps", "lr_final_fraction", "velocity_weight", "det_cls_loss",
                   "det_reg_min_heat", "det_iou_weight", "det_heat_size_fraction")


def step_config(config) -> ml_collections.FrozenConfigDict:
  """The part of `config` that the step functions read, frozen (hashable, a static jit arg).

  Loop-only keys (num_steps, log_every, paths, ...) are left out so that runs differing only
  in them reuse one traced and compiled step within a process.
  """
  d = config.data
  return ml_collections.FrozenConfigDict({
      "data": {k: d[k] for k in ("length_m", "width_m", "cell_m", "min_points")},
      "model": dict({k: config.model[k] for k in augment.KEYS},
                    det_stride=config.model.det_stride),
      "train": dict({k: config.train[k] for k in STEP_TRAIN_KEYS if k in config.train},
                    lr_decay_steps=schedules.lr_decay_steps(config.train))})


@functools.partial(jax.jit, static_argnames=("model", "config"), donate_argnums=0)
def _jit_train_step(state, batch, model, config):
  return train_step(state, batch, model=model, config=config)


@functools.partial(jax.jit, static_argnames=("model", "config"))
def _jit_eval_step(params, batch, key, beta, model, config):
  return compute_loss(params, batch, key, model=model, config=config, beta=beta,
                      noise=False)[1]


@functools.partial(jax.jit, static_argnames=("model",))
def _jit_init(rngs, batch, model):
  return model.init(rngs, batch)


def make_train_step(model, config):
  """`train_step` jitted with the state donated: `(state, batch) -> (state, metrics)`."""
  return functools.partial(_jit_train_step, model=model, config=step_config(config))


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


def shard_batch(batch, mesh: Mesh):
  """This process's rows of a global batch (numpy; one process: the whole batch) -> global
  jax arrays sharded along axis 0 on 'data' (`distributed.shard_batch`)."""
  return distributed.shard_batch(batch, mesh)


def replicate(tree, mesh: Mesh):
  return distributed.replicate(tree, mesh)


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


def _has_scenes(data_dir: str) -> bool:
  return os.path.isdir(data_dir) and any(
      f.endswith(".npz") for _, _, fs in os.walk(data_dir) for f in fs)


def prepare_data(config) -> str:
  """The dataset directory: used as is when it holds scenes, else generated once."""
  d = config.data.data_dir
  if _has_scenes(d):
    return d
  from ilvm_jax.data.generate import ensure_dataset
  return ensure_dataset(config.data)


def build_model(config):
  from ilvm_jax.model.ilvm import ILVM
  return ILVM(config.model, config.data)


def init_state(model, config, example_batch) -> TrainState:
  """Fresh TrainState from config.seed (params from an example batch)."""
  key = jax.random.PRNGKey(int(config.seed))
  k_params, k_latent, k_train = jax.random.split(key, 3)
  variables = _jit_init({"params": k_params, "latent": k_latent}, example_batch, model=model)
  params = variables["params"]
  opt_state = make_optimizer(config.train).init(params)
  return TrainState(step=jnp.asarray(0, jnp.int32), params=params, opt_state=opt_state,
                    rng=k_train)


def checkpoint_manager(workdir: str, train_config):
  return checkpoints.manager(workdir, train_config)


def restore_or_init(mngr, state: TrainState) -> TrainState:
  """The newest intact checkpoint restored into `state`'s structure / shardings, or `state`
  (`checkpoints.restore_or_init`: unreadable newer steps are moved aside)."""
  return checkpoints.restore_or_init(mngr, state)


def load_params(workdir: str, config, step: int | None = None):
  """Parameters of a checkpoint in WORKDIR/checkpoints (latest when `step` is None)."""
  return checkpoints.load_params(workdir, config.train, step)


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
  if t.det_cls_loss not in ("bce", "focal"):
    raise ValueError(f"config key 'train.det_cls_loss': {t.det_cls_loss!r}, want 'bce' or "
                     "'focal'")
  from ilvm_jax.model.backbone import check_det_stride
  check_det_stride(config.model.det_stride)
  schedules.make_lr_schedule(t)    # raises naming the train.lr_* key
  schedules.make_beta_schedule(t)  # raises naming the train.beta_* key
  distributed.validate_config(t)   # raises naming the train.distributed / process keys
  augment.validate_config(config.model)
  v = config.model.motion_roi_size
  if isinstance(v, bool) or not isinstance(v, int) or v < 0:
    raise ValueError(f"config key 'model.motion_roi_size' must be an int >= 0 (0: off), got {v!r}")


# ------------------------------------------------------------------------------ loop


# train.py times steps PROJECT_AFTER_STEPS[0] + 1 .. [1] of a run (after compilation and the
# first steps' warm-up) and prints the projected wall time of the rest.
PROJECT_AFTER_STEPS = (5, 25)


def projection_line(t_start: float, start: int, done: int, num_steps: int) -> str:
  """One line: the measured seconds per step and the projected time of the remaining steps."""
  timed = done - start - PROJECT_AFTER_STEPS[0]
  per_step = (time.perf_counter() - t_start) / timed
  left = num_steps - done
  return (f"train: {per_step:.2f} s/step over {timed} steps on this host: the remaining "
          f"{left} steps take ~{left * per_step / 60:.0f} min, plus the validation at the end "
          "(fewer steps: --config.train.num_steps=N)")


def _scalars(metrics: dict) -> dict:
  return {k: float(np.asarray(v)) for k, v in jax.device_get(metrics).items()}


def evaluate_split(model, config, params, data_dir: str, split: str, mesh: Mesh,
                   beta: float) -> dict:
  """Mean loss terms over the batches of a split (posterior latents, fixed key) on the clean
  labelled graph (no training-time noise).

  ceil(#scenes / train.batch_size) batches of equal weight (the last one is completed with
  scenes from the start of the split, so every scene is seen), at most train.val_batches
  (-1: all). Returns {} when the split has no scene.
  """
  from ilvm_jax.data import loader
  from ilvm_jax.types import ValidationError
  try:
    paths = loader.scenes_for_split(data_dir, split, config.data)
  except ValidationError as err:
    print(f"no {split} summary: {err}", file=sys.stderr)
    return {}
  bs = int(config.train.batch_size)
  ds = loader.SceneDataset(paths, config.data, bs, int(config.seed), shuffle=False,
                           rows=distributed.local_rows(mesh, bs))
  n = max(1, -(-len(paths) // bs))
  limit = int(config.train.get("val_batches", -1))
  if limit >= 0:
    n = min(n, limit)
  eval_step = make_eval_step(model, config)
  key = jax.random.PRNGKey(int(config.seed) + 1)
  sums: dict[str, float] = {}
  for i in range(n):
    terms = _scalars(eval_step(params, shard_batch(ds.batch(i), mesh),
                               jax.random.fold_in(key, i), jnp.float32(beta)))
    for k, v in terms.items():
      sums[k] = sums.get(k, 0.0) + v
  return {k: v / n for k, v in sums.items()}


@workdir_lock.exclusive_workdir("training", validate=validate_train_config)
def train_and_evaluate(config, workdir: str) -> dict:
  """Trains `config` in `workdir` (resuming from its checkpoints) and validates.

  Returns:
    {'step': final step, 'train': last logged train metrics, 'val': mean val loss terms}.
  """
  from tqdm import tqdm

  from ilvm_jax.data import loader, preflight

  validate_train_config(config)
  group = distributed.initialize(config.train)   # None unless train.distributed
  setup_compilation_cache(config.train.get("compilation_cache_dir", ""))
  setup_prng(config.train)
  mesh = make_mesh()
  check_batch_size(int(config.train.batch_size), mesh.size)
  rows = distributed.local_rows(mesh, int(config.train.batch_size))
  is_main = distributed.is_main()
  if group is not None and is_main:
    print(distributed.describe(group, mesh, rows), file=sys.stderr, flush=True)
  os.makedirs(workdir, exist_ok=True)

  data_dir = distributed.main_first("prepare_data", lambda: prepare_data(config))
  train_paths = loader.scenes_for_split(data_dir, "train", config.data)
  if not train_paths:
    raise ValueError(f"no training scenes in {data_dir} (config key 'data.data_dir')")
  preflight.check_split(data_dir, "val", config.data)  # read after the last step: check now
  ds = loader.SceneDataset(train_paths, config.data, int(config.train.batch_size),
                           int(config.seed), shuffle=True, rows=rows)

  model = build_model(config)
  host_first = ds.batch(0)
  first = shard_batch(host_first, mesh)
  # Initialised from the host batch (one device), so init compiles the same for any mesh.
  state = replicate(init_state(model, config, host_first), mesh)
  mngr = checkpoint_manager(workdir, config.train)
  state = restore_or_init(mngr, state)
  state = replicate(state.replace(opt_state=set_learning_rate(
      state.opt_state, float(config.train.learning_rate))), mesh)
  start = int(jax.device_get(state.step))
  if start and is_main:
    print(f"resumed from the checkpoint at step {start} in {mngr.directory}", file=sys.stderr)
  num_steps = int(config.train.num_steps)
  step_fn = make_train_step(model, config)
  log_every = int(config.train.log_every)
  ckpt_every = int(config.train.checkpoint_every)
  writer = (metric_writer.MetricWriter(workdir, bool(config.train.tensorboard)) if is_main
            else None)
  val_every = int(config.train.val_eval_every)

  def log_validation(step: int, write: bool = True) -> dict:
    summary = validation.validation_summary(model, distributed.host_local(state.params), config,
                                          data_dir, int(config.train.val_eval_scenes))
    if write:
      writer.write({"step": step, **{f"val_{k}": v for k, v in summary.items()}})
    return summary

  last: dict = {}
  bar = tqdm(total=num_steps, initial=start, desc="train", unit="step", disable=not is_main,
             file=sys.stderr, dynamic_ncols=True)
  t_log, s_log = time.perf_counter(), start
  t_project = t_log
  # The next step's host batch is read (npz decompression, padding) in a background thread
  # while the current step runs: ds.batch(step) is a pure function of the step, so this
  # changes no number, and it took 35-65 ms of a ~0.65 s default step when done in series.
  loader_pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
  pending = loader_pool.submit(ds.batch, start) if 0 < start < num_steps else None
  try:
    for step in range(start, num_steps):
      batch = first if step == 0 else shard_batch(pending.result(), mesh)
      pending = loader_pool.submit(ds.batch, step + 1) if step + 1 < num_steps else None
      state, metrics = step_fn(state, batch)
      done = step + 1
      if float(jax.device_get(metrics["finite"])) != 1.0:
        check_finite(jax.device_get(metrics), done)
      bar.update(1)
      if is_main and done == start + PROJECT_AFTER_STEPS[1] < num_steps:
        bar.write(projection_line(t_project, start, done, num_steps), file=sys.stderr)
      elif done == start + PROJECT_AFTER_STEPS[0]:
        t_project = time.perf_counter()
      # Step 1 is logged too: the starting values of every loss term.
      if done % log_every == 0 or done == num_steps or done == 1:
        now = time.perf_counter()
        last = _scalars(metrics)
        last.pop("finite", None)
        record = {"step": done, **last, "steps_per_s": (done - s_log) / max(now - t_log, 1e-9)}
        t_log, s_log = now, done
        bar.set_postfix(loss=f"{last['loss']:.4g}")
        if is_main:
          writer.write(record)
      if val_every > 0 and done % val_every == 0 and done != num_steps and is_main:
        log_validation(done)
      if done % ckpt_every == 0 or done == num_steps:
        mngr.save(done, args=_save_args(state))
  finally:
    loader_pool.shutdown(wait=True, cancel_futures=True)
    bar.close()
    mngr.wait_until_finished()
    mngr.close()

  final_step = int(jax.device_get(state.step))
  beta = float(schedules.make_beta_schedule(config.train)(final_step))
  val = evaluate_split(model, config, state.params, data_dir, "val", mesh, beta)
  if val and is_main:   # process 0 alone, on a host copy of the parameters
    # The curves' last point (val_eval_scenes); not logged again by a finished run's rerun.
    summary = log_validation(final_step, write=start < num_steps)
    for k in ("min_sfde", "scr_5s", "cv_min_sfde", "cv_scr_5s"):
      if k in summary:
        val[f"{k}_first{int(config.train.val_eval_scenes)}"] = summary[k]
    val.update(validation.validation_detection(   # detection AP on every val scene
        model, config, distributed.host_local(state.params), data_dir, -1))
  if is_main:
    writer.close()
    summary = ", ".join(f"{k}={v:.4g}" for k, v in val.items()
                        if not k.startswith("num_")) or "(empty val split)"
    print(f"validation at step {final_step}: {summary}", flush=True)
  return {"step": final_step, "train": last, "val": val}


def _save_args(state):
  import orbax.checkpoint as ocp
  return ocp.args.StandardSave(state)
