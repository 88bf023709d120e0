"""The bird's-eye-view (BEV) grid convention shared by every module.

The region is `length_m` along x (ego heading) by `width_m` along y, centred on the ego
(frames: `ilvm_jax.geometry.frames`). A raster is an array of shape `(nx, ny, C)`: index `i`
runs along x, index `j` along y, and cell `(i, j)` has its centre at

    x = -length_m / 2 + (i + 0.5) * cell_m,   y = -width_m / 2 + (j + 0.5) * cell_m.

LiDAR voxels, map rasters, detection outputs (at a down-sampled grid) and rotated RoI Align
all use this single convention through :class:`BevGrid`.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ilvm_jax.geometry.frames import array_module


@dataclasses.dataclass(frozen=True)
class BevGrid:
  """The BEV raster geometry (see module docstring for the index convention).

  Attributes:
    length_m: extent along ego x (paper: 144 m).
    width_m: extent along ego y (paper: 80 m).
    cell_m: cell size (paper: 0.2 m).
  """
  length_m: float = 144.0
  width_m: float = 80.0
  cell_m: float = 0.2

  @property
  def shape(self) -> tuple[int, int]:
    """(nx, ny)."""
    return (int(round(self.length_m / self.cell_m)), int(round(self.width_m / self.cell_m)))

  def downsampled(self, factor: int) -> "BevGrid":
    """The grid of a feature map down-sampled by `factor` (same extent, larger cells)."""
    return BevGrid(self.length_m, self.width_m, self.cell_m * factor)

  def xy_to_ij(self, xy):
    """(..., 2) metres -> (..., 2) continuous cell coordinates (i, j); cell centres are at
    integer + 0.5, the region spans [0, nx) x [0, ny)."""
    xp = array_module(xy)
    origin = xp.asarray([-self.length_m / 2, -self.width_m / 2], dtype=xy.dtype)
    return (xy - origin) / self.cell_m

  def ij_to_xy(self, ij):
    """Inverse of :meth:`xy_to_ij`."""
    xp = array_module(ij)
    origin = xp.asarray([-self.length_m / 2, -self.width_m / 2], dtype=ij.dtype)
    return ij * self.cell_m + origin

  def cell_centres(self):
    """(nx, ny, 2) float32 centres of all cells, metres."""
    nx, ny = self.shape
    i = (np.arange(nx, dtype=np.float32) + 0.5)
    j = (np.arange(ny, dtype=np.float32) + 0.5)
    ij = np.stack(np.meshgrid(i, j, indexing="ij"), -1)
    return self.ij_to_xy(ij).astype(np.float32)

  def contains(self, xy):
    """(..., 2) -> (...) bool, inside the region."""
    return ((np.abs(xy[..., 0]) < self.length_m / 2) & (np.abs(xy[..., 1]) < self.width_m / 2))
