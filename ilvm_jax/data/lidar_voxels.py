"""LiDAR points -> sparse BEV occupancy: the voxels `Scene.lidar` is made of.

:func:`voxelize` turns ego-frame sweeps (simulated by `ilvm_jax.data.lidar`, or read from
nuScenes by `ilvm_jax.data.nuscenes_lidar`) into sparse occupied indices (i, j, c) of the
BEV grid (`ilvm_jax.geometry.BevGrid`, i along ego x, j along ego y) with channel
c = sweep * num_height_bins + height_bin (sweep 0 the oldest), as `Scene.lidar` expects;
:func:`densify` makes the dense (nx, ny, C) occupancy.
"""
from __future__ import annotations

import numpy as np

from ilvm_jax import geometry
from ilvm_jax.types import ValidationError


def num_height_bins(height_m: float, height_bin_m: float) -> int:
  """Number of height bins over [0, height_m); raises when height_bin_m does not divide it."""
  if not (height_m > 0):
    raise ValidationError(f"config key 'data.height_m': {height_m!r}, want > 0")
  if not (height_bin_m > 0):
    raise ValidationError(f"config key 'data.height_bin_m': {height_bin_m!r}, want > 0")
  n = int(round(height_m / height_bin_m))
  if n < 1 or abs(n * height_bin_m - height_m) > 1e-6 * max(1.0, height_m):
    raise ValidationError(f"config key 'data.height_bin_m': {height_bin_m!r} does not divide "
                          f"data.height_m = {height_m!r}")
  return n


def num_lidar_channels(num_sweeps: int, height_m: float, height_bin_m: float) -> int:
  """C_lidar = num_sweeps * num_height_bins (height and time raveled into channels)."""
  return int(num_sweeps) * num_height_bins(height_m, height_bin_m)


def voxelize(points_per_sweep, grid: geometry.BevGrid, height_m: float,
             height_bin_m: float) -> np.ndarray:
  """Sparse BEV occupancy of ego-frame sweeps.

  Args:
    points_per_sweep: S arrays (M_s, 3) in the ego frame at t, oldest sweep first.
    grid: the BEV grid. height_m: height range [0, height_m) above the ground.
    height_bin_m: height bin size.
  Returns:
    (V, 3) int16 unique occupied (i, j, c), lexicographically sorted, with
    c = sweep * num_height_bins + height_bin. Points outside the region or the height range
    are dropped.
  """
  nhb = num_height_bins(height_m, height_bin_m)
  nx, ny = grid.shape
  nc = len(points_per_sweep) * nhb
  if max(nx, ny, nc) > np.iinfo(np.int16).max:
    raise ValidationError(f"BEV grid {nx} x {ny} x {nc} channels too large for int16 indices "
                          "(config keys data.length_m / data.width_m / data.cell_m)")
  keys = []
  for s, pts in enumerate(points_per_sweep):
    p = np.asarray(pts, np.float64).reshape(-1, 3)
    ij = np.floor(grid.xy_to_ij(p[:, :2])).astype(np.int64)
    hb = np.floor(p[:, 2] / height_bin_m).astype(np.int64)
    ok = ((ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
          & (p[:, 2] >= 0) & (p[:, 2] < height_m))
    hb = np.minimum(hb[ok], nhb - 1)  # z just below height_m may round up to nhb
    keys.append((ij[ok, 0] * ny + ij[ok, 1]) * nc + s * nhb + hb)
  flat = np.unique(np.concatenate(keys)) if keys else np.zeros((0,), np.int64)
  c = flat % nc
  j = (flat // nc) % ny
  i = flat // (nc * ny)
  return np.stack([i, j, c], -1).astype(np.int16)


def densify(indices, nx: int, ny: int, num_channels: int, dtype=np.float32) -> np.ndarray:
  """(V, 3) sparse (i, j, c) -> (nx, ny, num_channels) occupancy in {0, 1}."""
  idx = np.asarray(indices).reshape(-1, 3).astype(np.int64)
  if len(idx) and ((idx < 0).any() or (idx[:, 0] >= nx).any() or (idx[:, 1] >= ny).any()
                   or (idx[:, 2] >= num_channels).any()):
    raise ValidationError(f"field 'lidar_indices': index out of range for grid "
                          f"({nx}, {ny}, {num_channels})")
  out = np.zeros((nx, ny, num_channels), dtype)
  out[idx[:, 0], idx[:, 1], idx[:, 2]] = 1
  return out
