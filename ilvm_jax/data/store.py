"""On-disk scene format (version 2): one compressed `.npz` per scene, validated on read.

File layout
-----------
A scene file is a zip archive of `.npy` members (the format of `np.savez_compressed`,
readable by `np.load`), written with fixed member timestamps so that the same scene and
meta give byte-identical files. Member keys (N real actors, N may be 0; P past steps;
T future waypoints; V occupied LiDAR voxels; (nx, ny) the BEV grid, see
`ilvm_jax.geometry`):

=====================  ============  =====================================================
key                    dtype         shape / meaning
=====================  ============  =====================================================
meta                   unicode, ()   JSON object, see "Meta" below
lidar_indices          int16         (V, 3) occupied voxels (i, j, c), lexicographically
                                     sorted and unique; all other voxels are empty
lidar_shape            int32         (3,) dense LiDAR shape (nx, ny, C_lidar)
map_u8                 uint8         (nx, ny, C_map) map raster quantised as round(255 * v)
actors.xy_m            float32       (N, 2) box centre at t, ego frame
actors.yaw_rad         float32       (N,)
actors.length_m        float32       (N,)
actors.width_m         float32       (N,)
actors.speed_mps       float32       (N,)
actors.class_id        int32         (N,) index into `ilvm_jax.types.CLASS_NAMES`
actors.track_id        int32         (N,) simulated vehicle id (>= 0)
actors.past_xy_m       float32       (N, P, 2)
actors.past_yaw_rad    float32       (N, P)
actors.past_valid      bool          (N, P)
actors.future_xy_m     float32       (N, T, 2)
actors.future_yaw_rad  float32       (N, T)
actors.future_valid    bool          (N, T)
actors.num_points_last int32         (N,) LiDAR returns on the box in the latest sweep (t)
actors.num_points_all  int32         (N,) LiDAR returns on the box over all sweeps
ego.length_m           float32       ()
ego.width_m            float32       ()
ego.speed_mps          float32       ()
ego.past_xy_m          float32       (P, 2)
ego.past_yaw_rad       float32       (P,)
ego.future_xy_m        float32       (T, 2)
ego.future_yaw_rad     float32       (T,)
ego.future_valid       bool          (T,)
=====================  ============  =====================================================

Only real actors are stored (no padding, so no `actors.valid`: every stored actor is
valid); the loader pads to `data.max_actors`. Coordinates at invalid past / future steps
are stored as 0 (the writer zeroes them), so files are canonical.

Meta
----
Required keys: `format_version` (int, == FORMAT_VERSION, filled by the writer),
`network_id` (int), `network_family` (str: grid | spider | random | ...), `scene_index`
(int), `seed` (int), `time_s` (float, simulation time of t), `ego_id` (str, SUMO vehicle id
of the ego), `grid` (dict: `length_m`, `width_m`, `cell_m`, `height_m`, `height_bin_m`,
`num_sweeps`). Filled by the writer: `num_actors` (int), `num_map_channels` (int). Any
other JSON-serialisable key is kept as is (e.g. `map_channels`, `num_past`, sim settings).

Versions: 2 added `actors.num_points_last` / `actors.num_points_all` (the visibility of
each labelled actor, `Actors.visible`). A file of another version is refused with one error
that names it and says how to regenerate (the default data directory changes with the
version, so `python train.py` regenerates instead of reading an old cache).

Consistency checked on read: (nx, ny) == `BevGrid(length_m, width_m, cell_m).shape`,
C_lidar == num_sweeps * round(height_m / height_bin_m) (the channel layout of
`Scene.lidar`), C_map == num_map_channels, N == num_actors.

Every problem (truncated / corrupt zip, missing key, wrong dtype or shape, non-finite
coordinates, out-of-range index, wrong version) raises ONE `ValidationError` whose
message is `"{path}: field '{field}': {what}"`.
"""
from __future__ import annotations

import json
import math
import os
import zipfile

import numpy as np

from ilvm_jax.geometry import BevGrid
from ilvm_jax.types import CLASS_NAMES, Actors, Ego, Scene, ValidationError

FORMAT_VERSION = 2

# Fixed timestamp of every zip member (the earliest a zip can hold): reproducible bytes.
_ZIP_DATE_TIME = (1980, 1, 1, 0, 0, 0)

REQUIRED_META = {
    "network_id": int, "network_family": str, "scene_index": int, "seed": int,
    "time_s": (int, float), "ego_id": str, "grid": dict,
}
GRID_KEYS = ("length_m", "width_m", "cell_m", "height_m", "height_bin_m", "num_sweeps")

