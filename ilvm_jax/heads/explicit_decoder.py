"""Explicit SIM decoder: a full-covariance bivariate Gaussian per waypoint (ablation M1).

Same network as `latent.Decoder` (H0 = MLP_2(x_n (+) z_n), one SIM) but 5 outputs per
waypoint instead of 2: mean, two sigmas and the correlation, parameterised as in
`ilvm_jax.heads.gaussian.from_raw` (mean times TRAJ_SCALE_M = 10 m; sigma = softplus +
`model.heads.sigma_min_m`; rho = 0.99 tanh). Trained with the NLL; sampled ancestrally
(z first, then every waypoint independently from its Gaussian), so given z the actors'
(and waypoints') outputs are conditionally independent: the point of M1.
"""
from __future__ import annotations

import flax.linen as nn

from ilvm_jax.heads import gaussian
from ilvm_jax.heads.base import Mlp, masked
from ilvm_jax.model.latent import TRAJ_SCALE_M, sim_graph
from ilvm_jax.model.sim import SIM
from ilvm_jax.model.specs import LatentSpec


class GaussianSimDecoder(nn.Module):
  """(x, z, poses, valid) -> (mu (..., N, T, 2) m, sigma (..., N, T, 2) m, rho (..., N, T)).

  z may carry extra leading sample axes (broadcast against x, as `latent.Decoder`).
  """
  config: LatentSpec   # specs.LatentSpec of config.model
  num_future: int = 10
  sigma_min_m: float = 0.05

  @nn.compact
  def __call__(self, x, z, xy_m, yaw_rad, valid):
    c = self.config
    h0 = Mlp((c.sim_hidden, c.sim_hidden), name="h0")(masked(x, valid), masked(z, valid))
    o = SIM(c.sim_hidden, 5 * self.num_future, name="sim", **sim_graph(c))(h0, xy_m, yaw_rad, valid)
    raw = o.reshape(o.shape[:-1] + (self.num_future, 5))
    mu, sigma, rho = gaussian.from_raw(raw, mean_scale_m=TRAJ_SCALE_M,
                                       sigma_min_m=self.sigma_min_m)
    return masked(mu, valid, 2), sigma, rho
