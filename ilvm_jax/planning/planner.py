"""The sampling-based planner: tau = argmin_k cost(tau_k, {Y^s}) over K candidates (paper
"Motion Planning Results"), with the expected cost over S forecast scene samples.

`plan` runs the jitted costs (one compiled shape per (K, S, N bucket, map)). On the host,
the forecast is first reduced to the actors that can come near any candidate
(`relevant_actors`, exact: dropping the others changes no cost) and padded to a multiple of
`planning.actor_budget` actors so that few shapes compile. Ties go to the lowest candidate
index.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax import geometry
from ilvm_jax.metrics.collision import future_headings
from ilvm_jax.planning import costs as costs_lib
from ilvm_jax.planning.candidates import Candidates
from ilvm_jax.types import ValidationError

_FAR_M = 1e4  # where invalid / padded actors are put (never near the ego)


@dataclasses.dataclass(frozen=True)
class Forecast:
  """S scene samples of the other actors' futures, ego frame at t.

  Attributes:
    traj_m: (S, N, T, 2) waypoints at 0.5 s (t + 0.5 s ... t + 5 s).
    valid: (N,) bool, actors to avoid.
    xy_m: (N, 2), yaw_rad: (N,) current boxes (centre, heading).
    length_m, width_m: (N,) box sizes.
    yaw_future_rad: optional (S, N, T) headings at the waypoints; None: backward finite
      differences of the waypoints (`metrics.collision.future_headings`).
  """
  traj_m: np.ndarray
  valid: np.ndarray
  xy_m: np.ndarray
  yaw_rad: np.ndarray
  length_m: np.ndarray
  width_m: np.ndarray
  yaw_future_rad: np.ndarray | None = None

  @property
  def num_samples(self) -> int:
    return int(np.asarray(self.traj_m).shape[0])

  def validate(self, source: str | None = None) -> "Forecast":
    where = f"{source}: " if source else ""
    traj = np.asarray(self.traj_m)
    if traj.ndim != 4 or traj.shape[-1] != 2 or traj.shape[0] < 1:
      raise ValidationError(f"{where}field 'forecast.traj_m': shape {traj.shape}, want (S>=1, N, T, 2)")
    n = traj.shape[1]
    for name, shape in (("valid", (n,)), ("xy_m", (n, 2)), ("yaw_rad", (n,)),
                        ("length_m", (n,)), ("width_m", (n,))):
      a = np.asarray(getattr(self, name))
      if a.shape != shape:
        raise ValidationError(f"{where}field 'forecast.{name}': shape {a.shape}, want {shape}")
    if self.yaw_future_rad is not None and np.asarray(self.yaw_future_rad).shape != traj.shape[:3]:
      raise ValidationError(f"{where}field 'forecast.yaw_future_rad': shape "
                            f"{np.asarray(self.yaw_future_rad).shape}, want {traj.shape[:3]}")
    v = np.asarray(self.valid, bool)
    if not np.isfinite(traj[:, v]).all():
      raise ValidationError(f"{where}field 'forecast.traj_m': non-finite waypoint of a valid actor")
    return self


@dataclasses.dataclass(frozen=True)
class Plan:
  """The chosen candidate.

  Attributes:
    index: argmin over the K candidates.
    trajectory: Candidates with the single chosen row.
    costs: dict term -> (K,) numpy costs of every candidate (and 'total').
    candidates: all K candidates.
  """
  index: int
  trajectory: Candidates
  costs: dict
  candidates: Candidates


def weights_of(cfg) -> dict:
  """planning.weights -> dict term -> float32 scalar (a missing key is an error)."""
  w = {}
  for k in costs_lib.COST_TERMS:
    if k not in cfg.weights:
      raise ValidationError(f"config key 'planning.weights.{k}' is missing")
    w[k] = jnp.float32(cfg.weights[k])
  return w


def _pad(a, n_pad: int, axis: int, value=0):
  a = np.asarray(a)
  widths = [(0, 0)] * a.ndim
  widths[axis] = (0, n_pad - a.shape[axis])
  return np.pad(a, widths, constant_values=value)


def actor_inputs(forecast: Forecast, cfg, num_waypoints: int):
  """Host arrays of a Forecast's actors (unpadded): traj (S, N, T, 2), yaw (S, N, T) (the
  forecast's or finite differences), xy0 (N, 2), size_m (N, 2) [length, width], valid (N,);
  invalid actors' waypoints are moved far away."""
  traj = np.asarray(forecast.traj_m, np.float32)
  if traj.shape[2] < num_waypoints:
    raise ValidationError(f"field 'forecast.traj_m': {traj.shape[2]} waypoints, the plan "
                          f"horizon 'planning.horizon_s' needs {num_waypoints}")
  traj = traj[:, :, :num_waypoints]
  valid = np.asarray(forecast.valid, bool)
  xy0 = np.asarray(forecast.xy_m, np.float32)
  yaw0 = np.asarray(forecast.yaw_rad, np.float32)
  traj = np.where(valid[None, :, None, None], traj, _FAR_M).astype(np.float32)
  if forecast.yaw_future_rad is not None:
    yaw = np.asarray(forecast.yaw_future_rad, np.float32)[:, :, :num_waypoints]
  else:
    yaw = future_headings(traj, xy0, yaw0).astype(np.float32)
  size = np.stack([np.asarray(forecast.length_m, np.float32),
                   np.asarray(forecast.width_m, np.float32)], -1)
  return dict(traj=traj, yaw=yaw, xy0=xy0, size_m=size, valid=valid)


