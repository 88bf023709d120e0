"""S scene samples from the prior, decoded in parallel (Alg. 2), with as little work as the
outputs allow.

`sample_scenes` starts from actor features (perception runs once, however large S is):
the prior runs once, sample s draws Z^s = mu + tau sigma eps_s with `sample_keys(rng, S)[s]`
(tau the config key `model.sample_temperature`, 1 the prior itself)
and the deterministic decoder maps it to trajectories, `vmap`ped over the samples of a
chunk and `lax.map`ped over ceil(S / chunk) sequential chunks, so peak memory follows the
chunk, not S. What keeps the work down:

* Padding bucketed: outside a jit, the valid actors are moved to the front (stable order)
  and the actor axis cut to the largest valid count rounded up to `bucket` (8), so a scene
  of 40 actors padded to 48 runs 40^2 edges, not 48^2, and only a few shapes compile. The
  outputs are scattered back to the caller's slots (padded slots 0).
* The noise does not depend on the bucketing: eps_s is drawn for the caller's N slots
  (`jax.random.normal(keys[s], (..., N, latent))`) and gathered, so the samples are the same
  whatever the bucket, the chunk or the slot order of padding (tested bitwise on CPU).
* Terms that do not depend on Z (the pose part of the edge MLP, W_x x in H0) are computed
  once per call by construction (latent.py, sim.py); the last edge bias after the max.
* `model.sample_correlation` rho > 0 (0: the paper's independent actors) correlates the
  actors' noise by distance, eps = K^(1/2) eps_indep with K_ij = (1 - rho) [i = j] +
  rho exp(-d_ij^2 / 2 l^2), l = `model.sample_correlation_m` (`correlate_noise`): every
  actor's samples keep exactly its prior marginal, only the joint changes, so nearby
  actors (a queue) draw alike. The symmetric square root keeps samples permutation
  equivariant, and padded actors are uncorrelated, so bucketing does not change them.
* Chunks are cache-sized (`auto_chunk`) and balanced (S = 15 at a budget of 14 runs two
  chunks of 8, not 14 + 14): `resolve_chunk` and `map_chunks`, which the latent heads
  (`heads/latent_head.py`) sample with too.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax.model.ilvm import ILVM

EDGE_BUDGET = 32768   # edges (samples x scenes x N x N) per decoding chunk, see `auto_chunk`
BUCKET = 8            # actor budgets are rounded up to a multiple of this


def bucket_size(num_valid: int, budget: int, multiple: int = BUCKET) -> int:
  """Actor slots to decode: `num_valid` rounded up to `multiple` (at least `multiple`),
  never more than the caller's `budget`; `multiple` 0 keeps the budget."""
  if multiple <= 0:
    return int(budget)
  return int(min(budget, max(multiple, -(-int(num_valid) // multiple) * multiple)))


def balanced_chunk(num_samples: int, chunk: int) -> int:
  """The smallest chunk that needs as few chunks as `chunk` does: S = 15 at 14 -> 8."""
  chunk = max(1, min(int(chunk), int(num_samples)))
  n_chunks = -(-int(num_samples) // chunk)
  return -(-int(num_samples) // n_chunks)


def auto_chunk(num_actors: int, num_scenes: int = 1, num_samples: int | None = None,
               neighbours: int = 0, edge_budget: int = EDGE_BUDGET) -> int:
  """Samples per chunk so that a chunk holds about `edge_budget` edges (samples x
  num_scenes x edges per scene: N^2, or N k for a k-nearest SIM graph; num_scenes = the
  product of the batch shape), balanced over `num_samples` when given. The budget keeps
  the (chunk, N, N, 64) f32 edge tensors near the per-core cache size; docs/results.md has
  the chunk sweeps it was chosen from."""
  n = max(1, int(num_actors))
  edges = n * min(int(neighbours), n) if neighbours > 0 else n * n
  chunk = max(1, int(edge_budget) // (max(1, int(num_scenes)) * edges))
  return balanced_chunk(num_samples, chunk) if num_samples else chunk


def resolve_chunk(chunk: int | None, num_samples: int, num_actors: int, num_scenes: int = 1,
                  neighbours: int = 0) -> int:
  """Samples per decoding chunk: `chunk` (None or 0: `auto_chunk`), balanced over
  `num_samples`. Raises ValueError naming `model.sample_chunk` for chunk < 0 or S < 1."""
  if chunk is None or int(chunk) == 0:
    chunk = auto_chunk(num_actors, num_scenes, neighbours=neighbours)
  if int(num_samples) < 1 or int(chunk) < 1:
    raise ValueError(f"sampling: num_samples={num_samples} must be >= 1 and chunk={chunk} "
                     ">= 1 or 0 for auto (config key 'model.sample_chunk')")
  return balanced_chunk(num_samples, int(chunk))


def map_chunks(fn, xs, chunk: int):
  """fn over the leading (sample) axis of the pytree `xs`, `chunk` samples at a time.

  The S samples are cut into ceil(S / chunk) chunks run one after the other (`lax.map`; no
  loop for one chunk), the last one padded with copies of the last sample and the padding
  dropped. fn maps a chunk (leading axis `chunk`) to outputs with the same leading axis;
  returns fn's outputs for all S samples. Peak memory follows the chunk, not S.
  """
  s = jax.tree.leaves(xs)[0].shape[0]
  if chunk >= s:
    return fn(xs)
  n_chunks = -(-s // chunk)
  pad = n_chunks * chunk - s

  def split(a):
    if pad:
      a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)])
    return a.reshape((n_chunks, chunk) + a.shape[1:])

  y = jax.lax.map(fn, jax.tree.map(split, xs))
  return jax.tree.map(lambda a: a.reshape((n_chunks * chunk,) + a.shape[2:])[:s], y)


def noise_sqrt_covariance(xy_m, valid, rho: float, length_m: float):
  """(..., N, N) K^(1/2) of the actors' noise correlation K_ij = (1 - rho) [i = j] +
  rho exp(-|xy_i - xy_j|^2 / (2 length_m^2)) among valid actors, the identity elsewhere.

  K is positive definite (an RBF kernel, PSD, plus (1 - rho) I) with unit diagonal, so
  K^(1/2) eps has each actor's N(0, 1) marginal; the symmetric root (eigh) commutes with
  a permutation of the actors (a Cholesky factor would depend on their order).
  """
  valid = jnp.asarray(valid, bool)
  xy = jnp.where(valid[..., None], jnp.asarray(xy_m, jnp.float32), 0.0)
  d2 = jnp.sum((xy[..., :, None, :] - xy[..., None, :, :]) ** 2, -1)
  pair = valid[..., :, None] & valid[..., None, :]
  n = valid.shape[-1]
  eye = jnp.eye(n, dtype=jnp.float32)
  k = jnp.where(pair, rho * jnp.exp(-d2 / (2.0 * length_m ** 2)), 0.0) * (1.0 - eye)
  k = k + eye
  lam, vec = jnp.linalg.eigh(k)
  root = jnp.einsum("...ij,...j,...kj->...ik", vec, jnp.sqrt(jnp.maximum(lam, 0.0)), vec)
  # K is block diagonal (valid block, identity); eigh may mix the blocks' eigenvectors of
  # eigenvalue 1 in the last bits, so the blocks are cut apart exactly
  return jnp.where(pair, root, eye)


def config_noise_root(model_config, xy_m, valid):
  """`noise_sqrt_covariance` at the model config's `sample_correlation` rho and
  `sample_correlation_m` l, or None when rho = 0 (independent actors, nothing to apply)."""
  rho = float(model_config.get("sample_correlation", 0.0))
  if rho <= 0:
    return None
  return noise_sqrt_covariance(xy_m, valid, rho, float(model_config.sample_correlation_m))


def correlate_noise(eps, root):
  """eps (..., N, L) independent N(0, 1) -> root @ eps (root (..., N, N) from
  `noise_sqrt_covariance`): each latent dimension correlated across actors."""
  return jnp.einsum("...ij,...jl->...il", root, eps)


def sample_keys(rng, num_samples: int):
  """The per-sample keys `sample_scenes` uses: sample s decodes z_s drawn with keys[s]."""
  return jax.random.split(rng, num_samples)


def _concrete(valid):
  """valid as a numpy array, or None inside a trace (then no bucketing)."""
  try:
    return np.asarray(valid)
  except jax.errors.TracerArrayConversionError:
    return None


def slot_order(valid, multiple: int = BUCKET):
  """Host-side bucketing: (perm (..., N) int32, kept) with valid actors first (stable) and
  `kept` = `bucket_size` of the largest valid count; identity and N inside a trace."""
  n = valid.shape[-1]
  v = _concrete(valid)
  if v is None:
    return jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), valid.shape), n
  perm = np.argsort(~v.astype(bool), axis=-1, kind="stable").astype(np.int32)
  most = int(v.astype(bool).sum(-1).max()) if v.size else 0
  return perm, bucket_size(most, n, multiple)


def sample_scenes(model, params, x, xy_m, yaw_rad, valid, rng, num_samples: int,
                  chunk: int | None = None, bucket: int = BUCKET):
  """S scene samples from the prior, decoded in parallel, from ACTOR FEATURES.

  Args:
    model: the ILVM module (static). params: its variables ({'params': ...}), at least
      the prior and decoder.
    x: (..., N, D) actor features; xy_m (..., N, 2), yaw_rad (..., N) boxes (ego frame);
      valid (..., N) bool.
    rng: a PRNG key. num_samples: S. chunk: samples per chunk; None or 0 (config
      `model.sample_chunk = 0`): `auto_chunk`. bucket: actor-budget multiple (0: decode
      all N slots).
  Returns:
    (S, ..., N, T, 2) waypoints in each actor's frame, metres (0 for padded actors).
  """
  perm, kept = slot_order(valid, bucket)
  chunk = resolve_chunk(chunk, num_samples, kept, math.prod(valid.shape[:-1]),
                        int(model.model_config.sim_neighbours))
  return _sample(model, params, x, xy_m, yaw_rad, valid, jnp.asarray(perm), rng,
                 int(num_samples), chunk, int(kept))


def _take(a, idx, axis: int):
  """a gathered along its actor `axis` (negative) with idx (..., M) over a's batch dims."""
  idx = idx.reshape(idx.shape + (1,) * (-axis - 1))
  return jnp.take_along_axis(a, idx, axis=axis)


@functools.partial(jax.jit, static_argnames=("model", "num_samples", "chunk", "kept"))
def _sample(model, params, x, xy_m, yaw_rad, valid, perm, rng, num_samples: int, chunk: int,
            kept: int):
  """`sample_scenes` on the first `kept` slots of `perm` (see there)."""
  slots = perm[..., :kept]
  xk, xyk = _take(x, slots, -2), _take(xy_m, slots, -2)
  yawk, vk = _take(yaw_rad, slots, -1), _take(valid, slots, -1)
  mu, sigma = model.apply(params, xk, xyk, yawk, vk, method=ILVM.prior)
  sigma = sigma * float(model.model_config.sample_temperature)
  noise_shape = valid.shape + mu.shape[-1:]          # the caller's slots: bucket-invariant
  root = config_noise_root(model.model_config, xyk, vk)

  def decode_one(key):
    eps = _take(jax.random.normal(key, noise_shape, mu.dtype), slots, -2)
    if root is not None:
      eps = correlate_noise(eps, root)
    z = mu + sigma * eps
    return model.apply(params, xk, z, xyk, yawk, vk, method=ILVM.decode)

  y = map_chunks(jax.vmap(decode_one), sample_keys(rng, num_samples), chunk)  # (S, ..., kept, T, 2)
  n = valid.shape[-1]
  if kept < n:
    y = jnp.concatenate([y, jnp.zeros(y.shape[:-3] + (n - kept,) + y.shape[-2:], y.dtype)], -3)
  return _take(y, jnp.argsort(perm, axis=-1)[None], -3)
