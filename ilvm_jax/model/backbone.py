"""Two-stream residual BEV backbone (paper: supplementary, "Shared Perception Backbone").

Architecture (choices where the paper is silent are marked *):

* Two streams, one for the voxelised LiDAR `(B, nx, ny, C_lidar)` and one for the rasterised
  map `(B, nx, ny, C_map)`, each made of 4 residual blocks (`config.lidar_layers` /
  `config.map_layers` conv layers, `*_filters` filters, `config.strides`; paper: LiDAR 2,2,3,6
  layers with 32/64/128/256 filters, map 2,2,3,3 with 16/32/64/128, strides 1,2,2,2).
* A residual block (*, ResNet "basic" style): `L` 3x3 convs, GroupNorm after each, ReLU after
  all but the last; the first conv carries the block's stride; the shortcut is the identity
  when shape is unchanged, otherwise a strided 1x1 conv + GroupNorm; ReLU after the sum.
  There is no separate stem (*): block 1's first conv maps the input channels to its filters.
* Multi-resolution concatenation (Vote3Deep-style, as the paper says): every block's output is
  resampled to the 4x down-sampled grid (`FEATURE_STRIDE`) and the four are concatenated.
  With strides 1,2,2,2 the blocks sit at 1x, 2x, 4x, 8x down-sampling, so (*) blocks 1-2 are
  average-pooled (window = stride = 4 and 2), block 3 is used as is and block 4 is up-sampled
  2x bilinearly with `jax.image.resize` (parameter-free both ways). The code derives these
  factors from `config.strides`, so other stride patterns work as long as their cumulative
  strides are powers of two.
* The two streams' outputs are concatenated feature-wise and fused by a header of one conv
  per entry of `config.header_kernels` (its kernel size; the paper: 3x3 each) with
  `config.header_filters` filters, GroupNorm and ReLU.
* Patch stem (*, ours; `config.input_patch` = p > 1): each stream first maps every p x p
  patch of input cells to `*_filters[0]` channels by one linear map (space-to-depth and a
  matmul, + GroupNorm + ReLU), and its blocks start on that p-times coarser grid (the
  cumulative strides are p * prod(strides[:k+1])). No convolution then runs at the input
  resolution, where XLA:CPU's weight-gradient convolutions of wide, shallow layers are slow.
  p = 1 is the paper's stream.
* GroupNorm everywhere, with `num_groups(config.groups, C)` groups: the largest number of
  groups <= `config.groups` that divides `C`.

* Detection neck (*, ours; `config.det_stride`): the detection head may read a finer map than
  the 4x features. With det_stride = 2 (1 m cells at 0.5 m input) the header output is
  up-sampled to that stride and concatenated with both streams' block outputs at it, then
  fused by one conv (`config.det_neck_kernel`) + GroupNorm + ReLU of
  `config.det_neck_filters`. det_stride = 4
  is the paper's head on the 4x features (no neck).

Grid sizes: the output is on `BevGrid.downsampled(FEATURE_STRIDE)` (see
`feature_grid`), so nx and ny must be multiples of 4 (a clear `ValueError` names the
`data.length_m / data.width_m / data.cell_m` config keys otherwise). When they are not
multiples of the total stride (8), the inputs are zero-padded at the high-index end to the next
multiple and the 4x output is cropped back to (nx/4, ny/4).
"""
from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from ilvm_jax.geometry import BevGrid
from ilvm_jax.model.specs import BackboneSpec

# Down-sampling of the backbone's output with respect to its input grid (paper: 4x).
FEATURE_STRIDE = 4


def num_groups(groups: int, channels: int) -> int:
  """The largest group count <= `groups` that divides `channels` (>= 1)."""
  g = max(1, min(int(groups), int(channels)))
  while channels % g:
    g -= 1
  return g


def feature_grid(grid: BevGrid) -> BevGrid:
  """The BEV grid of the backbone's output features for input grid `grid`."""
  return grid.downsampled(FEATURE_STRIDE)


def _check_grid_factor(key: str, value) -> int:
  """`value` of config key `key` as an int; raises ValueError naming the key unless 1, 2 or 4."""
  if value not in (1, 2, FEATURE_STRIDE) or isinstance(value, bool):
    raise ValueError(f"config key '{key}': {value!r}, want 1, 2 or {FEATURE_STRIDE}")
  return int(value)


def check_det_stride(det_stride) -> int:
  """`config.model.det_stride` as an int (1, 2 or 4)."""
  return _check_grid_factor("model.det_stride", det_stride)


def detection_grid(grid: BevGrid, det_stride: int) -> BevGrid:
  """The BEV grid of the detection map (`config.model.det_stride`) for input grid `grid`."""
  return grid.downsampled(check_det_stride(det_stride))


