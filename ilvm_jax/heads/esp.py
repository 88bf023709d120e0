"""ESP / R2P2-MA-style social one-step policy (Rhinehart et al. 2018, 2019; paper Table 1).

    p(y_{n,t+1} | x_n, y_{n,t}, y_{n,t-1}, y_{m_1,t}, ..., y_{m_k,t}),  k = 4 neighbours

One step: h = ReLU(E(x_n) + W_o own + W_s [nbr_1..nbr_k]) -> ReLU(Dense) -> 5 raw Gaussian
parameters of the next displacement, whose mean is added to the last displacement
(R2P2's Verlet step: y_{t+1} = 2 y_t - y_{t-1} + mu + A eps). E(x_n) = MLP_2(x_n) is computed
once per call, outside the scan. Widths `model.heads.ar_hidden`. Shared rollout, inputs,
noisy teacher forcing and sampling: heads/autoregressive.py.

Simplification (documented gap): the published ESP / R2P2 read "whisker" features of the
BEV feature map at the sampled positions (radii 1, 2, 4 m, 7 angle bins in the paper's
version). The heads here start from cached per-actor features x_n, without the feature
map, so this policy conditions on x_n, its own sampled states and the neighbours' sampled
states only, not on whisker features. The past-trajectory encoder is likewise replaced by
x_n (as in the paper's adaptation).
"""
from __future__ import annotations

import flax.linen as nn

from ilvm_jax.heads.autoregressive import ArHeadBase
from ilvm_jax.heads.base import Mlp


class EspStep(nn.Module):
  """(rnn (unused), own (..., N, F), nbr (..., N, k, 5), mask, ctx) -> (rnn, raw (..., N, 5))."""
  hidden: int

  @nn.compact
  def __call__(self, rnn, own, nbr, nbr_mask, ctx):
    del nbr_mask  # empty slots are already 0 with flag 0
    flat = nbr.reshape(nbr.shape[:-2] + (-1,))
    h = ctx["x_embed"] + nn.Dense(self.hidden, use_bias=False, name="own")(own)
    h = h + nn.Dense(self.hidden, use_bias=False, name="social")(flat)
    h = nn.relu(nn.Dense(self.hidden, name="hidden")(nn.relu(h)))
    return rnn, nn.Dense(5, name="out")(h)


class EspHead(ArHeadBase):
  """ESP-style auto-regressive head (see the module docstring)."""
  verlet = True

  def setup(self):
    h = int(self.hc.ar_hidden)
    self.embed = Mlp((h, h))
    self.step = EspStep(h)

  def context(self, x, valid):
    return {"x_embed": self.embed(x), "rnn0": ()}