# key -> (dtype, symbolic shape). Symbols are bound on first use and must then agree.
ARRAY_SPEC = {
    "lidar_indices": (np.int16, ("V", 3)),
    "lidar_shape": (np.int32, (3,)),
    "map_u8": (np.uint8, ("nx", "ny", "Cm")),
    "actors.xy_m": (np.float32, ("N", 2)),
    "actors.yaw_rad": (np.float32, ("N",)),
    "actors.length_m": (np.float32, ("N",)),
    "actors.width_m": (np.float32, ("N",)),
    "actors.speed_mps": (np.float32, ("N",)),
    "actors.class_id": (np.int32, ("N",)),
    "actors.track_id": (np.int32, ("N",)),
    "actors.past_xy_m": (np.float32, ("N", "P", 2)),
    "actors.past_yaw_rad": (np.float32, ("N", "P")),
    "actors.past_valid": (np.bool_, ("N", "P")),
    "actors.future_xy_m": (np.float32, ("N", "T", 2)),
    "actors.future_yaw_rad": (np.float32, ("N", "T")),
    "actors.future_valid": (np.bool_, ("N", "T")),
    "actors.num_points_last": (np.int32, ("N",)),
    "actors.num_points_all": (np.int32, ("N",)),
    "ego.length_m": (np.float32, ()),
    "ego.width_m": (np.float32, ()),
    "ego.speed_mps": (np.float32, ()),
    "ego.past_xy_m": (np.float32, ("P", 2)),
    "ego.past_yaw_rad": (np.float32, ("P",)),
    "ego.future_xy_m": (np.float32, ("T", 2)),
    "ego.future_yaw_rad": (np.float32, ("T",)),
    "ego.future_valid": (np.bool_, ("T",)),
}
_ACTOR_FIELDS = [k.split(".", 1)[1] for k in ARRAY_SPEC if k.startswith("actors.")]
_EGO_FIELDS = [k.split(".", 1)[1] for k in ARRAY_SPEC if k.startswith("ego.")]


def _err(path, field, msg) -> ValidationError:
  return ValidationError(f"{path}: field '{field}': {msg}")


def _fail(path, field, msg):
  raise _err(path, field, msg)


def num_height_bins(grid: dict) -> int:
  """Height bins of the LiDAR voxelisation: round(height_m / height_bin_m)."""
  return int(round(float(grid["height_m"]) / float(grid["height_bin_m"])))


def lidar_channels(grid: dict) -> int:
  """C_lidar = num_sweeps * num_height_bins (channel c = sweep * bins + height_bin)."""
  return int(grid["num_sweeps"]) * num_height_bins(grid)


def grid_shape(grid: dict) -> tuple[int, int]:
  """(nx, ny) of a meta `grid` dict (see `ilvm_jax.geometry.BevGrid`)."""
  return BevGrid(float(grid["length_m"]), float(grid["width_m"]), float(grid["cell_m"])).shape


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


def _check_meta(path, meta: dict):
  """Required meta keys and their types (both for writing and reading)."""
  if not isinstance(meta, dict):
    _fail(path, "meta", f"want a JSON object, got {type(meta).__name__}")
  v = meta.get("format_version")
  if v is None:
    _fail(path, "meta.format_version", "missing")
  if v != FORMAT_VERSION:
    _fail(path, "meta.format_version",
          f"version {v!r}, this code reads {FORMAT_VERSION}; regenerate the dataset into a new "
          "directory (python -m ilvm_jax.data.generate --out_dir NEW_DIR, or python train.py "
          "with a data.data_dir that does not exist yet)")
  for key, typ in REQUIRED_META.items():
    if key not in meta:
      _fail(path, f"meta.{key}", "missing")
    val = meta[key]
    if isinstance(val, bool) or not isinstance(val, typ):
      _fail(path, f"meta.{key}", f"value {val!r} ({type(val).__name__}), want {typ}")
  grid = meta["grid"]
  for key in GRID_KEYS:
    if key not in grid:
      _fail(path, f"meta.grid.{key}", "missing")
    val = grid[key]
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val) \
        or val <= 0:
      _fail(path, f"meta.grid.{key}", f"value {val!r}, want a positive number")
  if int(grid["num_sweeps"]) != grid["num_sweeps"]:
    _fail(path, "meta.grid.num_sweeps", f"value {grid['num_sweeps']!r}, want an integer")


