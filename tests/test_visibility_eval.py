"""The visibility rule on the evaluation side: ignored ground truth in detection matching and
AP, AP by distance / return-count band, eval_detection's ground-truth records and the dataset
statistics' visibility shares."""
import os

import numpy as np
import pytest

from ilvm_jax import eval_detection
from ilvm_jax.data import stats, store
from ilvm_jax.data.synthetic import make_synthetic_meta, make_synthetic_scene
from ilvm_jax.metrics import detection


def _box(x, y=0.0):
  return [x, y, 0.0, 4.0, 2.0]


# Three real actors: 0 and 1 visible, 2 invisible (ignored).
GT = np.array([_box(0.0), _box(10.0), _box(20.0)])
GT_VALID = np.ones(3, bool)
GT_IGNORE = np.array([False, False, True])
# Detections: TP on 0, FP at 40 m, a miss of 1; det 2 is on the invisible actor.
DETS = np.array([_box(0.2), _box(40.0), _box(20.1)])
SCORES = np.array([0.9, 0.6, 0.8])


def _scene(with_invisible_det: bool, ignore=GT_IGNORE):
  k = 3 if with_invisible_det else 2
  return ((DETS[:k], SCORES[:k], np.ones(k, bool)), (GT, GT_VALID, ignore))


def test_match_ignored_and_visible():
  tp, m, ign = detection.match_detections(DETS, SCORES, np.ones(3, bool), GT, GT_VALID, 0.5,
                                          gt_ignore=GT_IGNORE)
  np.testing.assert_array_equal(tp, [True, False, False])  # on a visible actor: TP
  np.testing.assert_array_equal(ign, [False, False, True])  # on the invisible one: ignored
  np.testing.assert_array_equal(m, [0, -1, 2])
  # Without the ignore mask (or with an all-False one) the function is unchanged.
  ref = detection.match_detections(DETS, SCORES, np.ones(3, bool), GT, GT_VALID, 0.5)
  none = detection.match_detections(DETS, SCORES, np.ones(3, bool), GT, GT_VALID, 0.5,
                                    gt_ignore=np.zeros(3, bool))
  for a, b in zip(ref, none):
    np.testing.assert_array_equal(a, b)
  np.testing.assert_array_equal(ref[0], [True, False, True])
  assert not ref[2].any()


@pytest.mark.parametrize("iou", [0.5, 0.7])
def test_detection_on_invisible_actor_changes_nothing(iou):
  with_det = detection.detection_ap([_scene(True)], iou)
  without = detection.detection_ap([_scene(False)], iou)
  assert with_det["num_gt"] == without["num_gt"] == 2  # only visible actors count
  assert with_det["num_ignored"] == 1 and without["num_ignored"] == 0
  assert with_det["ap"] == pytest.approx(without["ap"]) == pytest.approx(0.5)
  np.testing.assert_allclose(with_det["precision"], without["precision"])
  np.testing.assert_allclose(with_det["recall"], without["recall"])
  for res in (with_det, without):
    p, r = detection.precision_recall_at(res["scores"], res["is_tp"], res["num_gt"], 0.5)
    assert (p, r) == pytest.approx((0.5, 0.5))
  # Counted as real ground truth, the same detection is a TP and raises AP.
  plain = detection.detection_ap([_scene(True, ignore=np.zeros(3, bool))], iou)
  assert plain["num_gt"] == 3 and plain["ap"] > with_det["ap"]


def test_band_ap_near_and_far():
  gt = np.array([_box(10.0), _box(0.0, 60.0)])       # 10 m and 60 m from the ego
  dets = np.array([_box(10.1), _box(0.1, 60.0)])
  scene = ((dets, np.array([0.9, 0.8]), np.ones(2, bool)), (gt, np.ones(2, bool)))
  by_dist = detection.ap_by_distance([scene], 0.5)
  assert by_dist["0-30m"]["ap"] == pytest.approx(1.0) and by_dist["0-30m"]["num_gt"] == 1
  assert by_dist[">50m"]["ap"] == pytest.approx(1.0) and by_dist[">50m"]["num_gt"] == 1
  assert by_dist["30-50m"]["ap"] is None and by_dist["30-50m"]["num_gt"] == 0
  # The far detection is left out of the near band (it took an out-of-band ground truth).
  assert by_dist["0-30m"]["num_det"] == 1 and by_dist["0-30m"]["num_ignored"] == 1
  # A false positive at 70 m only lowers the far band.
  fp = ((np.concatenate([dets, [_box(70.0)]]), np.array([0.9, 0.8, 0.95]), np.ones(3, bool)),
        (gt, np.ones(2, bool)))
  by_dist = detection.ap_by_distance([fp], 0.5)
  assert by_dist["0-30m"]["ap"] == pytest.approx(1.0)
  assert by_dist[">50m"]["ap"] == pytest.approx(0.5)
  # Return-count bands: one GT with 3 returns, one with 25.
  by_pts = detection.ap_by_return_count([scene], [np.array([3, 25])], 0.5)
  assert by_pts["1-4"]["ap"] == pytest.approx(1.0)
  assert by_pts[">=20"]["ap"] == pytest.approx(1.0)
  assert by_pts["5-19"]["ap"] is None
  # A false positive has no return count: it counts in every band.
  by_pts = detection.ap_by_return_count([fp], [np.array([3, 25])], 0.5)
  assert by_pts["1-4"]["ap"] == pytest.approx(0.5) == by_pts[">=20"]["ap"]


