"""The training loop: `train_and_evaluate(config, workdir)` around `train_lib.train_step`.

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


@workdir_lock.exclusive_workdir("training", validate=train_lib.validate_train_config)
def train_and_evaluate(config, workdir: str) -> dict:
  """Trains `config` in `workdir` (resuming from its checkpoints) and validates.

  Returns:
    {'step': final step, 'train': last logged train metrics, 'val': mean val loss terms}.
  """


  train_lib.validate_train_config(config)
  group = distributed.initialize(config.train)   # None unless train.distributed
  train_lib.setup_compilation_cache(config.train.compilation_cache_dir)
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
  host_first = ds.batch(0)
  first = distributed.shard_batch(host_first, mesh)
  # Initialised from the host batch (one device), so init compiles the same for any mesh.
  state = distributed.replicate(train_lib.init_state(model, config, host_first), mesh)
  mngr = checkpoints.manager(workdir, config.train)
  state = checkpoints.restore_or_init(mngr, state)
  state = distributed.replicate(state.replace(opt_state=train_lib.set_learning_rate(
      state.opt_state, float(config.train.learning_rate))), mesh)
  start = int(jax.device_get(state.step))
  if start and is_main:
    print(f"resumed from the checkpoint at step {start} in {mngr.directory}", file=sys.stderr)
  num_steps = int(config.train.num_steps)
  step_fn = train_lib.make_train_step(model, config)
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
      batch = first if step == 0 else distributed.shard_batch(pending.result(), mesh)
      pending = loader_pool.submit(ds.batch, step + 1) if step + 1 < num_steps else None
      state, metrics = step_fn(state, batch)
      done = step + 1
      if float(jax.device_get(metrics["finite"])) != 1.0:
        train_lib.check_finite(jax.device_get(metrics), done)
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
        mngr.save(done, args=checkpoints.save_args(state))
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
