"""Checkpoints that survive crashes: restore the newest intact one, never fail to resume.

    mngr = manager(workdir, config.train)        # orbax CheckpointManager, WORKDIR/checkpoints
    state = restore_or_init(mngr, state)         # newest intact checkpoint, or `state`
    params = load_params(workdir, config.train)  # a reader's restore (evaluate.py)

Saving is orbax's: a step is written into `STEP.orbax-checkpoint-tmp-*` and renamed to `STEP`
only when complete, so a process killed during a save (at any point) leaves at most a
temporary directory, which orbax does not list as a step; the next run resumes from the
previous step. What a kill cannot do but a crash of the machine or a full disk can is leave
a *renamed* step whose files are truncated. `restore_or_init` then:

* tries the steps newest first; a step whose restore fails is unreadable, unless its tree
  metadata can be read and differs from the state the config builds: that is a checkpoint of
  another config, refused with `CheckpointError` naming the first differing leaf (nothing is
  moved, the checkpoint is not damaged);
* restores the newest readable step, and moves every newer unreadable one aside (renamed to
  WORKDIR/checkpoints_unreadable/STEP, never deleted), one warning line each naming it;
* when no step can be read, raises `CheckpointError` and moves nothing.

Orbax logs its own errors about unreadable metadata, and a failed restore leaves reads in
flight that each print a traceback; both are silenced while these functions read
(`quiet_orbax`; the warning or error line says it once).
"""
from __future__ import annotations

import asyncio
import contextlib
import logging
import os

import jax
import jax.numpy as jnp

from ilvm_jax import cli

UNREADABLE_DIR = "checkpoints_unreadable"


class CheckpointError(Exception):
  """No usable checkpoint; `what` and `where` (the checkpoint path) for the error line."""

  def __init__(self, what: str, where: str):
    super().__init__(f"{what}, {where}")
    self.what, self.where = what, where


class _DropAll(logging.Filter):
  def filter(self, record):
    return False


def _run_sync_draining(coro):
  """orbax's `asyncio_utils._run_sync_via_new_loop`, but the loop is closed only once every
  task on it has ended.

  When one array of a step fails to read, orbax's gather raises at once and closes its loop
  while the other reads are still in flight; each of them then reports "Event loop is
  closed" (a traceback per array, printed by tensorstore) and "Task exception was never
  retrieved". Draining the loop first, with those tasks' errors dropped (the first one is
  raised), keeps a failed restore to the one exception.
  """
  loop = asyncio.new_event_loop()
  loop.set_exception_handler(lambda _loop, _context: None)
  try:
    asyncio.set_event_loop(loop)
    return loop.run_until_complete(coro)
  finally:
    try:
      while pending := [t for t in asyncio.all_tasks(loop) if not t.done()]:
        loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
    finally:
      asyncio.set_event_loop(None)
      loop.close()


@contextlib.contextmanager
def quiet_orbax():
  """While reading checkpoints: absl log records dropped (orbax logs its own errors about
  unreadable metadata through absl) and orbax's event loops drained before they close
  (`_run_sync_draining`; only where this orbax version has the function it replaces)."""
  from orbax.checkpoint._src import asyncio_utils
  logger, f = logging.getLogger("absl"), _DropAll()
  logger.addFilter(f)
  original = getattr(asyncio_utils, "_run_sync_via_new_loop", None)
  if original is not None:
    asyncio_utils._run_sync_via_new_loop = _run_sync_draining
  try:
    yield
  finally:
    if original is not None:
      asyncio_utils._run_sync_via_new_loop = original
    logger.removeFilter(f)


def manager(workdir: str, train_config):
  """The orbax CheckpointManager of WORKDIR/checkpoints (keeps `train.keep_checkpoints`)."""
  import orbax.checkpoint as ocp
  options = ocp.CheckpointManagerOptions(max_to_keep=int(train_config.keep_checkpoints),
                                         create=True)
  with quiet_orbax():  # it reads every step's metadata, logging errors for unreadable ones
    return ocp.CheckpointManager(os.path.abspath(os.path.join(workdir, "checkpoints")),
                                 options=options)


def save_args(state):
  """The orbax save arguments of a TrainState (`mngr.save(step, args=save_args(state))`)."""
  import orbax.checkpoint as ocp
  return ocp.args.StandardSave(state)


