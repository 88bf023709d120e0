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

With `correlation` (config `model.motion_corr`, ours) the velocity along the heading is also
*measured* rather than only regressed: a narrow, fine RoI of the height-summed sweeps
(`FINE_ROI`: 20 m behind to 4 m ahead, +-1.5 m across, 0.25 m cells) gives the latest sweep's
box window (+-3 m along) as a template; its normalised cross-correlation with each older sweep
at every along-shift, resampled onto one velocity axis (shift = v x age / 0.25 m, `VGRID_MPS`
-4..24 m/s at 0.25 m/s), is a (sweeps - 1, V) volume (`velocity_volume`, no parameters). A
1-D CNN over the velocity axis (`VelocityCorrelation`; translation along it is a change of
speed, so the same weights serve every speed and the net cannot memorise one) scores each
velocity; its soft-argmax v_C and peak probability are fused with the regression stream:
v = [v_C, 0] + Dense(2)(ReLU(Dense(hidden)([h; v_C / scale; p_max]))) x scale. Why: the
regression alone reached training errors half its held-out errors (it memorises the
training networks), the correlation alone had equal errors on both but a heavier tail;
the fused estimator was better than the regression at every speed on val and test
(docs/results.md, "A velocity estimator that cannot memorise").

__call__(roi (B, N, R, R, C_lidar), fine (B, N, 96, 12, sweeps) or None)
  -> (x (B, N, feature_dim), velocity_mps (B, N, 2)).
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax.model.roi import VELOCITY_SCALE_MPS

# The fine RoI of the correlation stream (kwargs of roi.rotated_roi_align): 0.25 m cells.
FINE_ROI = dict(behind_m=20.0, ahead_m=4.0, side_m=1.5, size=(96, 12))
FINE_CELL_M = (FINE_ROI["behind_m"] + FINE_ROI["ahead_m"]) / FINE_ROI["size"][0]
TEMPLATE_HALF_M = 3.0          # the latest sweep's window: the box +-3 m along
VGRID_MPS = np.arange(-4.0, 24.0, 0.25, dtype=np.float32)   # (V,) velocities scored


