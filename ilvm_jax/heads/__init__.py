"""Forecasting heads on cached actor features: ILVM, its ablations and the baselines.

    make_head(name, config.model, config.data.num_future) -> flax.linen.Module

`HEADS` maps each name to its constructor (model_config, num_future) -> Module:

    'ilvm'            the paper's model (M0): SIM prior / encoder, SIM decoder, Huber + beta KL
    'm1_explicit'     M1: explicit Gaussian-per-waypoint decoder, NLL, ancestral sampling
    'm2_fixed_prior'  M2: prior fixed to N(0, I)
    'm3_mlp_latent'   M3: per-actor MLP prior and encoder
    'm4_mlp_decoder'  M4: per-actor MLP decoder
    'm5_mlp_both'     M5: M3 + M4
    'mtp'             MTP / MultiPath: K Gaussian trajectory modes per actor (independent)
    'spagnn'          SpAGNN: SIM -> one Gaussian trajectory per actor (independent)
    'esp'             ESP / R2P2-MA: social one-step policy, sampled sequentially
    'social_lstm'     SocialLSTM: per-actor LSTM with kNN social pooling, sequential

The interface every head implements ('loss', 'sample', ...) is documented in
`ilvm_jax/heads/base.py`; hyper-parameters live in `config.model.heads`.
"""
from __future__ import annotations

import functools

from ilvm_jax.heads.base import HeadBase, freeze
from ilvm_jax.heads.esp import EspHead
from ilvm_jax.heads.latent_head import LatentHead
from ilvm_jax.heads.mtp import MtpHead
from ilvm_jax.heads.social_lstm import SocialLstmHead
from ilvm_jax.heads.spagnn import SpagnnHead


def _latent(prior, encoder, decoder):
  return functools.partial(LatentHead, prior_kind=prior, encoder_kind=encoder,
                           decoder_kind=decoder)


HEADS = {
    "ilvm": _latent("sim", "sim", "sim"),
    "m1_explicit": _latent("sim", "sim", "gaussian"),
    "m2_fixed_prior": _latent("fixed", "sim", "sim"),
    "m3_mlp_latent": _latent("mlp", "mlp", "sim"),
    "m4_mlp_decoder": _latent("sim", "sim", "mlp"),
    "m5_mlp_both": _latent("mlp", "mlp", "mlp"),
    "mtp": MtpHead,
    "spagnn": SpagnnHead,
    "esp": EspHead,
    "social_lstm": SocialLstmHead,
}

# Heads whose scene samples come from a scene latent with a deterministic decoder.
IMPLICIT_HEADS = ("ilvm", "m2_fixed_prior", "m3_mlp_latent", "m4_mlp_decoder", "m5_mlp_both")
AUTOREGRESSIVE_HEADS = ("esp", "social_lstm")


def make_head(name: str, model_config, num_future: int) -> HeadBase:
  """The head `name` (a key of HEADS) for `config.model` and T = `num_future` waypoints.

  Raises:
    ValueError naming the config key 'head' for an unknown name, 'model.heads' when the
    model config has no heads sub-config, 'data.num_future' for T < 1.
  """
  if name not in HEADS:
    raise ValueError(f"config key 'head': unknown head {name!r}; available: {sorted(HEADS)}")
  if model_config.get("heads") is None:
    raise ValueError("config key 'model.heads' is missing (see configs/default.py)")
  if int(num_future) < 1:
    raise ValueError(f"config key 'data.num_future': {num_future}, want >= 1")
  return HEADS[name](freeze(model_config), int(num_future))


__all__ = ["HEADS", "IMPLICIT_HEADS", "AUTOREGRESSIVE_HEADS", "HeadBase", "make_head"]
