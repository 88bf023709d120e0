"""Interaction graphs over padded actor sets: who sends messages to whom, and the masked max.

Actors are padded to N with a `valid` (..., N) mask. Two graph layouts:

* dense (the paper): every ordered pair, messages (..., N_u, N_v, F) with the sender u on
  axis -3 and the receiver v on axis -2; `edge_mask` says which exist.
* k-nearest (`knn`, beyond the paper): each receiver v keeps its k nearest other valid actors,
  messages (..., N_v, k, F) with the neighbour slot on axis -2; `gather_neighbours` brings
  per-actor rows to the slots. Used by the sparse SIM (`model.sim_neighbours`) and by the
  auto-regressive heads (`model.heads.ar_neighbours`).

Both layouts optionally drop pairs farther apart than a radius.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

_FAR_M = 1e9  # distance given to non-neighbours in the kNN selection


def pair_distances_m(xy_m):
  """(..., N, 2) -> (..., N, N) centre distances, metres (0 on the diagonal, exact)."""
  n = xy_m.shape[-2]
  off = xy_m[..., :, None, :] - xy_m[..., None, :, :]
  off = jnp.where(jnp.eye(n, dtype=bool)[..., None], 0.0, off)
  return jnp.sqrt(jnp.sum(off * off, -1))


def edge_mask(valid, xy_m=None, radius_m: float = 0.0):
  """(..., N) bool -> (..., N_u, N_v) bool: u and v valid, u != v, and (when `radius_m` > 0)
  their centres (..., N, 2) at most `radius_m` apart."""
  n = valid.shape[-1]
  mask = valid[..., :, None] & valid[..., None, :] & ~jnp.eye(n, dtype=bool)
  if radius_m > 0:
    mask = mask & (pair_distances_m(xy_m) <= radius_m)
  return mask


def knn(xy_m, valid, k: int, radius_m: float = 0.0):
  """The k nearest other valid actors of every actor, nearest first.

  Args:
    xy_m: (..., N, 2) current centres, metres. valid: (..., N) bool. k: neighbours (static).
    radius_m: when > 0, neighbours farther than this leave their slot empty.
  Returns:
    idx (..., N, k) int32 indices into N, slot_valid (..., N, k) bool (False for empty
    slots: fewer than k other valid actors in range, or a padded receiver). Ties in
    distance go to the lower index (`jax.lax.top_k`).
  """
  n = xy_m.shape[-2]
  d = jnp.where(edge_mask(valid), pair_distances_m(xy_m), _FAR_M)
  if radius_m > 0:
    d = jnp.where(d <= radius_m, d, _FAR_M)
  kk = min(int(k), n)
  neg, idx = jax.lax.top_k(-d, kk)
  slot = (-neg < _FAR_M) & valid[..., None]
  if kk < k:
    pad = [(0, 0)] * (idx.ndim - 1) + [(0, k - kk)]
    idx, slot = jnp.pad(idx, pad), jnp.pad(slot, pad)
  return idx.astype(jnp.int32), slot


def gather_neighbours(a, idx):
  """a (..., N, F), idx (..., N, k) -> (..., N, k, F): row idx[n, j] of a for each n, j.
  The leading axes broadcast (a decoder's extra sample axes against one scene's graph)."""
  lead = jnp.broadcast_shapes(a.shape[:-2], idx.shape[:-2])
  a = jnp.broadcast_to(a, lead + a.shape[-2:])
  idx = jnp.broadcast_to(idx, lead + idx.shape[-2:])
  return jnp.take_along_axis(a[..., None, :, :], idx[..., None], axis=-2)


def masked_max(messages, mask, axis: int = -3, offset=0.0):
  """Feature-wise max over the senders' axis (plus `offset`), 0 where there is none.

  Args:
    messages: (..., F) with the senders on `axis` (-3 dense: (..., N_u, N_v, F); -2 kNN:
      (..., N_v, k, F)).
    mask: `messages.shape[:-1]` bool, which messages exist.
    offset: (F,) or scalar added to the max (a bias common to all senders).
  Returns:
    messages without `axis`; rows with no True in the mask are exactly 0 (value and
    gradient finite: neither -inf nor NaN can appear).
  """
  low = jnp.finfo(messages.dtype).min
  pooled = jnp.max(jnp.where(mask[..., None], messages, low), axis=axis)
  if axis >= 0 or axis == -1:
    raise ValueError(f"masked_max: axis {axis}, want a negative axis other than the features'")
  has_any = jnp.any(mask, axis=axis + 1)[..., None]
  return jnp.where(has_any, pooled + offset, 0.0)
