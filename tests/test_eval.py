"""Evaluation pipeline: inference pieces, eval_lib helpers, evaluate() and evaluate.py end to
end on the tiny SUMO dataset, and the three errors.

The checkpoint is an initialised (untrained) model saved through train_lib's orbax
CheckpointManager in the TrainState format `train_and_evaluate` writes (training it first
would add a train-step compilation, about a minute here, without changing what these tests
check). Its detector finds nothing at IoU 0.5, so forecasting metrics with TPs are tested in
the oracle mode `eval.use_gt_boxes`.
"""
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ilvm_jax import (checkpoints, eval_lib, eval_rows, inference, kinematics, train_lib,
                      validation)
from ilvm_jax.data import loader
from ilvm_jax.metrics import collision
from ilvm_jax.model.ilvm import ILVM, build_model
from ilvm_jax.model.sampling import sample_scenes
from ilvm_jax.model.latent import actor_to_ego
from ilvm_jax.types import ValidationError
from tests.helpers import JAX_CACHE

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = JAX_CACHE


def make_config(tiny_config, data_dir, **eval_overrides):
  c = tiny_config.copy_and_resolve_references()
  c.data.data_dir = data_dir
  c.train.compilation_cache_dir = CACHE
  c.eval.num_figures = 1
  c.eval.fan_samples = 6
  for k, v in eval_overrides.items():
    c.eval[k] = v
  return c


@pytest.fixture(scope="module")
def setup(tiny_dataset, tiny_config, tmp_path_factory):
  """(config, workdir with a step-0 checkpoint, model, params, a padded test scene)."""
  config = make_config(tiny_config, tiny_dataset)
  workdir = str(tmp_path_factory.mktemp("eval_run"))
  paths = loader.scenes_for_split(tiny_dataset, "train", config.data)
  ds = loader.SceneDataset(paths, config.data, 1, 0, shuffle=False)
  model = build_model(config)
  state = train_lib.init_state(model, config, ds.batch(0))
  mngr = checkpoints.manager(workdir, config.train)
  mngr.save(0, args=checkpoints.save_args(state))
  mngr.wait_until_finished()
  mngr.close()
  test_paths = loader.scenes_for_split(tiny_dataset, "test", config.data)
  scene = loader.SceneDataset(test_paths, config.data, 1, 0, shuffle=False).scene(0)
  return config, workdir, model, {"params": state.params}, scene


# ------------------------------------------------------------------------------ inference


def test_score_threshold_after_nms_equals_threshold_in_nms(setup):
  _, _, model, params, scene = setup
  det0, _ = inference.perceive(model, params, scene.lidar[None], scene.map[None], 0.0)
  scores = np.asarray(det0["score"])[np.asarray(det0["valid"])]
  assert scores.size > 2
  thr = float(np.median(scores))
  det_t, _ = inference.perceive(model, params, scene.lidar[None], scene.map[None], thr)
  filt = inference.apply_score_threshold(det0, thr)
  np.testing.assert_array_equal(np.asarray(det_t["valid"]), filt["valid"])
  v = filt["valid"]
  assert 0 < v.sum() < np.asarray(det0["valid"]).sum()
  np.testing.assert_allclose(np.asarray(det_t["xy_m"])[v], filt["xy_m"][v], atol=1e-6)


def test_forecast_detections_matches_model_actor_features(setup):
  """Pooling from perceive's feature map = the model's own actor_features path; ego frame."""
  _, _, model, params, scene = setup
  a = scene.actors
  xy, yaw, valid = (jnp.asarray(a.xy_m)[None], jnp.asarray(a.yaw_rad)[None],
                    jnp.asarray(a.valid)[None])
  rng = jax.random.PRNGKey(3)
  got = inference.forecast_detections(model, params, scene.lidar[None], scene.map[None], xy,
                                      yaw, valid, rng, 3, 2)
  x, _ = model.apply(params, scene.lidar[None], scene.map[None], xy, yaw, valid,
                     method=ILVM.actor_features)
  ref = actor_to_ego(sample_scenes(model, params, x, xy, yaw, valid, rng, 3, 2), xy, yaw)
  assert got.shape == (3, 1, a.valid.shape[0], 10, 2)
  m = np.asarray(a.valid)
  np.testing.assert_allclose(np.asarray(got)[:, 0, m], np.asarray(ref)[:, 0, m], atol=1e-4)


