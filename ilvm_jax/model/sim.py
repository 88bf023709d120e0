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
* The last edge layer's bias is added after the max (`_LastEdgeLayer`): the same value, one
  pass over the edge tensor fewer.
* Beyond the paper, `neighbours = k` (config `model.sim_neighbours`) replaces the fully
  connected graph by each receiver's k nearest other actors (`graph.knn`, messages
  (..., N, k, E)), and `radius_m` (`model.sim_radius_m`) drops pairs farther apart; both 0
  by default (the paper's graph). With k >= N - 1 the kNN graph is the full graph.
* GRU: `flax.linen.GRUCell` with the incoming h as carry and a_v as input; the carry width is
  the width of h (the caller's H).
"""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from ilvm_jax import geometry
from ilvm_jax.model import graph

POSE_SCALE_M = 10.0  # edge-feature distances (dx, dy, dist) are divided by this
_POSE_SCALE = (1 / POSE_SCALE_M, 1 / POSE_SCALE_M, 1.0, 1.0, 1 / POSE_SCALE_M)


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
  return _scaled(rel)


def _scaled(rel):
  """Divides the distances of (..., 5) relative poses by POSE_SCALE_M."""
  return rel * jnp.asarray(_POSE_SCALE, rel.dtype)


class _LastEdgeLayer(nn.Module):
  """The edge MLP's last layer as (x @ kernel, bias), parameters named as `nn.Dense`'s.

  The bias is the same for every sender, so the SIM adds it after the max over senders:
  max_u(a_u + b) == max_u(a_u) + b exactly (rounding is monotone), one full pass over the
  (..., N, N, hidden) messages fewer."""
  features: int

  @nn.compact
  def __call__(self, x):
    kernel = self.param("kernel", nn.initializers.lecun_normal(),
                        (x.shape[-1], self.features))
    bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
    return jnp.dot(x, kernel), bias


class SIM(nn.Module):
  """Scene Interaction Module (see module docstring).

  Attributes:
    hidden: width of the edge MLP and of messages.
    out_dim: output width per actor.
    edge_layers: layers of the message MLP (paper: 3).
    out_layers: layers of the output MLP (paper: 2).
    neighbours: 0 (the paper): fully connected; k > 0: each actor receives from its k
      nearest other actors only (`graph.knn`), so the edge work grows as N k, not N^2.
    radius_m: 0: no limit; > 0: no messages between actors farther apart than this.
  """
  hidden: int
  out_dim: int
  edge_layers: int = 3
  out_layers: int = 2
  neighbours: int = 0
  radius_m: float = 0.0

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
    if self.edge_layers < 1 or self.out_layers < 1 or self.neighbours < 0:
      raise ValueError("SIM: edge_layers and out_layers must be >= 1, neighbours >= 0 "
                       "(config key 'model.sim_neighbours')")
    valid = valid.astype(bool)
    h = jnp.where(valid[..., None], h, 0.0)
    xy_m = jnp.where(valid[..., None], xy_m, 0.0)
    yaw_rad = jnp.where(valid, yaw_rad, 0.0)

    # First edge layer, factorised: W_a h_u + W_b h_v + W_c T + b.
    send = nn.Dense(self.hidden, name="edge_in_sender")(h)                # (..., N, E)
    recv = nn.Dense(self.hidden, use_bias=False, name="edge_in_receiver")(h)
    w_pose = nn.Dense(self.hidden, use_bias=False, name="edge_in_pose")
    if self.neighbours:   # (..., N_v, k, E): slot j of receiver v holds sender idx[v, j]
      idx, mask = graph.knn(xy_m, valid, self.neighbours, self.radius_m)
      pose = geometry.relative_pose(
          graph.gather_neighbours(xy_m, idx),
          graph.gather_neighbours(yaw_rad[..., None], idx)[..., 0],
          xy_m[..., :, None, :], yaw_rad[..., :, None])
      pose = _scaled(pose)
      e = graph.gather_neighbours(send, idx) + recv[..., :, None, :] + w_pose(pose)
      sender_axis = -2
    else:                 # (..., N_u, N_v, E)
      mask = graph.edge_mask(valid, xy_m, self.radius_m)
      e = send[..., :, None, :] + recv[..., None, :, :] + w_pose(pairwise_poses(xy_m, yaw_rad))
      sender_axis = -3
    for k in range(1, self.edge_layers - 1):
      e = nn.Dense(self.hidden, name=f"edge_{k}")(nn.relu(e))
    if self.edge_layers > 1:
      e, bias = _LastEdgeLayer(self.hidden, name=f"edge_{self.edge_layers - 1}")(nn.relu(e))
    else:
      bias = 0.0
    agg = graph.masked_max(e, mask, sender_axis, offset=bias)                 # (..., N, E)

    h_new, _ = nn.GRUCell(features=h.shape[-1], name="gru")(h, agg)
    o = h_new
    for k in range(self.out_layers - 1):
      o = nn.relu(nn.Dense(self.hidden, name=f"out_{k}")(o))
    o = nn.Dense(self.out_dim, name=f"out_{self.out_layers - 1}")(o)
    return jnp.where(valid[..., None], o, 0.0)
