"""SocialLSTM-style baseline (Alahi et al. 2016; paper Table 1), on cached actor features.

An LSTM per actor runs over its own sampled waypoints; at every step its input is the
embedding of its own state and a social pooling of its neighbours' hidden states:

    s_{n,t} = max_{j in kNN(n)} ReLU(W_h h_{j,t-1} + W_r r_{n,j,t})   (0 if no neighbour)
    (c, h)_{n,t} = LSTM((c, h)_{n,t-1}, [ReLU(W_o own_{n,t}), s_{n,t}])
    next displacement ~ N(MLP_2(h_{n,t}))

with r_{n,j,t} the neighbour's relative state (heads/autoregressive.py). The initial state
is (c, h)_0 = (0, tanh(Dense(x_n))): the actor features replace the published past
trajectory encoder. Widths `model.heads.ar_hidden`.

Choices (the paper is silent): social pooling is a feature-wise max over the k =
`model.heads.ar_neighbours` nearest neighbours (kNN max-pool, as the SIM's max
aggregation) instead of the published occupancy-grid sum pooling; neighbours fixed at t = 0.
Same noisy teacher forcing and sequential sampling as ESP.
"""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from ilvm_jax.heads.autoregressive import ArHeadBase
from ilvm_jax.heads.base import masked
from ilvm_jax.model.graph import gather_neighbours, masked_max


class SocialLstmStep(nn.Module):
  """(rnn (c, h) (..., N, H), own, nbr (..., N, k, 5), mask, ctx) -> ((c, h)', raw (..., N, 5))."""
  hidden: int

  @nn.compact
  def __call__(self, rnn, own, nbr, nbr_mask, ctx):
    c, h = rnn
    h_nb = gather_neighbours(h, ctx["idx"])                              # (..., N, k, H)
    msg = nn.relu(nn.Dense(self.hidden, name="pool_h")(h_nb)
                  + nn.Dense(self.hidden, use_bias=False, name="pool_rel")(nbr))
    social = masked_max(msg, nbr_mask, axis=-2)
    inp = jnp.concatenate([nn.relu(nn.Dense(self.hidden, name="own")(own)), social], -1)
    (c, h), _ = nn.LSTMCell(self.hidden, name="lstm")((c, h), inp)
    c, h = masked(c, ctx["valid"]), masked(h, ctx["valid"])
    raw = nn.Dense(5, name="out")(nn.relu(nn.Dense(self.hidden, name="hidden")(h)))
    return (c, h), raw


class SocialLstmHead(ArHeadBase):
  """SocialLSTM-style auto-regressive head (see the module docstring)."""

  def setup(self):
    h = int(self.hc.ar_hidden)
    self.init_h = nn.Dense(h)
    self.step = SocialLstmStep(h)

  def context(self, x, valid):
    h0 = masked(jnp.tanh(self.init_h(x)), valid)
    return {"rnn0": (jnp.zeros_like(h0), h0)}
