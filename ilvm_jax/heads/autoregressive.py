"""Social auto-regressive heads: the shared rollout (ESP, SocialLSTM; paper Table 1).

    p(Y | X) = prod_t prod_n p(y_{n,t+1} | x_n, y_{n,<=t}, y_{nbrs(n),t})

Every actor's next waypoint is drawn from a bivariate Gaussian over its next DISPLACEMENT
(heads/gaussian.py parameterisation, mean scale STEP_SCALE_M = 5 m), conditioned on its own
sampled state and on the sampled states of its k = `model.heads.ar_neighbours` nearest
neighbours. Sampling is genuinely sequential: `flax.linen.scan` (jax.lax.scan) over the T
steps, `flax.linen.vmap` over the S samples; training runs the SAME scan with the sampled
state replaced by the ground truth perturbed by white noise (the paper's trick, std
`model.heads.ar_noise_m` = 0.2 m: "eps ~ N(0, I alpha), alpha the amount of noise in metres
between time steps", read as a standard deviation).

State of actor n at step k (k = 0..T-1): its position p_{n,k} in its OWN actor frame (p_0 = 0,
the current box centre, exact in training and inference, so never perturbed; p_k the k-th
waypoint, sampled or noisy ground truth), the previous one p_{n,k-1} and validity flags.
Step k outputs N(mu, Sigma) over p_{n,k+1} - p_{n,k}.

Inputs of a step (choices where the paper is silent):
* own: [p_k / 10 m, (p_k - p_{k-1}) / 5 m (0 at k = 0: no past trajectory, the features
  x_n encode the past), flag(p_{k-1} known), one-hot(k)] (`own_features`).
* neighbours: the k nearest OTHER valid actors by current centre distance, chosen once at
  t = 0 and kept for the rollout (fixed shapes; the paper's "k-nearest neighbours, M = 4"),
  ordered nearest first. Per slot: [neighbour's current state minus p_{n,k}, in actor n's
  frame, / 10 m; its last displacement in n's frame / 5 m; flag] (`neighbour_features`),
  all 0 for an empty slot (fewer than k neighbours, or a neighbour whose teacher state is
  invalid). Ordering by distance (not by index) keeps the rollout equivariant to actor
  permutations (up to exact distance ties).
* training target: the CLEAN ground-truth next waypoint minus the NOISY conditioning
  state, so the policy learns to pull noisy states back towards the data; a step counts
  where both its conditioning state and its target are valid. NLL summed over those steps,
  mean over valid actors.

Noise leaf 'steps' (S, B, N, T, 2): eps of step k drives waypoint k (the k+1-th state),
so changing eps[..., k, :] can only change waypoints k.. T-1 (causality, tested).
"""
from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from ilvm_jax import geometry
from ilvm_jax.heads import gaussian
from ilvm_jax.heads.base import (HeadBase, actor_mean, base_metrics, masked, sanitize_inputs,
                                 sanitize_target, waypoint_sum)
from ilvm_jax.model.graph import gather_neighbours, knn

POS_SCALE_M = 10.0   # positions entering networks are divided by this
STEP_SCALE_M = 5.0   # displacements: network mean output times this; inputs divided by it


def own_features(p, p_prev, prev_valid, t, num_future: int):
  """(..., N, 2) state, previous state, (..., N) flag, () step -> (..., N, 5 + T)."""
  disp = masked(p - p_prev, prev_valid) / STEP_SCALE_M
  onehot = jnp.broadcast_to(jax.nn.one_hot(t, num_future), p.shape[:-1] + (num_future,))
  return jnp.concatenate([p / POS_SCALE_M, disp, prev_valid[..., None].astype(p.dtype),
                          onehot], -1)


def neighbour_features(p, p_prev, p_valid, prev_valid, ctx):
  """Per neighbour slot: relative state in the receiver's frame (see the module docstring).

  Args:
    p, p_prev: (..., N, 2) states in each actor's own frame; p_valid, prev_valid (..., N).
    ctx: dict with 'xy', 'yaw' (..., N, 2), (..., N) boxes; 'idx', 'slot_valid' (..., N, k).
  Returns:
    feats (..., N, k, 5) (0 in empty slots), mask (..., N, k) bool.
  """
  xy, yaw, idx = ctx["xy"], ctx["yaw"], ctx["idx"]
  ego = geometry.from_frame(p, xy, yaw)                        # (..., N, 2) ego frame
  ego_prev = geometry.from_frame(p_prev, xy, yaw)
  own_xy, own_yaw = xy[..., :, None, :], yaw[..., :, None]
  nb = geometry.to_frame(gather_neighbours(ego, idx), own_xy, own_yaw)        # (..., N, k, 2)
  nb_prev = geometry.to_frame(gather_neighbours(ego_prev, idx), own_xy, own_yaw)
  nb_valid = gather_neighbours(p_valid[..., None], idx)[..., 0]
  nb_prev_valid = gather_neighbours(prev_valid[..., None], idx)[..., 0]
  mask = ctx["slot_valid"] & nb_valid
  rel = (nb - p[..., None, :]) / POS_SCALE_M
  vel = masked(nb - nb_prev, nb_prev_valid) / STEP_SCALE_M
  feats = jnp.concatenate([rel, vel, jnp.ones_like(rel[..., :1])], -1)
  return masked(feats, mask), mask