# ------------------------------------------------------------------------------ helpers


def test_constant_velocity_by_hand():
  past = np.zeros((2, 3, 2))
  past[0, -2], past[0, -1] = [0.0, 0.0], [1.0, 0.5]       # 10 m/s, 5 m/s
  pv = np.array([[True, True, True], [True, False, True]])  # actor 1: no velocity
  vel, ok = kinematics.last_step_velocity(past, pv, 0.1)
  np.testing.assert_allclose(vel, [[10.0, 5.0], [0.0, 0.0]])
  assert list(ok) == [True, False]
  out = kinematics.constant_velocity(np.array([[2.0, 0.0], [5.0, 5.0]]), vel, 0.5, 3)
  assert out.shape == (2, 3, 2)
  np.testing.assert_allclose(out[0], [[7.0, 2.5], [12.0, 5.0], [17.0, 7.5]])
  np.testing.assert_allclose(out[1], [[5.0, 5.0]] * 3)
  vel, ok = kinematics.last_step_velocity(past[:, :1], pv[:, :1], 0.1)   # one past step
  assert not ok.any() and not vel.any()


def test_most_distinct_pair():
  s = np.zeros((4, 2, 3, 2))
  s[1] += 1.0
  s[3] -= 2.0      # samples 1 and 3 are 3 * sqrt(2) apart
  s[2, 1] += 50.0  # far, but only for the invalid actor
  assert eval_lib.most_distinct_pair(s, np.array([True, False])) == (1, 3)


def test_check_params_match_names_first_difference():
  a = {"enc": {"w": np.zeros((2, 3))}, "dec": {"w": np.zeros(4)}}
  checkpoints.check_params_match(a, {"enc": {"w": np.ones((2, 3))}, "dec": {"w": np.ones(4)}})
  with pytest.raises(checkpoints.CheckpointMismatchError, match=r"'dec/w' has shape \(5,\)"):
    checkpoints.check_params_match(a, {"enc": {"w": np.ones((2, 3))}, "dec": {"w": np.ones(5)}})
  with pytest.raises(checkpoints.CheckpointMismatchError, match="'enc/w'.*missing"):
    checkpoints.check_params_match(a, {"dec": {"w": np.ones(4)}})


def test_chunked_collisions_equal_scene_collision_rate():
  rng = np.random.default_rng(0)
  n, t, s = 6, 4, 7
  xy0 = rng.uniform(-6, 6, (n, 2))
  traj = xy0[None, :, None] + np.cumsum(rng.normal(0, 1.5, (s, n, t, 2)), 2)
  yaw0, length, width = rng.uniform(-3, 3, n), np.full(n, 4.5), np.full(n, 2.0)
  valid = np.array([True, True, True, True, False, True])
  first = collision.first_collisions(traj, xy0, yaw0, length, width, valid, 1e-3, chunk=3)
  np.testing.assert_array_equal(
      first, collision.first_collisions(traj, xy0, yaw0, length, width, valid, 1e-3, chunk=100))
  counts = collision.collision_counts(first, valid, t)
  ref = collision.scene_collision_rate(traj, xy0, yaw0, length, width, valid, 1e-3)
  assert counts["colliding"][-1] == ref["num_colliding"] > 0
  assert counts["samples"] == ref["num_actor_samples"] == s * 5
  assert np.all(np.diff(counts["colliding"]) >= 0)


# ------------------------------------------------------------------------------ evaluate


def _check_rows(m, num_samples):
  for name in eval_rows.ROW_NAMES:
    r = m["rows"][name]
    if m["num_tp_actors"] == 0:  # undefined without true positives: null, not 0
      assert r["min_sade"] is None and r["scr_5s"] is None and r["num_actors"] == 0
      assert np.all(np.asarray(r["hit_rate"]["rate"]) == 0)
      continue
    assert 0.0 <= r["scr_5s"] <= 100.0
    assert r["min_sade"] <= r["mean_sade"] + 1e-6 and r["min_sfde"] <= r["mean_sfde"] + 1e-6
    assert r["min_ade"] <= r["min_sade"] + 1e-6
    rate = np.asarray(r["hit_rate"]["rate"])
    assert rate.shape == (51, 10) and np.all((rate >= 0) & (rate <= 1))
    assert np.all(np.diff(rate, axis=0) >= -1e-9)  # cumulative in eps
  assert m["num_samples"] == num_samples


