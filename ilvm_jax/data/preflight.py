"""A fast check of scene files before a run reads them: headers and meta, not the arrays.

    preflight.check_files(paths, config.data)            # raises on the first bad file
    preflight.check_split(data_dir, "val", config.data)  # every file of a split (none: ok)

A training run reads its val split only after the last step, and a training file only when
the batch order reaches it, so a bad file used to stop a run late. `SceneDataset` calls
`check_files` on its files when it is built and `train_loop.train_and_evaluate` calls
`check_split` on the val split, both before step 1. Per file (the zip directory, the `meta`
member, the 12-byte `lidar_shape` and the `.npy` header of every other member, none of the
compressed arrays: 2.2 s for the 599 files of the default dataset, 3.7 ms a file, measured
on the 2-core CI host while it was loaded):

* the file opens as an npz archive, `meta` is valid JSON with the required keys and the
  format version this code reads (`store.read_meta`);
* every member of `store_format.ARRAY_SPEC` is present with its dtype and shape
  (`store_format.check_spec`), and the meta agrees: grid shape, LiDAR channels, map channels,
  number of actors;
* the file fits the config (`check_config`): `data.num_past`, `data.num_future`, the grid
  (`data.length_m / width_m / cell_m`) and the padding budget `data.max_actors`.

What it cannot see (a value: NaN coordinates, an index out of range, a flipped byte in a
compressed array) is found when the file is read; `python -m ilvm_jax.data.stats DIR --check`
reads every file in full. Errors are `ValidationError` naming the file and the field, as the
full read's.
"""
from __future__ import annotations

import os
import zipfile
from typing import Sequence

import numpy as np

from ilvm_jax.data import store, store_format
from ilvm_jax.types import ValidationError


def _cfg(config, key):
  if config is None:
    return None
  try:
    return config.get(key, None)
  except (AttributeError, KeyError, TypeError):
    return getattr(config, key, None)


def check_config(path: str, num_past: int, num_future: int, num_actors: int, meta: dict,
                 data_config) -> None:
  """Raises ValidationError naming `path` and the config key the file does not fit.

  num_past / num_future / num_actors: P, T and N of the file; meta: its meta dict. Keys
  missing from `data_config` (or a None config) are not checked.
  """
  for key, got in (("num_past", num_past), ("num_future", num_future)):
    want = _cfg(data_config, key)
    if want is not None and int(want) != got:
      raise ValidationError(f"{path}: field '{key}': file has {got}, config data.{key}={want}")
  for key in ("length_m", "width_m", "cell_m"):
    want = _cfg(data_config, key)
    if want is not None and abs(float(want) - float(meta["grid"][key])) > 1e-6:
      raise ValidationError(f"{path}: field 'meta.grid.{key}': file has "
                            f"{meta['grid'][key]}, config data.{key}={want}")
  budget = _cfg(data_config, "max_actors")
  if budget is not None and num_actors > int(budget):
    raise ValidationError(f"{path}: field 'actors': {num_actors} actors exceed the padding "
                          f"budget data.max_actors={int(budget)}; raise data.max_actors")


def _header(path: str, zf: zipfile.ZipFile, key: str):
  """(dtype, shape) from the `.npy` header of member `key` (decodes only its first bytes)."""
  name = key + ".npy"
  try:
    with zf.open(name) as f:
      version = np.lib.format.read_magic(f)
      if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(f)
      else:
        shape, _, dtype = np.lib.format.read_array_header_2_0(f)
  except KeyError:
    raise ValidationError(f"{path}: field '{key}': missing key") from None
  except Exception as err:  # a bad deflate stream or npy header: the member cannot be decoded
    raise ValidationError(f"{path}: field '{key}': cannot decode ({type(err).__name__}: "
                          f"{err})") from None
  return dtype, shape


def check_file(path: str, data_config=None) -> dict:
  """Checks one scene file's headers and meta (see the module docstring); returns the meta."""
  path = os.fspath(path)
  meta = store.read_meta(path)   # opens the archive; version and required keys
  dims: dict = {}
  try:
    zf = zipfile.ZipFile(path)
  except (OSError, zipfile.BadZipFile) as err:
    raise ValidationError(f"{path}: field 'file': not a readable npz archive "
                          f"({type(err).__name__}: {err})") from None
  with zf:
    headers = {key: _header(path, zf, key) for key in store_format.ARRAY_SPEC}
    for key, (dtype, shape) in headers.items():
      store_format.check_spec(path, key, dtype, shape, dims)
    try:
      with zf.open("lidar_shape.npy") as f:
        lidar_shape = tuple(int(s) for s in np.lib.format.read_array(f, allow_pickle=False))
    except Exception as err:  # as in _header
      raise ValidationError(f"{path}: field 'lidar_shape': cannot decode "
                            f"({type(err).__name__}: {err})") from None
  grid = meta["grid"]
  if lidar_shape[:2] != store_format.grid_shape(grid):
    raise ValidationError(f"{path}: field 'lidar_shape': grid {lidar_shape[:2]} differs from "
                          f"meta grid {store_format.grid_shape(grid)}")
  if lidar_shape[2] != store_format.lidar_channels(grid):
    raise ValidationError(f"{path}: field 'lidar_shape': {lidar_shape[2]} channels, meta grid "
                          f"implies {store_format.lidar_channels(grid)}")
  map_shape = tuple(headers["map_u8"][1])
  if map_shape[:2] != lidar_shape[:2]:
    raise ValidationError(f"{path}: field 'map_u8': grid {map_shape[:2]} differs from lidar "
                          f"grid {lidar_shape[:2]}")
  if map_shape[2] != meta.get("num_map_channels", map_shape[2]):
    raise ValidationError(f"{path}: field 'map_u8': {map_shape[2]} channels, "
                          f"meta.num_map_channels = {meta['num_map_channels']}")
  n = dims["N"]
  if n != meta.get("num_actors", n):
    raise ValidationError(f"{path}: field 'meta.num_actors': {meta['num_actors']} but the "
                          f"file holds {n} actors")
  check_config(path, dims["P"], dims["T"], n, meta, data_config)
  return meta


def check_files(paths: Sequence[str], data_config=None) -> None:
  """`check_file` on every path; raises on the first bad one."""
  for p in paths:
    check_file(p, data_config)


def check_split(data_dir: str, split: str, data_config) -> list[str]:
  """Checks every file of `split` of `data_dir`; returns its paths ([] for an empty split)."""
  from ilvm_jax.data import loader
  paths = loader.scenes_for_split(data_dir, split, data_config, allow_empty=True)
  check_files(paths, data_config)
  return paths
