"""SpAGNN-style independent-output baseline (Casas et al. 2019, paper Table 1 "SpAGNN").

    H0 = MLP_2(x_n) -> SIM (x `model.heads.spagnn_rounds`) -> 5T per actor:
    one bivariate Gaussian per waypoint (heads/gaussian.py parameterisation), NLL summed
    over valid waypoints, mean over valid actors.

Sampling: one trajectory per actor per scene sample with the paper's constant-noise
temporally consistent sampler (y_t = mu_t + A_t eps, eps fixed over t, independent across
actors): the output is conditionally independent across actors.

Choices (the paper uses SpAGNN as published, on the shared actor features): SIM widths
`model.sim_hidden`; rounds > 1 chain SIMs of width sim_hidden (each a full round with its
own GRU); the published model's heading output and its parametric pose encodings are left
out (trajectories only). Noise leaf 'eps' (S, B, N, 2).
"""
from __future__ import annotations

from ilvm_jax.heads import gaussian
from ilvm_jax.heads.base import (HeadBase, Mlp, actor_mean, base_metrics, masked,
                                 sanitize_inputs, sanitize_target, waypoint_sum)
from ilvm_jax.model.latent import TRAJ_SCALE_M, sim_graph
from ilvm_jax.model.specs import LatentSpec
from ilvm_jax.model.sim import SIM


class SpagnnHead(HeadBase):
  """Gaussian trajectory per actor from SIM message passing (see the module docstring)."""

  def setup(self):
    m, rounds = self.model_config, int(self.hc.spagnn_rounds)
    if rounds < 1:
      raise ValueError(f"config key 'model.heads.spagnn_rounds': {rounds}, want >= 1")
    lat = LatentSpec.from_config(m)
    self.h0 = Mlp((lat.sim_hidden, lat.sim_hidden))
    g = sim_graph(lat)
    self.sims = [SIM(lat.sim_hidden, lat.sim_hidden, **g) for _ in range(rounds - 1)] + [
        SIM(lat.sim_hidden, 5 * int(self.num_future), **g)]

  def distribution(self, x, xy_m, yaw_rad, valid):
    """-> mu (B, N, T, 2) m, sigma (B, N, T, 2) m, rho (B, N, T) per waypoint."""
    x, xy_m, yaw_rad, valid = sanitize_inputs(x, xy_m, yaw_rad, valid)
    h = self.h0(x)
    for sim in self.sims:
      h = sim(h, xy_m, yaw_rad, valid)
    raw = h.reshape(h.shape[:-1] + (int(self.num_future), 5))
    mu, sigma, rho = gaussian.from_raw(raw, mean_scale_m=TRAJ_SCALE_M,
                                       sigma_min_m=float(self.hc.sigma_min_m))
    return masked(mu, valid, 2), sigma, rho

  def loss(self, x, xy_m, yaw_rad, valid, target, target_valid, beta):
    del beta
    mu, sigma, rho = self.distribution(x, xy_m, yaw_rad, valid)
    valid = valid.astype(bool)
    target, mask = sanitize_target(target, target_valid, valid)
    nll = actor_mean(waypoint_sum(gaussian.nll(target, mu, sigma, rho), mask), valid)
    return nll, base_metrics(nll, nll, 0.0, valid, nll=nll)

  def noise_spec(self, num_samples, batch_shape):
    return {"eps": ((num_samples,) + batch_shape + (2,), "normal")}

  def sample_with_noise(self, x, xy_m, yaw_rad, valid, noise):
    mu, sigma, rho = self.distribution(x, xy_m, yaw_rad, valid)
    y = gaussian.constant_noise_sample(mu, sigma, rho, noise["eps"])
    return masked(y, valid.astype(bool), 2)
