"""The implicit latent variable model's forecasting networks (paper Sec. 3.2, supp. "Motion
Forecasting", Alg. 2): prior p(Z|X), encoder q(Z|X,Y), deterministic decoder Y = f(X, Z),
plus frame and Gaussian helpers.

Shapes: actors are padded to N with `valid` (..., N); x (..., N, D) actor features,
z (..., N, latent_dim), trajectories (..., N, T, 2) of waypoints in each ACTOR's frame
(its current centre and heading; x forward, y left), metres.

Choices where the paper is silent:
* Sigmas are positive by construction: sigma = softplus(raw) + SIGMA_MIN (1e-4), smooth and
  never 0, so KL terms and log-sigma stay finite.
* Positions entering networks (the encoder's ground-truth future) are divided by
  POS_SCALE_M = 10 m; the decoder's raw outputs are multiplied by TRAJ_SCALE_M = 10 m, so
  a ~50 m 5 s trajectory is an O(1) network output.
* Every MLP with a concatenated input ([x; y_embed], [x; z]) factorises its first layer
  into one Dense per part (identical function). In the decoder this keeps W_x x out of the
  per-sample work when S latent samples are vmapped over shared actor features.
* 2-layer MLPs are Dense -> ReLU -> Dense (linear output).
* The encoder's future embedding (`config.future_embed`): 'mlp' (supplementary) flattens the
  T masked waypoints with their validity flags; 'gru' (main text) runs a GRU over the
  waypoints, skipping invalid steps (the carry is kept where future_valid is False).
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from ilvm_jax import geometry
from ilvm_jax.model.sim import SIM
from ilvm_jax.model.specs import LatentSpec

SIGMA_MIN = 1e-4
POS_SCALE_M = 10.0
TRAJ_SCALE_M = 10.0
VELOCITY_BASE_SCALE_MPS = 10.0  # x's velocity channels hold v / this (Decoder.velocity_base)


# ---------------------------------------------------------------- helpers
def actor_to_ego(traj_actor, xy_m, yaw_rad):
  """Waypoints in each actor's frame -> ego frame.

  Args:
    traj_actor: (..., N, T, 2) metres. xy_m: (..., N, 2) actor centres (ego frame).
    yaw_rad: (..., N) actor headings (ego frame).
  Returns:
    (..., N, T, 2) waypoints in the ego frame.
  """
  return geometry.from_frame(traj_actor, xy_m[..., None, :], yaw_rad[..., None])


def ego_to_actor(traj_ego, xy_m, yaw_rad):
  """Inverse of :func:`actor_to_ego`: (..., N, T, 2) ego frame -> each actor's frame."""
  return geometry.to_frame(traj_ego, xy_m[..., None, :], yaw_rad[..., None])


def sample_diag_gaussian(rng, mu, sigma):
  """One reparameterised sample z = mu + sigma * eps, eps ~ N(0, I), shape of mu."""
  return mu + sigma * jax.random.normal(rng, mu.shape, mu.dtype)


def positive_sigma(raw):
  """Unconstrained -> sigma > 0: softplus(raw) + SIGMA_MIN."""
  return jax.nn.softplus(raw) + SIGMA_MIN


def _zero_padded(a, valid):
  """(..., N, F) -> the same with padded actors' rows replaced by 0 (any value, NaN too, so
  padding cannot reach gradients through 0 * NaN)."""
  return jnp.where(valid.astype(bool)[..., None], a, 0.0)


class _Mlp2(nn.Module):
  """Dense -> ReLU -> Dense over the concatenation of `parts` (first layer factorised)."""
  hidden: int
  out: int

  @nn.compact
  def __call__(self, *parts):
    y = sum(nn.Dense(self.hidden, use_bias=(k == 0), name=f"in_{k}")(p)
            for k, p in enumerate(parts))
    return nn.Dense(self.out, name="out")(nn.relu(y))


def sim_graph(config) -> dict:
  """The SIM graph fields of a `LatentSpec` (`sim_neighbours`, `sim_radius_m`) as SIM
  attributes."""
  return {"neighbours": int(config.sim_neighbours), "radius_m": float(config.sim_radius_m)}


class _GaussianSims(nn.Module):
  """Two SIMs over the same H0: means and sigmas of a diagonal Gaussian per actor."""
  hidden: int
  latent_dim: int
  graph: tuple = ()   # SIM graph attributes as sorted (name, value) pairs (`sim_graph`)

  @nn.compact
  def __call__(self, h0, xy_m, yaw_rad, valid):
    g = dict(self.graph)
    mu = SIM(self.hidden, self.latent_dim, name="sim_mu", **g)(h0, xy_m, yaw_rad, valid)
    raw = SIM(self.hidden, self.latent_dim, name="sim_sigma", **g)(h0, xy_m, yaw_rad, valid)
    sigma = jnp.where(valid[..., None], positive_sigma(raw), 1.0)
    return mu, sigma


