"""Rotated RoI Align and the per-actor CNN (paper: "Actor Feature Extraction").

For every actor a `(R, R)` grid of points is laid out in the actor's frame (its centre and
heading): rows along the heading from `-behind_m` to `+ahead_m`, columns across it from
`-side_m` (the actor's right) to `+side_m` (its left), one point at the centre of each of the
R x R bins (one sample per bin: the paper's bins, 2 m at 40 x 40 over 80 m, are about the size
of a feature cell, so RoI Align's multi-sample averaging is left out). Each point is read from
the BEV feature map by bilinear interpolation between the four surrounding cell centres;
cells outside the map read as zeros (so points within half a cell of the border blend towards
zero, points further out are exactly zero).

Gradients: `rotated_roi_align` has a custom VJP. The backward of a gather is a scatter-add,
which dominates on XLA CPU; the custom backward does ONE scatter-add (`segment_sum`) of all
four bilinear corners over flattened (batch, cell) indices instead of four, and keeps only
the indices and weights as residuals (about a quarter faster than autodiff on XLA:CPU:
docs/results.md, "Rotated RoI Align backward"). Gradients flow to the features only:
sampling positions (detections or ground-truth boxes) are treated as constants
(`stop_gradient`), their cotangents are zero. `rotated_roi_align_reference` is the same forward differentiated by
plain autodiff (for tests and comparison).
"""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from ilvm_jax.geometry import BevGrid
from ilvm_jax.model.backbone import num_groups


def roi_shape(size) -> tuple[int, int]:
  """`size` R -> (R, R); a pair (rows along the heading, columns across) stays as it is."""
  if isinstance(size, (tuple, list)):
    return int(size[0]), int(size[1])
  return int(size), int(size)


def strided_conv_taps(n: int) -> slice:
  """The points of an n-long axis that a 3-tap, stride-2, dilation-2 "SAME" convolution
  reads: its output i reads 2i - p, 2i - p + 2 and 2i - p + 4, with the low padding p = 1
  for even n and 2 for odd n, so every other point from the second (even n) or the first
  (odd n). The ActorCNN's first conv is such a convolution (see `ActorCNN`)."""
  return slice(1 - n % 2, None, 2)


def roi_sample_points(xy_m, yaw_rad, *, behind_m: float, ahead_m: float, side_m: float,
                      size, taps_only: bool = False):
  """Sampling points of the RoI grids, in the frame of the feature map.

  Args:
    xy_m: (..., 2) actor centres, yaw_rad: (...) headings (ego frame).
    size: R (an R x R grid) or (R_along, R_across).
    taps_only: keep only the rows and columns `strided_conv_taps` names.
  Returns:
    (..., R_along, R_across, 2) points in metres; [r, c] is at
    `-behind + (r + 0.5) * (behind + ahead) / R_along` along the heading and
    `-side + (c + 0.5) * 2 side / R_across` across it (towards the left). With taps_only
    (..., ceil(R_along / 2), ceil(R_across / 2), 2), those rows and columns of the grid.
  """
  rows, cols = roi_shape(size)
  u = -behind_m + (jnp.arange(rows, dtype=jnp.float32) + 0.5) * (behind_m + ahead_m) / rows
  v = -side_m + (jnp.arange(cols, dtype=jnp.float32) + 0.5) * (2 * side_m) / cols
  if taps_only:
    u, v = u[strided_conv_taps(rows)], v[strided_conv_taps(cols)]
  uu, vv = jnp.meshgrid(u, v, indexing="ij")                                   # (R, R)
  c = jnp.cos(yaw_rad)[..., None, None]
  s = jnp.sin(yaw_rad)[..., None, None]
  x = xy_m[..., 0, None, None] + c * uu - s * vv
  y = xy_m[..., 1, None, None] + s * uu + c * vv
  return jnp.stack([x, y], -1)


def _bilinear_corners(points, grid: BevGrid):
  """(B, P, 2) metres -> flat cell indices (B, P, 4) int32 and weights (B, P, 4) f32.

  Corners outside the map get weight 0 (and a clipped, valid index).
  """
  fx, fy = grid.shape
  ij = grid.xy_to_ij(points) - 0.5     # array-index coordinates: cell centres at integers
  i0 = jnp.floor(ij[..., 0])
  j0 = jnp.floor(ij[..., 1])
  wi1 = ij[..., 0] - i0
  wj1 = ij[..., 1] - j0
  idx, wts = [], []
  for di, wi in ((0, 1 - wi1), (1, wi1)):
    for dj, wj in ((0, 1 - wj1), (1, wj1)):
      ii = (i0 + di).astype(jnp.int32)
      jj = (j0 + dj).astype(jnp.int32)
      inb = (ii >= 0) & (ii < fx) & (jj >= 0) & (jj < fy)
      idx.append(jnp.clip(ii, 0, fx - 1) * fy + jnp.clip(jj, 0, fy - 1))
      wts.append(jnp.where(inb, wi * wj, 0.0))
  return jnp.stack(idx, -1), jnp.stack(wts, -1)


