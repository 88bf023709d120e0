"""Per-actor MLP decoder y_n = MLP(x_n, z_n): ablation M4 (and M5).

Deterministic like the ILVM decoder, but without the SIM: actor n's trajectory depends on
its own (x_n, z_n) only, so scene consistency can come from the latent alone.

Choices (the paper writes y_n = MLP(X, z_n) and is silent otherwise): H0 = MLP_2(x_n (+)
z_n) as in `latent.Decoder`, then MLP_2 (hidden `model.sim_hidden`) -> 2T, times
TRAJ_SCALE_M, i.e. the SIM (GRU + 2-layer output MLP) is replaced by a 2-layer MLP.
"""
from __future__ import annotations

import flax.linen as nn

from ilvm_jax.heads.base import Mlp, masked
from ilvm_jax.model.latent import TRAJ_SCALE_M
from ilvm_jax.model.specs import LatentSpec


class MlpDecoder(nn.Module):
  """Same call signature as `latent.Decoder`: (x, z, poses, valid) -> (..., N, T, 2) m.

  z may carry extra leading sample axes: x (B, N, D), z (S, B, N, L) -> (S, B, N, T, 2).
  """
  config: LatentSpec   # specs.LatentSpec of config.model
  num_future: int = 10

  @nn.compact
  def __call__(self, x, z, xy_m, yaw_rad, valid):
    del xy_m, yaw_rad
    c = self.config
    h0 = Mlp((c.sim_hidden, c.sim_hidden), name="h0")(masked(x, valid), masked(z, valid))
    o = Mlp((c.sim_hidden, 2 * self.num_future), name="out")(nn.relu(h0))
    o = o.reshape(o.shape[:-1] + (self.num_future, 2)) * TRAJ_SCALE_M
    return masked(o, valid, 2)