def test_evaluate_detections_mode(setup):
  config, workdir, _, _, _ = setup
  m = eval_lib.evaluate(config, workdir, progress=False)
  on_disk = json.load(open(os.path.join(workdir, "eval", "metrics.json")))
  for key in ("scr_5s", "min_sade", "min_sfde", "mean_sade", "mean_sfde", "min_ade", "min_fde",
              "det_ap_iou05", "det_ap_iou07", "recall_point", "recall_point_achieved",
              "num_scenes", "num_tp_actors", "num_samples", "hit_rate", "min_along_sade",
              "min_cross_sade", "along_per_step", "rows", "mode", "num_ignored",
              "num_ignored_gt", "min_points", "det_num_ignored_iou05", "det_precision",
              "det_recall", "recall_point_precision", "det_ap_iou05_by_distance",
              "det_ap_iou07_by_distance", "det_ap_iou05_by_return_count",
              "det_ap_iou07_by_return_count", "det_num_gt_by_distance",
              "det_num_gt_by_return_count"):
    assert key in on_disk, key
  assert set(on_disk["det_ap_iou05_by_distance"]) == {"0-30m", "30-50m", ">50m"}
  assert set(on_disk["det_ap_iou07_by_return_count"]) == {"1-4", "5-19", ">=20"}
  assert sum(on_disk["det_num_gt_by_distance"].values()) == on_disk["num_gt"]
  assert on_disk["min_points"] == config.data.min_points and on_disk["num_ignored"] >= 0
  assert set(on_disk["rows"]) == set(eval_rows.ROW_NAMES)
  assert on_disk["mode"] == "detections"
  assert on_disk["num_scenes"] == len(loader.scenes_for_split(config.data.data_dir, "test",
                                                              config.data))
  assert 0.0 <= m["det_ap_iou07"] <= m["det_ap_iou05"] <= 1.0
  assert 0.0 <= m["recall_point_achieved"] <= 1.0
  assert m["num_tp_actors"] + m["num_fn"] == m["num_gt"] > 0
  assert 0.0 <= m["recall_point_precision"] <= 1.0
  _check_rows(m, config.eval.num_samples)
  for f in ("pr_curves.png", "hit_rate.png", "along_cross.png", "scene_samples_0.png",
            "fan_0.png"):
    assert os.path.getsize(os.path.join(workdir, "eval", f)) > 1000, f


def test_evaluate_detection_only_equals_the_full_evaluation(setup, capsys):
  """eval.detection_only: the full run's detection numbers (same split), its own recall
  point, no forecasting rows."""
  config, workdir, _, _, _ = setup
  full = eval_lib.evaluate(config, workdir, progress=False)
  c = config.copy_and_resolve_references()
  c.eval.detection_only = True
  d = eval_lib.evaluate(c, workdir, progress=False)
  assert "AP@0.5" in capsys.readouterr().out
  on_disk = json.load(open(os.path.join(workdir, "eval", "metrics.json")))
  assert on_disk["mode"] == "detection_only" and "rows" not in on_disk
  for key in ("det_ap_iou05", "det_ap_iou07", "num_gt", "det_ap_iou05_by_distance",
              "det_num_gt_by_return_count", "det_num_ignored_iou05", "num_scenes"):
    assert d[key] == full[key], key
  assert 0.0 <= d["recall_point_achieved"] <= d["det_max_recall_iou05"] + 1e-12


