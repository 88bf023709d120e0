"""Writing and reading scene files (the format, its version and its checks:
`ilvm_jax.data.store_format`).

`write_scene` writes one file atomically, with fixed zip member timestamps so that the same
scene and meta give byte-identical files; `read_meta`, `read_arrays` and `read_scene` check
every file on read. Every problem raises ONE `ValidationError` whose message is
`"{path}: field '{field}': {what}"`.
"""
from __future__ import annotations

import json
import os
import zipfile

import numpy as np

from ilvm_jax.data.store_format import (ACTOR_FIELDS, ARRAY_SPEC, EGO_FIELDS, FORMAT_VERSION,
                                        check_arrays, check_meta, check_spec, fail, field_error,
                                        grid_shape, lidar_channels)
from ilvm_jax.types import Actors, Ego, Scene

# Fixed timestamp of every zip member (the earliest a zip can hold): reproducible bytes.
_ZIP_DATE_TIME = (1980, 1, 1, 0, 0, 0)


def sparse_lidar(dense: np.ndarray) -> np.ndarray:
  """(nx, ny, C) 0/1 occupancy (float, bool or uint8) -> (V, 3) int16 sorted indices."""
  return np.stack(np.nonzero(np.asarray(dense)), -1).astype(np.int16).reshape(-1, 3)


def dense_lidar(indices: np.ndarray, shape) -> np.ndarray:
  """(V, 3) indices + (nx, ny, C) shape -> (nx, ny, C) float32 occupancy in {0, 1}."""
  out = np.zeros(tuple(int(s) for s in shape), np.float32)
  idx = np.asarray(indices, np.intp)
  out[idx[:, 0], idx[:, 1], idx[:, 2]] = 1.0
  return out


# ------------------------------------------------------------------------------ writing


def _json_default(o):
  if isinstance(o, np.integer):
    return int(o)
  if isinstance(o, np.floating):
    return float(o)
  if isinstance(o, np.bool_):
    return bool(o)
  if isinstance(o, np.ndarray):
    return o.tolist()
  raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def _scene_arrays(path, scene: Scene, meta: dict, lidar_indices) -> dict:
  """Scene (possibly padded) -> dict of canonical arrays of the format."""
  grid = meta["grid"]
  m = np.asarray(scene.map)
  if m.ndim != 3:
    fail(path, "map", f"shape {m.shape}, want (nx, ny, C_map)")
  if m.dtype == np.uint8:
    map_u8 = m
  else:
    m = m.astype(np.float32)
    if not (np.isfinite(m).all() and m.min(initial=0) >= 0 and m.max(initial=0) <= 1):
      fail(path, "map", "values must be finite and in [0, 1]")
    map_u8 = np.round(m * 255).astype(np.uint8)
  nx, ny = map_u8.shape[:2]
  if (nx, ny) != grid_shape(grid):
    fail(path, "map", f"grid {(nx, ny)} differs from meta grid {grid_shape(grid)}")
  if lidar_indices is None:
    dense = np.asarray(scene.lidar)
    if dense.ndim != 3 or dense.shape[:2] != (nx, ny):
      fail(path, "lidar", f"shape {dense.shape}, want ({nx}, {ny}, C_lidar)")
    if not np.isin(dense, (0, 1)).all():
      fail(path, "lidar", "values must be 0/1 occupancy")
    shape = dense.shape
    idx = sparse_lidar(dense)
  else:
    shape = (nx, ny, lidar_channels(grid))
    idx = np.asarray(lidar_indices)
    if idx.ndim != 2 or idx.shape[1] != 3 or not np.issubdtype(idx.dtype, np.integer):
      fail(path, "lidar_indices", f"shape {idx.shape} dtype {idx.dtype}, want (V, 3) int")
    if idx.size and ((idx < 0).any() or (idx >= np.asarray(shape)).any()):
      fail(path, "lidar_indices", f"index outside the dense shape {shape}")
    idx = np.unique(idx.astype(np.int16), axis=0).reshape(-1, 3)  # sorted == np.nonzero order
  if shape[2] != lidar_channels(grid):
    fail(path, "lidar", f"{shape[2]} channels, meta grid implies {lidar_channels(grid)}")
  if max(shape) > np.iinfo(np.int16).max:
    fail(path, "lidar", f"shape {shape} too large for int16 indices")

  actors = scene.actors
  actors.validate(path)
  keep = np.asarray(actors.valid, bool)
  out = {"lidar_indices": idx, "lidar_shape": np.asarray(shape, np.int32), "map_u8": map_u8}
  for name in ACTOR_FIELDS:
    out[f"actors.{name}"] = np.asarray(getattr(actors, name))[keep]
  for name in EGO_FIELDS:
    out[f"ego.{name}"] = np.asarray(getattr(scene.ego, name))
  # Canonical zeros at invalid steps.
  for prefix, mask in (("actors.past", "actors.past_valid"), ("actors.future", "actors.future_valid")):
    v = out[mask].astype(bool)
    out[f"{prefix}_xy_m"] = np.where(v[..., None], out[f"{prefix}_xy_m"], 0)
    out[f"{prefix}_yaw_rad"] = np.where(v, out[f"{prefix}_yaw_rad"], 0)
  for key, (dtype, _) in ARRAY_SPEC.items():
    out[key] = np.asarray(out[key]).astype(dtype, order="C")
  return out


