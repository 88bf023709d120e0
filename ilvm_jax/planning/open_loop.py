"""Open-loop planning evaluation (paper Table 3, supplementary "Ego-motion Planning").

Open loop: at time t the planner gets one set of S forecast samples and commits to one
candidate for the whole 5 s horizon (no re-planning); the plan is then measured against the
logged future of the scene:

  collision_rate_pct  % of scenes where the plan's ego box overlaps a valid ground-truth
                      future box of another actor at any collision step up to the horizon
                      (every `collision_stride` fine steps, 0.25 s by default; the logged
                      boxes are interpolated between their 0.5 s waypoints like the
                      forecasts, an interval counting only where both its ends are valid).
  l2_5s_m             distance of the plan at 5 s to the logged ego position at 5 s (scenes
                      whose logged ego future is valid at 5 s).
  lat_accel_mps2      mean over the plan's fine steps of |v^2 curvature|.
  jerk_mps3           mean over the plan's fine steps of |(longitudinal, lateral) jerk|.
  progress_5s_m       distance travelled along the plan at 5 s.

Each is averaged over scenes (the paper gives no formula for the comfort terms; these are
the mean absolute values over the horizon).

Route: with `planning.use_route` the planner's route (costs.py) is the logged ego PATH:
the current position and the valid logged waypoints, extended 200 m straight beyond the
last one (by the direction of the last 2 m of path, the ego heading when it barely moves),
so that going further than the human is not penalised. It tells the planner which way to
turn, as the paper's "high-level route" does; its timing is never used.

Reference forecasters (`reference_forecasts`, one sample each, S = 1):
  oracle             the ground-truth future boxes; steps where an actor has left the
                     simulation are moved 10 km away (not obstacles there).
  constant_velocity  each actor's last past displacement (0.1 s) continued; the current
                     speed along the heading where the last two past steps are not valid or
                     the displacement is implausible (faster than speed_mps + 5 m/s: the
                     simulated pasts hold rare jumps, e.g. 190 m/s).
  no_forecast        actors static at their current boxes.
"""
from __future__ import annotations

import os

import numpy as np

from ilvm_jax import geometry, kinematics
from ilvm_jax.planning import candidates as cand_lib
from ilvm_jax.planning.planner import Forecast, Plan, plan
from ilvm_jax.types import Scene, ValidationError

REFERENCE_FORECASTERS = ("oracle", "constant_velocity", "no_forecast")
METRIC_KEYS = ("collision_rate_pct", "l2_5s_m", "lat_accel_mps2", "jerk_mps3", "progress_5s_m")
_FAR_M = 1e4
_CV_JUMP_TOL_MPS = 5.0  # a last displacement this much faster than speed_mps is a jump


def _sections(config):
  """(planning cfg, data cfg) of a full config; a clear error naming the missing key."""
  for key in ("planning", "data"):
    if key not in config:
      raise ValidationError(f"config key '{key}' is missing (evaluate_planner / plan_scene "
                            "take the full config: planning and data sections)")
  return config.planning, config.data


def grid_of(data_cfg) -> geometry.BevGrid:
  return geometry.BevGrid(float(data_cfg.length_m), float(data_cfg.width_m), float(data_cfg.cell_m))


def scene_maps(scene: Scene, grid: geometry.BevGrid, source: str | None = None) -> dict:
  """'drivable' (nx, ny); 'intersection' (nx, ny): intersection cells that are not painted
  'tl_red' (junction shapes overlap the ends of the incoming lanes by up to a cell, where
  a car waiting at the line has its centre); 'red': the ego centre at t on a 'tl_red'
  cell."""
  drv = cand_lib.map_layer(scene.map, "drivable", source)
  red_layer = cand_lib.map_layer(scene.map, "tl_red", source)
  inter = cand_lib.map_layer(scene.map, "intersection", source) * (red_layer < 0.5)
  red = bool(cand_lib.lookup(red_layer, grid, np.zeros((2,), np.float32)) > 0.5)
  return dict(drivable=drv, intersection=inter.astype(np.float32), red=red)