def test_evaluate_gt_boxes_one_and_many_samples(setup):
  config, workdir, _, _, _ = setup
  c1 = make_config(config, config.data.data_dir, use_gt_boxes=True, num_samples=1,
                   max_scenes=2)
  m1 = eval_lib.evaluate(c1, workdir, progress=False)
  assert m1["mode"] == "gt_boxes" and m1["num_fp"] == 0 and m1["num_fn"] == 0
  assert m1["num_tp_actors"] == m1["num_gt"] > 0
  _check_rows(m1, 1)
  assert m1["min_sade"] == pytest.approx(m1["mean_sade"]) and m1["min_sade"] > 0
  gt = m1["rows"]["ground_truth"]
  assert gt["min_sade"] == 0 and gt["mean_sfde"] == 0
  hr = np.asarray(gt["hit_rate"]["rate"])
  assert np.all(hr[0] == 0) and np.allclose(hr[1:], 1.0)  # all TP, errors 0
  cm = make_config(config, config.data.data_dir, use_gt_boxes=True, num_samples=20,
                   max_scenes=2)
  cm.model.sample_chunk = 8  # 3 chunks, the last padded
  mm = eval_lib.evaluate(cm, workdir, progress=False)
  _check_rows(mm, 20)
  assert mm["min_sade"] < mm["mean_sade"]
  assert mm["rows"]["constant_velocity"]["min_sade"] == pytest.approx(
      m1["rows"]["constant_velocity"]["min_sade"])  # deterministic, independent of S


def test_validation_summary_equals_evaluate_on_the_same_scenes(setup):
  """What training logs at validation is evaluate()'s numbers on the same val scenes."""
  config, workdir, model, params, _ = setup
  c = make_config(config, config.data.data_dir, use_gt_boxes=True, num_samples=3,
                  split="val", max_scenes=2)
  m = eval_lib.evaluate(c, workdir, progress=False)
  v = validation.validation_summary(model, params["params"], c, c.data.data_dir, 2)
  assert m["num_tp_actors"] > 0
  for key in ("min_sfde", "mean_sfde", "scr_5s", "det_ap_iou05", "det_ap_iou07"):
    assert v[key] == pytest.approx(m[key], rel=1e-6, abs=1e-9), key
  cv = m["rows"]["constant_velocity"]
  assert v["cv_min_sfde"] == pytest.approx(cv["min_sfde"], rel=1e-6)
  assert v["cv_scr_5s"] == pytest.approx(cv["scr_5s"], rel=1e-6, abs=1e-9)
  assert 0.0 <= v["recall_point_achieved"] <= 1.0


def test_collision_report_agrees_with_evaluate_in_oracle_mode(setup):
  """The diagnosis' kinematic-rule SCR of the samples and of constant velocity are
  evaluate()'s SCR_5s of the ILVM and constant-velocity rows on the same scenes."""
  from ilvm_jax import collision_report
  config, workdir, _, _, _ = setup
  c = make_config(config, config.data.data_dir, use_gt_boxes=True, num_samples=3,
                  max_scenes=2)
  m = eval_lib.evaluate(c, workdir, progress=False)
  r = collision_report.report(c, workdir, "test", 2, num_samples=3)
  assert r["scenes"] == 2 and r["checkpoint_step"] == 0
  assert r["scr_5s_percent"]["samples_kinematic"] == pytest.approx(m["scr_5s"], abs=1e-6)
  assert r["scr_5s_percent"]["cv_kinematic"] == pytest.approx(
      m["rows"]["constant_velocity"]["scr_5s"], abs=1e-6)
  assert all(0.0 <= v <= 100.0 for v in r["scr_5s_percent"].values())
  assert r["mean_forecast_pairs"]["count"] >= 0
  # The signed error along the heading is a part of the final error: |median| <= its median.
  for k, along in r["moving_along_error_median_m"].items():
    fde = r["moving_fde_median_m"][k]
    assert (along is None) == (fde is None)
    assert along is None or abs(along) <= fde + 1e-9, (k, along, fde)
  # The speed bands partition the movers: their counts add up, and a band's medians exist
  # exactly when it holds movers.
  bands = r["moving_along_error_median_by_speed_m"]
  assert list(bands) == ["0-5", "5-10", "10-15", "15-inf"]
  movers = sum(b["count"] for b in bands.values())
  assert (movers > 0) == (r["moving_along_error_median_m"]["sample_mean"] is not None)
  assert all((b["count"] > 0) == (b["sample_mean"] is not None) for b in bands.values())
  assert all(b["prior_mean_tracks_truth"] is None or -1.0 <= b["prior_mean_tracks_truth"] <= 1.0
             for b in bands.values())
  lat = r["latent_median"]
  assert lat["kl_nats"] >= 0.0 and lat["mean_gap_prior_sigmas"] >= 0.0
  assert lat["prior_sigma"] > 0.0 and lat["posterior_sigma"] > 0.0


