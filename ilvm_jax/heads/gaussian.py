"""Bivariate Gaussians per waypoint: parameterisation, NLL, Cholesky factor, samplers.

Used by the explicit-output heads (M1, MTP / MultiPath, SpAGNN) and, for the next
displacement, by the auto-regressive ones (ESP, SocialLSTM).

Parameterisation (the paper is silent): a network emits 5 raw numbers per waypoint,
    mu    = raw[0:2] * mean_scale_m                 (metres)
    sigma = softplus(raw[2:4]) + sigma_min_m        (metres, > 0, smooth)
    rho   = RHO_MAX * tanh(raw[4])                  (correlation, |rho| <= 0.99)
so the covariance [[sx^2, rho sx sy], [rho sx sy, sy^2]] is always positive definite and
its log-determinant is bounded below (|rho| < 1 strictly keeps 1 - rho^2 >= 0.0199).

Cholesky factor: the lower-triangular L = [[sx, 0], [rho sy, sy sqrt(1 - rho^2)]] with
L L^T = Sigma (the paper writes A^T A = Sigma; with A = L^T it is the same factorisation).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

RHO_MAX = 0.99
LOG_2PI = math.log(2 * math.pi)


def from_raw(raw, *, mean_scale_m: float, sigma_min_m: float):
  """(..., 5) raw outputs -> (mu (..., 2) m, sigma (..., 2) m, rho (...))."""
  mu = raw[..., 0:2] * mean_scale_m
  sigma = jax.nn.softplus(raw[..., 2:4]) + sigma_min_m
  rho = RHO_MAX * jnp.tanh(raw[..., 4])
  return mu, sigma, rho


def nll(y, mu, sigma, rho):
  """Negative log-likelihood (nats) of points y under N(mu, Sigma(sigma, rho)).

  Args: y, mu, sigma (..., 2) metres; rho (...). Returns (...).
  """
  d = (y - mu) / sigma
  one_m = 1.0 - rho * rho
  q = (d[..., 0] ** 2 + d[..., 1] ** 2 - 2.0 * rho * d[..., 0] * d[..., 1]) / one_m
  return (LOG_2PI + jnp.log(sigma[..., 0]) + jnp.log(sigma[..., 1]) + 0.5 * jnp.log(one_m)
          + 0.5 * q)


def cholesky(sigma, rho):
  """(..., 2), (...) -> (..., 2, 2) lower-triangular L with L L^T = Sigma."""
  sx, sy = sigma[..., 0], sigma[..., 1]
  zero = jnp.zeros_like(sx)
  row0 = jnp.stack([sx, zero], -1)
  row1 = jnp.stack([rho * sy, sy * jnp.sqrt(1.0 - rho * rho)], -1)
  return jnp.stack([row0, row1], -2)


def transform_noise(mu, sigma, rho, eps):
  """Reparameterised sample mu + L eps with L = `cholesky(sigma, rho)`, written out
  elementwise so that every argument broadcasts (eps may carry extra leading sample axes
  or size-1 axes, e.g. one eps shared by T waypoints).

  Args: mu, sigma (..., 2) m; rho (...); eps (..., 2) standard normal. Returns (..., 2).
  """
  e0, e1 = eps[..., 0], eps[..., 1]
  yx = mu[..., 0] + sigma[..., 0] * e0
  yy = mu[..., 1] + sigma[..., 1] * (rho * e0 + jnp.sqrt(1.0 - rho * rho) * e1)
  return jnp.stack([yx, yy], -1)


def constant_noise_sample(mu, sigma, rho, eps):
  """The paper's temporally consistent sampler y_t = mu_t + A_t eps, eps FIXED over t.

  Args:
    mu, sigma: (..., T, 2) per-waypoint Gaussians; rho (..., T).
    eps: (..., 2) standard normal, one per trajectory (shared by its T waypoints).
  Returns:
    (..., T, 2) waypoints.
  """
  return transform_noise(mu, sigma, rho, eps[..., None, :])


def independent_sample(mu, sigma, rho, eps):
  """Each waypoint drawn independently from its Gaussian: eps (..., T, 2), one per waypoint."""
  return transform_noise(mu, sigma, rho, eps)
