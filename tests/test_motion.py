"""The motion stream's velocity correlation (ilvm_jax.model.motion.velocity_volume): the NCC
volume peaks at the speed of a moving pattern, ignores the return intensity, and marks shifts
that leave the RoI. The stream inside the model: tests/test_ilvm.py."""
import jax.numpy as jnp
import numpy as np
import pytest

from ilvm_jax.model import motion

ROWS, COLS = motion.FINE_ROI["size"]
K = 10


def _moving_pattern(speed_mps, seed=0, dt=0.1):
  """(ROWS, COLS, K) fine RoI: a random 5 m long pattern centred at the actor in the latest
  sweep, displaced backwards by speed x age in the older ones (whole cells by construction)."""
  r = np.random.default_rng(seed)
  cells = speed_mps * dt / motion.FINE_CELL_M
  assert abs(cells - round(cells)) < 1e-6
  pattern = r.random((20, COLS)) * (r.random((20, COLS)) < 0.4)
  centre = int(motion.FINE_ROI["behind_m"] / motion.FINE_CELL_M)       # row of u = 0
  fine = np.zeros((ROWS, COLS, K), np.float32)
  for k in range(K):
    start = centre - 10 - int(round(cells)) * (K - 1 - k)
    if start >= 0:
      fine[start:start + 20, :, k] = pattern
  return fine


@pytest.mark.parametrize("speed", [0.0, 5.0, 7.5])
def test_velocity_volume_peaks_at_the_speed(speed):
  vol = np.asarray(motion.velocity_volume(jnp.asarray(_moving_pattern(speed)[None]), 0.1))[0]
  assert vol.shape == (K - 1, len(motion.VGRID_MPS))
  best = motion.VGRID_MPS[np.argmax(vol, axis=1)]
  np.testing.assert_allclose(best, speed)                    # every older sweep agrees
  at = int(np.argmin(np.abs(motion.VGRID_MPS - speed)))
  np.testing.assert_allclose(vol[:, at], 1.0, atol=2e-3)      # NCC of a perfect match
  # Scaling the returns changes nothing (normalised), batch dimensions are kept.
  two = jnp.asarray(np.stack([_moving_pattern(speed), 3.0 * _moving_pattern(speed)])[None])
  v2 = np.asarray(motion.velocity_volume(two, 0.1))
  assert v2.shape == (1, 2, K - 1, len(motion.VGRID_MPS))
  np.testing.assert_allclose(v2[0, 1], v2[0, 0], atol=1e-3)


def test_velocity_volume_marks_shifts_outside_the_roi():
  """The oldest sweep (0.9 s) at 23.75 m/s would be 21.4 m back: beyond the 20 m RoI."""
  vol = np.asarray(motion.velocity_volume(jnp.asarray(_moving_pattern(5.0)[None]), 0.1))[0]
  assert vol[0, -1] == -1.0 and vol[-1, -1] > -1.0      # the latest older sweep still sees it
  assert np.all(vol >= -1.0) and np.all(vol <= 1.0 + 1e-5)
  empty = np.asarray(motion.velocity_volume(jnp.zeros((1, ROWS, COLS, K)), 0.1))
  assert np.all(np.isfinite(empty))                           # no returns: no NaN


def test_velocity_volume_matches_a_direct_ncc():
  """Random returns: at every (sweep, velocity) whose window start is a whole cell the volume
  equals the NCC written out as a loop over windows in numpy (the reference of the batched
  diagonal sum)."""
  fine = np.random.default_rng(3).random((2, ROWS, COLS, K)).astype(np.float32)
  vol = np.asarray(motion.velocity_volume(jnp.asarray(fine), 0.1))
  behind, cell = motion.FINE_ROI["behind_m"], motion.FINE_CELL_M
  lo = int(round((behind - motion.TEMPLATE_HALF_M) / cell))
  hi = int(round((behind + motion.TEMPLATE_HALF_M) / cell))
  checked = 0
  for k in range(K - 1):
    for v, speed in enumerate(motion.VGRID_MPS):
      j = lo - speed * (K - 1 - k) * 0.1 / cell
      if abs(j - round(j)) > 1e-4 or not 0 <= round(j) <= ROWS - (hi - lo):
        continue
      j = int(round(j))
      for m in range(2):
        tpl, win = fine[m, lo:hi, :, K - 1], fine[m, j:j + hi - lo, :, k]
        ncc = (tpl * win).sum() / (np.linalg.norm(tpl) * np.linalg.norm(win) + 1e-3)
        np.testing.assert_allclose(vol[m, k, v], ncc, rtol=1e-4, atol=1e-5)
      checked += 1
  assert checked > 100
