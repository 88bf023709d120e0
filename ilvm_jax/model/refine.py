"""Second-stage box refinement from a fine RoI of the raw sweeps (ours; the paper is silent).

The detection head places each box on a 1 m grid from 2 m backbone features. Its error that
costs IoU 0.7 is along the car, not across it or in heading (docs/results.md, "What limits
AP@0.7"). `BoxRefiner` looks again at each detected box: a
rotated RoI of the INPUT LiDAR raster (every sweep and height bin, no gradient) around it,
`REFINE_ROI` (+-6 m along, +-2.5 m across, 0.25 m cells, so a bus's ends are inside it and a
car's ends are resolved to half an input cell), a per-cell Dense, three 3x3 convolutions
(the last two stride 2), flattened so that positions relative to the box are kept, and an
MLP that regresses the box's error in its own frame:

    out = (d_along_m, d_across_m, d_yaw_rad, log length_m, log width_m)

the offset of the true centre from the box's (box frame), the heading residual, and the
absolute size. It reads no backbone feature, so its training (`losses.box_refine_loss` on labelled
boxes moved by `jitter_boxes`, which stand in for detections) leaves the rest of the model
untouched, and it costs one small CNN per box at inference (`inference.perceive`).

__call__(roi (B, N, 48, 20, C_lidar)) -> (B, N, 5).
"""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from ilvm_jax.geometry.frames import from_frame, to_frame, wrap_angle

# The RoI (kwargs of roi.rotated_roi_align): 0.25 m cells, 12 x 5 m around the box centre.
REFINE_ROI = dict(behind_m=6.0, ahead_m=6.0, side_m=2.5, size=(48, 20))
MAX_YAW_STEP_RAD = 0.3       # a heading residual is clipped to this (a flipped box's is +-pi)
# Training boxes: labelled boxes moved by these standard deviations (`jitter_boxes`), a
# little wider than the detector's errors (median |error| 0.31 m along, 0.06 m across, 2 deg).
JITTER = dict(along_std_m=0.5, across_std_m=0.2, yaw_std_rad=0.07)


class BoxRefiner(nn.Module):
  """See the module docstring. roi (B, N, R_along, R_across, C) -> (B, N, 5)."""
  mix: int = 32
  filters: Sequence[int] = (32, 64, 64)
  hidden: int = 128

  @nn.compact
  def __call__(self, roi):
    b, n, r1, r2, c = roi.shape
    x = roi.reshape(b * n, r1, r2, c)
    x = nn.relu(nn.Dense(self.mix, name="mix")(x))
    for k, f in enumerate(self.filters):
      s = 1 if k == 0 else 2
      x = nn.relu(nn.Conv(f, (3, 3), strides=(s, s), padding="SAME", name=f"conv{k}")(x))
    h = nn.relu(nn.Dense(self.hidden, name="hidden")(x.reshape(b, n, -1)))
    out = nn.Dense(5, name="out")(h)
    # log sizes start at a car's (4.5 x 1.9 m), offsets at 0
    return out + jnp.asarray([0.0, 0.0, 0.0, 1.5, 0.64], out.dtype)


def box_error(xy_m, yaw_rad, true_xy_m, true_yaw_rad):
  """The targets of the offset terms: (d_along, d_across) of the true centre in the box's
  frame (..., 2), metres, and the heading residual (...,) wrapped to [-pi, pi)."""
  return to_frame(true_xy_m, xy_m, yaw_rad), wrap_angle(true_yaw_rad - yaw_rad)


def apply_refinement(xy_m, yaw_rad, length_m, width_m, out, *, size: bool):
  """Boxes moved by `BoxRefiner`'s output (..., 5): the centre by the offset (box frame),
  the heading by the residual (clipped to +-MAX_YAW_STEP_RAD); with `size` also the
  refiner's length and width. Returns (xy_m, yaw_rad, length_m, width_m)."""
  xy = from_frame(out[..., :2], xy_m, yaw_rad)
  yaw = wrap_angle(yaw_rad + jnp.clip(out[..., 2], -MAX_YAW_STEP_RAD, MAX_YAW_STEP_RAD))
  if size:
    length_m, width_m = jnp.exp(out[..., 3]), jnp.exp(out[..., 4])
  return xy, yaw, length_m, width_m


def training_slots(key, valid, num: int):
  """Which `num` of the N actor slots the refiner trains on: the valid ones first, a random
  subset of them where a scene has more (training cost grows with the slots, not the
  actors; docs/results.md has how many visible actors the default data's scenes hold).
  valid (B, N) bool -> (indices (B, K) int32, K = min(num, N); valid at them (B, K))."""
  k = min(int(num), valid.shape[-1])
  priority = valid.astype(jnp.float32) + 0.5 * jax.random.uniform(key, valid.shape)
  _, idx = jax.lax.top_k(priority, k)
  return idx, jnp.take_along_axis(valid, idx, -1)


def jitter_boxes(key, xy_m, yaw_rad, *, along_std_m: float, across_std_m: float,
                 yaw_std_rad: float):
  """Labelled boxes moved like detections: Gaussian offsets along / across each box and of
  its heading. xy_m (..., 2), yaw_rad (...,) -> (xy_m, yaw_rad)."""
  k_a, k_c, k_y = jax.random.split(key, 3)
  shape = yaw_rad.shape
  d = jnp.stack([along_std_m * jax.random.normal(k_a, shape, xy_m.dtype),
                 across_std_m * jax.random.normal(k_c, shape, xy_m.dtype)], -1)
  xy = from_frame(d, xy_m, yaw_rad)
  yaw = wrap_angle(yaw_rad + yaw_std_rad * jax.random.normal(k_y, shape, yaw_rad.dtype))
  return xy, yaw
