"""Motion features: each actor's velocity read from the raw LiDAR sweeps at its box.

The BEV backbone downsamples by 4 (2 m feature cells at the CPU default's 0.5 m input) and
mixes the ten sweeps of the last second into one feature map, so the few cells an actor's
past sweeps occupy are blurred together, and fast actors were forecast far too slow
(docs/results.md, "What changed the detection-mode numbers"). The motion of an actor
is plain in the input: with ego-motion compensated sweeps, sweep k shows the actor where it
was k x 0.1 s ago, i.e. displaced along its heading by its speed times that time.

`MotionFeatures` (ours; the paper is silent, its 0.2 m backbone keeps the resolution) takes a
rotated RoI of the INPUT LiDAR raster (B, nx, ny, C_lidar = sweeps x height bins, no
gradient: it is the input) around each actor, 16 m behind to 8 m ahead and +-3 m across by
default (`model.motion_roi_*`), mixes the channels per cell (Dense 16), applies two 3x3
stride-2 convolutions (32 filters), flattens (positions relative to the actor are kept) and
regresses the actor-frame velocity v (supervised by `losses.velocity_loss`) and a feature
vector added to the actor features: h = ReLU(Dense(hidden)), v = Dense(2)(h) x
VELOCITY_SCALE_MPS, x = Dense(feature_dim)([h; v / scale]).

__call__(roi (B, N, R, R, C_lidar)) -> (x (B, N, feature_dim), velocity_mps (B, N, 2)).
"""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from ilvm_jax.model.roi import VELOCITY_SCALE_MPS


class MotionFeatures(nn.Module):
  """See the module docstring. feature_dim: config.model.actor_feature_dim."""
  feature_dim: int
  hidden: int = 64
  mix: int = 16
  filters: int = 32

  @nn.compact
  def __call__(self, roi):
    b, n, r1, r2, c = roi.shape
    x = roi.reshape(b * n, r1, r2, c)
    x = nn.relu(nn.Dense(self.mix, name="mix")(x))
    for k in range(2):
      x = nn.relu(nn.Conv(self.filters, (3, 3), strides=(2, 2), padding="SAME",
                          name=f"conv{k}")(x))
    h = nn.relu(nn.Dense(self.hidden, name="hidden")(x.reshape(b, n, -1)))
    v = nn.Dense(2, name="velocity")(h)
    out = nn.Dense(self.feature_dim, name="out")(jnp.concatenate([h, v], -1))
    return out, v * VELOCITY_SCALE_MPS
