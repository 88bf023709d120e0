"""On-disk scene format (version 2): one compressed `.npz` per scene, validated on read.

This module is the format: what a file holds (`ARRAY_SPEC`, `REQUIRED_META`), its version
and the checks every file passes; `ilvm_jax.data.store` writes and reads the files.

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

import math

import numpy as np

from ilvm_jax.geometry import BevGrid
from ilvm_jax.types import CLASS_NAMES, Actors, ValidationError

FORMAT_VERSION = 2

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
ACTOR_FIELDS = [k.split(".", 1)[1] for k in ARRAY_SPEC if k.startswith("actors.")]
EGO_FIELDS = [k.split(".", 1)[1] for k in ARRAY_SPEC if k.startswith("ego.")]


def field_error(path, field, msg) -> ValidationError:
  return ValidationError(f"{path}: field '{field}': {msg}")


def fail(path, field, msg):
  raise field_error(path, field, msg)


def num_height_bins(grid: dict) -> int:
  """Height bins of the LiDAR voxelisation: round(height_m / height_bin_m)."""
  return int(round(float(grid["height_m"]) / float(grid["height_bin_m"])))


def lidar_channels(grid: dict) -> int:
  """C_lidar = num_sweeps * num_height_bins (channel c = sweep * bins + height_bin)."""
  return int(grid["num_sweeps"]) * num_height_bins(grid)


def grid_shape(grid: dict) -> tuple[int, int]:
  """(nx, ny) of a meta `grid` dict (see `ilvm_jax.geometry.BevGrid`)."""
  return BevGrid(float(grid["length_m"]), float(grid["width_m"]), float(grid["cell_m"])).shape


def check_meta(path, meta: dict):
  """Required meta keys and their types (both for writing and reading)."""
  if not isinstance(meta, dict):
    fail(path, "meta", f"want a JSON object, got {type(meta).__name__}")
  v = meta.get("format_version")
  if v is None:
    fail(path, "meta.format_version", "missing")
  if v != FORMAT_VERSION:
    fail(path, "meta.format_version",
          f"version {v!r}, this code reads {FORMAT_VERSION}; regenerate the dataset into a new "
          "directory (python -m ilvm_jax.data.generate --out_dir NEW_DIR, or python train.py "
          "with a data.data_dir that does not exist yet)")
  for key, typ in REQUIRED_META.items():
    if key not in meta:
      fail(path, f"meta.{key}", "missing")
    val = meta[key]
    if isinstance(val, bool) or not isinstance(val, typ):
      fail(path, f"meta.{key}", f"value {val!r} ({type(val).__name__}), want {typ}")
  grid = meta["grid"]
  for key in GRID_KEYS:
    if key not in grid:
      fail(path, f"meta.grid.{key}", "missing")
    val = grid[key]
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val) \
        or val <= 0:
      fail(path, f"meta.grid.{key}", f"value {val!r}, want a positive number")
  if int(grid["num_sweeps"]) != grid["num_sweeps"]:
    fail(path, "meta.grid.num_sweeps", f"value {grid['num_sweeps']!r}, want an integer")


def check_spec(path, key: str, dtype, shape: tuple, dims: dict) -> None:
  """Raises ValidationError unless member `key` of ARRAY_SPEC has its dtype and shape.

  `dims` binds the shape symbols (N, P, T, ...) across the members of one file: the first
  member that uses a symbol sets it (pass the same dict for every member, in ARRAY_SPEC
  order).
  """
  want_dtype, spec = ARRAY_SPEC[key]
  if np.dtype(dtype) != np.dtype(want_dtype):
    fail(path, key, f"dtype {np.dtype(dtype)}, want {np.dtype(want_dtype)}")
  shape, want = tuple(shape), []
  for s in spec:
    if isinstance(s, str):
      dims.setdefault(s, shape[len(want)] if len(shape) > len(want) else -1)
      want.append(dims[s])
    else:
      want.append(s)
  if shape != tuple(want):
    sym = "(" + ", ".join(str(s) for s in spec) + ("," if len(spec) == 1 else "") + ")"
    fail(path, key, f"shape {shape}, want {sym} = {tuple(want)}")


def check_arrays(path, a: dict, meta: dict):
  """Format checks beyond dtype / shape: ranges, finiteness and meta consistency."""
  grid = meta["grid"]
  shape = tuple(int(s) for s in a["lidar_shape"])
  if min(shape) <= 0:
    fail(path, "lidar_shape", f"{shape}, want positive sizes")
  if shape[:2] != grid_shape(grid):
    fail(path, "lidar_shape", f"grid {shape[:2]} differs from meta grid {grid_shape(grid)}")
  if shape[2] != lidar_channels(grid):
    fail(path, "lidar_shape", f"{shape[2]} channels, meta grid implies {lidar_channels(grid)}")
  if a["map_u8"].shape[:2] != shape[:2]:
    fail(path, "map_u8", f"grid {a['map_u8'].shape[:2]} differs from lidar grid {shape[:2]}")
  if a["map_u8"].shape[2] != meta.get("num_map_channels", a["map_u8"].shape[2]):
    fail(path, "map_u8", f"{a['map_u8'].shape[2]} channels, meta.num_map_channels = "
          f"{meta['num_map_channels']}")
  idx = a["lidar_indices"]
  if idx.size and ((idx < 0).any() or (idx >= np.asarray(shape)).any()):
    fail(path, "lidar_indices", f"index outside the dense shape {shape}")
  n = a["actors.xy_m"].shape[0]
  if n != meta.get("num_actors", n):
    fail(path, "meta.num_actors", f"{meta['num_actors']} but the file holds {n} actors")
  n_actors = a["actors.xy_m"].shape[0]
  Actors(valid=np.ones((n_actors,), bool),
         **{name: a[f"actors.{name}"] for name in ACTOR_FIELDS}).validate(path)
  cls = a["actors.class_id"]
  if ((cls < 0) | (cls >= len(CLASS_NAMES))).any():
    fail(path, "actors.class_id", f"values outside [0, {len(CLASS_NAMES)})")
  if (a["actors.track_id"] < 0).any():
    fail(path, "actors.track_id", "negative id for a stored (real) actor")
  for name in ("length_m", "width_m", "speed_mps"):
    if not np.isfinite(a[f"ego.{name}"]):
      fail(path, f"ego.{name}", "non-finite value")
  for name in ("past_xy_m", "past_yaw_rad"):
    if not np.isfinite(a[f"ego.{name}"]).all():
      fail(path, f"ego.{name}", "non-finite (NaN/inf) value")
  fv = a["ego.future_valid"]
  for name, mask in (("future_xy_m", fv[:, None]), ("future_yaw_rad", fv)):
    if (~np.isfinite(a[f"ego.{name}"]) & mask).any():
      fail(path, f"ego.{name}", "non-finite (NaN/inf) value at a valid step")
  for name in ("past_yaw_rad", "future_yaw_rad"):
    mask = a[f"actors.{name.replace('yaw_rad', 'valid')}"]
    if (~np.isfinite(a[f"actors.{name}"]) & mask).any():
      fail(path, f"actors.{name}", "non-finite (NaN/inf) value at a valid step")