def _scene_arrays(path, scene: Scene, meta: dict, lidar_indices) -> dict:
  """Scene (possibly padded) -> dict of canonical arrays of the format."""
  grid = meta["grid"]
  m = np.asarray(scene.map)
  if m.ndim != 3:
    _fail(path, "map", f"shape {m.shape}, want (nx, ny, C_map)")
  if m.dtype == np.uint8:
    map_u8 = m
  else:
    m = m.astype(np.float32)
    if not (np.isfinite(m).all() and m.min(initial=0) >= 0 and m.max(initial=0) <= 1):
      _fail(path, "map", "values must be finite and in [0, 1]")
    map_u8 = np.round(m * 255).astype(np.uint8)
  nx, ny = map_u8.shape[:2]
  if (nx, ny) != grid_shape(grid):
    _fail(path, "map", f"grid {(nx, ny)} differs from meta grid {grid_shape(grid)}")
  if lidar_indices is None:
    dense = np.asarray(scene.lidar)
    if dense.ndim != 3 or dense.shape[:2] != (nx, ny):
      _fail(path, "lidar", f"shape {dense.shape}, want ({nx}, {ny}, C_lidar)")
    if not np.isin(dense, (0, 1)).all():
      _fail(path, "lidar", "values must be 0/1 occupancy")
    shape = dense.shape
    idx = sparse_lidar(dense)
  else:
    shape = (nx, ny, lidar_channels(grid))
    idx = np.asarray(lidar_indices)
    if idx.ndim != 2 or idx.shape[1] != 3 or not np.issubdtype(idx.dtype, np.integer):
      _fail(path, "lidar_indices", f"shape {idx.shape} dtype {idx.dtype}, want (V, 3) int")
    if idx.size and ((idx < 0).any() or (idx >= np.asarray(shape)).any()):
      _fail(path, "lidar_indices", f"index outside the dense shape {shape}")
    idx = np.unique(idx.astype(np.int16), axis=0).reshape(-1, 3)  # sorted == np.nonzero order
  if shape[2] != lidar_channels(grid):
    _fail(path, "lidar", f"{shape[2]} channels, meta grid implies {lidar_channels(grid)}")
  if max(shape) > np.iinfo(np.int16).max:
    _fail(path, "lidar", f"shape {shape} too large for int16 indices")

  actors = scene.actors
  actors.validate(path)
  keep = np.asarray(actors.valid, bool)
  out = {"lidar_indices": idx, "lidar_shape": np.asarray(shape, np.int32), "map_u8": map_u8}
  for name in _ACTOR_FIELDS:
    out[f"actors.{name}"] = np.asarray(getattr(actors, name))[keep]
  for name in _EGO_FIELDS:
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
    _fail(path, "path", "scene files must end in .npz")
  meta = dict(meta)
  if meta.setdefault("format_version", FORMAT_VERSION) != FORMAT_VERSION:
    _fail(path, "meta.format_version", f"writer only writes version {FORMAT_VERSION}")
  _check_meta(path, meta)
  arrays = _scene_arrays(path, scene, meta, lidar_indices)
  meta["num_actors"] = int(arrays["actors.xy_m"].shape[0])
  meta["num_map_channels"] = int(arrays["map_u8"].shape[2])
  try:
    meta_json = json.dumps(meta, sort_keys=True, default=_json_default, allow_nan=False)
  except (TypeError, ValueError) as err:
    raise _err(path, "meta", f"not JSON serialisable: {err}") from None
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
    raise _err(path, "file", "no such file") from None
  except OSError as err:
    raise _err(path, "file", f"cannot be read ({err.strerror})") from None
  if head not in (b"PK\x03\x04", b"PK\x05\x06", b"\x93NUM"):  # zip (or empty zip), .npy
    raise _err(path, "file", f"not an npz archive (starts with {head!r}, not a zip signature)")
  try:
    z = np.load(path, allow_pickle=False)
  except FileNotFoundError:
    raise _err(path, "file", "no such file") from None
  except Exception as err:  # BadZipFile, truncated header, not an npz at all, ...
    raise _err(path, "file", f"not a readable npz archive ({type(err).__name__}: {err})") from None
  if not isinstance(z, np.lib.npyio.NpzFile):
    raise _err(path, "file", "a single .npy array, not an npz archive")
  return z


def _member(path, z, key):
  if key not in z.files:
    _fail(path, key, "missing key")
  try:
    return z[key]
  except Exception as err:  # CRC errors, truncated deflate streams, bad headers
    raise _err(path, key, f"cannot decode ({type(err).__name__}: {err})") from None


def _meta_from(path, z) -> dict:
  raw = _member(path, z, "meta")
  if raw.shape != () or raw.dtype.kind != "U":
    _fail(path, "meta", f"dtype {raw.dtype} shape {raw.shape}, want a unicode scalar")
  try:
    meta = json.loads(str(raw[()]))
  except ValueError as err:
    raise _err(path, "meta", f"invalid JSON ({err})") from None
  _check_meta(path, meta)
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
  _check_arrays(path, arrays, meta)
  return arrays, meta


