"""Stage planning (paper Table 3): the ego planner on every run's forecast samples.

The table1 runs (end-to-end ILVM, ILVM head, the table1 baselines) each draw S =
`planning.num_samples` scene samples of every test scene (`evaluation.sample_test`, the
same keys for every run), in BOTH perception modes:
* detections: the real system; the planner's obstacles are all the detections above the
  recall-point threshold (true AND false positives, each with its own box and samples); a
  missed actor is not avoided, so with a weak detector this mode mostly measures the
  detector.
* gt_boxes: oracle perception; samples of every ground-truth actor from the features pooled
  at its true box: what the forecasts alone do.
`planning.open_loop.evaluate_planner` plans each scene once (open loop) and measures the
plan against the logged future. The references (ground-truth future as an oracle forecast,
constant velocity, static actors) have no detection mode (constant velocity needs the
actors' pasts, which detections do not carry): they plan on the ground-truth actors. The
planner and its candidate set K (`planning.candidates`) are the same for every row; the
figure scene is chosen from the data only (`planning_figure_index`), not from any result.
"""
from __future__ import annotations

import os
import time

import numpy as np

from ilvm_jax import viz
from ilvm_jax.data import loader
from ilvm_jax.experiments import tables
from ilvm_jax.experiments.cache import ActorFeatureCache, load_cache
from ilvm_jax.experiments.evaluation import (mode_inputs, pending_runs, sample_test,
                                             write_run)
from ilvm_jax.experiments.records import log, read_json, write_json
from ilvm_jax.experiments.suites import E2E_RUN, MODES
from ilvm_jax.planning import open_loop
from ilvm_jax.planning.planner import Forecast

MODE_SHORT = {"detections": "detections (green TP, orange FP)",
              "gt_boxes": "ground-truth boxes (oracle perception)"}


def planning_path(workdir: str, run: str, ext: str = "json") -> str:
  return os.path.join(workdir, "planning", f"{run}.{ext}")


def planning_scene(config, path: str, keep_lidar: bool = False):
  """Test scene `path` as the loader pads it (the cache's actor order); lidar replaced by a
  (1, 1, 1) placeholder unless `keep_lidar` (the planner reads map, ego and actors only)."""
  scene = loader.SceneDataset([path], config.data, 1, 0, shuffle=False,
                              cache_bytes=0).scene(0)
  return scene if keep_lidar else scene.replace(lidar=np.zeros((1, 1, 1), np.float32))


def mode_forecast(cache: ActorFeatureCache, mode: str, i: int, samples) -> Forecast:
  """`planning.Forecast` of test scene i: (S, N, T, 2) ego-frame samples of the actors of
  `mode` (detections: the detected boxes, true and false positives; gt_boxes: the
  ground-truth boxes), headings by finite differences of the samples."""
  b = cache.boxes(mode)
  return Forecast(traj_m=np.asarray(samples), valid=b.valid[i], xy_m=b.xy_m[i],
                  yaw_rad=b.yaw_rad[i], length_m=b.length_m[i], width_m=b.width_m[i])


def logged_ego_progress_m(scene) -> float:
  """Path length (m) of the logged ego future up to 5 s (nan if its last waypoint is not
  valid): the human's progress, the yardstick of the planner's."""
  fv = np.asarray(scene.ego.future_valid, bool)
  if not fv[-1]:
    return float("nan")
  pts = np.concatenate([np.zeros((1, 2)), np.asarray(scene.ego.future_xy_m, np.float64)[fv]])
  return float(np.linalg.norm(np.diff(pts, axis=0), axis=-1).sum())


def planning_figure_index(cache: ActorFeatureCache, ego_progress_m, near_m: float = 30.0,
                          moving_m: float = 2.0, ego_moving_m: float = 15.0) -> int:
  """The test scene drawn in planning_RUN.png: among the scenes whose logged ego moves at
  least `ego_moving_m` in 5 s (all scenes if none does), the one with the most
  ground-truth actors within `near_m` of the ego that move more than `moving_m` over the
  horizon (first on ties). ego_progress_m: (M,) `logged_ego_progress_m` per scene."""
  a, m = cache.actors, cache.motion
  v = m.future_valid[..., -1] & a.valid
  moved = np.linalg.norm(m.future_xy_m[:, :, -1] - a.xy_m, axis=-1) > moving_m
  near = np.linalg.norm(a.xy_m, axis=-1) < near_m
  score = (v & moved & near).sum(-1).astype(np.float64)
  ok = np.nan_to_num(np.asarray(ego_progress_m, np.float64), nan=0.0) >= ego_moving_m
  if ok.any():
    score = np.where(ok, score, -1.0)
  return int(np.argmax(score))


def _planning_json(res: dict) -> dict:
  """evaluate_planner output with per-scene rows as plain python values."""
  out = dict(res)
  out["per_scene"] = [{k: (v.item() if hasattr(v, "item") else v) for k, v in r.items()}
                      for r in res.get("per_scene", [])]
  return out


def _plan_references(config, workdir: str, scenes) -> dict:
  """W/planning/reference_NAME.json of every reference forecaster; {name: wall_s}."""
  info = {}
  for name, _ in tables.PLANNING_REFERENCES:
    path = planning_path(workdir, f"reference_{name}")
    if os.path.exists(path):
      info[name] = read_json(path)["wall_s"]
      continue
    t0 = time.perf_counter()
    res = _planning_json(open_loop.evaluate_planner(scenes, name, config,
                                                    return_per_scene=True))
    res["wall_s"] = time.perf_counter() - t0
    write_json(path, res)
    info[name] = res["wall_s"]
    log(f"planning reference {name}: done in {res['wall_s']:.1f} s")
  return info