def check_grid_shape(nx: int, ny: int) -> None:
  """Raises ValueError unless (nx, ny) are multiples of FEATURE_STRIDE."""
  if nx % FEATURE_STRIDE or ny % FEATURE_STRIDE:
    raise ValueError(
        f"backbone: input grid (nx, ny) = ({nx}, {ny}) must be multiples of {FEATURE_STRIDE} "
        f"(the feature stride) so that features align with BevGrid.downsampled({FEATURE_STRIDE}); "
        "choose data.cell_m (and data.length_m / data.width_m) so that length_m / cell_m and "
        f"width_m / cell_m are multiples of {FEATURE_STRIDE}")


def conv(features: int, kernel: int, stride: int = 1, dilation: int = 1, **kwargs):
  """A bias-free 'SAME' conv module; a 1x1 conv of stride 1 is an nn.Dense (the same
  function), whose weight gradient XLA:CPU runs as a matmul instead of a convolution."""
  if kernel == 1 and stride == 1:
    return nn.Dense(features, use_bias=False, **kwargs)
  return nn.Conv(features, (kernel, kernel), strides=(stride, stride),
                 kernel_dilation=(dilation, dilation), padding="SAME", use_bias=False, **kwargs)


class ConvGN(nn.Module):
  """3x3 (or `kernel`) conv -> GroupNorm -> optional ReLU. (..., H, W, C) -> (..., H', W', F)."""
  features: int
  groups: int
  kernel: int = 3
  stride: int = 1
  dilation: int = 1
  relu: bool = True

  @nn.compact
  def __call__(self, x):
    x = conv(self.features, self.kernel, self.stride, self.dilation)(x)
    x = nn.GroupNorm(num_groups=num_groups(self.groups, self.features))(x)
    return nn.relu(x) if self.relu else x


class ResidualBlock(nn.Module):
  """`layers` 3x3 conv+GN layers with a shortcut (see module docstring).

  (B, H, W, C) -> (B, ceil(H / stride), ceil(W / stride), features).
  """
  features: int
  layers: int
  stride: int
  groups: int

  @nn.compact
  def __call__(self, x):
    if self.layers < 1:
      raise ValueError(f"backbone: a residual block needs >= 1 layer, got {self.layers} "
                       "(config.model.lidar_layers / map_layers)")
    shortcut = x
    if self.stride != 1 or x.shape[-1] != self.features:
      shortcut = ConvGN(self.features, self.groups, kernel=1, stride=self.stride, relu=False,
                        name="shortcut")(x)
    y = x
    for k in range(self.layers):
      y = ConvGN(self.features, self.groups, stride=self.stride if k == 0 else 1,
                 relu=k < self.layers - 1, name=f"conv{k}")(y)
    return nn.relu(y + shortcut)