def scene_route(scene: Scene, use_route: bool = True, extend_m: float = 200.0) -> dict:
  """The route polyline (module docstring): 'xy_m' (T + 2, 2), 'valid' (T + 2,)."""
  fut = np.asarray(scene.ego.future_xy_m, np.float64)
  fv = np.asarray(scene.ego.future_valid, bool)
  t = fut.shape[0]
  xy = np.zeros((t + 2, 2))
  valid = np.zeros((t + 2,), bool)
  if not use_route:
    return dict(xy_m=xy.astype(np.float32), valid=valid)
  pts = np.concatenate([np.zeros((1, 2)), fut[fv]], 0)
  xy[:pts.shape[0]] = pts
  valid[:pts.shape[0]] = True
  end = pts[-1]
  back = [p for p in pts[::-1] if np.linalg.norm(end - p) >= 2.0]
  d = end - back[0] if back else np.asarray([1.0, 0.0])
  xy[pts.shape[0]] = end + d / np.linalg.norm(d) * extend_m
  valid[pts.shape[0]] = True
  return dict(xy_m=xy.astype(np.float32), valid=valid)


def _as_forecast(scene: Scene, fc, source=None) -> Forecast:
  """A Forecast from a Forecast, an (S, N, T, 2) array or a (traj, valid) pair of the
  scene's actors (boxes from scene.actors). N may exceed the scene's actor count (samples
  padded to a budget, e.g. a cache): the extra actors must then be invalid."""
  if isinstance(fc, Forecast):
    return fc
  valid = None
  if isinstance(fc, (tuple, list)):
    fc, valid = fc
  traj = np.asarray(fc)
  a = scene.actors
  n_scene = np.asarray(a.valid).shape[-1]
  where = f"{source}: " if source else ""
  if traj.ndim != 4 or traj.shape[1] < n_scene or traj.shape[-1] != 2:
    raise ValidationError(f"{where}field 'forecast': shape {traj.shape}, want (S, N, T, 2) with "
                          f"N >= {n_scene} actors of the scene (or a Forecast)")
  n = traj.shape[1]
  scene_valid = np.zeros(n, bool)
  scene_valid[:n_scene] = np.asarray(a.valid, bool)
  if valid is None:
    valid = scene_valid
  else:
    valid = np.asarray(valid, bool)
    if valid.shape != (n,):
      raise ValidationError(f"{where}field 'valid': shape {valid.shape}, want ({n},)")
    if valid[n_scene:].any():
      raise ValidationError(f"{where}field 'valid': actors beyond the scene's {n_scene} are "
                            "marked valid (pass a Forecast with their boxes)")

  def padded(x, fill):
    x = np.asarray(x)
    return np.concatenate([x, np.full((n - n_scene,) + x.shape[1:], fill, x.dtype)], 0)

  return Forecast(traj_m=traj, valid=valid, xy_m=padded(a.xy_m, 0.0), yaw_rad=padded(a.yaw_rad, 0.0),
                  length_m=padded(a.length_m, 1.0), width_m=padded(a.width_m, 1.0))


def plan_scene(scene: Scene, forecast_ego, valid=None, config=None, source: str | None = None) -> Plan:
  """Plans one scene from forecast samples.

  Args:
    scene: one unbatched Scene (map with the hdmap channels, ego state and logged path).
    forecast_ego: (S, N, T, 2) ego-frame waypoint samples of the scene's N actors (boxes
      from scene.actors), or a `Forecast` (e.g. on detections, with their own boxes).
    valid: (N,) bool actors to avoid (default scene.actors.valid; ignored for a Forecast).
    config: the full config (planning and data sections).
  Returns:
    Plan (the chosen candidate, every candidate's costs).
  """
  if config is None:
    raise ValidationError("plan_scene: config is required (the full config)")
  pcfg, dcfg = _sections(config)
  grid = grid_of(dcfg)
  fc = _as_forecast(scene, forecast_ego if valid is None or isinstance(forecast_ego, Forecast)
                    else (forecast_ego, valid), source)
  cand = cand_lib.build_candidates(scene, grid, pcfg, float(dcfg.future_dt_s), source)
  maps = scene_maps(scene, grid, source)
  route = scene_route(scene, bool(pcfg.use_route))
  ego_size = (float(np.asarray(scene.ego.length_m)), float(np.asarray(scene.ego.width_m)))
  return plan(cand, fc, ego_size, maps, route, pcfg, grid)


# --------------------------------------------------------------------------- references


def _forward_fill(values, valid, initial):
  """(N, T, ...) values where valid, else the last valid one (`initial` (N, ...) before)."""
  out = np.array(values, np.float64)
  last = np.array(initial, np.float64)
  for k in range(out.shape[1]):
    last = np.where(valid[:, k].reshape(valid.shape[:1] + (1,) * (out.ndim - 2)), out[:, k], last)
    out[:, k] = last
  return out


