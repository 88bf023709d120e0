"""SE(2) geometry and the bird's-eye-view (BEV) grid convention shared by every module.

Frames
------
All scene quantities live in the *ego frame at the current time t*: x points along the ego
heading (forward), y to the ego's left, yaw is measured counter-clockwise from +x, in
radians. Actor trajectories for the forecaster are expressed in each *actor's frame* (its
current box centre and heading), exactly like the paper.

BEV grid
--------
The region is `length_m` along x (ego heading) by `width_m` along y, centred on the ego.
A raster is an array of shape `(nx, ny, C)`: index `i` runs along x, index `j` along y, and
cell `(i, j)` has its centre at

    x = -length_m / 2 + (i + 0.5) * cell_m,   y = -width_m / 2 + (j + 0.5) * cell_m.

LiDAR voxels, map rasters, detection outputs (at a down-sampled grid) and rotated RoI Align
all use this single convention through :class:`BevGrid`.

Every function here works for numpy and jax.numpy inputs of any leading batch shape (pass
`xp=jnp` for jax; the default picks the module from the input).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np


def _xp(x):
  """numpy or jax.numpy, whichever owns `x`."""
  if type(x).__module__.startswith("jax") or "Tracer" in type(x).__name__:
    import jax.numpy as jnp
    return jnp
  return np


def wrap_angle(theta):
  """Wraps angles (rad) to [-pi, pi)."""
  xp = _xp(theta)
  return xp.mod(theta + math.pi, 2 * math.pi) - math.pi


def rotation_matrix(theta):
  """(..., ) rad -> (..., 2, 2) counter-clockwise rotation matrices."""
  xp = _xp(theta)
  c, s = xp.cos(theta), xp.sin(theta)
  return xp.stack([xp.stack([c, -s], -1), xp.stack([s, c], -1)], -2)


def to_frame(xy, origin_xy, origin_yaw):
  """Expresses points in the frame of a pose.

  Args:
    xy: (..., 2) points in the parent frame, metres.
    origin_xy: (..., 2) frame origin in the parent frame (broadcast against xy).
    origin_yaw: (...) frame heading in the parent frame, rad.
  Returns:
    (..., 2) points in the pose's frame.
  """
  xp = _xp(xy)
  d = xy - origin_xy
  c, s = xp.cos(origin_yaw), xp.sin(origin_yaw)
  return xp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def from_frame(xy, origin_xy, origin_yaw):
  """Inverse of :func:`to_frame`: points in a pose's frame -> parent frame."""
  xp = _xp(xy)
  c, s = xp.cos(origin_yaw), xp.sin(origin_yaw)
  x, y = xy[..., 0], xy[..., 1]
  return xp.stack([c * x - s * y, s * x + c * y], -1) + origin_xy


def relative_pose(xy_u, yaw_u, xy_v, yaw_v):
  """SE(2) pose of u in the frame of v (the receiver), as the SIM's edge features.

  Args:
    xy_u, xy_v: (..., 2) centres in a common frame, metres.
    yaw_u, yaw_v: (...) headings, rad.
  Returns:
    (..., 5): [dx, dy] offset of u in v's frame, cos and sin of (yaw_u - yaw_v), distance.
  """
  xp = _xp(xy_u)
  d = to_frame(xy_u, xy_v, yaw_v)
  dyaw = yaw_u - yaw_v
  dist = xp.sqrt(xp.sum(d * d, -1) + 1e-12)
  return xp.concatenate(
      [d, xp.cos(dyaw)[..., None], xp.sin(dyaw)[..., None], dist[..., None]], -1)


def box_corners(xy, yaw, length, width):
  """Corners of rotated boxes.

  Args:
    xy: (..., 2) centres, metres. yaw: (...) rad. length (along heading), width: (...) m.
  Returns:
    (..., 4, 2) corners, counter-clockwise starting at front-left.
  """
  xp = _xp(xy)
  hl, hw = length / 2, width / 2
  local = xp.stack([
      xp.stack([hl, hw], -1), xp.stack([-hl, hw], -1),
      xp.stack([-hl, -hw], -1), xp.stack([hl, -hw], -1)], -2)  # (..., 4, 2)
  rot = rotation_matrix(yaw)  # (..., 2, 2)
  return xp.einsum("...ij,...kj->...ki", rot, local) + xy[..., None, :]


def sumo_to_centre(front_xy, sumo_angle_deg, length):
  """SUMO vehicle pose -> box centre and yaw.

  SUMO reports the front-bumper position and an angle in degrees *clockwise from north*
  (+y). Our yaw is counter-clockwise from +x, in radians: yaw = pi/2 - angle.

  Args:
    front_xy: (..., 2) front bumper, metres. sumo_angle_deg: (...). length: (...) metres.
  Returns:
    centre (..., 2), yaw (...) in [-pi, pi).
  """
  xp = _xp(front_xy)
  yaw = wrap_angle(math.pi / 2 - xp.deg2rad(sumo_angle_deg))
  heading = xp.stack([xp.cos(yaw), xp.sin(yaw)], -1)
  return front_xy - heading * (length / 2)[..., None], yaw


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
    xp = _xp(xy)
    origin = xp.asarray([-self.length_m / 2, -self.width_m / 2], dtype=xy.dtype)
    return (xy - origin) / self.cell_m

  def ij_to_xy(self, ij):
    """Inverse of :meth:`xy_to_ij`."""
    xp = _xp(ij)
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