def _flat_indices(idx, num_cells: int):
  """(B, P, 4) per-example cell indices -> indices into the (B * F) flattened cells."""
  return idx + (jnp.arange(idx.shape[0], dtype=idx.dtype) * num_cells)[:, None, None]


def _gather(features_flat, idx, w):
  """(B, F, C), (B, P, 4), (B, P, 4) -> (B, P, C): sum_k w_k * features[b, idx_k].

  Four separate gathers summed elementwise: XLA fuses them into one loop without
  materialising the (B, P, 4, C) corner values (measured 6x faster on CPU than one gather of
  all corners followed by a weighted sum). Indices are in bounds by construction.
  """
  b, f, c = features_flat.shape
  flat = _flat_indices(idx, f)
  ff = features_flat.reshape(b * f, c)
  out = ff.at[flat[..., 0]].get(mode="promise_in_bounds") * w[..., 0, None]
  for k in range(1, 4):
    out = out + ff.at[flat[..., k]].get(mode="promise_in_bounds") * w[..., k, None]
  return out


@jax.custom_vjp
def _gather_custom(features_flat, idx, w):
  return _gather(features_flat, idx, w)


def _gather_fwd(features_flat, idx, w):
  return _gather(features_flat, idx, w), (idx, w, features_flat.shape)


def _gather_bwd(res, g):
  idx, w, shape = res
  b, f, c = shape
  flat = _flat_indices(idx, f).reshape(-1)                                        # (B*P*4,)
  vals = (g[:, :, None, :] * w[..., None]).reshape(-1, c)                         # (B*P*4, C)
  d_feat = jax.ops.segment_sum(vals, flat, num_segments=b * f).reshape(b, f, c)
  return d_feat.astype(g.dtype), None, None


_gather_custom.defvjp(_gather_fwd, _gather_bwd)


def _roi_align(gather, features, grid, xy_m, yaw_rad, valid, behind_m, ahead_m, side_m, size,
               taps_only=False):
  b, fx, fy, c = features.shape
  if (fx, fy) != grid.shape:
    raise ValueError(f"rotated_roi_align: features grid {(fx, fy)} differs from "
                     f"feature_grid.shape {grid.shape} (check model strides and data.cell_m)")
  n = xy_m.shape[1]
  if valid is not None:  # padding may hold anything (NaN): sanitise before any arithmetic
    xy_m = jnp.where(valid[..., None], xy_m, 0.0)
    yaw_rad = jnp.where(valid, yaw_rad, 0.0)
  xy_m = jax.lax.stop_gradient(jnp.asarray(xy_m, jnp.float32))
  yaw_rad = jax.lax.stop_gradient(jnp.asarray(yaw_rad, jnp.float32))
  pts = roi_sample_points(xy_m, yaw_rad, behind_m=behind_m, ahead_m=ahead_m, side_m=side_m,
                          size=size, taps_only=taps_only)        # (B, N, rows, cols, 2)
  rows, cols = pts.shape[-3:-1]
  idx, w = _bilinear_corners(pts.reshape(b, n * rows * cols, 2), grid)
  if valid is not None:
    w = w * jnp.repeat(valid.astype(w.dtype), rows * cols, axis=1)[..., None]
  out = gather(features.reshape(b, fx * fy, c), idx, w)
  return out.reshape(b, n, rows, cols, c)


def rotated_roi_align(features, feature_grid: BevGrid, xy_m, yaw_rad, *, valid=None,
                      behind_m: float = 10.0, ahead_m: float = 70.0, side_m: float = 40.0,
                      size=40, taps_only: bool = False):
  """Bilinear rotated RoI Align in each actor's frame (custom VJP, see module docstring).

  Args:
    features: (B, fx, fy, C) on `feature_grid`.
    xy_m: (B, N, 2) actor centres, yaw_rad: (B, N) headings (ego frame); not differentiated.
    valid: optional (B, N) bool; padded actors get all-zero features (and may hold NaN).
    behind_m, ahead_m, side_m, size (R, or a pair (R_along, R_across)): the region and
      resolution (config.model.roi_behind_m / roi_ahead_m / roi_side_m / roi_size).
    taps_only: sample only the points `strided_conv_taps` names (the input of `ActorCNN`).
  Returns:
    (B, N, R_along, R_across, C): [b, n, r, c] is `features` at the r-th point along actor
    n's heading (from -behind to +ahead) and the c-th across (from -side, its right, to
    +side). With taps_only (B, N, ceil(R_along / 2), ceil(R_across / 2), C): those points.
  """
  return _roi_align(_gather_custom, features, feature_grid, xy_m, yaw_rad, valid,
                    behind_m, ahead_m, side_m, size, taps_only)


