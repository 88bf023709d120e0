"""Latent variable heads: ILVM (M0) and its ablations M1-M5 (paper Table 4), one module.

    'ilvm'           prior SIMs,      encoder SIMs, SIM decoder (deterministic), Huber + beta KL
    'm1_explicit'    prior SIMs,      encoder SIMs, SIM decoder -> a Gaussian per waypoint,
                                                    NLL + beta KL, ancestral sampling
    'm2_fixed_prior' N(0, I) prior,   encoder SIMs, SIM decoder, Huber + beta KL(q || N(0, I))
    'm3_mlp_latent'  per-actor MLPs,  per-actor MLPs, SIM decoder
    'm4_mlp_decoder' prior SIMs,      encoder SIMs, per-actor MLP decoder
    'm5_mlp_both'    per-actor MLPs,  per-actor MLPs, per-actor MLP decoder

Training ('loss'): z ~ q(Z | X, Y_gt) (one reparameterised sample, 'sample' rng), decoded;
the implicit heads use `ilvm_jax.losses.forecast_loss` (Huber summed over waypoints and
(x, y), mean over valid actors, + beta KL(q || p), KL mean over valid actors) exactly as the
full model; M1 replaces the Huber term by the bivariate-Gaussian NLL summed over valid
waypoints (same reduction). For M2, p = N(0, I) (the KL is against it, and it is what is
sampled at inference). With `model.heads.prior_min_weight` > 0 (as `train.prior_min_weight`
for the full model) the loss adds `sample_losses.prior_best_of_k_loss` of
`model.heads.prior_min_samples` prior samples decoded with the decoder frozen, so the term
trains the prior only (M1: on each sample's mean waypoints; M2: skipped, its prior has no
parameters).

Sampling ('sample'): the prior runs once, S latents Z^s = mu + sigma * eps^s are drawn and
decoded in parallel: z carries a leading S axis that broadcasts through the decoder
(equivalent to vmapping the decoder over S with shared actor features and poses, and the
Z-independent terms (W_x x, the SIM's pose term) are computed once, as in
`ilvm.sample_scenes`). M1 then draws every waypoint from its own Gaussian (ancestral).
Noise leaves: 'z' (S, B, N, latent_dim) and, for M1, 'waypoints' (S, B, N, T, 2). With
`model.sample_correlation` rho > 0 the actors' 'z' noise is correlated by distance exactly
as in the full model's sampler (`model/sampling.py`), before the chunks; M1's waypoint noise
stays independent (it is its explicit output distribution).

S is decoded in chunks of `model.sample_chunk` samples (0: cache-sized edge tensors),
sequentially over chunks, with the full model's `sampling.map_chunks` (`sample_with_noise`).
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from ilvm_jax import losses, sample_losses
from ilvm_jax.heads import gaussian
from ilvm_jax.heads.base import (HeadBase, actor_mean, base_metrics, masked, sanitize_inputs,
                                 sanitize_target, waypoint_sum)
from ilvm_jax.heads.explicit_decoder import GaussianSimDecoder
from ilvm_jax.heads.mlp_decoder import MlpDecoder
from ilvm_jax.heads.mlp_latent import MlpEncoder, MlpPrior
from ilvm_jax.model import latent
from ilvm_jax.model import sampling
from ilvm_jax.model.specs import LatentSpec

PRIOR_KINDS = ("sim", "mlp", "fixed")
ENCODER_KINDS = ("sim", "mlp")
DECODER_KINDS = ("sim", "mlp", "gaussian")


class LatentHead(HeadBase):
  """Prior, encoder and decoder chosen by kind (see the module docstring).

  Attributes:
    prior_kind: 'sim' (latent.Prior) | 'mlp' (MlpPrior) | 'fixed' (N(0, I)).
    encoder_kind: 'sim' (latent.Encoder) | 'mlp' (MlpEncoder).
    decoder_kind: 'sim' (latent.Decoder) | 'mlp' (MlpDecoder) | 'gaussian'
      (GaussianSimDecoder, explicit).
  """
  prior_kind: str = "sim"
  encoder_kind: str = "sim"
  decoder_kind: str = "sim"

  def setup(self):
    for field, value, kinds in (("prior_kind", self.prior_kind, PRIOR_KINDS),
                                ("encoder_kind", self.encoder_kind, ENCODER_KINDS),
                                ("decoder_kind", self.decoder_kind, DECODER_KINDS)):
      if value not in kinds:
        raise ValueError(f"LatentHead.{field}: {value!r}, want one of {kinds}")
    m, t = LatentSpec.from_config(self.model_config), int(self.num_future)
    if self.prior_kind == "sim":
      self.prior_net = latent.Prior(m)
    elif self.prior_kind == "mlp":
      self.prior_net = MlpPrior(m)
    self.encoder = latent.Encoder(m) if self.encoder_kind == "sim" else MlpEncoder(m)
    if self.decoder_kind == "sim":
      self.decoder = latent.Decoder(m, t)
    elif self.decoder_kind == "mlp":
      self.decoder = MlpDecoder(m, t)
    else:
      self.decoder = GaussianSimDecoder(m, t, float(self.hc.sigma_min_m))

  @property
  def explicit(self) -> bool:
    return self.decoder_kind == "gaussian"

  # ------------------------------------------------------------ parts
  def prior(self, x, xy_m, yaw_rad, valid):
    """p(Z|X): (mu, sigma), each (B, N, latent_dim); padded actors mu = 0, sigma = 1."""
    x, xy_m, yaw_rad, valid = sanitize_inputs(x, xy_m, yaw_rad, valid)
    if self.prior_kind == "fixed":
      shape = valid.shape + (int(self.model_config.latent_dim),)
      return jnp.zeros(shape, jnp.float32), jnp.ones(shape, jnp.float32)
    return self.prior_net(x, xy_m, yaw_rad, valid)

  def encode(self, x, target, target_valid, xy_m, yaw_rad, valid):
    """q(Z|X,Y): (mu, sigma), each (B, N, latent_dim)."""
    x, xy_m, yaw_rad, valid = sanitize_inputs(x, xy_m, yaw_rad, valid)
    target, mask = sanitize_target(target, target_valid, valid)
    return self.encoder(x, target, mask, xy_m, yaw_rad, valid)

  def decode(self, x, z, xy_m, yaw_rad, valid):
    """Decoder outputs for latents z (..., B, N, L) (leading sample axes allowed):
    implicit heads: waypoints (..., B, N, T, 2) m; M1: (mu, sigma, rho) of each waypoint."""
    x, xy_m, yaw_rad, valid = sanitize_inputs(x, xy_m, yaw_rad, valid)
    return self.decoder(x, masked(z, valid), xy_m, yaw_rad, valid)

  def sample_given_z(self, x, z, xy_m, yaw_rad, valid, waypoint_noise=None):
    """Trajectories for latents z: the decoder output (implicit heads: deterministic), or
    for M1 one independent draw per waypoint (noise (..., B, N, T, 2), default from the
    'sample' rng)."""
    out = self.decode(x, z, xy_m, yaw_rad, valid)
    if not self.explicit:
      return out
    mu, sigma, rho = out
    if waypoint_noise is None:
      waypoint_noise = jax.random.normal(self.make_rng("sample"), mu.shape, jnp.float32)
    return masked(gaussian.independent_sample(mu, sigma, rho, waypoint_noise),
                  jnp.asarray(valid, bool), 2)

  # ------------------------------------------------------------ interface
  def loss(self, x, xy_m, yaw_rad, valid, target, target_valid, beta):
    """Training loss from one posterior sample (see the module docstring)."""
    x, xy_m, yaw_rad, valid = sanitize_inputs(x, xy_m, yaw_rad, valid)
    target, mask = sanitize_target(target, target_valid, valid)
    prior_mu, prior_sigma = self.prior(x, xy_m, yaw_rad, valid)
    post_mu, post_sigma = self.encoder(x, target, mask, xy_m, yaw_rad, valid)
    z = latent.sample_diag_gaussian(self.make_rng("sample"), post_mu, post_sigma)
    out = self.decoder(x, masked(z, valid), xy_m, yaw_rad, valid)
    extra, pmin_term = {}, 0.0
    if self.prior_min_weight > 0:
      extra["prior_min"] = self.prior_min(x, xy_m, yaw_rad, valid, prior_mu, prior_sigma,
                                          target, mask)
      pmin_term = self.prior_min_weight * extra["prior_min"]
    if not self.explicit:
      loss, terms = losses.forecast_loss(out, target, mask, valid, prior_mu, prior_sigma,
                                         post_mu, post_sigma, beta=beta,
                                         huber_delta=float(self.hc.huber_delta))
      loss = loss + pmin_term
      return loss, base_metrics(loss, terms["huber"], terms["kl"], valid, huber=terms["huber"],
                                **extra)
    mu, sigma, rho = out
    nll = actor_mean(waypoint_sum(gaussian.nll(target, mu, sigma, rho), mask), valid)
    v = valid[..., None]
    kl_actor = losses.gaussian_kl(jnp.where(v, post_mu, 0.0), jnp.where(v, post_sigma, 1.0),
                                  jnp.where(v, prior_mu, 0.0), jnp.where(v, prior_sigma, 1.0))
    kl = actor_mean(kl_actor, valid)
    loss = nll + beta * kl + pmin_term
    return loss, base_metrics(loss, nll, kl, valid, nll=nll, **extra)

  @property
  def prior_min_weight(self) -> float:
    """Weight of the best-of-K prior term; 0 for the fixed prior (nothing to train)."""
    w = float(self.hc.get("prior_min_weight", 0.0))
    return 0.0 if self.prior_kind == "fixed" else w

  def prior_min(self, x, xy_m, yaw_rad, valid, prior_mu, prior_sigma, target, mask):
    """() `sample_losses.prior_best_of_k_loss` of K = `model.heads.prior_min_samples` prior
    samples (one draw of the 'sample' rng, after the posterior's), decoded with the decoder's
    variables and the features under stop_gradient: its gradient reaches the prior only.
    M1 scores each sample's mean waypoints."""
    k = int(self.hc.prior_min_samples)
    shape = (k,) + prior_mu.shape
    z = latent.sample_diag_gaussian(self.make_rng("sample"), jnp.broadcast_to(prior_mu, shape),
                                    jnp.broadcast_to(prior_sigma, shape))   # (K, B, N, L)
    frozen = jax.tree.map(jax.lax.stop_gradient, self.decoder.variables)
    out = self.decoder.clone(parent=None).apply(frozen, jax.lax.stop_gradient(x),
                                                masked(z, valid), xy_m, yaw_rad, valid)
    traj = out[0] if self.explicit else out                            # (K, ..., N, T, 2)
    n, t = valid.shape[-1], target.shape[-2]
    traj = jnp.moveaxis(traj.reshape((k, -1, n, t, 2)), 0, 1)            # (B', K, N, T, 2)
    return sample_losses.prior_best_of_k_loss(
        traj, target.reshape((-1, n, t, 2)), mask.reshape((-1, n, t)), valid.reshape((-1, n)),
        huber_delta=float(self.hc.huber_delta))

  def noise_spec(self, num_samples, batch_shape):
    spec = {"z": ((num_samples,) + batch_shape + (int(self.model_config.latent_dim),),
                  "normal")}
    if self.explicit:
      spec["waypoints"] = ((num_samples,) + batch_shape + (int(self.num_future), 2), "normal")
    return spec

  def sample_chunk(self, num_samples: int, batch_shape) -> int:
    """Samples decoded at once: `model.sample_chunk` (0: cache-sized), balanced over S
    (`sampling.resolve_chunk`, as the full model)."""
    return sampling.resolve_chunk(int(self.model_config.sample_chunk), num_samples,
                                  batch_shape[-1], math.prod(batch_shape[:-1]),
                                  int(self.model_config.sim_neighbours))

  def sample_with_noise(self, x, xy_m, yaw_rad, valid, noise):
    """(S, B, N, T, 2): Z^s = mu + sigma * noise['z'][s] from the prior, decoded.

    The prior runs once. S is decoded in sequential chunks by `sampling.map_chunks`, the
    full model's chunking (within a chunk the samples broadcast through the decoder), so
    the (chunk, B, N, N, hidden) edge tensors stay cache-sized. The decoder runs there as a
    pure function of its variables (an unbound clone), since a bound flax module cannot be
    called inside `lax.map`. Chunking does not change the samples (tested).
    """
    x, xy_m, yaw_rad, valid = sanitize_inputs(x, xy_m, yaw_rad, valid)
    mu, sigma = self.prior(x, xy_m, yaw_rad, valid)
    root = sampling.config_noise_root(self.model_config, xy_m, valid)   # the full model's
    if root is not None:                                                 # correlated actors
      noise = dict(noise, z=sampling.correlate_noise(noise["z"], root))
    ctx = (x, mu, sigma, xy_m, yaw_rad, valid)
    chunk = self.sample_chunk(noise["z"].shape[0], valid.shape)
    decoder = functools.partial(self.decoder.clone(parent=None).apply, self.decoder.variables)
    return sampling.map_chunks(
        functools.partial(_decode_noise, decoder, ctx=ctx, explicit=self.explicit), noise, chunk)


def _decode_noise(decoder, noise, *, ctx, explicit: bool):
  """Decodes latent noise (leading sample axis) with the prior (mu, sigma) of `ctx`:
  (S', B, N, T, 2) trajectories (M1: one independent draw per waypoint), 0 for padding."""
  x, mu, sigma, xy_m, yaw_rad, valid = ctx
  z = masked(mu + sigma * noise["z"], valid)            # (S', B, N, L)
  out = decoder(x, z, xy_m, yaw_rad, valid)
  if explicit:
    out = gaussian.independent_sample(*out, noise["waypoints"])
  return masked(out, valid, 2)