def step_path(mngr, step: int) -> str:
  return os.path.join(os.fspath(mngr.directory), str(step))


def _reason(err: BaseException, limit: int = 160) -> str:
  text = " ".join(str(err).split())
  if len(text) > limit:
    text = text[:limit] + "..."
  return f"{type(err).__name__}: {text}" if text else type(err).__name__


def leaf_specs(tree) -> dict[str, tuple]:
  """{'a/b/0/c': (shape, dtype)} of a pytree of arrays / shape structs / orbax metadata.

  Keys are dict keys, attribute names and sequence indices joined by '/', so a TrainState
  and the tree metadata orbax saved for it give the same keys.
  """
  out = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
    key = "/".join(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k))))
                   for k in path)
    out[key] = (tuple(getattr(leaf, "shape", ())), str(getattr(leaf, "dtype", "?")))
  return out


def _saved_tree(mngr, step: int):
  """A step's saved tree metadata (orbax ArrayMetadata leaves); None when unreadable."""
  import orbax.checkpoint as ocp
  from etils import epath
  try:
    with quiet_orbax():
      md = ocp.StandardCheckpointer().metadata(epath.Path(step_path(mngr, step)) / "default")
    return getattr(md, "item_metadata", md)
  except Exception:  # any failure to read the metadata means: unreadable
    return None


def _saved_specs(mngr, step: int) -> dict | None:
  """leaf_specs of a step's saved tree metadata; None when that cannot be read."""
  tree = _saved_tree(mngr, step)
  try:
    specs = None if tree is None else leaf_specs(tree)
  except Exception:  # metadata of an unexpected form: unreadable
    return None
  return specs or None


def _local_target(tree):
  """Shape structs of a saved tree on this process's first device: a checkpoint written by
  several processes (its shardings name their devices) restores in a one-process reader."""
  device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  return jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=device),
                      tree)


def _first_difference(want: dict, got: dict) -> str | None:
  for key in list(want) + [k for k in got if k not in want]:
    if key not in got:
      return f"'{key}' {want[key][0]} of the config is missing from it"
    if key not in want:
      return f"it has '{key}' {got[key][0]} that the config does not build"
    if want[key] != got[key]:
      return f"'{key}' is {got[key]} in it but {want[key]} for the config"
  return None


def _unreadable_dest(mngr, step: int) -> str:
  root = os.path.join(os.path.dirname(os.fspath(mngr.directory)), UNREADABLE_DIR)
  dest, k = os.path.join(root, str(step)), 1
  while os.path.exists(dest):
    k += 1
    dest = os.path.join(root, f"{step}_{k}")
  return dest


def _move_aside(mngr, steps_reasons, restored_step: int) -> None:
  """Renames unreadable steps out of the manager's directory (process 0), then reloads."""
  if jax.process_index() == 0:
    for step, reason in steps_reasons:
      src = step_path(mngr, step)
      dest = _unreadable_dest(mngr, step)
      os.makedirs(os.path.dirname(dest), exist_ok=True)
      os.rename(src, dest)
      cli.warn(f"checkpoint step {step} cannot be read ({reason}); moved aside to {dest}, "
               f"resuming from step {restored_step}", src)
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices("ilvm_jax.checkpoints.moved_aside")
  with quiet_orbax():
    mngr.reload()


def restore_or_init(mngr, state):
  """The newest intact checkpoint restored into `state`'s structure / shardings, or `state`
  when the manager holds no step (see the module docstring).

  Raises:
    CheckpointError: no step can be read, or the checkpoints hold another config's state.
  """
  import orbax.checkpoint as ocp
  steps = sorted(mngr.all_steps(), reverse=True)
  if not steps:
    return state
  abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
  want = leaf_specs(abstract)
  unreadable = []
  for step in steps:
    try:
      with quiet_orbax():
        restored = mngr.restore(step, args=ocp.args.StandardRestore(abstract))
    except Exception as err:  # any failure to read the step; told apart from a mismatch below
      saved = _saved_specs(mngr, step)
      diff = None if saved is None else _first_difference(want, saved)
      if diff is not None:
        raise CheckpointError(
            f"checkpoint step {step} holds a training state the config does not build: {diff}; "
            "train with the config it was written with, or use another --workdir",
            step_path(mngr, step)) from err
      unreadable.append((step, _reason(err)))
      continue
    if unreadable:
      _move_aside(mngr, unreadable, step)
    return restored
  newest, reason = unreadable[0]
  raise CheckpointError(
      f"no checkpoint can be read: steps {', '.join(str(s) for s, _ in unreadable)} all fail "
      f"(step {newest}: {reason}); nothing was moved. Move {mngr.directory} aside to start "
      "afresh", os.fspath(mngr.directory))