def rotated_roi_align_reference(features, feature_grid: BevGrid, xy_m, yaw_rad, *, valid=None,
                                behind_m: float = 10.0, ahead_m: float = 70.0,
                                side_m: float = 40.0, size=40):
  """`rotated_roi_align` differentiated by plain autodiff of the gather (for tests)."""
  return _roi_align(_gather, features, feature_grid, xy_m, yaw_rad, valid,
                    behind_m, ahead_m, side_m, size)


class ActorCNN(nn.Module):
  """Per-actor CNN: 4 down-sampling convs (3x3, stride 2, dilation 2, GroupNorm, ReLU),
  spatial max-pool, then Dense to `feature_dim` (the paper's 512-d x_n; the final Dense is
  ours (*) so that the width is free of the last conv's filters).

  The first conv reads only every other point of the R x R RoI (`strided_conv_taps`), so
  the module takes the RoI sampled at those points only (`rotated_roi_align(...,
  taps_only=True)`) and runs that conv as a 3x3, stride-1 "SAME" conv on them: the same
  function with the same parameters, on a quarter of the samples (the other three quarters
  were gathered, scattered back and transposed for nothing).

  Attributes:
    filters: conv widths (config.model.actor_cnn_filters). feature_dim:
      config.model.actor_feature_dim. groups: config.model.groups.

  __call__(roi (B, N, R', R', C), the taps of an R x R RoI, R' = ceil(R / 2))
    -> (B, N, feature_dim).
  """
  filters: Sequence[int]
  feature_dim: int
  groups: int = 8

  @nn.compact
  def __call__(self, roi):
    b, n, r1, r2, c = roi.shape
    x = roi.reshape(b * n, r1, r2, c)
    for k, f in enumerate(self.filters):
      s = 1 if k == 0 else 2          # conv0's stride and dilation are in its input's taps
      x = nn.Conv(f, (3, 3), strides=(s, s), kernel_dilation=(s, s), padding="SAME",
                  use_bias=False, name=f"conv{k}")(x)
      x = nn.relu(nn.GroupNorm(num_groups=num_groups(self.groups, f), name=f"gn{k}")(x))
    x = jnp.max(x, axis=(1, 2))
    x = nn.Dense(self.feature_dim, name="out")(x)
    return x.reshape(b, n, self.feature_dim)


VELOCITY_SCALE_MPS = 10.0  # the velocity output is an O(1) network output times this


class LocalFeatures(nn.Module):
  """The actor's own surroundings, kept in place, and its velocity read from them.

  A small rotated RoI (config `model.local_roi_*`; default 16 m behind to 8 m ahead, +-4 m
  across, 6 x 6 points) is flattened -> h = ReLU(Dense(hidden)); the actor's current
  velocity v (its frame, m/s) = Dense(2)(h) * VELOCITY_SCALE_MPS; the output
  Dense(feature_dim)([h; v / scale]) is added to the ActorCNN output. v is supervised by
  `losses.velocity_loss` (weight `train.velocity_weight`) against the velocity of the
  labelled past track (last 0.1 s).

  Why (ours, not the paper's): at the CPU default the context RoI's 5 m bins are
  max-pooled, so the actor falls between bins and its features barely say whether THIS
  actor moves; the sweeps of the last second just behind and ahead of it are where its
  motion shows, flattening keeps where each cell lies relative to it, and the velocity
  target (the auxiliary task of FaF / IntentNet) makes the backbone read the motion within a
  CPU-sized run. `configs/paper.py` turns it off (`local_roi_size = 0`). With the motion
  stream on (`model.motion_roi_size > 0`, the default; `model/motion.py`) the supervised
  velocity is the motion stream's and this v is an unsupervised bottleneck.

  Gradient share (`model.local_grad_scale`, default 0.1, applied in `ILVM.pool`): the
  backbone receives only this fraction of the gradient through the local RoI (the forward
  pass is unchanged); with the full gradient the forecasting and velocity terms, which
  land on the detector's positive cells, stalled the detector. Measurements of both in
  docs/results.md, "Local actor features".

  __call__(local (B, N, r, r, C)) -> (x (B, N, feature_dim), velocity_mps (B, N, 2)).
  """
  feature_dim: int
  hidden: int = 64

  @nn.compact
  def __call__(self, local):
    b, n = local.shape[:2]
    h = nn.relu(nn.Dense(self.hidden, name="hidden")(local.reshape(b, n, -1)))
    v = nn.Dense(2, name="velocity")(h)
    x = nn.Dense(self.feature_dim, name="out")(jnp.concatenate([h, v], -1))
    return x, v * VELOCITY_SCALE_MPS
