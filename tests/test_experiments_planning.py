"""The planning suite (paper Table 3) of the experiments runner end to end on the tiny
config: `--suite planning` trains what is missing, plans from every table1 run's samples
in both perception modes and from the references, writes the table and the figure, and a
second run is a no-op (resumable)."""
import json
import math
import os

import numpy as np
import pytest

from ilvm_jax import experiments as ex
from ilvm_jax.planning import open_loop
from tests.helpers import JAX_CACHE

CACHE = JAX_CACHE
ORACLE = "ground-truth future (oracle forecast)"
REFERENCE_LABELS = [label for _, label in ex.PLANNING_REFERENCES]


@pytest.fixture(scope="module")
def run_planning(tiny_dataset, tiny_config, tmp_path_factory):
  c = tiny_config.copy_and_resolve_references()
  c.data.data_dir = tiny_dataset
  c.train.compilation_cache_dir = CACHE
  workdir = str(tmp_path_factory.mktemp("experiments_planning"))
  summary = ex.run_experiments(c, workdir, "planning")
  return c, workdir, summary


def model_labels(config):
  return ["ILVM (end to end)"] + [("ILVM (head on cached features)" if h == "ilvm" else h)
                                  for h in config.experiments.table1_heads]


def test_planning_table_rows_and_metrics(run_planning):
  config, workdir, summary = run_planning
  md = open(os.path.join(workdir, "results", "planning.md")).read()
  header = ("| Model | Collision (% up to 5s) | L2 human (m @ 5s) | Lat. acc. (m/s^2) | "
            "Jerk (m/s^3) | Progress (m @ 5s) | Scenes |")
  assert md.count(header) == 2  # detections and oracle perception
  for label in model_labels(config):
    assert md.count(f"| {label} |") == 2, label
  for label in REFERENCE_LABELS:
    assert md.count(f"| {label} |") == 1, label
  tables = summary["planning"]
  assert set(tables) == set(ex.MODES)
  m_scenes = ex.load_cache(workdir, "test").num_scenes
  for mode, rows in tables.items():
    want = set(model_labels(config)) | (set(REFERENCE_LABELS) if mode == "gt_boxes" else set())
    assert set(rows) == want, mode
    for label, r in rows.items():
      for k in open_loop.METRIC_KEYS:
        assert math.isfinite(r[k]), (mode, label, k)
      assert 0.0 <= r["collision_rate_pct"] <= 100.0
      assert r["progress_5s_m"] >= 0.0 and r["jerk_mps3"] >= 0.0
      assert r["num_scenes"] == m_scenes
      want_s = 1 if label in REFERENCE_LABELS else config.planning.num_samples
      assert r["num_samples"] == want_s, (mode, label)
  oracle = tables["gt_boxes"][ORACLE]["collision_rate_pct"]
  for mode in ex.MODES:
    for label in model_labels(config):
      assert oracle <= tables[mode][label]["collision_rate_pct"], (mode, label)
  # The per-run files hold one row per test scene, consistent with the table.
  r = json.load(open(ex.planning_path(workdir, ex.E2E_RUN)))
  rows = r["gt_boxes"]["per_scene"]
  assert len(rows) == m_scenes
  assert 100.0 * np.mean([x["collision"] for x in rows]) == pytest.approx(
      tables["gt_boxes"]["ILVM (end to end)"]["collision_rate_pct"])
  # Figures: every run planned has one; the stage was recorded.
  for run in [ex.E2E_RUN] + [x[0] for x in ex.planning_runs(config)]:
    p = os.path.join(workdir, "results", f"planning_{run}.png")
    assert os.path.getsize(p) > 0, run
  assert summary["stages"]["planning"]["wall_s"] > 0
  assert "planning.md" in summary["tables"]
  # Planning does not run the forecasting evaluation.
  assert not os.path.exists(os.path.join(workdir, "stages", "eval_planning.json"))


def test_planning_figure_is_the_plan(run_planning):
  """The figure's scene re-planned from the saved samples gives the per-scene row."""
  config, workdir, _ = run_planning
  cache = ex.load_cache(workdir, "test")
  f = dict(np.load(ex.planning_path(workdir, f"{ex.E2E_RUN}_figure", "npz")))
  i = int(f["index"])
  assert f["gt_boxes"].shape[0] == config.planning.num_samples
  scene = ex.planning_scene(config, str(cache.paths[i]))
  p = open_loop.plan_scene(scene, ex.mode_forecast(cache, "gt_boxes", i, f["gt_boxes"]), None,
                           config)
  row = json.load(open(ex.planning_path(workdir, ex.E2E_RUN)))["gt_boxes"]["per_scene"][i]
  assert p.index == row["candidate"]


def test_planning_rerun_is_noop(run_planning):
  config, workdir, _ = run_planning

  def mtimes(d):
    d = os.path.join(workdir, d)
    return {f: os.path.getmtime(os.path.join(d, f)) for f in os.listdir(d)}
  before = {d: mtimes(d) for d in ("stages", "planning", "heads")}
  s = ex.run_experiments(config, workdir, "planning")
  assert {d: mtimes(d) for d in ("stages", "planning", "heads")} == before
  assert all(v == "skipped" for k, v in s["this_invocation"].items() if k != "report")
  assert set(s["this_invocation"]) >= {"data", "e2e", "cache", "heads", "planning"}


def test_bad_planning_key_named(tiny_config):
  c = tiny_config.copy_and_resolve_references()
  c.planning.num_samples = 0
  with pytest.raises(ValueError, match="planning.num_samples"):
    ex.validate_planning_config(c)
