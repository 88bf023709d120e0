"""Scene listing, splits by network, host-side padding, batching and a resumable dataset.

Splits are by *network* (road map), so validation / test maps are never seen in training.
Padding: every scene is padded on the host to one fixed actor budget `data.max_actors`
(padded actors have valid=False, zeros, track_id -1), so a jitted step compiles once.
Bucketing (a few budgets, e.g. 16 / 32 / 64, choosing the smallest that fits a batch)
would cut padding work for sparse scenes; it is a possible extension, not implemented.

`SceneDataset.batch(step)` is a pure function of (seed, step): the k-th sample of the run
(k = step * batch_size + b) belongs to epoch k // num_scenes and takes position
k % num_scenes of that epoch's permutation `np.random.default_rng([seed, epoch])`. A
resumed run therefore sees exactly the batches it would have seen, and a batch may span
two epochs (no scene is dropped or repeated within an epoch). With `rows` (multi-process
training, `ilvm_jax.distributed.local_rows`) a dataset returns only those rows of every
global batch: process p reads its own scenes, and the processes' rows together are the
one-process batch.
"""
from __future__ import annotations

import collections
import os
from typing import Iterator, Sequence

import jax
import numpy as np

from ilvm_jax.data import preflight, store
from ilvm_jax.types import Actors, Scene, ValidationError

SPLITS = ("train", "val", "test")


def _cfg(config, key, default=None):
  """config[key] for a ConfigDict, dict or attribute object; `default` when absent."""
  if isinstance(config, dict) or hasattr(config, "get"):
    try:
      return config.get(key, default)
    except (AttributeError, KeyError):
      return default
  return getattr(config, key, default)


def list_scenes(data_dir: str) -> list[str]:
  """Sorted paths of the scene files (`*.npz`) directly in `data_dir`.

  Leftover `*.npz.tmp` files of an interrupted write are ignored.
  Raises:
    ValidationError naming the directory if it is missing or holds no scene file.
  """
  data_dir = os.fspath(data_dir)
  if not os.path.isdir(data_dir):
    raise ValidationError(f"{data_dir}: field 'data_dir': no such directory")
  paths = sorted(os.path.join(data_dir, f) for f in os.listdir(data_dir)
                 if f.endswith(".npz") and os.path.isfile(os.path.join(data_dir, f)))
  if not paths:
    raise ValidationError(f"{data_dir}: field 'data_dir': no scene files (*.npz)")
  return paths


def split_networks(network_ids, val_fraction: float, test_fraction: float,
                   seed: int = 0, strata: dict | None = None) -> dict[str, set]:
  """Assigns whole networks to train / val / test, deterministically.

  The sorted unique ids are permuted with `np.random.default_rng(seed)` (so the held-out
  networks are not simply the last generated, which may share a family), then the first
  round(n * test_fraction) go to test, the next round(n * val_fraction) to val, the rest
  to train. With n >= 3 networks every split gets at least one; with fewer, val / test
  may be empty (fraction rounding), train never is.

  With `strata` ({id: sortable key}, e.g. (speed class, demand class, ...)) the permuted
  ids are instead stably sorted by stratum, and test and val are systematic samples of
  that order: test takes positions floor((k + 1/2) n / n_test), k < n_test; val the
  positions floor((k + 1/2) m / n_val) of the m remaining ones. Every stratum then sends
  its share of networks (to within one) to each split, so the splits see the same mix of
  traffic (`data.split_strata`).

  Args:
    network_ids: iterable of ints (repeats allowed, e.g. one per scene).
    val_fraction, test_fraction: >= 0 with sum < 1.
    strata: None, or a key for every id.
  Returns:
    {"train": set, "val": set, "test": set}, pairwise disjoint, covering all ids.
  """
  if not (0 <= val_fraction and 0 <= test_fraction and val_fraction + test_fraction < 1):
    raise ValidationError(
        f"field 'data.val_fraction' / 'data.test_fraction': {val_fraction}, {test_fraction}; "
        "want non-negative fractions summing to < 1")
  ids = sorted({int(i) for i in network_ids})
  n = len(ids)
  n_test = int(round(n * test_fraction))
  n_val = int(round(n * val_fraction))
  if n >= 3:
    n_test, n_val = max(1, n_test), max(1, n_val)
  while n_test + n_val > max(n - 1, 0):  # keep at least one training network
    if n_test >= n_val and n_test > (1 if n >= 3 else 0):
      n_test -= 1
    elif n_val > (1 if n >= 3 else 0):
      n_val -= 1
    else:
      break
  order = [ids[k] for k in np.random.default_rng(seed).permutation(n)]
  if strata is None:
    return {"test": set(order[:n_test]), "val": set(order[n_test:n_test + n_val]),
            "train": set(order[n_test + n_val:])}
  missing = [i for i in ids if i not in strata]
  if missing:
    raise ValidationError(f"field 'data.split_strata': no stratum for network {missing[0]}")
  order.sort(key=lambda i: strata[i])
  test = {order[int((k + 0.5) * n / n_test)] for k in range(n_test)}
  rest = [i for i in order if i not in test]
  val = {rest[int((k + 0.5) * len(rest) / n_val)] for k in range(n_val)}
  return {"test": test, "val": val, "train": set(rest) - val}


