"""Multi-process data parallelism on JAX's runtime: who this process is, which rows it reads.

    settings = resolve(config.train)          # coordinator, process count and id, and whence
    initialize(config.train)                  # jax.distributed.initialize with those values
    rows = local_rows(mesh, batch_size)       # the rows of every global batch read here
    batch = shard_batch(local_batch, mesh)    # process-local rows -> one global jax.Array

Under `train.distributed=True` every process of a job runs the same `train.py` command; each
value comes from the first source that sets it:

* coordinator address: `train.coordinator_address` ("": unset), else JAX_COORDINATOR_ADDRESS,
  else MASTER_ADDR:MASTER_PORT, else SLURM's (jax: the first node of SLURM_STEP_NODELIST, port
  JAX_COORDINATOR_PORT or one derived from SLURM_JOB_ID);
* number of processes: `train.num_processes` (0: unset), else JAX_NUM_PROCESSES, WORLD_SIZE,
  SLURM_NTASKS;
* this process's id: `train.process_id` (-1: unset), else JAX_PROCESS_ID, RANK, SLURM_PROCID.

Config keys are also flags: `--config.train.process_id=1`.

What is still unset is left to jax's own cluster detection (SLURM, Open MPI, Cloud TPU); if
that finds nothing either, the run ends with one error line naming the config key.
`train.heartbeat_timeout_s` is how long the coordinator waits for a silent process: a
process that is killed makes the others end (non-zero status) within about that time, so
that the scheduler (or the user) restarts the whole job, which resumes from the last
checkpoint. CPU processes exchange gradients over gloo (jax's default CPU collectives).

Data: the mesh is 1-D over the global devices (`train_lib.make_mesh`); global batch row r
lives on device r // (B / #devices). Process p reads only the rows of its own devices
(`local_rows`, a contiguous range) from `SceneDataset(..., rows=...)`, which is still a pure
function of the step, and `shard_batch` assembles the global array from every process's
rows. Parameters are replicated; XLA all-reduces the gradients across processes, so the
update equals a one-process step on the same global batch up to float summation order.
"""
from __future__ import annotations

import dataclasses
import os
import re

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

# (config key, environment variables in order) per value; see the module docstring.
_SOURCES = {
    "coordinator_address": ("JAX_COORDINATOR_ADDRESS", "MASTER_ADDR"),
    "num_processes": ("JAX_NUM_PROCESSES", "WORLD_SIZE", "SLURM_NTASKS"),
    "process_id": ("JAX_PROCESS_ID", "RANK", "SLURM_PROCID"),
}
_ADDRESS = re.compile(r"^(\[[0-9a-fA-F:.]+\]|[^\s:\[\]]+):(\d{1,5})$")


@dataclasses.dataclass(frozen=True)
class Settings:
  """Resolved arguments of `jax.distributed.initialize`; None: left to jax's detection.
  `source` names where each value came from (a config key or an environment variable)."""
  coordinator_address: str | None
  num_processes: int | None
  process_id: int | None
  source: dict


def _int_key(t, key: str, minimum: int) -> int:
  v = t.get(key, minimum)
  if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
    raise ValueError(f"config key 'train.{key}' must be an int >= {minimum}, got {v!r}")
  return v


def validate_config(t) -> None:
  """The distributed keys of `config.train`; raises naming the key (no jax call)."""
  distributed = t.distributed
  if not isinstance(distributed, bool):
    raise ValueError(f"config key 'train.distributed' must be True or False, got {distributed!r}")
  n = _int_key(t, "num_processes", 0)
  pid = _int_key(t, "process_id", -1)
  address = t.coordinator_address
  if not isinstance(address, str) or (address and not _ADDRESS.match(address)):
    raise ValueError(f"config key 'train.coordinator_address' must be HOST:PORT (or \"\"), "
                     f"got {address!r}")
  heartbeat = t.heartbeat_timeout_s
  if isinstance(heartbeat, bool) or not isinstance(heartbeat, int) or heartbeat < 1:
    raise ValueError(f"config key 'train.heartbeat_timeout_s' must be an int >= 1, got "
                     f"{heartbeat!r}")
  if n and pid >= n:
    raise ValueError(f"config key 'train.process_id' must be below train.num_processes={n} "
                     f"(ids 0..{n - 1}), got {pid}")
  if not distributed:
    given = [f"train.{k}={v!r}" for k, v, unset in (("coordinator_address", address, ""),
                                                    ("num_processes", n, 0),
                                                    ("process_id", pid, -1)) if v != unset]
    if given:
      raise ValueError(f"config key 'train.distributed' is False but {', '.join(given)} "
                       "is set; add --config.train.distributed=True for a multi-process run")


def _from_env(key: str, environ) -> tuple[str, str] | None:
  """(value, source) of `key` from the environment, or None."""
  for var in _SOURCES[key]:
    value = environ.get(var)
    if value in (None, ""):
      continue
    if var == "MASTER_ADDR":
      port = environ.get("MASTER_PORT")
      if not port:
        continue
      return f"{value}:{port}", "MASTER_ADDR:MASTER_PORT"
    return value, var
  return None


