"""The experiments runner end to end on the tiny config: `--suite all` finishes, writes
tables with the paper's columns and the expected rows, figures and summary.json, and a
second run skips every finished stage (resumable); plus the suite logic and head
checkpoint round trip."""
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from ilvm_jax import experiments as ex
from tests.helpers import JAX_CACHE

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = JAX_CACHE


def make_config(tiny_config, data_dir):
  c = tiny_config.copy_and_resolve_references()
  c.data.data_dir = data_dir
  c.train.compilation_cache_dir = CACHE
  c.eval.num_figures = 1
  c.eval.fan_samples = 3
  return c


@pytest.fixture(scope="module")
def run_all(tiny_dataset, tiny_config, tmp_path_factory):
  config = make_config(tiny_config, tiny_dataset)
  workdir = str(tmp_path_factory.mktemp("experiments"))
  summary = ex.run_experiments(config, workdir, "all")
  return config, workdir, summary


def test_suite_runs_union_and_beta_alias(tiny_config):
  c = tiny_config.copy_and_resolve_references()
  c.experiments.betas = (0.01, 0.05, 1.0)
  c.train.beta = 0.05
  names = [r[0] for r in ex.suite_runs(c, "all")]
  assert len(names) == len(set(names))  # each head trained once
  assert set(c.experiments.table1_heads) <= set(names)
  assert set(c.experiments.ablation_heads) <= set(names)
  beta_runs = ex.suite_runs(c, "beta")
  assert beta_runs == [("ilvm_beta0.01", "ilvm", 0.01), ("ilvm", "ilvm", 0.05),
                       ("ilvm_beta1", "ilvm", 1.0)]
  with pytest.raises(ValueError, match="suite"):
    ex.suite_runs(c, "nope")


def test_bad_config_key_named(tiny_config):
  c = tiny_config.copy_and_resolve_references()
  c.experiments.head_steps = 0
  with pytest.raises(ValueError, match="experiments.head_steps"):
    ex.validate_experiments_config(c)


def test_bad_sampler_key_named_before_any_stage(tiny_config, tmp_path):
  """The heads sample with model.sample_correlation: a bad value stops the runner with the
  key named before any stage writes to the workdir."""
  c = tiny_config.copy_and_resolve_references()
  c.model.sample_correlation = 1.5
  workdir = str(tmp_path / "w")
  with pytest.raises(ValueError, match="model.sample_correlation"):
    ex.run_experiments(c, workdir, suite="table1")
  assert not os.path.exists(workdir)


def test_all_suite_writes_tables(run_all):
  config, workdir, summary = run_all
  res = os.path.join(workdir, "results")
  for s in ("table1", "ablations", "beta", "planning", "all"):
    assert os.path.exists(os.path.join(res, f"{s}.md")), s
  # --suite all includes planning (tests/test_experiments_planning.py checks its table).
  assert "## planning (paper Table 3)" in open(os.path.join(res, "all.md")).read()
  assert summary["stages"]["planning"]["wall_s"] > 0
  md = open(os.path.join(res, "table1.md")).read()
  header = "| model | SCR_5s % | minSFDE m | minSADE m | meanSFDE m | meanSADE m |"
  assert md.count(header) == 2  # detections and oracle (ground-truth boxes) tables
  for label in ("ILVM (end to end)", "ILVM (head on cached features)", "mtp", "spagnn", "esp",
                "social_lstm", "constant velocity (reference)", "ground truth (reference)"):
    assert md.count(f"| {label} |") == 2, label
  abl = open(os.path.join(res, "ablations.md")).read()
  for h in ("m1_explicit", "m2_fixed_prior", "m3_mlp_latent", "m4_mlp_decoder", "m5_mlp_both"):
    assert abl.count(f"| {h} |") == 2, h
  beta = open(os.path.join(res, "beta.md")).read()
  for b in config.experiments.betas:
    assert beta.count(f"| beta = {float(b):g} |") == 2
  # Every run evaluated in both modes, with finite displacement errors on the oracle boxes
  # (every ground-truth actor is a true positive there) and a ground truth with 0 error.
  runs = [ex.E2E_RUN] + [r[0] for r in ex.suite_runs(config, "all")]
  assert set(summary["results"]) == set(runs)
  key_scr = ex.scr_key(config.data)
  for run in runs:
    for mode in ex.MODES:
      assert set(summary["results"][run][mode]) == {"model", "constant_velocity",
                                                    "ground_truth"}
    gt = summary["results"][run]["gt_boxes"]
    assert np.isfinite(gt["model"]["min_sade"]) and gt["model"]["min_sade"] >= 0
    assert gt["model"]["min_sade"] <= gt["model"]["mean_sade"] + 1e-6
    assert gt["model"]["min_sfde"] <= gt["model"]["mean_sfde"] + 1e-6
    assert 0 <= gt["model"][key_scr] <= 100
    assert gt["ground_truth"]["min_sade"] == pytest.approx(0.0, abs=1e-6)
    assert summary["results"][run]["gt_boxes"]["model"]["num_actors"] > 0
  # Figures per evaluated run; heads checkpointed; stage wall times recorded.
  for run in runs:
    assert os.path.exists(os.path.join(res, f"samples_{run}.png")), run
    if run != ex.E2E_RUN:
      assert os.path.getsize(ex.head_path(workdir, run)) > 0
  for stage in ("data", "e2e", "cache"):
    assert summary["stages"][stage]["wall_s"] > 0
  assert summary["stages"]["data"]["info"]["stats"]["num_scenes"] == config.data.num_scenes
  with open(os.path.join(res, "summary.json")) as f:
    assert json.load(f)["suite"] == "all"