def _plan_run(config, cache: ActorFeatureCache, scenes, sampler, fig_i: int):
  """(W/planning/RUN.json's dict, the figure scene's samples per mode) of one run."""
  t0 = time.perf_counter()
  res, fig = {}, dict(index=fig_i)
  for mode in MODES:
    ts = time.perf_counter()
    samples = sample_test(config, sampler, cache, mode,
                          num_samples=int(config.planning.num_samples))
    t_sample = time.perf_counter() - ts
    fcs = [mode_forecast(cache, mode, i, samples[i]) for i in range(len(scenes))]
    res[mode] = _planning_json(open_loop.evaluate_planner(scenes, fcs, config,
                                                          return_per_scene=True))
    res[mode].update(sample_wall_s=t_sample, plan_wall_s=time.perf_counter() - ts - t_sample)
    fig[mode] = samples[fig_i]
  res["wall_s"] = time.perf_counter() - t0
  return res, fig


def stage_planning(config, workdir: str, runs) -> dict:
  """Plans every test scene from every run's S = planning.num_samples scene samples, in
  both perception modes, and from the reference forecasters; one W/planning/NAME.json per
  run or reference (skipped when it exists) and W/planning/RUN_figure.npz (the figure
  scene's samples of both modes)."""
  cache = load_cache(workdir, "test")
  scenes = [planning_scene(config, str(p)) for p in cache.paths]
  ego_prog = np.asarray([logged_ego_progress_m(sc) for sc in scenes])
  fig_i = planning_figure_index(cache, ego_prog)
  write_json(planning_path(workdir, "logged_ego"), dict(
      progress_5s_m=float(np.nanmean(ego_prog)), per_scene_progress_5s_m=ego_prog.tolist(),
      num_scenes_valid_5s=int(np.isfinite(ego_prog).sum())))
  info = _plan_references(config, workdir, scenes)
  for run, path, sampler in pending_runs(config, workdir, runs,
                                         lambda r: planning_path(workdir, r), "planning", info):
    res, fig = _plan_run(config, cache, scenes, sampler, fig_i)
    write_run(path, res, planning_path(workdir, f"{run}_figure", "npz"), fig, "planning", run,
              info)
  return dict(wall_s=info, num_samples=int(config.planning.num_samples),
              num_scenes=len(scenes), figure_scene=fig_i)


def write_planning_figure(config, workdir: str, run: str,
                          cache: ActorFeatureCache) -> str | None:
  """W/results/planning_RUN.png from W/planning/RUN_figure.npz (re-planned: exact, the
  planner is deterministic)."""
  fig_path = planning_path(workdir, f"{run}_figure", "npz")
  if not os.path.exists(fig_path):
    return None
  f = dict(np.load(fig_path))
  i = int(f["index"])
  scene = planning_scene(config, str(cache.paths[i]), keep_lidar=True)
  panels = []
  for mode in MODES:
    fc = mode_forecast(cache, mode, i, f[mode])
    p = open_loop.plan_scene(scene, fc, None, config)
    met = open_loop.scene_metrics(scene, p, config.planning)
    m = mode_inputs(cache, mode, i)
    colours = (np.where(m["tp"], "tab:green", "tab:orange") if mode == "detections"
               else np.full(m["tp"].shape, "k"))
    panels.append(dict(
        title=(f"{MODE_SHORT[mode]}: {int(np.sum(fc.valid))} actors x {fc.num_samples} "
               f"samples\nplan {'COLLIDES' if met['collision'] else 'does not collide'} "
               f"with the true future; L2 @ 5 s {met['l2_5s_m']:.1f} m; progress "
               f"{met['progress_5s_m']:.1f} m"),
        samples=f[mode], valid=fc.valid, boxes=m["boxes"], colours=colours,
        plan_xy=np.asarray(p.trajectory.xy_m[0]), plan_yaw=np.asarray(p.trajectory.yaw_rad[0]),
        dt_s=float(p.trajectory.dt_s)))
  out = os.path.join(workdir, "results", f"planning_{run}.png")
  title = (f"{run}, {os.path.basename(str(cache.paths[i]))}: planned ego (blue: box at t, "
           "outline at 5 s) among the forecast samples")
  return viz.planning_figure(out, scene, title, panels, config.data)


def planning_report(config, workdir: str, runs, cache_info: dict) -> dict:
  """Writes W/results/planning.md and planning_RUN.png; returns paths, markdown and the
  tables."""
  run_names = [E2E_RUN] + [r[0] for r in runs]
  results = {run: read_json(planning_path(workdir, run)) for run in run_names
             if os.path.exists(planning_path(workdir, run))}
  refs = {label: read_json(planning_path(workdir, f"reference_{name}"))
          for name, label in tables.PLANNING_REFERENCES
          if os.path.exists(planning_path(workdir, f"reference_{name}"))}
  ego_path = planning_path(workdir, "logged_ego")
  logged_ego = read_json(ego_path) if os.path.exists(ego_path) else None
  md, planning_tables = tables.planning_markdown(config, run_names, results, refs, logged_ego,
                                                 cache_info)
  out_dir = os.path.join(workdir, "results")
  os.makedirs(out_dir, exist_ok=True)
  path = os.path.join(out_dir, "planning.md")
  with open(path, "w") as fh:
    fh.write(md)
  cache = load_cache(workdir, "test")
  figures = [write_planning_figure(config, workdir, run, cache) for run in run_names]
  return dict(table=path, markdown=md, tables=planning_tables, figures=[f for f in figures if f])