def relevant_actors(ego_xy, ego_size_m, actor_xy, actor_size_m, margin_m: float):
  """Actors that can come within `margin_m` (the proximity margin) of ANY candidate.

  Per collision time, the box of all K candidate centres is grown by
  sqrt(2) * (ego circumradius + actor circumradius + margin): farther than that, the
  separating-axis gap of the two boxes is at least the margin (the better of the ego's two
  perpendicular axes sees at least 1 / sqrt(2) of the centre distance, and a rectangle
  projects to at most its circumradius), so neither the collision nor the proximity term
  of any candidate can change by dropping the actor. Exact, and sample-order invariant.

  Args:
    ego_xy: (K, Tc, 2) candidate centres at the collision times.
    ego_size_m: (2,) [length, width]. actor_xy: (S, N, Tc, 2). actor_size_m: (N, 2).
  Returns:
    (N,) bool.
  """
  lo = ego_xy.min(0)  # (Tc, 2)
  hi = ego_xy.max(0)
  r_e = 0.5 * float(np.hypot(*ego_size_m))
  r_a = 0.5 * np.hypot(actor_size_m[:, 0], actor_size_m[:, 1])  # (N,)
  grow = (np.sqrt(2.0) * (r_e + r_a + margin_m) + 0.1)[None, :, None, None]
  inside = np.all((actor_xy >= lo - grow) & (actor_xy <= hi + grow), -1)  # (S, N, Tc)
  return inside.any(axis=(0, 2))


def _bucket(a: dict, keep, budget: int) -> dict:
  """Gathers the kept actors and pads them to a multiple of `budget` (at least one)."""
  idx = np.flatnonzero(keep)
  n_pad = max(budget, -(-idx.size // budget) * budget)
  out = {}
  for k, axis, fill in (("xy_m", 1, _FAR_M), ("yaw_rad", 1, 0.0), ("size_m", 0, 1.0),
                        ("valid", 0, False)):
    v = np.take(a[k], idx, axis=axis)
    out[k] = jnp.asarray(_pad(v, n_pad, axis, fill))
  return out


def candidate_arrays(cand: Candidates) -> dict:
  return {k: jnp.asarray(getattr(cand, k)) for k in (
      "xy_m", "yaw_rad", "lat_accel_mps2", "jerk_mps3", "progress_m")}


def cost_inputs(cand: Candidates, forecast: Forecast, ego_size_m, maps: dict, route: dict,
                cfg, grid: geometry.BevGrid):
  """Device inputs of `costs.candidate_costs`: (args tuple, static kwargs dict).

  The forecast is validated, interpolated to the collision times, reduced to the actors
  that can matter (`relevant_actors`) and padded to a multiple of `cfg.actor_budget`.
  """
  forecast.validate()
  stride = int(cfg.collision_stride)
  w = int(cand.waypoint_stride)
  if w % stride:
    raise ValidationError(f"config key 'planning.collision_stride' ({stride}) must divide "
                          f"'planning.fine_steps_per_waypoint' ({w})")
  tf = cand.xy_m.shape[1]
  if tf % w:
    raise ValidationError(f"config key 'planning.horizon_s': {tf} fine steps are not whole waypoints")
  a = actor_inputs(forecast, cfg, tf // w)
  xy, yaw = costs_lib.interpolate_boxes(a["traj"], a["yaw"], a["xy0"], w // stride)
  ego_c = np.asarray(cand.xy_m)[:, stride - 1::stride]
  keep = a["valid"] & relevant_actors(ego_c, np.asarray(ego_size_m, np.float64), xy, a["size_m"],
                                      float(cfg.proximity_margin_m))
  actors = _bucket(dict(xy_m=xy, yaw_rad=yaw, size_m=a["size_m"], valid=a["valid"]), keep,
                   max(int(cfg.actor_budget), 1))
  params = dict(proximity_margin_m=jnp.float32(cfg.proximity_margin_m),
                route_tolerance_m=jnp.float32(cfg.route_tolerance_m))
  maps_j = dict(drivable=jnp.asarray(maps["drivable"], jnp.float32),
                intersection=jnp.asarray(maps["intersection"], jnp.float32),
                red=jnp.asarray(bool(maps["red"])))
  route_j = dict(xy_m=jnp.asarray(route["xy_m"], jnp.float32),
                 valid=jnp.asarray(route["valid"], bool))
  args = (candidate_arrays(cand), jnp.asarray(ego_size_m, jnp.float32), actors, maps_j, route_j,
          weights_of(cfg), params)
  static = dict(grid=(float(grid.length_m), float(grid.width_m), float(grid.cell_m)),
                collision_stride=stride)
  return args, static


def plan(cand: Candidates, forecast: Forecast, ego_size_m, maps: dict, route: dict, cfg,
         grid: geometry.BevGrid) -> Plan:
  """Picks the least-cost candidate against the forecast's S samples.

  Args:
    cand: K candidates (`candidates.build_candidates`).
    forecast: the S samples (validated here).
    ego_size_m: (length_m, width_m) of the ego.
    maps: 'drivable', 'intersection' (nx, ny) rasters, 'red' bool.
    route: 'xy_m' (R, 2), 'valid' (R,) (all False: no route).
    cfg: the planning ConfigDict (weights, margins, fine / collision steps).
    grid: the map's BevGrid.
  Returns:
    Plan.
  """
  args, static = cost_inputs(cand, forecast, ego_size_m, maps, route, cfg, grid)
  terms = costs_lib.candidate_costs(*args, **static)
  terms = jax.tree_util.tree_map(np.asarray, terms)
  k = int(np.argmin(terms["total"]))
  return Plan(index=k, trajectory=cand.take(k), costs=terms, candidates=cand)