# ---------------------------------------------------------------- networks
class Prior(nn.Module):
  """p(Z | X): H0 = MLP_2(x_n) (actor_feature_dim -> sim_hidden), two SIMs -> mu, sigma.

  Attributes:
    config: `specs.LatentSpec` (sim_hidden, latent_dim, the SIM graph).
  """
  config: LatentSpec

  @nn.compact
  def __call__(self, x, xy_m, yaw_rad, valid):
    """x (..., N, D), xy_m (..., N, 2), yaw_rad (..., N), valid (..., N) ->
    (mu, sigma), each (..., N, latent_dim); padded actors get mu = 0, sigma = 1."""
    c = self.config
    x = _zero_padded(x, valid)
    h0 = _Mlp2(c.sim_hidden, c.sim_hidden, name="h0")(x)
    return _GaussianSims(c.sim_hidden, c.latent_dim, tuple(sorted(sim_graph(c).items())),
                         name="latent")(h0, xy_m, yaw_rad, valid)


class FutureEmbed(nn.Module):
  """Embeds a masked ground-truth future (..., N, T, 2) (actor frame, m) -> (..., N, dim).

  Attributes:
    kind: 'mlp' | 'gru'.
    dim: embedding width (paper: 64).
  """
  kind: str
  dim: int

  @nn.compact
  def __call__(self, traj_m, traj_valid):
    m = traj_valid.astype(traj_m.dtype)[..., None]
    inp = jnp.concatenate([jnp.where(m > 0, traj_m / POS_SCALE_M, 0.0), m], -1)  # (..., T, 3)
    if self.kind == "mlp":
      flat = inp.reshape(inp.shape[:-2] + (-1,))
      return _Mlp2(self.dim, self.dim, name="mlp")(flat)
    if self.kind == "gru":
      cell = nn.GRUCell(features=self.dim, name="gru")
      carry = jnp.zeros(inp.shape[:-2] + (self.dim,), inp.dtype)
      for t in range(inp.shape[-2]):
        new, _ = cell(carry, inp[..., t, :])
        carry = jnp.where(m[..., t, :] > 0, new, carry)
      return carry
    raise ValueError(f"config key 'model.future_embed': {self.kind!r}, want 'mlp' or 'gru'")


class Encoder(nn.Module):
  """q(Z | X, Y): H0 = MLP_2(x_n (+) embed(y_n)) -> sim_hidden, two SIMs -> mu, sigma.

  Attributes:
    config: `specs.LatentSpec` (sim_hidden, latent_dim, future_embed, future_embed_dim, the
      SIM graph).
  """
  config: LatentSpec

  @nn.compact
  def __call__(self, x, future_m, future_valid, xy_m, yaw_rad, valid):
    """Args:
      x: (..., N, D) actor features.
      future_m: (..., N, T, 2) ground-truth future in each actor's frame, metres.
      future_valid: (..., N, T) bool; invalid waypoints (any value) are ignored.
      xy_m, yaw_rad, valid: actor poses (..., N, 2), (..., N) and mask (..., N).
    Returns:
      (mu, sigma), each (..., N, latent_dim); padded actors get mu = 0, sigma = 1.
    """
    c = self.config
    fv = future_valid.astype(bool) & valid.astype(bool)[..., None]
    x = _zero_padded(x, valid)
    y = FutureEmbed(c.future_embed, c.future_embed_dim, name="future")(future_m, fv)
    h0 = _Mlp2(c.sim_hidden, c.sim_hidden, name="h0")(x, y)
    return _GaussianSims(c.sim_hidden, c.latent_dim, tuple(sorted(sim_graph(c).items())),
                         name="latent")(h0, xy_m, yaw_rad, valid)


class Decoder(nn.Module):
  """Deterministic decoder Y = f(X, Z): H0 = MLP_2(x_n (+) z_n), one SIM -> 2T per actor.

  With `velocity_base` (ours, beyond the paper; config `model.decoder_velocity_base`) the
  last two channels of x are a velocity (actor frame, / VELOCITY_BASE_SCALE_MPS) and the
  SIM's output is a residual on its constant-velocity path: waypoint_k = v (k + 1) dt +
  residual_k. The displacement is then linear in the velocity by construction, where the
  plain decoder has to learn that mapping and falls short of it on faster traffic than it
  was trained on (docs/results.md, "The decoder falls short of its own velocity").

  Attributes:
    config: `specs.LatentSpec` (sim_hidden, the SIM graph).
    num_future: T waypoints (data config `num_future`).
    velocity_base: see above. future_dt_s: the waypoints' spacing (data `future_dt_s`).
  """
  config: LatentSpec
  num_future: int = 10
  velocity_base: bool = False
  future_dt_s: float = 0.5

  @nn.compact
  def __call__(self, x, z, xy_m, yaw_rad, valid):
    """x (..., N, D), z (..., N, latent_dim), poses, valid (..., N) ->
    (..., N, T, 2) waypoints in each actor's frame, metres (0 for padded actors)."""
    c = self.config
    x, z = _zero_padded(x, valid), _zero_padded(z, valid)
    h0 = _Mlp2(c.sim_hidden, c.sim_hidden, name="h0")(x, z)
    o = SIM(c.sim_hidden, 2 * self.num_future, name="sim", **sim_graph(c))(h0, xy_m, yaw_rad,
                                                                           valid)
    traj = o.reshape(o.shape[:-1] + (self.num_future, 2)) * TRAJ_SCALE_M
    if self.velocity_base:
      v = x[..., -2:] * VELOCITY_BASE_SCALE_MPS                             # (..., N, 2)
      t = self.future_dt_s * jnp.arange(1, self.num_future + 1, dtype=traj.dtype)
      traj = traj + v[..., None, :] * t[:, None]
    return traj