def test_cache_matches_frozen_model(run_all):
  """The cached ground-truth-box features are the e2e model's actor features."""
  from ilvm_jax.data import loader
  from ilvm_jax.model.ilvm import ILVM
  config, workdir, _ = run_all
  cache = ex.load_cache(workdir, "test")
  a = cache.actors
  model, variables, _ = ex.e2e_model_and_params(config, workdir)
  path = str(cache.paths[0])
  scene = loader.SceneDataset([path], config.data, 1, 0, shuffle=False).scene(0)
  x, _ = model.apply(variables, scene.lidar[None], scene.map[None], a.xy_m[:1],
                     a.yaw_rad[:1], a.valid[:1], method=ILVM.actor_features)
  np.testing.assert_allclose(np.asarray(x)[0], a.features[0], rtol=1e-4, atol=1e-4)
  # Actor-frame targets map back to the ego-frame futures.
  from ilvm_jax.model.latent import actor_to_ego
  m = cache.motion
  back = np.asarray(actor_to_ego(m.target_xy_m, a.xy_m, a.yaw_rad))
  tv = m.target_valid
  np.testing.assert_allclose(back[tv], m.future_xy_m[tv], atol=1e-3)
  # Detections: true positives are valid detections matched to valid ground truth.
  tp, matched = cache.matches.tp, cache.matches.matched
  assert np.all(cache.detections.valid[tp]) and np.all(matched[tp] >= 0)
  assert np.all(matched[~tp] == -1)


def test_cache_file_roundtrip_and_trim(run_all, tmp_path):
  """W/cache/test.npz keeps its flat keys; save / load is exact, and trimming drops only
  slots that are padding in every scene."""
  _, workdir, _ = run_all
  full = ex.load_cache(workdir, "test", trim=False)
  with np.load(os.path.join(workdir, "cache", "test.npz")) as f:
    keys = set(f.files)
  assert keys == set(full.to_arrays())
  assert {"x", "xy", "yaw", "valid", "target", "det_x", "det_tp", "det_num_fn",
          "paths"} <= keys
  path = str(tmp_path / "cache" / "test.npz")
  full.save(path)
  again = ex.ActorFeatureCache.load(path, trim=False)
  for k, v in full.to_arrays().items():
    np.testing.assert_array_equal(again.to_arrays()[k], v, err_msg=k)
  small = full.trimmed()
  n = small.actors.valid.shape[1]
  assert small.motion.future_xy_m.shape[1] == n and not full.actors.valid[:, n:].any()
  d = small.detections.valid.shape[1]
  assert small.matches.tp.shape[1] == d and not full.detections.valid[:, d:].any()
  np.testing.assert_array_equal(small.matches.num_fp, full.matches.num_fp)
  np.testing.assert_array_equal(small.actors.features, full.actors.features[:, :n])


def test_head_checkpoint_roundtrip(run_all):
  config, workdir, _ = run_all
  head = ex.make_head(config, "mtp")
  template = ex.init_head(head, config, ex.load_cache(workdir, "train"))["params"]
  params = ex.load_head(ex.head_path(workdir, "mtp"), template)
  leaves_t = jax.tree.leaves(template)
  leaves_p = jax.tree.leaves(params)
  assert [np.shape(a) for a in leaves_t] == [np.shape(a) for a in leaves_p]
  # Trained: differs from the initialisation.
  assert any(not np.allclose(a, b) for a, b in zip(leaves_t, leaves_p))


def test_second_run_is_resumed(run_all):
  """A second invocation (the command line) skips every finished stage and leaves the
  stage records untouched."""
  config, workdir, _ = run_all
  stages = os.path.join(workdir, "stages")
  before = {f: os.path.getmtime(os.path.join(stages, f)) for f in os.listdir(stages)}
  heads_before = {f: os.path.getmtime(os.path.join(workdir, "heads", f))
                  for f in os.listdir(os.path.join(workdir, "heads"))}
  cmd = [sys.executable, "-m", "ilvm_jax.experiments", "--config", "configs/test.py",
         f"--config.data.data_dir={config.data.data_dir}",
         f"--config.train.compilation_cache_dir={CACHE}", "--config.eval.num_figures=1",
         "--config.eval.fan_samples=3", "--suite", "all", "--workdir", workdir]
  env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_THREEFRY_PARTITIONABLE="0")
  out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300, env=env)
  assert out.returncode == 0, out.stderr[-3000:]
  after = {f: os.path.getmtime(os.path.join(stages, f)) for f in os.listdir(stages)}
  assert after == before
  assert {f: os.path.getmtime(os.path.join(workdir, "heads", f))
          for f in os.listdir(os.path.join(workdir, "heads"))} == heads_before
  with open(os.path.join(workdir, "results", "summary.json")) as f:
    s = json.load(f)
  assert all(v == "skipped" for k, v in s["this_invocation"].items() if k != "report")
  assert "| ILVM (end to end) |" in out.stdout
