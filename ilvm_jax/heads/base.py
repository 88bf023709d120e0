"""The common interface of every forecasting head, and the small pieces they share.

A head is a `flax.linen` module that forecasts from CACHED actor features (the output of
`ILVM.actor_features`): perception is not part of it. `make_head(name, config.model,
config.data.num_future)` (ilvm_jax/heads/__init__.py) builds one by name.

Inputs, per batch of scenes (any leading batch shape `...`; (B, N) below):
  x          (B, N, D) actor features (any width D).
  xy_m       (B, N, 2) actor centres, ego frame, metres.
  yaw_rad    (B, N)    actor headings, ego frame, rad.
  valid      (B, N)    bool, real actors (padding may hold any value, NaN included).
  target     (B, N, T, 2) ground-truth future in each ACTOR's frame, metres.
  target_valid (B, N, T) bool.

Methods (strings for `head.apply(..., method=NAME)`):
  'loss'(x, xy_m, yaw_rad, valid, target, target_valid, beta) -> (loss (), metrics)
      needs `rngs={'sample': key}` (posterior sample, teacher-forcing noise; heads that draw
      nothing ignore it). Every term is masked and divided by max(#valid actors, 1), so a
      batch without valid actors gives a finite loss (0) with finite gradients. `metrics`
      always has 'loss', 'recon' (reconstruction term: Huber or NLL), 'kl' (0 for heads
      without a latent) and 'num_actors', plus head-specific terms, all float32 scalars.
  'sample'(x, xy_m, yaw_rad, valid, num_samples) -> (S, B, N, T, 2) waypoints in each
      actor's frame, metres, 0 at padded actors; `num_samples` is a Python int (static under
      jit); needs `rngs={'sample': key}`.
  'draw_noise'(num_samples, batch_shape) -> dict of arrays, each (S, *batch_shape, ...)
      (batch_shape = valid.shape): all the randomness of one call of 'sample'.
  'sample_with_noise'(x, xy_m, yaw_rad, valid, noise) -> (S, B, N, T, 2): the deterministic
      part of 'sample' ('sample' = 'sample_with_noise' of 'draw_noise'). Tests use it to
      perturb, permute or pad the noise along the actor axis (axis 2 of every leaf).

Initialise with
    head.init({'params': k, 'sample': k2}, x, xy, yaw, valid, target, target_valid, 0.0,
              method='loss')
which creates every parameter 'sample' uses.
"""
from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections


def masked(a, mask, trailing: int = 1):
  """`a` where `mask`, else 0 (any value in `a`, NaN too, cannot leak).

  `a` has `trailing` axes after those of `mask` (e.g. x (B, N, D) with valid (B, N):
  trailing=1; samples (S, B, N, T, 2) with valid (B, N): trailing=2); extra leading axes of
  `a` broadcast.
  """
  mask = jnp.asarray(mask, bool)
  return jnp.where(mask.reshape(mask.shape + (1,) * trailing), a, 0.0)


def sanitize_inputs(x, xy_m, yaw_rad, valid):
  """Padded actors' inputs -> 0, f32; returns (x, xy_m, yaw_rad, valid bool)."""
  valid = jnp.asarray(valid, bool)
  return (masked(jnp.asarray(x, jnp.float32), valid),
          masked(jnp.asarray(xy_m, jnp.float32), valid),
          masked(jnp.asarray(yaw_rad, jnp.float32), valid, 0), valid)


def sanitize_target(target, target_valid, valid):
  """-> (target with invalid waypoints 0 (B, N, T, 2), mask (B, N, T) = target_valid & valid)."""
  mask = jnp.asarray(target_valid, bool) & jnp.asarray(valid, bool)[..., None]
  return masked(jnp.asarray(target, jnp.float32), mask), mask


def actor_mean(per_actor, valid):
  """(..., N) per-actor values -> () sum over valid actors / max(#valid, 1)."""
  valid = jnp.asarray(valid, bool)
  return jnp.sum(jnp.where(valid, per_actor, 0.0)) / jnp.maximum(jnp.sum(valid), 1)


def waypoint_sum(per_waypoint, mask):
  """(..., N, T) -> (..., N): sum over the waypoints where `mask` (the paper sums over t)."""
  return jnp.sum(jnp.where(mask, per_waypoint, 0.0), -1)


def base_metrics(loss, recon, kl, valid, **extra):
  """The metrics every head returns (float32 scalars)."""
  out = {"loss": loss, "recon": recon, "kl": kl,
         "num_actors": jnp.sum(jnp.asarray(valid, bool))}
  out.update(extra)
  return {k: jnp.asarray(v, jnp.float32) for k, v in out.items()}


def freeze(config):
  """ConfigDict -> FrozenConfigDict (hashable, compares by value); others unchanged."""
  if isinstance(config, ml_collections.ConfigDict):
    return ml_collections.FrozenConfigDict(config)
  return config


class Mlp(nn.Module):
  """Dense -> ReLU -> ... -> Dense (linear output) over the concatenation of `parts`.

  The first layer is factorised into one Dense per part (the same function as a Dense of
  the concatenation), so parts with different leading shapes broadcast: e.g. x (B, N, D)
  and z (S, B, N, L) give (S, B, N, widths[-1]) without tiling x over S.

  Attributes:
    widths: output width of each layer (len >= 1).
  """
  widths: Sequence[int]

  @nn.compact
  def __call__(self, *parts):
    y = sum(nn.Dense(self.widths[0], use_bias=(k == 0), name=f"in_{k}")(p)
            for k, p in enumerate(parts))
    for k, w in enumerate(self.widths[1:]):
      y = nn.Dense(w, name=f"dense_{k + 1}")(nn.relu(y))
    return y


class HeadBase(nn.Module):
  """Shared fields and the generic 'sample' / 'draw_noise' of every head.

  Attributes:
    model_config: `config.model` (frozen on construction), with a `heads` sub-config.
    num_future: T waypoints (`config.data.num_future`).
  Subclasses define `loss`, `noise_spec` and `sample_with_noise`.
  """
  model_config: Any
  num_future: int = 10

  def __post_init__(self):
    object.__setattr__(self, "model_config", freeze(self.model_config))
    super().__post_init__()

  @property
  def hc(self):
    """The `model.heads` sub-config."""
    return self.model_config.heads

  def noise_spec(self, num_samples: int, batch_shape) -> dict[str, tuple[tuple, str]]:
    """name -> (shape, 'normal' | 'gumbel') of each noise array 'sample' draws."""
    raise NotImplementedError

  def draw_noise(self, num_samples: int, batch_shape):
    """All the randomness of one 'sample' call, from the 'sample' rng stream."""
    if int(num_samples) < 1:
      raise ValueError(f"{type(self).__name__}.sample: num_samples={num_samples} must be >= 1")
    spec = self.noise_spec(int(num_samples), tuple(batch_shape))
    keys = jax.random.split(self.make_rng("sample"), len(spec))
    out = {}
    for key, name in zip(keys, sorted(spec)):
      shape, kind = spec[name]
      if kind == "normal":
        out[name] = jax.random.normal(key, shape, jnp.float32)
      elif kind == "gumbel":
        out[name] = jax.random.gumbel(key, shape, jnp.float32)
      else:
        raise ValueError(f"noise kind {kind!r}")
    return out

  def sample(self, x, xy_m, yaw_rad, valid, num_samples: int):
    """(S, ..., N, T, 2) scene samples, actor frame, metres (see the module docstring)."""
    noise = self.draw_noise(num_samples, jnp.shape(valid))
    return self.sample_with_noise(x, xy_m, yaw_rad, valid, noise)
