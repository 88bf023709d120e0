"""Per-actor MLP prior p(z_n | x_n) and encoder q(z_n | x_n, y_n): ablation M3 (and M5).

The paper's M3 "replaces [the SIM encoder and prior] with MLPs that model p(z_n|x_n) and
p(z_n|x_n, y_n) at the actor-level": no message passing, so z_n sees only actor n.

Choices (the paper is silent): the structure mirrors `latent.Prior` / `latent.Encoder`
with each of their two SIMs (means, sigmas) replaced by a 2-layer MLP of the same width:
    H0 = MLP_2(x_n)                      (prior)   or MLP_2(x_n (+) embed(y_n)) (encoder)
    mu_n = MLP_2(H0_n), sigma_n = softplus(MLP_2(H0_n)) + SIGMA_MIN
with widths `model.sim_hidden`, the future embedding `latent.FutureEmbed`
(`model.future_embed`), padded actors mu = 0, sigma = 1 (as latent.py).
"""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from ilvm_jax.heads.base import Mlp, masked
from ilvm_jax.model.latent import FutureEmbed, positive_sigma
from ilvm_jax.model.specs import LatentSpec


class _GaussianMlps(nn.Module):
  """H0 (..., N, H) -> (mu, sigma) (..., N, latent_dim), two per-actor 2-layer MLPs."""
  hidden: int
  latent_dim: int

  @nn.compact
  def __call__(self, h0, valid):
    mu = Mlp((self.hidden, self.latent_dim), name="mlp_mu")(h0)
    sigma = positive_sigma(Mlp((self.hidden, self.latent_dim), name="mlp_sigma")(h0))
    return masked(mu, valid), jnp.where(valid[..., None], sigma, 1.0)


class MlpPrior(nn.Module):
  """p(z_n | x_n) per actor. Same call signature as `latent.Prior` (poses unused)."""
  config: LatentSpec   # specs.LatentSpec of config.model

  @nn.compact
  def __call__(self, x, xy_m, yaw_rad, valid):
    del xy_m, yaw_rad  # per actor: no interactions
    c = self.config
    h0 = Mlp((c.sim_hidden, c.sim_hidden), name="h0")(masked(x, valid))
    return _GaussianMlps(c.sim_hidden, c.latent_dim, name="latent")(h0, valid)


class MlpEncoder(nn.Module):
  """q(z_n | x_n, y_n) per actor. Same call signature as `latent.Encoder` (poses unused)."""
  config: LatentSpec   # specs.LatentSpec of config.model

  @nn.compact
  def __call__(self, x, future_m, future_valid, xy_m, yaw_rad, valid):
    del xy_m, yaw_rad
    c = self.config
    fv = future_valid.astype(bool) & valid.astype(bool)[..., None]
    y = FutureEmbed(c.future_embed, c.future_embed_dim, name="future")(future_m, fv)
    h0 = Mlp((c.sim_hidden, c.sim_hidden), name="h0")(masked(x, valid), y)
    return _GaussianMlps(c.sim_hidden, c.latent_dim, name="latent")(h0, valid)