def reference_forecast(scene: Scene, name: str, data_config) -> Forecast:
  """One-sample Forecast of the scene's actors by a reference forecaster (module docstring);
  `data_config` (config.data) gives the past step (sim.step_s) and the waypoint step
  (future_dt_s)."""
  a = scene.actors
  xy = np.asarray(a.xy_m, np.float64)
  yaw = np.asarray(a.yaw_rad, np.float64)
  fut_valid = np.asarray(a.future_valid, bool)
  n, t = fut_valid.shape
  common = dict(valid=np.asarray(a.valid, bool), xy_m=xy, yaw_rad=yaw,
                length_m=np.asarray(a.length_m), width_m=np.asarray(a.width_m))
  if name == "oracle":
    traj = np.where(fut_valid[..., None], np.asarray(a.future_xy_m, np.float64), _FAR_M)
    fyaw = _forward_fill(np.asarray(a.future_yaw_rad), fut_valid, yaw)
    return Forecast(traj_m=traj[None], yaw_future_rad=fyaw[None], **common)
  if name == "constant_velocity":
    speed = np.asarray(a.speed_mps, np.float64)
    heading_v = speed[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    disp_v, ok = kinematics.last_step_velocity(a.past_xy_m, a.past_valid,
                                               float(data_config.sim.step_s))
    ok &= np.linalg.norm(disp_v, axis=-1) <= speed + _CV_JUMP_TOL_MPS
    vel = np.where(ok[:, None], disp_v, heading_v)
    traj = kinematics.constant_velocity(xy, vel, float(data_config.future_dt_s), t)
    return Forecast(traj_m=traj[None], **common)
  if name == "no_forecast":
    traj = np.broadcast_to(xy[:, None], (n, t, 2))
    return Forecast(traj_m=traj[None], yaw_future_rad=np.broadcast_to(yaw[:, None], (n, t))[None],
                    **common)
  raise ValueError(f"reference forecaster {name!r}, want one of {REFERENCE_FORECASTERS}")


def reference_forecasts(scenes, name: str, data_config) -> list[Forecast]:
  return [reference_forecast(s, name, data_config) for s in scenes]


# --------------------------------------------------------------------------- evaluation


def _collision_times_truth(scene: Scene, substeps: int):
  """Ground-truth boxes at the collision times: xy (N, Tc, 2), yaw (N, Tc), valid (N, Tc)."""
  a = scene.actors
  fut = np.asarray(a.future_xy_m, np.float64)
  fv = np.asarray(a.future_valid, bool) & np.asarray(a.valid, bool)[:, None]
  prev = np.concatenate([np.asarray(a.xy_m, np.float64)[:, None], fut[:, :-1]], 1)
  prev_v = np.concatenate([np.asarray(a.valid, bool)[:, None], fv[:, :-1]], 1)
  f = (np.arange(1, substeps + 1) / substeps)[:, None]
  xy = (prev[:, :, None] + (fut - prev)[:, :, None] * f).reshape(fut.shape[0], -1, 2)
  yaw = np.repeat(np.asarray(a.future_yaw_rad, np.float64), substeps, -1)
  valid = np.repeat(fv & prev_v, substeps, -1)
  return xy, yaw, valid


def candidate_collisions(scene: Scene, cand: cand_lib.Candidates, pcfg):
  """(K,) bool: each candidate's ego box overlaps a valid ground-truth future box of another
  actor at some collision step (exact separating-axis test, float64)."""
  stride = int(pcfg.collision_stride)
  xy_e = np.asarray(cand.xy_m, np.float64)[:, stride - 1::stride]  # (K, Tc, 2)
  yaw_e = np.asarray(cand.yaw_rad, np.float64)[:, stride - 1::stride]
  axy, ayaw, av = _collision_times_truth(scene, cand.waypoint_stride // stride)
  tc = min(xy_e.shape[1], axy.shape[1])
  ego_box = geometry.pack_boxes(xy_e[:, :tc], yaw_e[:, :tc],
                                float(np.asarray(scene.ego.length_m)),
                                float(np.asarray(scene.ego.width_m)))  # (K, Tc, 5)
  a = scene.actors
  act_box = geometry.pack_boxes(axy[:, :tc], ayaw[:, :tc],
                                np.asarray(a.length_m, np.float64)[:, None],
                                np.asarray(a.width_m, np.float64)[:, None])  # (N, Tc, 5)
  hit = geometry.boxes_overlap(ego_box[:, None], act_box[None]) & av[None, :, :tc]  # (K, N, Tc)
  return hit.any(axis=(1, 2))


def scene_metrics(scene: Scene, p: Plan, pcfg) -> dict:
  """Open-loop metrics of one plan against the scene's logged future (module docstring),
  plus 'free_path': whether any candidate of the set avoids the logged actors."""
  coll = candidate_collisions(scene, p.candidates, pcfg)
  tr = p.trajectory
  wp_xy, _ = tr.waypoints()
  fv = np.asarray(scene.ego.future_valid, bool)
  l2 = (float(np.linalg.norm(np.asarray(wp_xy[0, -1], np.float64)
                             - np.asarray(scene.ego.future_xy_m, np.float64)[-1]))
        if fv[-1] else float("nan"))
  return dict(collision=bool(coll[p.index]), free_path=bool((~coll).any()), l2_5s_m=l2,
              lat_accel_mps2=float(np.mean(np.abs(tr.lat_accel_mps2[0]))),
              jerk_mps3=float(np.mean(tr.jerk_mps3[0])),
              progress_5s_m=float(tr.progress_m[0, -1]), candidate=p.index,
              num_candidates=p.candidates.num_candidates)


def evaluate_planner(scenes, forecasts_per_scene, config, return_per_scene: bool = False) -> dict:
  """Plans every scene from its forecasts and measures the plans open loop.

  Args:
    scenes: sequence of unbatched Scenes (or scene file paths, read with `data.store`).
    forecasts_per_scene: one entry per scene: an (S, N, T, 2) ego-frame array of samples of
      the scene's actors (N >= the scene's actor count; extra, padded actors ignored), a
      (samples, valid (N,)) pair, or a `Forecast` (forecasts on detections, with their
      boxes); or the name of a reference forecaster ('oracle', 'constant_velocity',
      'no_forecast').
    config: the full config (planning and data sections).
    return_per_scene: also return the per-scene rows under 'per_scene'.
  Returns:
    dict collision_rate_pct, l2_5s_m, lat_accel_mps2, jerk_mps3, progress_5s_m (means over
    scenes; l2 over scenes with a valid logged ego position at 5 s), num_scenes,
    num_candidates, num_samples (of the first scene), free_path_pct (% of scenes where
    some candidate avoids the logged actors: a floor on any forecaster's collision rate is
    100 - free_path_pct).
  """
  pcfg, _ = _sections(config)
  loaded, sources = [], []
  for s in scenes:
    if isinstance(s, (str, os.PathLike)):
      from ilvm_jax.data import store
      loaded.append(store.read_scene(os.fspath(s))[0])
      sources.append(os.fspath(s))
    else:
      loaded.append(s)
      sources.append(None)
  if isinstance(forecasts_per_scene, str):
    forecasts_per_scene = reference_forecasts(loaded, forecasts_per_scene, config.data)
  forecasts_per_scene = list(forecasts_per_scene)
  if len(forecasts_per_scene) != len(loaded):
    raise ValidationError(f"field 'forecasts_per_scene': {len(forecasts_per_scene)} entries "
                          f"for {len(loaded)} scenes")
  if not loaded:
    raise ValidationError("field 'scenes': evaluate_planner needs at least one scene")
  rows, num_s = [], None
  for scene, fc, src in zip(loaded, forecasts_per_scene, sources):
    fc = _as_forecast(scene, fc, src)
    num_s = fc.num_samples if num_s is None else num_s
    p = plan_scene(scene, fc, None, config, src)
    rows.append(scene_metrics(scene, p, pcfg))
  l2 = np.asarray([r["l2_5s_m"] for r in rows])
  out = dict(
      collision_rate_pct=100.0 * float(np.mean([r["collision"] for r in rows])),
      l2_5s_m=float(np.nanmean(l2)) if np.isfinite(l2).any() else float("nan"),
      lat_accel_mps2=float(np.mean([r["lat_accel_mps2"] for r in rows])),
      jerk_mps3=float(np.mean([r["jerk_mps3"] for r in rows])),
      progress_5s_m=float(np.mean([r["progress_5s_m"] for r in rows])),
      num_scenes=len(rows), num_candidates=int(rows[0]["num_candidates"]), num_samples=int(num_s),
      free_path_pct=100.0 * float(np.mean([r["free_path"] for r in rows])))
  if return_per_scene:
    out["per_scene"] = rows
  return out


def planning_table(rows: dict) -> str:
  """Markdown table of Table 3 columns: rows name -> evaluate_planner dict."""
  head = ("| Model | Collision (% up to 5s) | L2 human (m @ 5s) | Lat. acc. (m/s^2) | "
          "Jerk (m/s^3) | Progress (m @ 5s) | Scenes |")
  lines = [head, "|" + "---|" * 7]
  for name, m in rows.items():
    vals = " | ".join(f"{float(m[k]):.2f}" for k in METRIC_KEYS)
    lines.append(f"| {name} | {vals} | {int(m.get('num_scenes', 0))} |")
  return "\n".join(lines) + "\n"