# ---------------------------------------------------------------- rollout
def _step(mdl, carry, xs, ctx, *, teacher: bool, num_future: int, sigma_min_m: float,
          verlet: bool):
  """One auto-regressive step (scan body). Returns (carry', per-step outputs)."""
  p, p_prev, pv, ppv = carry["p"], carry["p_prev"], carry["p_valid"], carry["prev_valid"]
  own = own_features(p, p_prev, ppv, xs["t"], num_future)
  nbr, nbr_mask = neighbour_features(p, p_prev, pv, ppv, ctx)
  rnn, raw = mdl(carry["rnn"], own, nbr, nbr_mask, ctx)
  mu, sigma, rho = gaussian.from_raw(raw, mean_scale_m=STEP_SCALE_M, sigma_min_m=sigma_min_m)
  if verlet:  # R2P2: mean displacement = last displacement + learned residual
    mu = mu + masked(p - p_prev, ppv)
  if teacher:
    nxt, nxt_valid = xs["next"], xs["next_valid"]
  else:
    nxt = p + gaussian.transform_noise(mu, sigma, rho, xs["eps"])
    nxt_valid = ctx["valid"]
  nxt = masked(nxt, nxt_valid)
  out = {"mu": mu, "sigma": sigma, "rho": rho, "p": p, "p_valid": pv, "next": nxt}
  new = {"p": nxt, "p_prev": p, "p_valid": nxt_valid, "prev_valid": pv, "rnn": rnn}
  return new, out


def _rollout(mdl, xs, ctx, *, teacher: bool, num_future: int, sigma_min_m: float,
             verlet: bool):
  """Scan of `_step` over the T steps of `xs` (leading axis T); outputs stacked on axis 0."""
  valid = ctx["valid"]
  zeros = jnp.zeros(valid.shape + (2,), jnp.float32)
  carry = {"p": zeros, "p_prev": zeros, "p_valid": valid, "prev_valid": jnp.zeros_like(valid),
           "rnn": ctx["rnn0"]}
  body = functools.partial(_step, teacher=teacher, num_future=num_future,
                           sigma_min_m=sigma_min_m, verlet=verlet)
  scan = nn.scan(body, variable_broadcast="params", split_rngs={"params": False},
                 in_axes=(0, nn.broadcast), out_axes=0)
  _, out = scan(mdl, carry, xs, ctx)
  return out


class ArHeadBase(HeadBase):
  """Loss and sampling shared by the auto-regressive heads.

  Subclasses set, in `setup`, `self.step` (a module (rnn, own, nbr, nbr_mask, ctx) ->
  (rnn', raw (..., N, 5))) and implement `context(x, valid) -> dict` with 'rnn0' (the
  initial recurrent state pytree, (..., N, ...) leaves) and any per-actor tensors the step
  reads; `verlet` (class attribute) adds the last displacement to the mean (R2P2).
  """
  verlet = False

  def _ctx(self, x, xy_m, yaw_rad, valid):
    x, xy_m, yaw_rad, valid = sanitize_inputs(x, xy_m, yaw_rad, valid)
    idx, slot = knn(xy_m, valid, int(self.hc.ar_neighbours))
    ctx = {"xy": xy_m, "yaw": yaw_rad, "valid": valid, "idx": idx, "slot_valid": slot}
    ctx.update(self.context(x, valid))
    return ctx

  def _kw(self, teacher):
    return dict(teacher=teacher, num_future=int(self.num_future),
                sigma_min_m=float(self.hc.sigma_min_m), verlet=self.verlet)

  def loss(self, x, xy_m, yaw_rad, valid, target, target_valid, beta):
    """Noisy teacher forcing NLL (see the module docstring)."""
    del beta
    ctx = self._ctx(x, xy_m, yaw_rad, valid)
    valid = ctx["valid"]
    target, mask = sanitize_target(target, target_valid, valid)
    t = int(self.num_future)
    noise = jax.random.normal(self.make_rng("sample"), target.shape, jnp.float32)
    noisy = masked(target + float(self.hc.ar_noise_m) * noise, mask)
    xs = {"t": jnp.arange(t), "next": jnp.moveaxis(noisy, -2, 0),
          "next_valid": jnp.moveaxis(mask, -1, 0)}
    out = _rollout(self.step, xs, ctx, **self._kw(teacher=True))
    disp = jnp.moveaxis(target, -2, 0) - out["p"]                      # (T, ..., N, 2)
    step_mask = out["p_valid"] & jnp.moveaxis(mask, -1, 0)              # (T, ..., N)
    nll_t = gaussian.nll(disp, out["mu"], out["sigma"], out["rho"])
    nll = actor_mean(waypoint_sum(jnp.moveaxis(nll_t, 0, -1), jnp.moveaxis(step_mask, 0, -1)),
                     valid)
    return nll, base_metrics(nll, nll, 0.0, valid, nll=nll)

  def noise_spec(self, num_samples, batch_shape):
    return {"steps": ((num_samples,) + batch_shape + (int(self.num_future), 2), "normal")}

  def sample_with_noise(self, x, xy_m, yaw_rad, valid, noise):
    """Sequential sampling: scan over T (vmapped over S) -> (S, B, N, T, 2)."""
    ctx = self._ctx(x, xy_m, yaw_rad, valid)
    eps = jnp.moveaxis(noise["steps"], -2, 1)                           # (S, T, ..., N, 2)
    t = int(self.num_future)
    kw = self._kw(teacher=False)

    def one_sample(mdl, eps_s, ctx):
      return _rollout(mdl, {"t": jnp.arange(t), "eps": eps_s}, ctx, **kw)["next"]

    roll = nn.vmap(one_sample, variable_axes={"params": None}, split_rngs={"params": False},
                   in_axes=(0, None), out_axes=0)
    y = roll(self.step, eps, ctx)                                       # (S, T, ..., N, 2)
    return masked(jnp.moveaxis(y, 1, -2), ctx["valid"], 2)
