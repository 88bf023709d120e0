"""Stage report: W/results/{suite}.md, the sample figures and summary.json."""
from __future__ import annotations

import json
import os

import numpy as np

from ilvm_jax import eval_detection, eval_lib, viz
from ilvm_jax.data import loader
from ilvm_jax.experiments import tables
from ilvm_jax.experiments.cache import ActorFeatureCache, load_cache
from ilvm_jax.experiments.evaluation import eval_path, mode_inputs
from ilvm_jax.experiments.heads import head_path
from ilvm_jax.experiments.planning import planning_report
from ilvm_jax.experiments.records import STAGES, now_utc, read_json, write_json
from ilvm_jax.experiments.suites import E2E_RUN, MODES, planning_runs


def summary_name(suite: str) -> str:
  """summary.json; summary_planning.json for the planning suite (which adds a table to a
  workdir whose forecasting suites' summary.json it must not replace)."""
  return "summary_planning.json" if suite == "planning" else "summary.json"


def write_figure(config, workdir: str, run: str, cache: ActorFeatureCache) -> str | None:
  """W/results/samples_RUN.png: the two most distinct samples of the figure scene."""
  fig_path = eval_path(workdir, run, "npz")
  if not os.path.exists(fig_path):
    return None
  f = dict(np.load(fig_path))
  i = int(f["index"])
  path = str(cache.paths[i])
  scene = loader.SceneDataset([path], config.data, 1, 0, shuffle=False).scene(0)
  m = mode_inputs(cache, "detections", i)
  valid = cache.detections.valid[i]
  fan = f["samples"]
  sc = dict(path=f"{run}: {os.path.basename(path)}", lidar=np.asarray(scene.lidar),
            map=np.asarray(scene.map), boxes=m["boxes"], valid=valid, tp=m["tp"],
            gt_boxes=eval_detection.gt_boxes(scene.actors),
            gt_valid=np.asarray(scene.actors.valid),
            gt_future=np.asarray(scene.actors.future_xy_m),
            gt_future_valid=np.asarray(scene.actors.future_valid), fan=fan,
            pair=eval_lib.most_distinct_pair(fan, valid))
  out = os.path.join(workdir, "results", f"samples_{run}.png")
  return viz.scene_samples_figure(out, sc, config.data)


def _write_text(path: str, text: str) -> str:
  with open(path, "w") as fh:
    fh.write(text)
  return path


def _head_summaries(workdir: str, runs) -> dict:
  heads = {}
  for run, _, _ in runs:
    p = head_path(workdir, run, "json")
    if os.path.exists(p):
      h = read_json(p)
      heads[run] = dict(head=h.get("head"), beta=h["beta"], steps=h["steps"],
                        batch_size=h["batch_size"], wall_s=h["wall_s"], final=h["log"][-1])
  return heads


def stage_report(config, workdir: str, suite: str, runs, timings: dict) -> dict:
  """Writes the suite's tables and figures and W/results/summary_name(suite); returns the
  summary."""
  evals = {run: read_json(eval_path(workdir, run)) for run in [E2E_RUN] + [r[0] for r in runs]
           if os.path.exists(eval_path(workdir, run))}
  stages = {}
  for name in STAGES[:-1]:  # every stage but this one
    p = os.path.join(workdir, "stages", f"{name}.json")
    if os.path.exists(p):
      stages[name] = read_json(p)
  data_info = stages.get("data", {}).get("info", {})
  cache_info = stages.get("cache", {}).get("info", {})
  out_dir = os.path.join(workdir, "results")
  os.makedirs(out_dir, exist_ok=True)
  suites = {"all": ("table1", "ablations", "beta"), "planning": ()}.get(suite, (suite,))
  test = load_cache(workdir, "test")
  header = tables.protocol_header(config, data_info, cache_info)
  written = [_write_text(os.path.join(out_dir, f"{s}.md"),
                         f"# {s}\n\n{header}\n\n" + tables.suite_markdown(config, s, evals))
             for s in suites]
  planning = None
  if suite in ("planning", "all"):
    planning = planning_report(config, workdir, planning_runs(config), cache_info)
  if suite == "all":
    md = "# all suites\n\n" + header + "\n\n" + "\n".join(
        tables.suite_markdown(config, s, evals) for s in suites)
    md += "\n" + planning["markdown"].replace("# planning", "## planning", 1)
    written.append(_write_text(os.path.join(out_dir, "all.md"), md))
  if planning is not None:
    written.append(planning["table"])
  # Forecast sample figures belong to the forecasting suites (planning has its own).
  figures = [write_figure(config, workdir, run, test) for run in evals] if suites else []
  if planning is not None:
    figures += planning["figures"]
  summary = dict(suite=suite, workdir=os.path.abspath(workdir), written_utc=now_utc(),
                 config=json.loads(config.to_json_best_effort()), stages=stages,
                 this_invocation=timings, heads=_head_summaries(workdir, runs),
                 results={run: {m: ev[m] for m in MODES} for run, ev in evals.items()},
                 eval_wall_s={run: ev["wall_s"] for run, ev in evals.items()},
                 planning=None if planning is None else planning["tables"],
                 tables=[os.path.basename(p) for p in written],
                 figures=[os.path.basename(p) for p in figures if p])
  write_json(os.path.join(out_dir, summary_name(suite)), summary)
  return summary
