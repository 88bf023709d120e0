"""The typed fields each network reads from `config.model`, one frozen dataclass per family.

`ILVM.setup` (the module `build_model` returns) and the heads' `setup` build them from
`config.model`; the networks take them as fields, so what each one reads is visible in its signature, and they
hash and compare by value (static jit arguments). Field names are the config keys
(documented in configs/default.py).
"""
from __future__ import annotations

import dataclasses


class _Spec:
  """Base of the specs: `from_config` reads every field from `config.model` by name."""

  @classmethod
  def from_config(cls, model_config):
    """The spec of `model_config` (sequences -> tuples, so it hashes)."""
    values = {}
    for f in dataclasses.fields(cls):
      v = model_config[f.name]
      values[f.name] = tuple(v) if isinstance(v, (list, tuple)) else v
    return cls(**values)


@dataclasses.dataclass(frozen=True)
class BackboneSpec(_Spec):
  """What `backbone.Backbone` reads: the two streams, the header and the detection neck."""
  lidar_layers: tuple[int, ...]
  lidar_filters: tuple[int, ...]
  map_layers: tuple[int, ...]
  map_filters: tuple[int, ...]
  strides: tuple[int, ...]
  groups: int
  input_patch: int
  header_filters: int
  header_kernels: tuple[int, ...]
  det_stride: int
  det_neck_filters: int
  det_neck_kernel: int


@dataclasses.dataclass(frozen=True)
class LatentSpec(_Spec):
  """What the latent networks read (latent.Prior / Encoder / Decoder and the heads' MLP and
  explicit variants): SIM width and graph, latent size, the encoder's future embedding."""
  sim_hidden: int
  latent_dim: int
  sim_neighbours: int
  sim_radius_m: float
  future_embed: str
  future_embed_dim: int