def _write_member(zf: zipfile.ZipFile, key: str, arr: np.ndarray) -> None:
  """One `.npy` member with a fixed timestamp (what np.savez_compressed writes, minus the
  wall-clock date)."""
  info = zipfile.ZipInfo(key + ".npy", date_time=_ZIP_DATE_TIME)
  info.compress_type = zipfile.ZIP_DEFLATED
  info.external_attr = 0o644 << 16
  with zf.open(info, "w", force_zip64=True) as fid:
    np.lib.format.write_array(fid, arr, allow_pickle=False)


def write_scene(path: str, scene: Scene, meta: dict, *, lidar_indices=None) -> None:
  """Writes one scene file atomically (temp file in the same directory, fsync, rename).

  Args:
    path: destination, must end in `.npz`. A crash leaves at most `path + '.tmp'`, which
      `loader.list_scenes` ignores; an existing file at `path` is replaced only once the
      new one is complete.
    scene: one unbatched Scene. Padded actors (valid=False) are dropped. `scene.map` is
      float in [0, 1] (quantised to uint8) or already uint8. `scene.lidar` is dense 0/1
      occupancy (float, bool or uint8) of shape (nx, ny, C_lidar), unless `lidar_indices`
      is given, in which case `scene.lidar` is ignored (pass None).
    meta: the REQUIRED_META keys plus any extras (JSON-serialisable); `format_version`,
      `num_actors` and `num_map_channels` are filled in here.
    lidar_indices: optional (V, 3) integer occupied voxels (i, j, c); the dense shape is
      (nx, ny) of the map and C_lidar = num_sweeps * num_height_bins from meta['grid'].
  Raises:
    ValidationError naming `path` and the field for inconsistent input.
  """
  path = os.fspath(path)
  if not path.endswith(".npz"):
    fail(path, "path", "scene files must end in .npz")
  meta = dict(meta)
  if meta.setdefault("format_version", FORMAT_VERSION) != FORMAT_VERSION:
    fail(path, "meta.format_version", f"writer only writes version {FORMAT_VERSION}")
  check_meta(path, meta)
  arrays = _scene_arrays(path, scene, meta, lidar_indices)
  meta["num_actors"] = int(arrays["actors.xy_m"].shape[0])
  meta["num_map_channels"] = int(arrays["map_u8"].shape[2])
  try:
    meta_json = json.dumps(meta, sort_keys=True, default=_json_default, allow_nan=False)
  except (TypeError, ValueError) as err:
    raise field_error(path, "meta", f"not JSON serialisable: {err}") from None
  arrays["meta"] = np.asarray(meta_json)

  tmp = path + ".tmp"
  try:
    with open(tmp, "wb") as f:
      with zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        for key in ["meta"] + list(ARRAY_SPEC):
          _write_member(zf, key, arrays[key])
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise
  try:  # Make the rename durable; not all file systems allow fsync on a directory.
    dfd = os.open(os.path.dirname(os.path.abspath(path)), os.O_RDONLY)
    try:
      os.fsync(dfd)
    finally:
      os.close(dfd)
  except OSError:
    pass


