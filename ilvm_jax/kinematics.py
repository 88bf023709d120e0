"""Kinematics shared by evaluation and planning: the last observed velocity and its
constant-velocity extrapolation (numpy, metres and seconds)."""
from __future__ import annotations

import numpy as np


def last_step_velocity(past_xy_m, past_valid, past_dt_s: float, xp=np):
  """Velocity from the last two past positions.

  Args:
    past_xy_m: (..., P, 2) positions, oldest first, `past_dt_s` apart. past_valid: (..., P).
    xp: the array module: numpy (float64, evaluation and planning) or jax.numpy (traced,
      `model.ilvm.past_velocity`).
  Returns:
    velocity_mps (..., 2) (0 where not ok), ok (...) bool: both last positions labelled.
  """
  past = xp.asarray(past_xy_m, np.float64 if xp is np else None)
  pv = xp.asarray(past_valid, bool)
  if past.shape[-2] < 2:
    return xp.zeros(past.shape[:-2] + (2,)), xp.zeros(past.shape[:-2], bool)
  ok = pv[..., -1] & pv[..., -2]
  vel = xp.where(ok[..., None], (past[..., -1, :] - past[..., -2, :]) / past_dt_s, 0.0)
  return vel, ok


def constant_velocity(xy0_m, velocity_mps, future_dt_s: float, num_future: int):
  """(N, 2) start positions, (N, 2) velocities -> (N, T, 2) waypoints xy0 + v (k + 1) dt,
  k < T = num_future."""
  t = future_dt_s * np.arange(1, num_future + 1)
  return (np.asarray(xy0_m, np.float64)[:, None, :]
          + np.asarray(velocity_mps, np.float64)[:, None, :] * t[None, :, None])
