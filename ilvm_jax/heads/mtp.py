"""MTP / MultiPath-style baseline: a mixture of K Gaussian trajectories per actor.

(Cui et al. 2019, Chai et al. 2019; paper Table 1 "MTP", "MultiPath".)

    x_n -> MLP (2 x `model.heads.mlp_hidden`, ReLU) -> K x T x 5 (a bivariate Gaussian per
    waypoint and mode, heads/gaussian.py) and K mode logits.

Loss (MTP): the best mode k* = argmin_k ADE(mu_k, y_gt) over the valid waypoints (chosen
without gradient), the NLL of y_gt under mode k* summed over valid waypoints, plus
`model.heads.mode_loss_weight` x the cross-entropy of the mode logits with label k*; both
averaged over valid actors (actors without a valid waypoint contribute 0).

Sampling: per actor and scene sample, a mode from softmax(logits) (Gumbel-max with noise
leaf 'mode_gumbel' (S, B, N, K)), then the paper's constant-noise sampler y_t = mu_t + A_t
eps with eps (leaf 'eps' (S, B, N, 2)) fixed over t. Actors are independent.

Choices (the paper is silent): full covariance per waypoint (MultiPath; MTP proper has
diagonal); no MultiPath anchors (the modes are free regressions, MTP-style); the paper's
MTP and MultiPath rows differ only in these details, which we do not separate.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ilvm_jax.heads import gaussian
from ilvm_jax.heads.base import (HeadBase, Mlp, actor_mean, base_metrics, masked,
                                 sanitize_inputs, sanitize_target, waypoint_sum)
from ilvm_jax.model.latent import TRAJ_SCALE_M


def _take_mode(a, k):
  """a (..., K, ...rest), k (...) int -> (..., ...rest): the entries of mode k."""
  lead = k.ndim
  idx = k.reshape(k.shape + (1,) * (a.ndim - lead))
  return jnp.take_along_axis(a, idx, axis=lead)[(slice(None),) * lead + (0,)]


class MtpHead(HeadBase):
  """Mixture of K Gaussian trajectories per actor (see the module docstring)."""

  def setup(self):
    k, t, w = int(self.hc.num_modes), int(self.num_future), int(self.hc.mlp_hidden)
    if k < 1:
      raise ValueError(f"config key 'model.heads.num_modes': {k}, want >= 1")
    self.trunk = Mlp((w, w))
    self.traj_out = Mlp((k * t * 5,))
    self.logit_out = Mlp((k,))

  def distribution(self, x, xy_m, yaw_rad, valid):
    """-> logits (B, N, K), mu (B, N, K, T, 2) m, sigma (B, N, K, T, 2) m, rho (B, N, K, T)."""
    x, _, _, valid = sanitize_inputs(x, xy_m, yaw_rad, valid)
    k, t = int(self.hc.num_modes), int(self.num_future)
    h = jax.nn.relu(self.trunk(x))
    raw = self.traj_out(h).reshape(h.shape[:-1] + (k, t, 5))
    mu, sigma, rho = gaussian.from_raw(raw, mean_scale_m=TRAJ_SCALE_M,
                                       sigma_min_m=float(self.hc.sigma_min_m))
    logits = masked(self.logit_out(h), valid)
    return logits, masked(mu, valid, 3), sigma, rho

  def loss(self, x, xy_m, yaw_rad, valid, target, target_valid, beta):
    del beta
    logits, mu, sigma, rho = self.distribution(x, xy_m, yaw_rad, valid)
    valid = valid.astype(bool)
    target, mask = sanitize_target(target, target_valid, valid)
    m_k = mask[..., None, :]                                         # (B, N, 1, T)
    dist = jnp.linalg.norm(jnp.where(m_k[..., None], mu - target[..., None, :, :], 1.0), axis=-1)
    ade = jnp.sum(jnp.where(m_k, dist, 0.0), -1) / jnp.maximum(jnp.sum(m_k, -1), 1)
    best = jnp.argmin(jax.lax.stop_gradient(ade), -1)                 # (B, N)
    nll_wp = gaussian.nll(target[..., None, :, :], mu, sigma, rho)     # (B, N, K, T)
    nll = actor_mean(waypoint_sum(_take_mode(nll_wp, best), mask), valid)
    has_wp = jnp.any(mask, -1)
    ce_actor = jax.nn.logsumexp(logits, -1) - _take_mode(logits, best)
    ce = actor_mean(jnp.where(has_wp, ce_actor, 0.0), valid)
    loss = nll + float(self.hc.mode_loss_weight) * ce
    return loss, base_metrics(loss, nll, 0.0, valid, nll=nll, mode_ce=ce)

  def noise_spec(self, num_samples, batch_shape):
    return {"mode_gumbel": ((num_samples,) + batch_shape + (int(self.hc.num_modes),), "gumbel"),
            "eps": ((num_samples,) + batch_shape + (2,), "normal")}

  def sample_with_noise(self, x, xy_m, yaw_rad, valid, noise):
    logits, mu, sigma, rho = self.distribution(x, xy_m, yaw_rad, valid)
    mode = jnp.argmax(logits + noise["mode_gumbel"], -1)             # (S, B, N)
    s = mode.shape[0]
    pick = lambda a: _take_mode(jnp.broadcast_to(a, (s,) + a.shape), mode)
    y = gaussian.constant_noise_sample(pick(mu), pick(sigma), pick(rho), noise["eps"])
    return masked(y, valid.astype(bool), 2)

