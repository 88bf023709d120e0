"""The training loop: `fit` (the model and every head) and `train_and_evaluate(config, workdir)`,
the main job (data + `fit` of the model + validation), around `train_lib.train_step`.

Loop (`fit`, with the model's data and validation in `train_and_evaluate`)
-------------------------------------------------------------------------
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
* Compilation cache: the entry points (train.py, evaluate.py, `python -m ...` tools) turn on
  the persistent XLA cache at `train.compilation_cache_dir` (`train_lib.setup_compilation_cache`)
  before calling the library; the library itself never sets process-wide jax options other
  than the RNG (`train_lib.setup_prng`).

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
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from tqdm import tqdm

from ilvm_jax import (checkpoints, distributed, metric_writer, schedules, train_lib, validation,
                      workdir_lock)
from ilvm_jax.data import loader, preflight
from ilvm_jax.data.generate import ensure_dataset
from ilvm_jax.model import ilvm
from ilvm_jax.types import ValidationError


def _has_scenes(data_dir: str) -> bool:
  return os.path.isdir(data_dir) and any(
      f.endswith(".npz") for _, _, fs in os.walk(data_dir) for f in fs)


def prepare_data(config) -> str:
  """The dataset directory: used as is when it holds scenes, else generated once."""
  d = config.data.data_dir
  if _has_scenes(d):
    return d
  return ensure_dataset(config.data)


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
  try:
    paths = loader.scenes_for_split(data_dir, split, config.data)
  except ValidationError as err:
    print(f"no {split} summary: {err}", file=sys.stderr)
    return {}
  bs = int(config.train.batch_size)
  ds = loader.SceneDataset(paths, config.data, bs, int(config.seed), shuffle=False,
                           rows=distributed.local_rows(mesh, bs))
  n = max(1, -(-len(paths) // bs))
  limit = int(config.train.val_batches)
  if limit >= 0:
    n = min(n, limit)
  eval_step = train_lib.make_eval_step(model, config)
  key = jax.random.PRNGKey(int(config.seed) + 1)
  sums: dict[str, float] = {}
  for i in range(n):
    terms = _scalars(eval_step(params, distributed.shard_batch(ds.batch(i), mesh),
                               jax.random.fold_in(key, i), jnp.float32(beta)))
    for k, v in terms.items():
      sums[k] = sums.get(k, 0.0) + v
  return {k: v / n for k, v in sums.items()}


def fit(init_fn, loss_fn, batch_fn, config, workdir: str, *, mesh: Mesh | None = None,
        on_step=None, writer=None, progress: bool = True) -> tuple:
  """Trains the parameters of `init_fn` on `loss_fn` in `workdir`, resuming from its checkpoints.

  The one training loop, for the model (`train_and_evaluate`) and every forecasting head
  (`ilvm_jax.experiments.heads.train_head`).

  Args:
    init_fn: () -> (params, rng): the initial parameters (host) and the base key of the
      step keys (step s uses fold_in(rng, s)).
    loss_fn: (params, batch, key, beta) -> (loss, terms), hashable (a static jit argument).
    batch_fn: step -> host batch, a pure function of the step (a resumed run sees the
      batches it would have seen).
    config: a ConfigDict whose `train` holds what `train_lib.train_step` reads and the
      loop's num_steps, log_every, checkpoint_every, keep_checkpoints (and tensorboard when
      `writer` is None).
    mesh: batches are sharded over it and the state replicated; None: one device, no
      sharding.
    on_step: (done, state) -> dict or None, called after every step on process 0; a dict
      is logged at that step (validation).
    writer: a `metric_writer.MetricWriter` the caller keeps open; None: one of WORKDIR,
      closed at the end. progress: tqdm bar and the projected wall time on stderr.
  Returns:
    (state, records): the final TrainState and the records logged by this call.
  """
  t = config.train
  is_main = distributed.is_main()
  os.makedirs(workdir, exist_ok=True)
  place = ((lambda tree: distributed.replicate(tree, mesh)) if mesh is not None
           else (lambda tree: tree))
  shard = ((lambda b: distributed.shard_batch(b, mesh)) if mesh is not None
           else (lambda b: b))
  state = place(train_lib.new_state(*init_fn(), t))
  mngr = checkpoints.manager(workdir, t)
  state = checkpoints.restore_or_init(mngr, state)
  state = place(state.replace(opt_state=train_lib.set_learning_rate(
      state.opt_state, float(t.learning_rate))))
  start = int(jax.device_get(state.step))
  if start and is_main and progress:
    print(f"resumed from the checkpoint at step {start} in {mngr.directory}", file=sys.stderr)
  num_steps = int(t.num_steps)
  step_fn = train_lib.make_step(loss_fn, train_lib.optimizer_config(t))
  log_every, ckpt_every = int(t.log_every), int(t.checkpoint_every)
  own_writer = writer is None and is_main
  if own_writer:
    writer = metric_writer.MetricWriter(workdir, bool(t.tensorboard))
  records: list[dict] = []

  def write(record: dict) -> None:
    records.append(record)
    if is_main:
      writer.write(record)

  bar = tqdm(total=num_steps, initial=start, desc="train", unit="step",
             disable=not (is_main and progress), file=sys.stderr, dynamic_ncols=True)
  t0 = t_log = time.perf_counter()
  s_log, t_project = start, t_log
  # The next host batch is read (npz decompression, padding) in a background thread while
  # the current step runs: batch_fn is a pure function of the step, so no number changes.
  loader_pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
  pending = loader_pool.submit(batch_fn, start) if start < num_steps else None
  try:
    for step in range(start, num_steps):
      batch = shard(pending.result())
      pending = loader_pool.submit(batch_fn, step + 1) if step + 1 < num_steps else None
      state, metrics = step_fn(state, batch)
      done = step + 1
      if float(jax.device_get(metrics["finite"])) != 1.0:
        train_lib.check_finite(jax.device_get(metrics), done)
      bar.update(1)
      if is_main and progress and done == start + PROJECT_AFTER_STEPS[1] < num_steps:
        bar.write(projection_line(t_project, start, done, num_steps), file=sys.stderr)
      elif done == start + PROJECT_AFTER_STEPS[0]:
        t_project = time.perf_counter()
      # Step 1 is logged too: the starting values of every loss term.
      if done % log_every == 0 or done == num_steps or done == 1:
        now = time.perf_counter()
        last = _scalars(metrics)
        last.pop("finite", None)
        write({"step": done, **last, "steps_per_s": (done - s_log) / max(now - t_log, 1e-9),
               "wall_s": now - t0})
        t_log, s_log = now, done
        bar.set_postfix(loss=f"{last['loss']:.4g}")
      if on_step is not None and is_main:
        extra = on_step(done, state)
        if extra:
          write({"step": done, **extra})
      if done % ckpt_every == 0 or done == num_steps:
        mngr.save(done, args=checkpoints.save_args(state))
  finally:
    loader_pool.shutdown(wait=True, cancel_futures=True)
    bar.close()
    mngr.wait_until_finished()
    mngr.close()
    if own_writer:
      writer.close()
  return state, records


@workdir_lock.exclusive_workdir("training", validate=train_lib.validate_train_config)
def train_and_evaluate(config, workdir: str) -> dict:
  """Trains `config` in `workdir` (resuming from its checkpoints) and validates.

  Returns:
    {'step': final step, 'train': last logged train metrics, 'val': mean val loss terms}.
  """
  train_lib.validate_train_config(config)
  group = distributed.initialize(config.train)   # None unless train.distributed
  train_lib.setup_prng(config.train)
  mesh = train_lib.make_mesh()
  train_lib.check_batch_size(int(config.train.batch_size), mesh.size)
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
  model = ilvm.build_model(config)
  num_steps = int(config.train.num_steps)
  writer = (metric_writer.MetricWriter(workdir, bool(config.train.tensorboard)) if is_main
            else None)
  val_every = int(config.train.val_eval_every)

  def validate(params) -> dict:
    return validation.validation_summary(model, distributed.host_local(params), config,
                                         data_dir, int(config.train.val_eval_scenes))

  def on_step(done: int, state):
    if val_every > 0 and done % val_every == 0 and done != num_steps:
      return {f"val_{k}": v for k, v in validate(train_lib.eval_params(state, config)).items()}
    return None

  # Initialised from the host batch (one device), so init compiles the same for any mesh.
  state, records = fit(lambda: train_lib.init_params(model, config, ds.batch(0)),
                       train_lib.ModelLoss(model, train_lib.step_config(config)), ds.batch,
                       config, workdir, mesh=mesh, on_step=on_step, writer=writer)
  last = next((r for r in reversed(records) if "loss" in r), {})
  last = {k: v for k, v in last.items() if k not in ("step", "wall_s", "steps_per_s")}

  final_step = int(jax.device_get(state.step))
  beta = float(schedules.make_beta_schedule(config.train)(final_step))
  params = train_lib.eval_params(state, config)
  val = evaluate_split(model, config, params, data_dir, "val", mesh, beta)
  if val and is_main:   # process 0 alone, on a host copy of the parameters
    summary = validate(params)
    if records:   # the curves' last point; not logged again by a finished run's rerun
      writer.write({"step": final_step, **{f"val_{k}": v for k, v in summary.items()}})
    for k in ("min_sfde", "scr_5s", "cv_min_sfde", "cv_scr_5s"):
      if k in summary:
        val[f"{k}_first{int(config.train.val_eval_scenes)}"] = summary[k]
    val.update(validation.validation_detection(   # detection AP on every val scene
        model, config, distributed.host_local(params), data_dir, -1))
  if is_main:
    writer.close()
    summary = ", ".join(f"{k}={v:.4g}" for k, v in val.items()
                        if not k.startswith("num_")) or "(empty val split)"
    print(f"validation at step {final_step}: {summary}", flush=True)
  return {"step": final_step, "train": last, "val": val}