def load_params(workdir: str, train_config, step: int | None = None, *, ema: bool = False):
  """Parameters of checkpoint `step` (latest when None) of WORKDIR/checkpoints, restored on
  this process's first device whatever the devices that wrote it (a reader: nothing is moved).
  ema: the moving average of the parameters instead, when the checkpoint holds one
  (train.ema_decay > 0); the raw parameters otherwise.

  Raises:
    FileNotFoundError when there is no checkpoint; CheckpointError when it cannot be read.
  """
  import orbax.checkpoint as ocp
  mngr = manager(workdir, train_config)
  try:
    step = mngr.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint under {os.path.join(workdir, 'checkpoints')}")
    try:
      saved = _saved_tree(mngr, step)
      with quiet_orbax():
        restored = mngr.restore(step, args=ocp.args.StandardRestore(
            None if saved is None else _local_target(saved)))
    except Exception as err:  # any failure to read it: the error line names the step
      raise CheckpointError(
          f"checkpoint step {step} cannot be read ({_reason(err)}); train.py on this workdir "
          "moves it aside and resumes from the newest intact one", step_path(mngr, step)) from err
  finally:
    mngr.close()
  if ema and restored.get("ema_params") is not None:
    return restored["ema_params"]
  return restored["params"]


class CheckpointMismatchError(ValueError):
  """The checkpoint's parameter tree differs from the one the config builds."""


def check_params_match(expected, restored, source: str = "checkpoint") -> None:
  """Raises CheckpointMismatchError naming the first parameter whose presence or shape
  differs between `expected` (e.g. the abstract tree of `model.init`) and `restored`."""
  want, got = ({k: shape for k, (shape, _) in leaf_specs(t).items()}
               for t in (expected, restored))
  for path in list(want) + [p for p in got if p not in want]:
    if path not in got:
      msg = f"parameter '{path}' {want[path]} of the config is missing from it"
    elif path not in want:
      msg = f"it has parameter '{path}' {got[path]} that the config does not build"
    elif want[path] != got[path]:
      msg = (f"parameter '{path}' has shape {got[path]} in the checkpoint but "
             f"{want[path]} for the config")
    else:
      continue
    raise CheckpointMismatchError(
        f"{source}: the checkpoint's parameter shapes differ from the config: {msg}; "
        "evaluate with the config (config.model / config.data) the model was trained with")


def checkpoint_dir(workdir: str) -> str:
  return os.path.join(os.path.abspath(workdir), "checkpoints")


def restore_params(model, config, workdir: str, example_batch):
  """The latest checkpoint's params (their moving average when it holds one and
  eval.use_ema is True), checked against `model.init` on `example_batch`.

  Raises:
    FileNotFoundError naming WORKDIR/checkpoints when there is no checkpoint;
    CheckpointMismatchError when its parameter shapes differ from the config's.
  Returns:
    (params pytree of jax arrays, step).
  """
  ckpt = checkpoint_dir(workdir)
  if not os.path.isdir(ckpt):
    raise FileNotFoundError(f"no checkpoint under {ckpt} (train first: python train.py "
                            f"--workdir {workdir})")
  mngr = manager(workdir, config.train)
  step = mngr.latest_step()
  mngr.close()
  if step is None:
    raise FileNotFoundError(f"no checkpoint under {ckpt} (the directory holds no step)")
  params = load_params(workdir, config.train, step, ema=bool(config.eval.use_ema))
  key = jax.random.PRNGKey(0)
  abstract = jax.eval_shape(lambda b: model.init({"params": key, "latent": key}, b),
                            example_batch)["params"]
  check_params_match(abstract, params, source=f"{ckpt} step {step}")
  return jax.tree.map(jnp.asarray, params), int(step)