def check_spec(path, key: str, dtype, shape: tuple, dims: dict) -> None:
  """Raises ValidationError unless member `key` of ARRAY_SPEC has its dtype and shape.

  `dims` binds the shape symbols (N, P, T, ...) across the members of one file: the first
  member that uses a symbol sets it (pass the same dict for every member, in ARRAY_SPEC
  order).
  """
  want_dtype, spec = ARRAY_SPEC[key]
  if np.dtype(dtype) != np.dtype(want_dtype):
    _fail(path, key, f"dtype {np.dtype(dtype)}, want {np.dtype(want_dtype)}")
  shape, want = tuple(shape), []
  for s in spec:
    if isinstance(s, str):
      dims.setdefault(s, shape[len(want)] if len(shape) > len(want) else -1)
      want.append(dims[s])
    else:
      want.append(s)
  if shape != tuple(want):
    sym = "(" + ", ".join(str(s) for s in spec) + ("," if len(spec) == 1 else "") + ")"
    _fail(path, key, f"shape {shape}, want {sym} = {tuple(want)}")


def _check_arrays(path, a: dict, meta: dict):
  """Format checks beyond dtype / shape: ranges, finiteness and meta consistency."""
  grid = meta["grid"]
  shape = tuple(int(s) for s in a["lidar_shape"])
  if min(shape) <= 0:
    _fail(path, "lidar_shape", f"{shape}, want positive sizes")
  if shape[:2] != grid_shape(grid):
    _fail(path, "lidar_shape", f"grid {shape[:2]} differs from meta grid {grid_shape(grid)}")
  if shape[2] != lidar_channels(grid):
    _fail(path, "lidar_shape", f"{shape[2]} channels, meta grid implies {lidar_channels(grid)}")
  if a["map_u8"].shape[:2] != shape[:2]:
    _fail(path, "map_u8", f"grid {a['map_u8'].shape[:2]} differs from lidar grid {shape[:2]}")
  if a["map_u8"].shape[2] != meta.get("num_map_channels", a["map_u8"].shape[2]):
    _fail(path, "map_u8", f"{a['map_u8'].shape[2]} channels, meta.num_map_channels = "
          f"{meta['num_map_channels']}")
  idx = a["lidar_indices"]
  if idx.size and ((idx < 0).any() or (idx >= np.asarray(shape)).any()):
    _fail(path, "lidar_indices", f"index outside the dense shape {shape}")
  n = a["actors.xy_m"].shape[0]
  if n != meta.get("num_actors", n):
    _fail(path, "meta.num_actors", f"{meta['num_actors']} but the file holds {n} actors")
  n_actors = a["actors.xy_m"].shape[0]
  Actors(valid=np.ones((n_actors,), bool),
         **{name: a[f"actors.{name}"] for name in _ACTOR_FIELDS}).validate(path)
  cls = a["actors.class_id"]
  if ((cls < 0) | (cls >= len(CLASS_NAMES))).any():
    _fail(path, "actors.class_id", f"values outside [0, {len(CLASS_NAMES)})")
  if (a["actors.track_id"] < 0).any():
    _fail(path, "actors.track_id", "negative id for a stored (real) actor")
  for name in ("length_m", "width_m", "speed_mps"):
    if not np.isfinite(a[f"ego.{name}"]):
      _fail(path, f"ego.{name}", "non-finite value")
  for name in ("past_xy_m", "past_yaw_rad"):
    if not np.isfinite(a[f"ego.{name}"]).all():
      _fail(path, f"ego.{name}", "non-finite (NaN/inf) value")
  fv = a["ego.future_valid"]
  for name, mask in (("future_xy_m", fv[:, None]), ("future_yaw_rad", fv)):
    if (~np.isfinite(a[f"ego.{name}"]) & mask).any():
      _fail(path, f"ego.{name}", "non-finite (NaN/inf) value at a valid step")
  for name in ("past_yaw_rad", "future_yaw_rad"):
    mask = a[f"actors.{name.replace('yaw_rad', 'valid')}"]
    if (~np.isfinite(a[f"actors.{name}"]) & mask).any():
      _fail(path, f"actors.{name}", "non-finite (NaN/inf) value at a valid step")


def scene_from_arrays(a: dict) -> Scene:
  """Compact arrays (from `read_arrays`) -> unpadded Scene, dense float32 LiDAR and map."""
  n = a["actors.xy_m"].shape[0]
  actors = Actors(valid=np.ones((n,), bool),
                  **{name: a[f"actors.{name}"] for name in _ACTOR_FIELDS})
  ego = Ego(**{name: a[f"ego.{name}"] for name in _EGO_FIELDS})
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