def test_collision_report_prior_tracking_correlation():
  """The per-band correlation is +1 when the prior mean's progress beyond constant velocity
  is the truth's scaled, -1 when mirrored, None for fewer than three movers."""
  from ilvm_jax import collision_report
  speed = [11.0, 12.0, 13.0, 14.0, 2.0, 3.0]
  cv_along = np.array([-4.0, 1.0, 3.0, -2.0, 0.5, 1.0])        # CV end - truth end
  ends = {k: list(np.zeros(6)) for k in ("samples", "sample_mean", "posterior_mean",
                                         "cv_estimated_velocity")}
  for sign, want in ((2.0, 1.0), (-1.0, -1.0)):
    prior_along = cv_along - sign * cv_along           # prior - CV = sign * (truth - CV)
    bands = collision_report._by_speed(speed, {**ends, "prior_mean": list(prior_along),
                                              "cv_true_velocity": list(cv_along)})
    assert bands["10-15"]["prior_mean_tracks_truth"] == pytest.approx(want)
    assert bands["10-15"]["truth_beyond_cv_median_m"] == pytest.approx(-np.median(cv_along[:4]))
    assert bands["10-15"]["prior_mean_beyond_cv_median_m"] == pytest.approx(
        -sign * np.median(cv_along[:4]))
    assert bands["0-5"]["count"] == 2 and bands["0-5"]["prior_mean_tracks_truth"] is None
    assert bands["15-inf"]["prior_mean_tracks_truth"] is None


def test_missing_checkpoint(setup, tmp_path):
  config = setup[0]
  with pytest.raises(FileNotFoundError, match=str(tmp_path / "nothing" / "checkpoints")):
    eval_lib.evaluate(config, str(tmp_path / "nothing"), progress=False)
  assert not (tmp_path / "nothing").exists()


def test_data_dir_without_scenes(setup, tmp_path):
  config, workdir, _, _, _ = setup
  c = make_config(config, config.data.data_dir)
  c.eval.data_dir = str(tmp_path)
  with pytest.raises(ValidationError, match=str(tmp_path)):
    eval_lib.evaluate(c, workdir, progress=False)


def test_config_not_matching_checkpoint(setup):
  config, workdir, _, _, _ = setup
  c = make_config(config, config.data.data_dir)
  c.model.sim_hidden = 8
  with pytest.raises(checkpoints.CheckpointMismatchError,
                     match=r"parameter shapes differ from the config: parameter "
                     r"'[\w/]+' has shape \(16,\) in the checkpoint but \(8,\)"):
    eval_lib.evaluate(c, workdir, progress=False)


def test_evaluate_py_end_to_end(setup, tmp_path):
  config, workdir, _, _, _ = setup
  cfg = tmp_path / "cfg.py"
  cfg.write_text("from configs import test\n\n\ndef get_config():\n  c = test.get_config()\n"
                 f"  c.data.data_dir = {config.data.data_dir!r}\n"
                 f"  c.train.compilation_cache_dir = {CACHE!r}\n  return c\n")
  env = dict(os.environ, PYTHONPATH=REPO)
  base = [sys.executable, os.path.join(REPO, "evaluate.py"), f"--config={cfg}"]
  out = subprocess.run(base + [f"--workdir={workdir}", "--config.eval.use_gt_boxes=True",
                               "--config.eval.max_scenes=1", "--config.eval.num_samples=2",
                               "--config.eval.fan_samples=4", "--config.eval.num_figures=1"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-3000:]
  assert "constant_velocity" in out.stdout and "scr_5s" in out.stdout
  m = json.load(open(os.path.join(workdir, "eval", "metrics.json")))
  assert m["num_samples"] == 2 and m["num_scenes"] == 1
  bad = subprocess.run(base + [f"--workdir={tmp_path / 'none'}"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=120)
  assert bad.returncode == 2
  assert bad.stderr.startswith("evaluate.py: error: no checkpoint") and "Traceback" not in bad.stderr