def space_to_depth(x, k: int):
  """(B, H, W, C) -> (B, H / k, W / k, k * k * C): each k x k patch's cells on the channel axis."""
  b, h, w, c = x.shape
  x = x.reshape(b, h // k, k, w // k, k, c).transpose(0, 1, 3, 2, 4, 5)
  return x.reshape(b, h // k, w // k, k * k * c)


class PatchStem(nn.Module):
  """Patch embedding: space-to-depth by `patch`, a linear map to `features`, GroupNorm, ReLU.

  (B, H, W, C) -> (B, H / patch, W / patch, features). The same function as a conv with
  kernel = stride = patch, written as a reshape and a matmul because XLA:CPU runs the
  weight gradient of a matmul near its peak and that of a wide, shallow conv far below it.
  """
  features: int
  patch: int
  groups: int

  @nn.compact
  def __call__(self, x):
    x = nn.Dense(self.features, use_bias=False)(space_to_depth(x, self.patch))
    return nn.relu(nn.GroupNorm(num_groups=num_groups(self.groups, self.features))(x))


def resample(x, factor: float):
  """Resamples (B, H, W, C) by `factor` (< 1: average pooling by 1/factor, > 1: bilinear
  up-sampling with jax.image.resize, 1: identity)."""
  if factor == 1:
    return x
  if factor < 1:
    # Average pooling (window = stride = k, VALID) as a reshape and a mean: the same numbers
    # as nn.avg_pool, but its gradient is a broadcast, where avg_pool's is a padded
    # reduce-window that measured ~10 ms per full-resolution map on 2 CPU cores.
    k = int(round(1 / factor))
    b, h, w, c = x.shape
    x = x[:, :h - h % k, :w - w % k]
    return x.reshape(b, h // k, k, w // k, k, c).mean(axis=(2, 4))
  b, h, w, c = x.shape
  k = int(round(factor))
  return jax.image.resize(x, (b, h * k, w * k, c), method="bilinear")


class Stream(nn.Module):
  """One residual stream with its multi-resolution concatenation.

  (B, H, W, C) with H, W multiples of the total stride ->
  ((B, H / FEATURE_STRIDE, W / FEATURE_STRIDE, sum(filters)), the blocks' outputs by their
  cumulative stride {stride: (B, H / stride, W / stride, filters)}).
  """
  layers: Sequence[int]
  filters: Sequence[int]
  strides: Sequence[int]
  groups: int
  patch: int = 1

  @nn.compact
  def __call__(self, x):
    if not len(self.layers) == len(self.filters) == len(self.strides):
      raise ValueError(
          "backbone: config.model.{lidar,map}_layers, *_filters and strides must have the same "
          f"length, got {tuple(self.layers)}, {tuple(self.filters)}, {tuple(self.strides)}")
    cum = check_input_patch(self.patch)
    if cum > 1:
      x = PatchStem(self.filters[0], cum, self.groups, name="stem")(x)
    outs, blocks = [], {}
    for k, (l, f, s) in enumerate(zip(self.layers, self.filters, self.strides)):
      x = ResidualBlock(f, l, s, self.groups, name=f"block{k}")(x)
      cum *= s
      blocks[cum] = x
      outs.append(resample(x, cum_factor(cum)))
    return jnp.concatenate(outs, axis=-1), blocks


def check_input_patch(patch) -> int:
  """`config.model.input_patch` as an int (1, 2 or 4)."""
  return _check_grid_factor("model.input_patch", patch)


def cum_factor(cum_stride: int) -> float:
  """Resampling factor taking a map at `cum_stride` down-sampling to FEATURE_STRIDE."""
  if cum_stride & (cum_stride - 1) or cum_stride < 1:
    raise ValueError(f"backbone: cumulative strides must be powers of two, got {cum_stride} "
                     "(config.model.strides)")
  return cum_stride / FEATURE_STRIDE


class Backbone(nn.Module):
  """The shared perception backbone.

  Attributes:
    config: `specs.BackboneSpec` (lidar_layers, lidar_filters, map_layers, map_filters,
      strides, input_patch, header_kernels, header_filters, groups, det_stride,
      det_neck_filters, det_neck_kernel).

  __call__(lidar (B, nx, ny, C_lidar) f32, map (B, nx, ny, C_map) f32)
    -> (features (B, nx / 4, ny / 4, header_filters) f32 on `feature_grid(grid)`,
        det_features (B, nx / d, ny / d, C) on `detection_grid(grid, d)`, d = det_stride:
        the features themselves when d = 4, else the neck's output).
  """
  config: BackboneSpec

  @nn.compact
  def __call__(self, lidar, map):  # noqa: A002 (the paper's name for the input)
    cfg = self.config
    if lidar.shape[:-1] != map.shape[:-1]:
      raise ValueError(f"backbone: lidar grid {lidar.shape[:-1]} differs from map grid "
                       f"{map.shape[:-1]}")
    _, nx, ny, _ = lidar.shape
    check_grid_shape(nx, ny)
    patch = check_input_patch(cfg.input_patch)
    total = patch * math.prod(cfg.strides)
    px, py = -nx % total, -ny % total
    if px or py:
      pad = ((0, 0), (0, px), (0, py), (0, 0))
      lidar, map = jnp.pad(lidar, pad), jnp.pad(map, pad)
    a, a_blocks = Stream(tuple(cfg.lidar_layers), tuple(cfg.lidar_filters),
                         tuple(cfg.strides), cfg.groups, patch, name="lidar")(lidar)
    b, b_blocks = Stream(tuple(cfg.map_layers), tuple(cfg.map_filters), tuple(cfg.strides),
                         cfg.groups, patch, name="map")(map)
    x = jnp.concatenate([a, b], axis=-1)
    x = x[:, :nx // FEATURE_STRIDE, :ny // FEATURE_STRIDE]
    for k, kernel in enumerate(cfg.header_kernels):
      x = ConvGN(cfg.header_filters, cfg.groups, kernel=int(kernel), name=f"header{k}")(x)
    d = check_det_stride(cfg.det_stride)
    if d == FEATURE_STRIDE:
      return x, x
    if d not in a_blocks or d not in b_blocks:
      raise ValueError(f"config key 'model.det_stride': {d} is not a block stride of "
                       f"model.strides = {tuple(cfg.strides)}")
    crop = lambda y: y[:, :nx // d, :ny // d]
    y = jnp.concatenate([resample(x, FEATURE_STRIDE / d), crop(a_blocks[d]), crop(b_blocks[d])],
                        axis=-1)
    return x, ConvGN(int(cfg.det_neck_filters), cfg.groups, kernel=int(cfg.det_neck_kernel),
                  name="det_neck")(y)
