"""Tests of ilvm_jax.metrics: hand-computed cases, invariances, masks and shapely agreement
(the box IoU itself: test_geometry)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ilvm_jax import metrics
from ilvm_jax.metrics import collision, detection, displacement, hit_rate, track_errors
from tests.helpers import shapely_iou

SETTINGS = settings(max_examples=15, deadline=None)


def _f(x):
  return float(np.asarray(x))


# --------------------------------------------------------------------------- displacement


def _hand_scene():
  """2 samples, 2 actors, 2 waypoints, ground truth at the origin.

  sample 0: actor 0 exact, actor 1 off by (3, 4) (5 m)  -> SADE 2.5, SFDE 2.5
  sample 1: actor 0 off by (0, 2) (2 m), actor 1 exact  -> SADE 1.0, SFDE 1.0
  """
  gt = np.zeros((2, 2, 2), np.float32)
  pred = np.zeros((2, 2, 2, 2), np.float32)
  pred[0, 1] = [3.0, 4.0]
  pred[1, 0] = [0.0, 2.0]
  return pred, gt


def test_scene_displacement_hand_case():
  pred, gt = _hand_scene()
  r = metrics.scene_displacement_errors(pred, gt, np.ones(2, bool))
  assert _f(r["min_sade"]) == pytest.approx(1.0)
  assert _f(r["mean_sade"]) == pytest.approx(1.75)
  assert _f(r["min_sfde"]) == pytest.approx(1.0)
  assert _f(r["mean_sfde"]) == pytest.approx(1.75)
  assert int(r["num_actors"]) == 2 and int(r["num_final_actors"]) == 2
  # Actor level picks the best sample per actor: both actors exact somewhere.
  a = metrics.actor_displacement_errors(pred, gt, np.ones(2, bool))
  assert _f(a["min_ade"]) == pytest.approx(0.0)
  assert _f(a["min_fde"]) == pytest.approx(0.0)


def test_displacement_masks_ignore_padding_and_missing_waypoints():
  pred, gt = _hand_scene()
  ref = metrics.scene_displacement_errors(pred, gt, np.ones(2, bool))
  # A padded third actor with a huge error changes nothing.
  pred3 = np.concatenate([pred, np.full((2, 1, 2, 2), 100.0, np.float32)], 1)
  gt3 = np.concatenate([gt, np.zeros((1, 2, 2), np.float32)], 0)
  r = metrics.scene_displacement_errors(pred3, gt3, np.array([True, True, False]))
  for k in ref:
    assert _f(r[k]) == pytest.approx(_f(ref[k]))
  # (N, T) mask: actor 1's final waypoint unlabelled and wrong by 100 m.
  pred4 = pred.copy()
  pred4[:, 1, 1] = 100.0
  valid = np.array([[True, True], [True, False]])
  r = metrics.scene_displacement_errors(pred4, gt, valid)
  # SADE over 3 valid waypoints: s0 (0+0+5)/3, s1 (2+2+0)/3; SFDE over actor 0 only: 0, 2.
  assert _f(r["min_sade"]) == pytest.approx(4 / 3)
  assert _f(r["mean_sade"]) == pytest.approx(4.5 / 3)
  assert _f(r["min_sfde"]) == pytest.approx(0.0)
  assert _f(r["mean_sfde"]) == pytest.approx(1.0)
  assert int(r["num_actors"]) == 2 and int(r["num_final_actors"]) == 1


def test_zero_valid_actors_contribute_nothing():
  pred, gt = _hand_scene()
  empty = metrics.scene_displacement_errors(pred, gt, np.zeros(2, bool))
  for k, v in empty.items():
    assert np.isfinite(_f(v)) and _f(v) == 0.0, k
  full = metrics.scene_displacement_errors(pred, gt, np.ones(2, bool))
  red = metrics.reduce_scenes([full, empty])
  for k in ("min_sade", "mean_sade", "min_sfde", "mean_sfde"):
    assert red[k] == pytest.approx(_f(full[k]))
  assert metrics.reduce_scenes([empty])["min_sade"] == 0.0


def test_reduce_scenes_weights_by_valid_actors():
  # Scene A: 1 actor with error 1; scene B: 3 actors with error 3 -> per actor (1 + 9) / 4.
  a = metrics.scene_displacement_errors(np.ones((1, 1, 2, 2)) * [1.0, 0.0], np.zeros((1, 2, 2)),
                                        np.ones(1, bool))
  b = metrics.scene_displacement_errors(np.ones((1, 3, 2, 2)) * [0.0, 3.0], np.zeros((3, 2, 2)),
                                        np.ones(3, bool))
  red = metrics.reduce_scenes([a, b])
  assert red["min_sade"] == pytest.approx(2.5)
  assert red["num_actors"] == 4
  with pytest.raises(ValueError, match="no weight known"):
    metrics.reduce_scenes([{"foo": 1.0}])


@SETTINGS
@given(seed=st.integers(0, 2 ** 16), perm_s=st.permutations(range(3)),
       perm_n=st.permutations(range(4)))
def test_displacement_permutation_invariant(seed, perm_s, perm_n):
  rng = np.random.default_rng(seed)
  pred = rng.normal(size=(3, 4, 5, 2))
  gt = rng.normal(size=(4, 5, 2))
  valid = rng.random((4, 5)) > 0.3
  r = metrics.scene_displacement_errors(pred, gt, valid)
  a = metrics.actor_displacement_errors(pred, gt, valid)
  ps, pn = np.array(perm_s), np.array(perm_n)
  rp = metrics.scene_displacement_errors(pred[ps][:, pn], gt[pn], valid[pn])
  ap = metrics.actor_displacement_errors(pred[ps][:, pn], gt[pn], valid[pn])
  for k in r:
    assert _f(rp[k]) == pytest.approx(_f(r[k]), abs=1e-5)
  for k in a:
    assert _f(ap[k]) == pytest.approx(_f(a[k]), abs=1e-5)
  # Ordering facts: min <= mean; and, with per-actor masks (every actor weighted alike
  # in both metrics), actor-level min <= scene-level min (a mean of minima is at most the
  # minimum of means). With (N, T) masks SADE weights waypoints and ADE weights actors, so
  # the second fact need not hold there.
  assert _f(r["min_sade"]) <= _f(r["mean_sade"]) + 1e-6
  valid_n = valid.any(-1)
  r_n = metrics.scene_displacement_errors(pred, gt, valid_n)
  a_n = metrics.actor_displacement_errors(pred, gt, valid_n)
  assert _f(a_n["min_ade"]) <= _f(r_n["min_sade"]) + 1e-6
  assert _f(a_n["min_fde"]) <= _f(r_n["min_sfde"]) + 1e-6


def test_displacement_jit_matches_eager():
  rng = np.random.default_rng(0)
  pred, gt = rng.normal(size=(3, 4, 5, 2)), rng.normal(size=(4, 5, 2))
  valid = rng.random(4) > 0.3
  eager = metrics.scene_displacement_errors(pred, gt, valid)
  jitted = jax.jit(metrics.scene_displacement_errors)(pred, gt, valid)
  for k in eager:
    assert _f(jitted[k]) == pytest.approx(_f(eager[k]), abs=1e-6)


# --------------------------------------------------------------------------- headings, SCR


def test_future_headings_follow_the_path_within_the_turning_radius():
  r = collision.MIN_TURN_RADIUS_M
  xy0 = np.array([[0.0, 0.0], [5.0, 5.0], [0.0, 10.0], [20.0, 0.0]])
  yaw0 = np.array([math.pi / 2, -1.0, 0.0, math.pi / 2])
  traj = np.zeros((1, 4, 4, 2))
  traj[0, 0] = [[0, 1], [0, 2], [0, 2.0001], [0, 4]]            # north, a 0.1 mm step, north
  traj[0, 1] = [[5.1, 5.0], [5.0, 5.15], [5.1, 5.1], [5.0, 5.0]]  # parked, jittering
  traj[0, 2] = [[-1, 10], [-2, 10], [-3, 10], [-4, 10]]           # reversing along -x
  ang = np.arange(1, 5) * 0.2                                     # a bend of radius 10 m
  traj[0, 3] = np.stack([10 + 10 * np.cos(ang), 10 * np.sin(ang)], -1)
  h = collision.future_headings(traj, xy0, yaw0)
  np.testing.assert_allclose(h[0, 0], [math.pi / 2] * 4, atol=1e-9)
  steps = np.linalg.norm(np.diff(np.concatenate([xy0[1:2], traj[0, 1]]), axis=0), axis=-1)
  assert np.all(np.abs(h[0, 1] + 1.0) <= np.cumsum(steps) / r + 1e-9)   # bounded turning
  assert np.abs(h[0, 1] + 1.0).max() < 0.1
  np.testing.assert_allclose(h[0, 2], [0.0] * 4, atol=1e-9)               # no spin round
  chords = np.diff(np.concatenate([xy0[3:4], traj[0, 3]]), axis=0)
  np.testing.assert_allclose(h[0, 3], np.arctan2(chords[:, 1], chords[:, 0]), atol=1e-9)
  # A 1 m sideways step turns the heading by 1 m / r only; the exact rule follows it.
  side = collision.future_headings(np.array([[[[1.0, 0.0]]]]), np.zeros((1, 2)),
                                   np.array([math.pi / 2]))
  np.testing.assert_allclose(side[0, 0], [math.pi / 2 - 1.0 / r], atol=1e-9)
  exact = collision.future_headings(np.array([[[[1.0, 0.0]]]]), np.zeros((1, 2)),
                                    np.array([math.pi / 2]), min_turn_radius_m=0.0)
  np.testing.assert_allclose(exact[0, 0], [0.0], atol=1e-9)
  hj = jax.jit(collision.future_headings)(jnp.asarray(traj, jnp.float32), xy0, yaw0)
  np.testing.assert_allclose(np.asarray(hj), h, atol=1e-5)


def _lanes(num_s=2, num_t=10):
  """3 cars on parallel lanes 10 m apart, driving +x at 10 m/s (0.5 s steps)."""
  xy0 = np.array([[0.0, 0.0], [0.0, 10.0], [0.0, 20.0]])
  t = 0.5 * np.arange(1, num_t + 1)
  gt = xy0[:, None] + np.stack([10 * t, 0 * t], -1)[None]
  traj = np.broadcast_to(gt, (num_s,) + gt.shape).copy()
  return traj, xy0, np.zeros(3), np.full(3, 4.5), np.full(3, 2.0)


def test_scr_far_apart_zero_and_coincident_one():
  traj, xy0, yaw0, length, width = _lanes()
  r = collision.scene_collision_rate(traj, xy0, yaw0, length, width, np.ones(3, bool))
  assert r["scr"] == 0.0 and r["num_actor_samples"] == 6
  same = np.broadcast_to(traj[:, :1], traj.shape).copy()
  r = collision.scene_collision_rate(same, xy0 * 0, yaw0, length, width, np.ones(3, bool))
  assert r["scr"] == 1.0


def test_scr_hand_case_horizon_and_masks():
  traj, xy0, yaw0, length, width = _lanes()
  # Sample 0: actor 1 swerves onto actor 0's lane at waypoint 5 only (t = 3 s).
  traj[0, 1, 5, 1] = 0.5
  valid = np.ones(3, bool)
  r = collision.scene_collision_rate(traj, xy0, yaw0, length, width, valid)
  assert r["scr"] == pytest.approx(2 / 6) and r["num_colliding"] == 2
  assert collision.scene_collision_rate(traj, xy0, yaw0, length, width, valid,
                                        horizon_steps=5)["scr"] == 0.0
  assert collision.scene_collision_rate(traj, xy0, yaw0, length, width, valid,
                                        horizon_steps=6)["scr"] == pytest.approx(2 / 6)
  curve = collision.collision_rate_by_horizon(traj, xy0, yaw0, length, width, valid)
  np.testing.assert_allclose(curve["scr"], [0] * 5 + [2 / 6] * 5)
  # Invalid actor 1: nobody collides, and it is not counted.
  r = collision.scene_collision_rate(traj, xy0, yaw0, length, width, np.array([1, 0, 1], bool))
  assert r["scr"] == 0.0 and r["num_actor_samples"] == 4
  # (N, T) mask: the colliding waypoint of actor 1 is not valid.
  vt = np.ones((3, 10), bool)
  vt[1, 5] = False
  assert collision.scene_collision_rate(traj, xy0, yaw0, length, width, vt)["scr"] == 0.0
  # A tiny IoU below eps is not a collision: in sample 0 actor 1 drives 1.998 m beside
  # actor 0 (2 m wide boxes): IoU = 0.009 / 17.991 = 5e-4.
  g, g0 = _lanes()[0], xy0.copy()
  g[0, 1, :, 1] = 1.998
  g0[1, 1] = 1.998
  assert collision.scene_collision_rate(g, g0, yaw0, length, width, valid,
                                        iou_eps=1e-3)["scr"] == 0.0
  assert collision.scene_collision_rate(g, g0, yaw0, length, width, valid,
                                        iou_eps=1e-4)["scr"] == pytest.approx(2 / 6)


def _dense_scene(seed, num_s=4, num_n=8, num_t=5):
  rng = np.random.default_rng(seed)
  xy0 = rng.uniform(-10, 10, (num_n, 2))
  yaw0 = rng.uniform(-3, 3, num_n)
  traj = xy0[None, :, None] + np.cumsum(rng.normal(0, 1.0, (num_s, num_n, num_t, 2)), 2)
  return traj, xy0, yaw0, rng.uniform(3.5, 5.5, num_n), rng.uniform(1.6, 2.2, num_n)


def test_scr_matches_brute_force_all_pairs():
  for seed in range(3):
    traj, xy0, yaw0, length, width = _dense_scene(seed)
    valid = np.arange(8) != 3
    yaw = collision.future_headings(traj, xy0, yaw0)
    boxes = np.concatenate([traj, yaw[..., None],
                            np.broadcast_to(length[None, :, None, None], yaw.shape + (1,)),
                            np.broadcast_to(width[None, :, None, None], yaw.shape + (1,))], -1)
    iou = shapely_iou(boxes[:, :, None], boxes[:, None, :])  # (S, N, N, T), the oracle
    pair = np.any(iou > 1e-3, -1) & valid[None, :, None] & valid[None, None, :]
    pair &= ~np.eye(8, dtype=bool)[None]
    want = np.sum(np.any(pair, -1)) / (4 * 7)
    r = collision.scene_collision_rate(traj, xy0, yaw0, length, width, valid)
    assert r["scr"] == pytest.approx(want), seed
    assert 0 < want < 1  # the case is not trivial


@SETTINGS
@given(seed=st.integers(0, 2 ** 16), perm_s=st.permutations(range(4)),
       perm_n=st.permutations(range(8)))
def test_scr_permutation_invariant(seed, perm_s, perm_n):
  traj, xy0, yaw0, length, width = _dense_scene(seed)
  valid = np.random.default_rng(seed).random(8) > 0.2
  r = collision.scene_collision_rate(traj, xy0, yaw0, length, width, valid)
  ps, pn = np.array(perm_s), np.array(perm_n)
  rp = collision.scene_collision_rate(traj[ps][:, pn], xy0[pn], yaw0[pn], length[pn],
                                      width[pn], valid[pn])
  assert rp == r


def test_ground_truth_overlap_rate():
  traj, _, _, length, width = _lanes(num_s=1)
  gt, gt_yaw = traj[0], np.zeros((3, 10))
  valid = np.ones((3, 10), bool)
  assert collision.ground_truth_overlap_rate(gt, gt_yaw, length, width, valid)["scr"] == 0.0
  gt = gt.copy()
  gt[2, 9, 1] = 11.0  # actor 2 overlaps actor 1 at the last waypoint
  r = collision.ground_truth_overlap_rate(gt, gt_yaw, length, width, valid)
  assert r["scr"] == pytest.approx(2 / 3) and r["num_actor_samples"] == 3
  assert collision.ground_truth_overlap_rate(gt, gt_yaw, length, width, valid,
                                             horizon_steps=9)["scr"] == 0.0
  valid[2, 9] = False
  assert collision.ground_truth_overlap_rate(gt, gt_yaw, length, width, valid)["scr"] == 0.0


# --------------------------------------------------------------------------- detection


def test_perfect_detections_ap_one():
  rng = np.random.default_rng(2)
  gts = np.concatenate([rng.uniform(-40, 40, (6, 2)), rng.uniform(-3, 3, (6, 1)),
                        np.tile([[4.5, 2.0]], (6, 1))], -1)
  scenes = [((gts, rng.random(6), np.ones(6, bool)), (gts, np.ones(6, bool)))] * 2
  for iou in (0.5, 0.7):
    r = detection.detection_ap(scenes, iou)
    assert r["ap"] == pytest.approx(1.0) and r["num_gt"] == 12
    assert np.all(r["is_tp"])


def test_ap_hand_case():
  # Scores 0.9 TP, 0.8 FP, 0.7 TP with 3 ground truths: P = 1, 1/2, 2/3; R = 1/3, 1/3, 2/3.
  # All-point interpolation: 1/3 * 1 + 1/3 * 2/3 = 5/9.
  scores, tp = np.array([0.7, 0.9, 0.8]), np.array([True, True, False])
  p, r, thr = detection.precision_recall_curve(scores, tp, 3)
  np.testing.assert_allclose(p, [1, 0.5, 2 / 3])
  np.testing.assert_allclose(r, [1 / 3, 1 / 3, 2 / 3])
  np.testing.assert_allclose(thr, [0.9, 0.8, 0.7])
  assert detection.average_precision(scores, tp, 3) == pytest.approx(5 / 9)
  assert detection.score_threshold_at_recall(scores, tp, 3, 0.5) == pytest.approx((0.7, 2 / 3))
  assert detection.score_threshold_at_recall(scores, tp, 3, 0.3) == pytest.approx((0.9, 1 / 3))
  # Unreachable recall: lowest score, best achievable recall.
  assert detection.score_threshold_at_recall(scores, tp, 3, 0.9) == pytest.approx((0.7, 2 / 3))
  with pytest.raises(ValueError, match="num_gt"):
    detection.average_precision(scores, tp, 0)


def test_match_detections_greedy_masks_and_threshold():
  gt = np.array([[0.0, 0, 0, 4, 2], [10.0, 0, 0, 4, 2], [20.0, 0, 0, 4, 2]])
  gt_valid = np.array([True, True, False])
  dets = np.array([
      [0.2, 0, 0, 4, 2],    # 0: best on gt 0 but lower score
      [0.5, 0, 0, 4, 2],    # 1: higher score, takes gt 0 (IoU 0.6)
      [20.0, 0, 0, 4, 2],   # 2: exact on an invalid gt -> FP
      [10.0, 0, 0, 4, 2],   # 3: padding (invalid) -> never TP
      [12.0, 0, 0, 4, 2],   # 4: IoU 1/3 with gt 1 -> FP at 0.5
  ])
  scores = np.array([0.5, 0.9, 0.8, 0.99, 0.7])
  valid = np.array([True, True, True, False, True])
  tp, m, ign = detection.match_detections(dets, scores, valid, gt, gt_valid, 0.5)
  assert not ign.any()  # no ignore mask: nothing is ignored
  np.testing.assert_array_equal(tp, [False, True, False, False, False])
  np.testing.assert_array_equal(m, [-1, 0, -1, -1, -1])
  tp, m, _ = detection.match_detections(dets, scores, valid, gt, gt_valid, 0.3)
  np.testing.assert_array_equal(tp, [False, True, False, False, True])
  np.testing.assert_array_equal(m, [-1, 0, -1, -1, 1])
  # Across scenes: a detection cannot match another scene's ground truth.
  scenes = [((dets[:2], scores[:2], valid[:2]), (gt[:1], gt_valid[:1])),
            ((dets[4:], scores[4:], valid[4:]), (gt[1:2], gt_valid[1:2]))]
  r = detection.detection_ap(scenes, 0.5)
  assert r["num_gt"] == 2 and r["num_det"] == 3 and int(np.sum(r["is_tp"])) == 1
  assert r["ap"] == pytest.approx(0.5)


# --------------------------------------------------------------------------- hit rate


def test_hit_rate_hand_case():
  errors = np.array([[[0.5]], [[1.5]]])  # S = 2, one TP actor, T = 1
  hr = hit_rate.cumulative_hit_rate(errors, num_fp=1, num_fn=0, thresholds=[0.0, 1.0, 2.0])
  np.testing.assert_allclose(np.asarray(hr)[:, 0], [0.0, 0.25, 0.5])
  # Pooling scenes sums counts.
  c1 = hit_rate.hit_rate_counts(errors, 1, 0, [1.0])
  c2 = hit_rate.hit_rate_counts(np.zeros((2, 0, 1)), 0, 2, [1.0])  # only missed actors
  assert float(hit_rate.reduce_hit_rate([c1, c2])[0, 0]) == pytest.approx(1 / 8)
  # An unlabelled waypoint is dropped from both counts.
  hr = hit_rate.cumulative_hit_rate(np.array([[[0.5, 9.0]]]), 0, 0, [1.0],
                                    valid=np.array([[True, False]]))
  np.testing.assert_allclose(np.asarray(hr), [[1.0, 0.0]])


@SETTINGS
@given(seed=st.integers(0, 2 ** 16), num_fp=st.integers(0, 5), num_fn=st.integers(0, 5))
def test_hit_rate_monotone_and_bounded(seed, num_fp, num_fn):
  rng = np.random.default_rng(seed)
  errors = np.abs(rng.normal(0, 2, (3, 4, 6)))
  hr = np.asarray(hit_rate.cumulative_hit_rate(errors, num_fp, num_fn,
                                               hit_rate.default_thresholds()))
  assert hr.shape == (51, 6)
  assert np.all(np.diff(hr, axis=0) >= 0)
  assert np.all(hr[0] == 0)
  assert np.all(hr <= 4 / (4 + num_fp + num_fn) + 1e-7)


# --------------------------------------------------------------------------- track errors


def test_along_cross_hand_case_and_pythagoras():
  gt = np.zeros((1, 1, 2))
  pred = np.array([[[[1.0, 2.0]]]])  # ahead by 2 and 1 m to the right of a north-bound car
  along, cross = track_errors.along_cross_errors(pred, gt, np.array([[math.pi / 2]]))
  assert _f(along[0, 0, 0]) == pytest.approx(2.0)
  assert _f(cross[0, 0, 0]) == pytest.approx(-1.0)
  rng = np.random.default_rng(3)
  pred, gt, h = rng.normal(size=(3, 4, 5, 2)), rng.normal(size=(4, 5, 2)), rng.normal(size=(4, 5))
  along, cross = track_errors.along_cross_errors(pred, gt, h)
  np.testing.assert_allclose(np.asarray(along ** 2 + cross ** 2),
                             np.asarray(displacement.l2_errors(pred, gt)) ** 2, rtol=1e-5)


def test_track_error_breakdown_selects_min_sade_sample():
  # Heading +x. Sample 0: 1 m along error (SADE 1); sample 1: 3 m cross error (SADE 3).
  gt = np.zeros((1, 2, 2))
  pred = np.zeros((2, 1, 2, 2))
  pred[0, ..., 0] = 1.0
  pred[1, ..., 1] = 3.0
  heading = track_errors.ground_truth_headings(np.array([[[1.0, 0], [2.0, 0]]]),
                                               np.zeros((1, 2)), np.zeros(1))
  np.testing.assert_allclose(np.asarray(heading), 0.0, atol=1e-7)
  r = track_errors.track_error_breakdown(pred, gt, np.zeros((1, 2)), np.ones(1, bool))
  assert _f(r["min_along_sade"]) == pytest.approx(1.0)
  assert _f(r["min_cross_sade"]) == pytest.approx(0.0)
  assert _f(r["mean_along_sade"]) == pytest.approx(0.5)
  assert _f(r["mean_cross_sade"]) == pytest.approx(1.5)
  assert _f(r["min_cross_sfde"]) == pytest.approx(0.0)
  np.testing.assert_allclose(np.asarray(r["cross_per_step"]), [1.5, 1.5])
  # Dataset reduction with per-step weights; padding ignored.
  pad = track_errors.track_error_breakdown(pred, gt, np.zeros((1, 2)), np.zeros(1, bool))
  red = metrics.reduce_scenes([r, pad])
  assert red["min_along_sade"] == pytest.approx(1.0)
  np.testing.assert_allclose(red["along_per_step"], [0.5, 0.5])
  jitted = jax.jit(track_errors.track_error_breakdown)(pred, gt, np.zeros((1, 2)),
                                                       np.ones(1, bool))
  for k in r:
    np.testing.assert_allclose(np.asarray(jitted[k]), np.asarray(r[k]), atol=1e-6)