def test_eval_gt_record_and_band_aps():
  rng = np.random.default_rng(0)
  actors = make_synthetic_scene(rng, 4, (32, 16)).actors.replace(
      num_points_last=np.array([0, 2, 7, 30], np.int32),
      num_points_all=np.array([1, 4, 9, 60], np.int32))
  boxes, valid, ignore = eval_detection.gt_record(actors, 1)
  np.testing.assert_array_equal(valid, [True] * 4)
  np.testing.assert_array_equal(ignore, [True, False, False, False])
  np.testing.assert_array_equal(eval_detection.gt_record(actors, 5)[2], [True, True, False, False])
  assert not eval_detection.gt_record(actors, 0)[2].any()
  # Perfect detections of every actor: the invisible one is ignored, the rest are TPs.
  rec = ((boxes, np.linspace(0.9, 0.6, 4), np.ones(4, bool)), (boxes, valid, ignore))
  res = eval_detection.detection_ap([rec], 0.5)
  assert res["ap"] == pytest.approx(1.0) and res["num_gt"] == 3 and res["num_ignored"] == 1
  bands = eval_detection.band_aps([rec], [actors.num_points_last])
  assert set(bands) == {"distance", "return_count"}
  assert set(bands["distance"]) == {"iou05", "iou07"}
  for band in ("1-4", "5-19", ">=20"):
    assert bands["return_count"]["iou07"][band]["ap"] == pytest.approx(1.0)
  assert bands["distance"]["iou05"]["0-30m"]["ap"] == pytest.approx(1.0)  # a 32 x 16 m grid
  # No visible actor at all: AP 0, not an error.
  none = ((boxes, np.ones(4), np.ones(4, bool)), (boxes, valid, valid))
  assert eval_detection.detection_ap([none], 0.5)["num_gt"] == 0


def _write_scene(path, xy, num_points_last, seed=0):
  n = len(xy)
  scene = make_synthetic_scene(np.random.default_rng(seed), n, (32, 16))
  actors = scene.actors.replace(
      xy_m=np.asarray(xy, np.float32),
      num_points_last=np.asarray(num_points_last, np.int32),
      num_points_all=np.asarray(num_points_last, np.int32) + 1)
  scene = scene.replace(actors=actors)
  store.write_scene(str(path), scene, make_synthetic_meta(scene, seed=seed))


def test_stats_visibility_shares(tmp_path):
  d = tmp_path / "vis"
  os.makedirs(d)
  # 8 actors: returns 0, 0, 3, 10 (near), 25, 1 (30-50 m), 0, 50 (far).
  _write_scene(d / "a.npz", [[5, 0], [-8, 3], [10, 0], [0, 20]], [0, 0, 3, 10], seed=0)
  _write_scene(d / "b.npz", [[35, 0], [0, -40], [60, 0], [-70, 10]], [25, 1, 0, 50], seed=1)
  s = stats.dataset_stats(str(d), min_points=1)
  assert s["points_last_shares"] == pytest.approx(
      {"0": 3 / 8, "1-4": 2 / 8, "5-19": 1 / 8, ">=20": 2 / 8})
  assert s["actors_by_distance"] == {"0-30m": 4, "30-50m": 2, ">50m": 2}
  by = s["points_last_shares_by_distance"]
  assert by["0-30m"] == pytest.approx({"0": 0.5, "1-4": 0.25, "5-19": 0.25, ">=20": 0.0})
  assert by["30-50m"] == pytest.approx({"0": 0.0, "1-4": 0.5, "5-19": 0.0, ">=20": 0.5})
  assert by[">50m"] == pytest.approx({"0": 0.5, "1-4": 0.0, "5-19": 0.0, ">=20": 0.5})
  assert s["visible_fraction"] == pytest.approx(5 / 8) and s["visible_min_points"] == 1
  assert stats.dataset_stats(str(d), min_points=5)["visible_fraction"] == pytest.approx(3 / 8)
  assert stats.dataset_stats(str(d))["visible_min_points"] == 1  # configs/default.py
  assert "visible" in stats.format_summary(s)