# ------------------------------------------------------------------------------ reading


def _open(path):
  try:
    with open(path, "rb") as f:
      head = f.read(4)
  except FileNotFoundError:
    raise field_error(path, "file", "no such file") from None
  except OSError as err:
    raise field_error(path, "file", f"cannot be read ({err.strerror})") from None
  if head not in (b"PK\x03\x04", b"PK\x05\x06", b"\x93NUM"):  # zip (or empty zip), .npy
    raise field_error(path, "file", f"not an npz archive (starts with {head!r}, not a zip signature)")
  try:
    z = np.load(path, allow_pickle=False)
  except FileNotFoundError:
    raise field_error(path, "file", "no such file") from None
  except Exception as err:  # BadZipFile, truncated header, not an npz at all, ...
    raise field_error(path, "file", f"not a readable npz archive ({type(err).__name__}: {err})") from None
  if not isinstance(z, np.lib.npyio.NpzFile):
    raise field_error(path, "file", "a single .npy array, not an npz archive")
  return z


def _member(path, z, key):
  if key not in z.files:
    fail(path, key, "missing key")
  try:
    return z[key]
  except Exception as err:  # CRC errors, truncated deflate streams, bad headers
    raise field_error(path, key, f"cannot decode ({type(err).__name__}: {err})") from None


def _meta_from(path, z) -> dict:
  raw = _member(path, z, "meta")
  if raw.shape != () or raw.dtype.kind != "U":
    fail(path, "meta", f"dtype {raw.dtype} shape {raw.shape}, want a unicode scalar")
  try:
    meta = json.loads(str(raw[()]))
  except ValueError as err:
    raise field_error(path, "meta", f"invalid JSON ({err})") from None
  check_meta(path, meta)
  return meta


def read_meta(path: str) -> dict:
  """Only the meta of a scene file (decodes one small member; for split listing)."""
  path = os.fspath(path)
  with _open(path) as z:
    return _meta_from(path, z)


def read_arrays(path: str) -> tuple[dict, dict]:
  """The validated compact arrays of a scene file (sparse LiDAR, uint8 map) and its meta.

  This is what the loader caches: a few hundred kB per scene instead of the dense grids.
  """
  path = os.fspath(path)
  with _open(path) as z:
    meta = _meta_from(path, z)
    arrays, dims = {}, {}
    for key in ARRAY_SPEC:
      a = _member(path, z, key)
      check_spec(path, key, a.dtype, a.shape, dims)
      arrays[key] = a
  check_arrays(path, arrays, meta)
  return arrays, meta


def scene_from_arrays(a: dict) -> Scene:
  """Compact arrays (from `read_arrays`) -> unpadded Scene, dense float32 LiDAR and map."""
  n = a["actors.xy_m"].shape[0]
  actors = Actors(valid=np.ones((n,), bool),
                  **{name: a[f"actors.{name}"] for name in ACTOR_FIELDS})
  ego = Ego(**{name: a[f"ego.{name}"] for name in EGO_FIELDS})
  return Scene(lidar=dense_lidar(a["lidar_indices"], a["lidar_shape"]),
               map=a["map_u8"].astype(np.float32) / np.float32(255.0),
               actors=actors, ego=ego)


def read_scene(path: str) -> tuple[Scene, dict]:
  """Reads and validates one scene file.

  Returns:
    (scene, meta): the unpadded Scene (N real actors, all valid; lidar (nx, ny, C_lidar)
    float32 in {0, 1}; map (nx, ny, C_map) float32 = uint8 / 255) and the meta dict.
  Raises:
    ValidationError naming the file and the field.
  """
  path = os.fspath(path)
  arrays, meta = read_arrays(path)
  scene = scene_from_arrays(arrays)
  scene.validate(source=path)
  return scene, meta