def fine_sweeps(lidar, num_sweeps: int):
  """(B, nx, ny, sweeps x height bins) -> (B, nx, ny, sweeps): returns summed over height."""
  b, nx, ny, c = lidar.shape
  return lidar.reshape(b, nx, ny, num_sweeps, c // num_sweeps).sum(-1)


def velocity_volume(fine, sweep_dt_s: float):
  """NCC of the latest sweep's template with each older sweep, on the velocity axis.

  Args:
    fine: (..., L, W, K) height-summed sweeps on the `FINE_ROI` grid (rows along the heading
      from behind, sweep K - 1 the latest). sweep_dt_s: the time between sweeps.
  Returns:
    (..., K - 1, V) in [-1, 1]: [k, v] compares the template with sweep k shifted by the
    displacement v x (K - 1 - k) x sweep_dt_s (linear interpolation between whole cells); -1
    where that shift leaves the RoI.
  """
  lead, (l, w, k) = fine.shape[:-3], fine.shape[-3:]
  f = fine.reshape((-1, l, w, k)).astype(jnp.float32)
  behind = FINE_ROI["behind_m"]
  lo = int(round((behind - TEMPLATE_HALF_M) / FINE_CELL_M))
  hi = int(round((behind + TEMPLATE_HALF_M) / FINE_CELL_M))
  lt, shifts = hi - lo, l - (hi - lo) + 1        # template rows; window starts j = 0..l - lt
  tpl = f[:, lo:hi, :, k - 1]                    # (M, lt, W)
  old = f[:, :, :, :k - 1]                       # (M, L, W, K - 1)
  # num[m, j, k] = sum_{r, w} tpl[m, r, w] old[m, j + r, w, k]: every (template row, RoI
  # row) product in one batched matmul, then the sum along the diagonals j = i - r. (A loop
  # over r of sliced einsums is the same sum, but XLA:CPU fused the RoI's gather into each
  # of the lt slices and recomputed it lt times.)
  prod = jnp.einsum("mrw,miwk->mirk", tpl, old)                   # (M, L, lt, K - 1)
  rows = np.arange(shifts)[:, None] + np.arange(lt)[None]         # (J, lt): i = j + r
  cols = np.broadcast_to(np.arange(lt)[None], (shifts, lt))
  num = prod[:, rows, cols].sum(2)                                # (M, J, K - 1)
  cs = jnp.pad(jnp.cumsum(jnp.sum(old ** 2, 2), 1), ((0, 0), (1, 0), (0, 0)))
  energy = cs[:, lt:lt + shifts] - cs[:, :shifts]                 # (M, J, K - 1)
  tn = jnp.sqrt(jnp.sum(tpl ** 2, (1, 2)))[:, None, None]
  ncc = num / (tn * jnp.sqrt(jnp.maximum(energy, 0.0)) + 1e-3)    # (M, J, K - 1)
  # Static resampling: window start j = lo - v * age / cell for each (sweep, velocity).
  age = (k - 1 - np.arange(k - 1, dtype=np.float32))[:, None] * sweep_dt_s
  j = lo - VGRID_MPS[None] * age / FINE_CELL_M                    # (K - 1, V)
  j0 = np.floor(j).astype(np.int32)
  frac = jnp.asarray(j - j0, jnp.float32)
  inside = jnp.asarray((j >= 0) & (j <= shifts - 1))
  i0, i1 = np.clip(j0, 0, shifts - 1), np.clip(j0 + 1, 0, shifts - 1)
  kk = np.arange(k - 1)[:, None]
  vol = (1 - frac) * ncc[:, i0, kk] + frac * ncc[:, i1, kk]       # (M, K - 1, V)
  vol = jnp.where(inside, vol, -1.0)
  return vol.reshape(lead + vol.shape[1:])


class VelocityCorrelation(nn.Module):
  """Scores of the velocity axis: (M, K - 1, V) volume -> (v_C (M,) m/s, p_max (M,)).

  Three dilated 1-D convolutions (32 filters, kernel 5, dilation 1 / 2 / 4) over V with the
  sweeps as channels, a kernel-5 logit, softmax over V, soft-argmax onto `VGRID_MPS`.
  """
  filters: int = 32

  @nn.compact
  def __call__(self, vol):
    x = jnp.swapaxes(vol, -1, -2)                                  # (M, V, K - 1)
    for i, d in enumerate((1, 2, 4)):
      x = nn.relu(nn.Conv(self.filters, (5,), kernel_dilation=(d,), padding="SAME",
                          name=f"conv{i}")(x))
    logit = nn.Conv(1, (5,), padding="SAME", name="logit")(x)[..., 0]
    p = jax.nn.softmax(logit, -1)
    return jnp.sum(p * VGRID_MPS, -1), jnp.max(p, -1)


class MotionFeatures(nn.Module):
  """See the module docstring. feature_dim: config.model.actor_feature_dim; correlation:
  config.model.motion_corr; sweep_dt_s: the time between sweeps (data.sim.step_s)."""
  feature_dim: int
  hidden: int = 64
  mix: int = 16
  filters: int = 32
  correlation: bool = False
  sweep_dt_s: float = 0.1

  @nn.compact
  def __call__(self, roi, fine=None):
    b, n, r1, r2, c = roi.shape
    x = roi.reshape(b * n, r1, r2, c)
    x = nn.relu(nn.Dense(self.mix, name="mix")(x))
    for k in range(2):
      x = nn.relu(nn.Conv(self.filters, (3, 3), strides=(2, 2), padding="SAME",
                          name=f"conv{k}")(x))
    h = nn.relu(nn.Dense(self.hidden, name="hidden")(x.reshape(b, n, -1)))
    if self.correlation:
      if fine is None:
        raise ValueError("MotionFeatures(correlation=True) needs the fine RoI")
      v_c, p_max = VelocityCorrelation(name="correlation")(
          velocity_volume(jax.lax.stop_gradient(fine), self.sweep_dt_s))
      z = jnp.concatenate([h, v_c[..., None] / VELOCITY_SCALE_MPS, p_max[..., None]], -1)
      z = nn.relu(nn.Dense(self.hidden, name="fuse")(z))
      v = (jnp.stack([v_c, jnp.zeros_like(v_c)], -1) / VELOCITY_SCALE_MPS
           + nn.Dense(2, name="velocity")(z))
    else:
      v = nn.Dense(2, name="velocity")(h)
    out = nn.Dense(self.feature_dim, name="out")(jnp.concatenate([h, v], -1))
    return out, v * VELOCITY_SCALE_MPS