def resolve(t, environ=None) -> Settings:
  """The process group of `config.train` (see the module docstring); raises naming the key
  or the environment variable when a value is malformed or the process id is out of range."""
  environ = os.environ if environ is None else environ
  validate_config(t)
  unset = {"coordinator_address": "", "num_processes": 0, "process_id": -1}
  values, source = {}, {}
  for key, none in unset.items():
    v = t.get(key, none)
    if v != none:
      values[key], source[key] = v, f"train.{key}"
      continue
    found = _from_env(key, environ)
    if found is None:
      values[key] = None
      continue
    raw, var = found
    if key == "coordinator_address":
      if not _ADDRESS.match(raw):
        raise ValueError(f"config key 'train.coordinator_address' is unset and {var}={raw!r} "
                         "is not HOST:PORT")
      values[key] = raw
    else:
      try:
        values[key] = int(raw)
      except ValueError:
        raise ValueError(f"config key 'train.{key}' is unset and {var}={raw!r} is not an "
                         "int") from None
    source[key] = var
  n, pid = values["num_processes"], values["process_id"]
  if n is not None and n < 1:
    raise ValueError(f"config key 'train.num_processes': {source['num_processes']}={n}, "
                     "want >= 1")
  if pid is not None and (pid < 0 or (n is not None and pid >= n)):
    raise ValueError(f"config key 'train.process_id': {source['process_id']}={pid} is not a "
                     f"process id of {n} processes ({source.get('num_processes')})")
  return Settings(values["coordinator_address"], n, pid, source)


def is_initialized() -> bool:
  from jax._src import distributed as jax_distributed
  return jax_distributed.global_state.client is not None


def initialize(t) -> Settings | None:
  """`jax.distributed.initialize` from `config.train` when `train.distributed` (once per
  process: a second call, e.g. a second run in one process, keeps the first group).
  Returns the settings used (None when not distributed)."""
  if not t.distributed:
    return None
  settings = resolve(t)
  if is_initialized():
    return settings
  try:
    jax.distributed.initialize(
        coordinator_address=settings.coordinator_address,
        num_processes=settings.num_processes, process_id=settings.process_id,
        heartbeat_timeout_seconds=int(t.heartbeat_timeout_s))
  except ValueError as err:  # jax's detection found no value: name the key to set
    key = next((k for k, v in (("coordinator_address", settings.coordinator_address),
                               ("num_processes", settings.num_processes),
                               ("process_id", settings.process_id)) if v is None),
               "coordinator_address")
    raise ValueError(f"config key 'train.{key}' is needed: {err} (set it, or "
                     f"{' / '.join(_SOURCES[key])} in the environment)") from None
  return settings


def describe(settings: Settings | None, mesh: Mesh, rows: slice) -> str:
  """One line: the process, the group, the devices and the rows of each batch read here."""
  where = ("" if settings is None else
           f", coordinator {settings.coordinator_address or '(detected by jax)'} (from "
           f"{', '.join(f'{k}: {v}' for k, v in sorted(settings.source.items())) or 'jax'})")
  return (f"distributed: process {jax.process_index()} of {jax.process_count()}{where}; "
          f"{mesh.size} devices ({jax.local_device_count()} here), batch rows "
          f"{rows.start}:{rows.stop} read here")


def is_main() -> bool:
  """Process 0: the one that prints, logs metrics and moves files."""
  return jax.process_index() == 0


def local_rows(mesh: Mesh, batch_size: int) -> slice:
  """The contiguous rows of a global batch of `batch_size` held by this process's devices."""
  index_map = NamedSharding(mesh, P("data")).addressable_devices_indices_map((batch_size,))
  spans = sorted((s[0].indices(batch_size)[:2]) for s in index_map.values())
  lo, hi = spans[0][0], spans[-1][1]
  if sum(b - a for a, b in spans) != hi - lo:
    raise ValueError(f"this process's devices hold rows {spans} of the batch, not one "
                     "contiguous range (config key 'train.batch_size')")
  return slice(lo, hi)


def shard_batch(batch, mesh: Mesh):
  """This process's rows (numpy, `local_rows`) -> global jax arrays sharded on 'data'.

  One process: the rows are the whole batch (`jax.make_array_from_process_local_data` then
  places each device's slice, as `jax.make_array_from_callback` would)."""
  sharding = NamedSharding(mesh, P("data"))
  return jax.tree.map(
      lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch)


def replicate(tree, mesh: Mesh):
  """Every leaf replicated on all devices of the mesh.

  Several processes: a leaf that this process holds whole (a host array, or the output of a
  local computation, identical on every process) is placed through a callback, without
  `jax.device_put`'s cross-process equality check (one collective per leaf)."""
  sharding = NamedSharding(mesh, P())
  if jax.process_count() == 1:
    return jax.device_put(tree, sharding)

  def put(x):
    if isinstance(x, jax.Array) and (x.sharding == sharding or not x.is_fully_addressable):
      return jax.device_put(x, sharding)
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])
  return jax.tree.map(put, tree)


def host_local(tree):
  """`tree` as host arrays when several processes share it (replicated leaves), so that one
  process can compute with it alone (e.g. detection AP on process 0); unchanged otherwise."""
  return tree if jax.process_count() == 1 else jax.device_get(tree)


def main_first(name: str, fn):
  """Runs `fn()` on process 0, then (after a barrier named `name`) on the others: e.g. a
  dataset generated once that the others then find in place. Returns fn()'s value."""
  if jax.process_count() == 1:
    return fn()
  from jax._src import distributed as jax_distributed
  client = jax_distributed.global_state.client
  if is_main():
    out = fn()
    client.wait_at_barrier(f"ilvm_jax.{name}", 24 * 3600 * 1000)
    return out
  client.wait_at_barrier(f"ilvm_jax.{name}", 24 * 3600 * 1000)
  return fn()
