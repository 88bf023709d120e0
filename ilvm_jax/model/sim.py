"""Scene Interaction Module (SIM): one round of spatially-aware message passing (Alg. 1).

The scene is a fully connected graph over the actors, padded to a budget N with a `valid`
mask. For every ordered pair (sender u, receiver v):

    T(c_u, c_v) = [dx/10 m, dy/10 m, cos(dyaw), sin(dyaw), dist/10 m]
                  (`ilvm_jax.geometry.relative_pose`: pose of u in v's frame; distances are
                  divided by POSE_SCALE_M = 10 m so the edge inputs are O(1))
    m_{u->v}   = MLP_3(h_u, h_v, T(c_u, c_v))
    a_v        = max over valid u != v of m_{u->v}   (feature-wise; 0 if v has no neighbour)
    h'_v       = GRU(h_v, a_v)
    o_v        = MLP_2(h'_v)

Choices where the paper is silent (Alg. 1 / supplementary "Scene Interaction Module"):
* The edge MLP's first layer is factorised, W [h_u; h_v; T] + b = W_a h_u + W_b h_v + W_c T + b:
  the same function as the concatenation, but W_a h and W_b h are per-node (N rows instead
  of N^2) and W_c T does not depend on h at all, so under `jax.vmap` over scene samples
  with shared poses (the decoder at inference) it is computed once, not S times.
* All edge MLP widths equal `hidden`; ReLU between layers, the last layer linear. Messages
  have width `hidden` (the GRU input width).
* No self-loops: N(v) = {u valid, u != v}. The node's own state already reaches h'_v through
  the GRU's carry, and the paper's N(v) reads as "neighbours".
* An empty neighbourhood (v alone in the scene, or padding) aggregates to the constant 0,
  chosen by `jnp.where` after a max over a where-masked tensor, so neither -inf nor NaN can
  reach values or gradients.
* Inputs of padded actors (h, xy, yaw) are replaced by zeros before use, so padding may hold
  ANY values (even NaN / inf) without touching valid outputs or gradients; padded actors
  never send messages and their outputs are exactly 0.
* GRU: `flax.linen.GRUCell` with the incoming h as carry and a_v as input; the carry width is
  the width of h (the caller's H).
"""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from ilvm_jax import geometry

POSE_SCALE_M = 10.0  # edge-feature distances (dx, dy, dist) are divided by this


def pairwise_poses(xy_m, yaw_rad):
  """Scaled SE(2) edge features of every ordered actor pair.

  Args:
    xy_m: (..., N, 2) actor centres, metres, any common frame.
    yaw_rad: (..., N) headings, rad.
  Returns:
    (..., N_u, N_v, 5): [dx, dy] of sender u in receiver v's frame / POSE_SCALE_M,
    cos and sin of (yaw_u - yaw_v), distance / POSE_SCALE_M.
  """
  rel = geometry.relative_pose(
      xy_m[..., :, None, :], yaw_rad[..., :, None],   # sender u along axis -3
      xy_m[..., None, :, :], yaw_rad[..., None, :])   # receiver v along axis -2
  scale = jnp.asarray([1 / POSE_SCALE_M, 1 / POSE_SCALE_M, 1.0, 1.0, 1 / POSE_SCALE_M],
                      rel.dtype)
  return rel * scale


def edge_mask(valid):
  """(..., N) bool -> (..., N_u, N_v) bool: u and v valid and u != v."""
  n = valid.shape[-1]
  not_self = ~jnp.eye(n, dtype=bool)
  return valid[..., :, None] & valid[..., None, :] & not_self


def masked_max(messages, mask):
  """Feature-wise max over senders, 0 where there is none.

  Args:
    messages: (..., N_u, N_v, F).
    mask: (..., N_u, N_v) bool, which messages exist.
  Returns:
    (..., N_v, F); rows with no True in the mask are exactly 0 (value and gradient finite).
  """
  low = jnp.finfo(messages.dtype).min
  pooled = jnp.max(jnp.where(mask[..., None], messages, low), axis=-3)
  has_any = jnp.any(mask, axis=-2)[..., None]
  return jnp.where(has_any, pooled, 0.0)


class SIM(nn.Module):
  """Scene Interaction Module (see module docstring).

  Attributes:
    hidden: width of the edge MLP and of messages.
    out_dim: output width per actor.
    edge_layers: layers of the message MLP (paper: 3).
    out_layers: layers of the output MLP (paper: 2).
  """
  hidden: int
  out_dim: int
  edge_layers: int = 3
  out_layers: int = 2

  @nn.compact
  def __call__(self, h, xy_m, yaw_rad, valid):
    """One round of message passing.

    Args:
      h: (..., N, H) node states.
      xy_m: (..., N, 2) actor centres, metres (any common frame: outputs are SE(2)
        invariant because only relative poses enter).
      yaw_rad: (..., N) headings, rad.
      valid: (..., N) bool, real actors.
    Returns:
      (..., N, out_dim) outputs, 0 for padded actors.
    """
    if self.edge_layers < 1 or self.out_layers < 1:
      raise ValueError("SIM: edge_layers and out_layers must be >= 1")
    valid = valid.astype(bool)
    h = jnp.where(valid[..., None], h, 0.0)
    xy_m = jnp.where(valid[..., None], xy_m, 0.0)
    yaw_rad = jnp.where(valid, yaw_rad, 0.0)

    # First edge layer, factorised: W_a h_u + W_b h_v + W_c T + b.
    pose = pairwise_poses(xy_m, yaw_rad)                                  # (..., N, N, 5)
    send = nn.Dense(self.hidden, name="edge_in_sender")(h)                # (..., N, E)
    recv = nn.Dense(self.hidden, use_bias=False, name="edge_in_receiver")(h)
    rel = nn.Dense(self.hidden, use_bias=False, name="edge_in_pose")(pose)  # (..., N, N, E)
    e = send[..., :, None, :] + recv[..., None, :, :] + rel
    for k in range(1, self.edge_layers):
      e = nn.Dense(self.hidden, name=f"edge_{k}")(nn.relu(e))
    agg = masked_max(e, edge_mask(valid))                                 # (..., N, E)

    h_new, _ = nn.GRUCell(features=h.shape[-1], name="gru")(h, agg)
    o = h_new
    for k in range(self.out_layers - 1):
      o = nn.relu(nn.Dense(self.hidden, name=f"out_{k}")(o))
    o = nn.Dense(self.out_dim, name=f"out_{self.out_layers - 1}")(o)
    return jnp.where(valid[..., None], o, 0.0)
