"""What lies ahead of each actor: a few numbers read from the map and the graph, no memory.

The prior has to know whether a mover keeps its speed or brakes, and that is decided ahead
of it: the light of its lane, how far the junction is, the car in front and its speed. The
context RoI holds all of this, but a network reading the map ahead memorises the training
networks (docs/results.md, "What lies ahead"). `ahead_context`
(ours; the paper is silent) therefore reduces it to `NUM_AHEAD` parameter-free numbers per
actor that mean the same on every network:

  0      own speed along the heading / AHEAD_SPEED_SCALE_MPS (the velocity estimate)
  1-3    red / yellow / green under the actor (the map's light channels, max of the first
         two ray samples)
  4      distance to the first junction cell along the heading / AHEAD_RANGE_M (1: none)
  5-7    red / yellow / green just before that junction (0 without one)
  8      1 if a junction lies within AHEAD_RANGE_M
  9      1 if a leader exists: the nearest other graph actor ahead, within +-LEADER_HALF_WIDTH_M
         across and LEADER_MAX_YAW_RAD of the heading
  10     its gap (centre to centre, along) / AHEAD_RANGE_M (1: none)
  11     its speed along this actor's heading / AHEAD_SPEED_SCALE_MPS (0: none)

The map is sampled along the heading ray at 1 m (rotated RoI Align of the input raster, no
gradient). Leaders come from the same graph the SIM sees (ground-truth boxes with training
noise in training, detections at inference), with the stop-gradient velocity estimates.
`AheadFeatures` turns the numbers into a feature vector added to the actor features.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax.data.hdmap import CH
from ilvm_jax.geometry import BevGrid, frames
from ilvm_jax.model import graph
from ilvm_jax.model.roi import rotated_roi_align

AHEAD_RANGE_M = 64.0
AHEAD_SAMPLES = 64                 # ray samples, AHEAD_RANGE_M / AHEAD_SAMPLES = 1 m apart
AHEAD_SPEED_SCALE_MPS = 15.0
LEADER_HALF_WIDTH_M = 2.0
LEADER_MAX_YAW_RAD = np.pi / 4
NUM_AHEAD = 12
_RAY_CHANNELS = (CH["tl_red"], CH["tl_yellow"], CH["tl_green"], CH["intersection"])


def ahead_context(map_, grid: BevGrid, xy_m, yaw_rad, valid, velocity_mps):
  """The `NUM_AHEAD` look-ahead numbers of each actor (module docstring).

  Args:
    map_: (B, nx, ny, C_map) the input map raster on `grid` ({0, 1}, channels
      `hdmap.MAP_CHANNELS`). xy_m (B, N, 2), yaw_rad (B, N): the graph's boxes (ego frame).
    valid: (B, N) bool. velocity_mps: (B, N, 2) each actor's velocity in its own frame.
  Returns:
    (B, N, NUM_AHEAD) float32, 0 for padded actors; no gradient to any input.
  """
  map_ = jax.lax.stop_gradient(jnp.asarray(map_, jnp.float32)[..., list(_RAY_CHANNELS)])
  xy = jnp.where(valid[..., None], jnp.asarray(xy_m, jnp.float32), 0.0)
  yaw = jnp.where(valid, jnp.asarray(yaw_rad, jnp.float32), 0.0)
  vel = jnp.where(valid[..., None], jax.lax.stop_gradient(velocity_mps), 0.0)
  ray = rotated_roi_align(map_, grid, xy, yaw, valid=valid, behind_m=0.0,
                          ahead_m=AHEAD_RANGE_M, side_m=0.25,
                          size=(AHEAD_SAMPLES, 1))[..., 0, :]          # (B, N, R, 4)
  own = ray[..., :2, :3].max(-2)                                       # (B, N, 3)
  junction = ray[..., 3] > 0.5                                         # (B, N, R)
  has_junction = junction.any(-1)
  first = jnp.where(has_junction, jnp.argmax(junction, -1), AHEAD_SAMPLES)
  before = jnp.take_along_axis(ray[..., :3], jnp.maximum(first - 2, 0)[..., None, None],
                               axis=-2)[..., 0, :]
  before = jnp.where(has_junction[..., None], before, 0.0)
  dist = first.astype(jnp.float32) / AHEAD_SAMPLES

  # leaders: [b, k, j] is actor j seen from actor k's frame
  rel = frames.to_frame(xy[..., None, :, :], xy[..., :, None, :], yaw[..., :, None])
  along, across = rel[..., 0], rel[..., 1]
  dyaw = frames.wrap_angle(yaw[..., None, :] - yaw[..., :, None])
  cand = (graph.edge_mask(valid)                 # symmetric: both valid, j != k
          & (along > 0.5) & (along < AHEAD_RANGE_M) & (jnp.abs(across) < LEADER_HALF_WIDTH_M)
          & (jnp.abs(dyaw) < LEADER_MAX_YAW_RAD))
  gap = jnp.where(cand, along, AHEAD_RANGE_M)
  lead = jnp.argmin(gap, -1)                                            # (B, N)
  has_leader = cand.any(-1)
  gap_m = jnp.min(gap, -1)
  v_j = jnp.take_along_axis(vel, lead[..., None], axis=-2)              # (B, N, 2), j's frame
  dyaw_j = jnp.take_along_axis(dyaw, lead[..., None], axis=-1)[..., 0]
  v_lead = v_j[..., 0] * jnp.cos(dyaw_j) - v_j[..., 1] * jnp.sin(dyaw_j)
  v_lead = jnp.where(has_leader, v_lead, 0.0)

  out = jnp.concatenate([
      vel[..., :1] / AHEAD_SPEED_SCALE_MPS, own, dist[..., None], before,
      has_junction[..., None].astype(jnp.float32), has_leader[..., None].astype(jnp.float32),
      (gap_m / AHEAD_RANGE_M)[..., None], (v_lead / AHEAD_SPEED_SCALE_MPS)[..., None]], -1)
  return jnp.where(valid[..., None], out, 0.0)


class AheadFeatures(nn.Module):
  """`ahead_context`'s numbers -> (B, N, feature_dim): Dense(hidden), ReLU, Dense."""
  feature_dim: int
  hidden: int = 64

  @nn.compact
  def __call__(self, ctx):
    h = nn.relu(nn.Dense(self.hidden, name="hidden")(ctx))
    return nn.Dense(self.feature_dim, name="out")(h)