def scenes_for_split(data_dir: str, split: str, data_config,
                     allow_empty: bool = False) -> list[str]:
  """Sorted scene paths of `split` ("train" | "val" | "test") of `data_dir`.

  Networks are read from each file's meta (`store.read_meta`, cheap) and split with
  `split_networks(ids, data_config.val_fraction, data_config.test_fraction)`; with a
  non-empty `data.split_strata` (keys of the meta's `network_params` or `network_traffic`,
  written by `data.variation` "v1"), stratified by the tuple of those values.
  Raises:
    ValidationError naming the directory if the split has no scene (unless `allow_empty`:
    then []), or naming the file whose meta lacks a stratum key.
  """
  if split not in SPLITS:
    raise ValueError(f"split {split!r}, want one of {SPLITS}")
  paths = list_scenes(data_dir)
  keys = tuple(_cfg(data_config, "split_strata", ()) or ())
  metas = {p: store.read_meta(p) for p in paths}
  nets = {p: int(m["network_id"]) for p, m in metas.items()}
  strata = None
  if keys:
    strata = {}
    for p, m in metas.items():
      params = {**(m.get("network_params") or {}), **(m.get("network_traffic") or {})}
      absent = [k for k in keys if k not in params]
      if absent:
        raise ValidationError(
            f"{p}: field 'meta.network_params.{absent[0]}': missing (nor in "
            "meta.network_traffic), but data.split_strata names it; generate with "
            "data.variation='v1' or set data.split_strata=()")
      strata[nets[p]] = tuple(params[k] for k in keys)
  splits = split_networks(nets.values(), float(_cfg(data_config, "val_fraction", 0.1)),
                          float(_cfg(data_config, "test_fraction", 0.1)), strata=strata)
  out = [p for p in paths if nets[p] in splits[split]]
  if not out and not allow_empty:
    key = f"data.{split}_fraction" if split != "train" else "data.val_fraction + test_fraction"
    raise ValidationError(
        f"{data_dir}: field '{key}': split {split!r} has no network "
        f"({len(set(nets.values()))} networks in the directory)")
  return out


def pad_actors(scene: Scene, budget: int, source: str | None = None) -> Scene:
  """Pads (or compacts) the actor axis of one unbatched scene to exactly `budget`.

  Real actors (valid=True) keep their order and come first; padded entries are zeros with
  valid=False, past_valid / future_valid False and track_id -1.
  Raises:
    ValidationError naming `source` and `data.max_actors` if more real actors than budget.
  """
  a = scene.actors
  keep = np.asarray(a.valid, bool)
  n = int(keep.sum())
  if n > budget:
    where = f"{source}: " if source else ""
    raise ValidationError(f"{where}field 'actors': {n} actors exceed the padding budget "
                          f"data.max_actors={budget}; raise data.max_actors")

  def pad(x, fill=0):
    x = np.asarray(x)[keep]
    out = np.full((budget,) + x.shape[1:], fill, x.dtype)
    out[:n] = x
    return out

  fields = {f: pad(getattr(a, f)) for f in a.__dataclass_fields__ if f != "track_id"}
  fields["track_id"] = pad(a.track_id, -1)
  return scene.replace(actors=Actors(**fields))


def stack_scenes(scenes: Sequence[Scene]) -> Scene:
  """[Scene] with equal shapes -> one Scene with a leading batch axis (numpy)."""
  if not scenes:
    raise ValueError("stack_scenes: empty list")
  try:
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *scenes)
  except ValueError as err:
    raise ValueError(f"stack_scenes: shapes differ ({err}); pad with pad_actors first") from None


