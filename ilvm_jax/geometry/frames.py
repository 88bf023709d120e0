"""SE(2) frames shared by every module (numpy or jax.numpy, any leading batch shape).

All scene quantities live in the *ego frame at the current time t*: x points along the ego
heading (forward), y to the ego's left, yaw is measured counter-clockwise from +x, in
radians. Actor trajectories for the forecaster are expressed in each *actor's frame* (its
current box centre and heading), exactly like the paper.
"""
from __future__ import annotations

import math

import numpy as np


def array_module(*xs):
  """jax.numpy if any of `xs` is a jax array (or tracer), else numpy."""
  for x in xs:
    if type(x).__module__.startswith("jax") or "Tracer" in type(x).__name__:
      import jax.numpy as jnp
      return jnp
  return np


def wrap_angle(theta):
  """Wraps angles (rad) to [-pi, pi)."""
  xp = array_module(theta)
  return xp.mod(theta + math.pi, 2 * math.pi) - math.pi


def rotation_matrix(theta):
  """(..., ) rad -> (..., 2, 2) counter-clockwise rotation matrices."""
  xp = array_module(theta)
  c, s = xp.cos(theta), xp.sin(theta)
  return xp.stack([xp.stack([c, -s], -1), xp.stack([s, c], -1)], -2)


def to_frame(xy, origin_xy, origin_yaw):
  """Expresses points in the frame of a pose.

  Args:
    xy: (..., 2) points in the parent frame, metres.
    origin_xy: (..., 2) frame origin in the parent frame (broadcast against xy).
    origin_yaw: (...) frame heading in the parent frame, rad.
  Returns:
    (..., 2) points in the pose's frame.
  """
  xp = array_module(xy)
  d = xy - origin_xy
  c, s = xp.cos(origin_yaw), xp.sin(origin_yaw)
  return xp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def from_frame(xy, origin_xy, origin_yaw):
  """Inverse of :func:`to_frame`: points in a pose's frame -> parent frame."""
  xp = array_module(xy)
  c, s = xp.cos(origin_yaw), xp.sin(origin_yaw)
  x, y = xy[..., 0], xy[..., 1]
  return xp.stack([c * x - s * y, s * x + c * y], -1) + origin_xy


def relative_pose(xy_u, yaw_u, xy_v, yaw_v):
  """SE(2) pose of u in the frame of v (the receiver), as the SIM's edge features.

  Args:
    xy_u, xy_v: (..., 2) centres in a common frame, metres.
    yaw_u, yaw_v: (...) headings, rad.
  Returns:
    (..., 5): [dx, dy] offset of u in v's frame, cos and sin of (yaw_u - yaw_v), distance.
  """
  xp = array_module(xy_u)
  d = to_frame(xy_u, xy_v, yaw_v)
  dyaw = yaw_u - yaw_v
  dist = xp.sqrt(xp.sum(d * d, -1) + 1e-12)
  return xp.concatenate(
      [d, xp.cos(dyaw)[..., None], xp.sin(dyaw)[..., None], dist[..., None]], -1)


def sumo_to_centre(front_xy, sumo_angle_deg, length):
  """SUMO vehicle pose -> box centre and yaw.

  SUMO reports the front-bumper position and an angle in degrees *clockwise from north*
  (+y). Our yaw is counter-clockwise from +x, in radians: yaw = pi/2 - angle.

  Args:
    front_xy: (..., 2) front bumper, metres. sumo_angle_deg: (...). length: (...) metres.
  Returns:
    centre (..., 2), yaw (...) in [-pi, pi).
  """
  xp = array_module(front_xy)
  yaw = wrap_angle(math.pi / 2 - xp.deg2rad(sumo_angle_deg))
  heading = xp.stack([xp.cos(yaw), xp.sin(yaw)], -1)
  return front_xy - heading * (length / 2)[..., None], yaw
