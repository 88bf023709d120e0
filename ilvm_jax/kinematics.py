"""Kinematics shared by evaluation and planning: the last observed velocity and its
constant-velocity extrapolation (numpy, metres and seconds)."""
from __future__ import annotations

import numpy as np


def last_step_velocity(past_xy_m, past_valid, past_dt_s: float):
  """Velocity from the last two past positions.

  Args:
    past_xy_m: (N, P, 2) positions, oldest first, `past_dt_s` apart. past_valid: (N, P).
  Returns:
    velocity_mps (N, 2) (0 where not ok), ok (N,) bool: both last positions labelled.
  """
  past = np.asarray(past_xy_m, np.float64)
  pv = np.asarray(past_valid, bool)
  if past.shape[1] < 2:
    return np.zeros(past.shape[:1] + (2,)), np.zeros(past.shape[:1], bool)
  ok = pv[:, -1] & pv[:, -2]
  vel = np.where(ok[:, None], (past[:, -1] - past[:, -2]) / past_dt_s, 0.0)
  return vel, ok


def constant_velocity(xy0_m, velocity_mps, future_dt_s: float, num_future: int):
  """(N, 2) start positions, (N, 2) velocities -> (N, T, 2) waypoints xy0 + v (k + 1) dt,
  k < T = num_future."""
  t = future_dt_s * np.arange(1, num_future + 1)
  return (np.asarray(xy0_m, np.float64)[:, None, :]
          + np.asarray(velocity_mps, np.float64)[:, None, :] * t[None, :, None])