class SceneDataset:
  """Deterministic, resumable batches of padded scenes.

  Args:
    paths: scene files (e.g. `scenes_for_split(...)`).
    data_config: the `data` ConfigDict (uses max_actors; checks num_past, num_future,
      length_m, width_m, cell_m against each file when present).
    batch_size: B.
    seed: permutation seed.
    shuffle: False keeps file order every epoch.
    cache_bytes: bound of an LRU cache of *compact* decoded scenes (sparse LiDAR, uint8
      map: a few hundred kB each); 0 disables it. Dense grids are rebuilt per batch.
    check_files: check every file's headers and meta against the config now
      (`preflight.check_files`, a few ms a file), so a bad file is named before the first batch.
    rows: None (the whole batch), or the slice of each global batch of `batch_size` that
      `batch` returns (this process's rows; `indices` still lists the whole batch).
  """

  def __init__(self, paths: Sequence[str], data_config, batch_size: int, seed: int,
               shuffle: bool = True, cache_bytes: int = 256 * 2**20, check_files: bool = True,
               rows: slice | None = None):
    self.paths = [os.fspath(p) for p in paths]
    if not self.paths:
      raise ValidationError("field 'paths': SceneDataset needs at least one scene file")
    if check_files:
      preflight.check_files(self.paths, data_config)
    if batch_size < 1:
      raise ValueError(f"batch_size {batch_size}, want >= 1")
    self.data_config = data_config
    self.max_actors = int(_cfg(data_config, "max_actors"))
    self.batch_size = int(batch_size)
    self.rows = slice(0, self.batch_size) if rows is None else rows
    if not 0 <= self.rows.start < self.rows.stop <= self.batch_size:
      raise ValueError(f"rows {self.rows.start}:{self.rows.stop} of a batch of {batch_size}")
    self.seed = int(seed)
    self.shuffle = bool(shuffle)
    self.cache_bytes = int(cache_bytes)
    self._cache: collections.OrderedDict[str, tuple[dict, int]] = collections.OrderedDict()
    self._cache_used = 0
    self._perm_epoch, self._perm = None, None

  def __len__(self) -> int:
    """Number of scenes (one epoch)."""
    return len(self.paths)

  @property
  def steps_per_epoch(self) -> float:
    return len(self.paths) / self.batch_size

  def _permutation(self, epoch: int) -> np.ndarray:
    if not self.shuffle:
      return np.arange(len(self.paths))
    if self._perm_epoch != epoch:
      self._perm = np.random.default_rng([self.seed, epoch]).permutation(len(self.paths))
      self._perm_epoch = epoch
    return self._perm

  def indices(self, step: int) -> list[int]:
    """Scene indices (into `paths`) of the batch at global `step`."""
    if step < 0:
      raise ValueError(f"step {step}, want >= 0")
    n = len(self.paths)
    ks = range(step * self.batch_size, (step + 1) * self.batch_size)
    return [int(self._permutation(k // n)[k % n]) for k in ks]

  def _check_config(self, path: str, arrays: dict, meta: dict) -> None:
    preflight.check_config(path, arrays["ego.past_yaw_rad"].shape[0],
                           arrays["ego.future_valid"].shape[0], arrays["actors.xy_m"].shape[0],
                           meta, self.data_config)

  def _compact(self, path: str) -> dict:
    hit = self._cache.get(path)
    if hit is not None:
      self._cache.move_to_end(path)
      return hit[0]
    arrays, meta = store.read_arrays(path)
    self._check_config(path, arrays, meta)
    size = sum(a.nbytes for a in arrays.values())
    if size <= self.cache_bytes:
      self._cache[path] = (arrays, size)
      self._cache_used += size
      while self._cache_used > self.cache_bytes:
        _, (_, s) = self._cache.popitem(last=False)
        self._cache_used -= s
    return arrays

  def scene(self, index: int) -> Scene:
    """The validated, padded scene `paths[index]`."""
    path = self.paths[index]
    scene = store.scene_from_arrays(self._compact(path))
    scene.validate(source=path)
    return pad_actors(scene, self.max_actors, source=path)

  def batch(self, step: int) -> Scene:
    """Batch at global `step`: Scene with leading axis B (this dataset's `rows` of it),
    actors padded to max_actors."""
    return stack_scenes([self.scene(i) for i in self.indices(step)[self.rows]])

  def iterate(self, start_step: int = 0) -> Iterator[Scene]:
    """Endless batches for steps start_step, start_step + 1, ..."""
    step = start_step
    while True:
      yield self.batch(step)
      step += 1

  def __iter__(self) -> Iterator[Scene]:
    return self.iterate(0)
