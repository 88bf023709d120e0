"""The SUMO benchmark in nuScenes format, round trip: the session's tiny SUMO dataset ->
`export_nuscenes` -> NuScenes / NuScenesMap load it -> the adapter (`data.nuscenes`) -> the
original scene files, within the tolerances stated in ROUND_TRIP below; then train.py /
evaluate.py with configs/nuscenes.py:test on the converted export.

Needs the official nuscenes-devkit (the `devkit` fixture of tests/conftest.py skips
without it; see tests/test_nuscenes.py).
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ilvm_jax import geometry
from ilvm_jax.data import hdmap, loader, store
from ilvm_jax.data import nuscenes as nu
from ilvm_jax.types import CLASS_NAMES
from tests.helpers import JAX_CACHE

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ------------------------------------------------------------------------------ round trip

# Tolerances of the round trip SUMO scene file -> nuScenes -> scene file (keyframe at t):
ROUND_TRIP = dict(
    box_m=0.01, yaw_rad=0.01,         # boxes and future waypoints (exact up to float32)
    speed_max_mps=2.5,                # box_velocity: centred difference over +-0.5 s
    speed_mean_mps=0.3,               # (braking at 4.5 m/s^2 changes speed 2.25 m/s in 0.5 s)
    ego_speed_mps=2.5,                # the last two ego poses (SUMO's speed is along the lane)
    past_interp_m=0.5,                # past between keyframes: linear interpolation
    # map: cells that differ and are not within one cell of the original channel's
    # boundary (both rasterisers are half-cell accurate; lanes may change turn class)
    map_far_fraction=0.02,
)
# Not preserved (documented): class van (nuScenes files vans as vehicle.car), the
# traffic-light channels (no states in nuScenes), the ego size (not in nuScenes),
# num_points_all (SUMO counts rays that hit the box; nuScenes-style counting takes the
# points inside the box, and range noise puts about half the surface returns outside),
# past steps where the instance was not in the simulation at a bracketing keyframe.
TRIP_CHANNELS = [c for c in hdmap.MAP_CHANNELS if c not in hdmap.TL_CHANNELS]


@pytest.fixture(scope="module")
def round_trip(devkit, tiny_dataset, data_config, tmp_path_factory):
  from ilvm_jax.data import export_nuscenes
  root = str(tmp_path_factory.mktemp("sumo_as_nuscenes"))
  exported = export_nuscenes.export_dataset(tiny_dataset, root, workers=2, progress=False)
  out = str(tmp_path_factory.mktemp("sumo_roundtrip_scenes"))
  summary = nu.convert_dataset(root, "v1.0-sumo", out, data_config, workers=2, progress=False)
  return root, out, exported, summary


def test_export_loads_in_the_devkit(round_trip, tiny_dataset):
  from nuscenes.map_expansion.map_api import NuScenesMap
  from nuscenes.nuscenes import NuScenes
  from nuscenes.utils.data_classes import LidarPointCloud
  from nuscenes.utils.splits import get_scenes_of_split
  root, _, exported, _ = round_trip
  nusc = NuScenes("v1.0-sumo", root, verbose=False)
  assert len(nusc.scene) == len(loader.list_scenes(tiny_dataset)) == exported["scenes"]
  assert {c["name"] for c in nusc.category} >= {"vehicle.car", "vehicle.truck",
                                                "vehicle.bus.rigid"}
  sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
  pc = LidarPointCloud.from_file(nusc.get_sample_data_path(sample["data"]["LIDAR_TOP"]))
  assert pc.points.shape[0] == 4 and pc.points.shape[1] > 100
  nmap = NuScenesMap(root, "boston-seaport")
  assert len(nmap.lane) and len(nmap.lane_connector) and len(nmap.drivable_area)
  assert all(nmap.get_arcline_path(l["token"]) for l in nmap.lane[:20])
  names = set(get_scenes_of_split("sumo_train", nusc)) | set(get_scenes_of_split("sumo_val", nusc)) \
      | set(get_scenes_of_split("sumo_test", nusc))
  assert names == {s["name"] for s in nusc.scene}
  # The semantic prior PNG: the ego drives on it (MapMask's row / y flip included).
  pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
  assert nusc.map[0]["mask"].is_on_mask(pose["translation"][0], pose["translation"][1])[0]


def _boundary_near(x):
  from scipy import ndimage
  edge = ndimage.binary_dilation(x) & ~ndimage.binary_erosion(x, border_value=1)
  return ndimage.binary_dilation(edge)


def test_round_trip_equals_the_sumo_scenes(round_trip, tiny_dataset):
  root, out, _, summary = round_trip
  info = json.load(open(os.path.join(root, "ilvm_export.json")))
  assert summary["skipped"].get("too_few_sweeps", 0) > 0  # keyframes at t - 1 s, t - 0.5 s
  far = {c: [0, 0] for c in TRIP_CHANNELS}
  n_actors, speed_err = 0, []
  for name, s in sorted(info["scenes"].items()):
    a, ma = store.read_arrays(os.path.join(tiny_dataset, s["source"]))
    b, mb = store.read_arrays(nu.scene_file(out, name, s["keyframe_at_t"]))
    assert mb["network_id"] == ma["network_id"] and mb["grid"] == ma["grid"]
    # LiDAR: identical voxels, or differing only at cell boundaries (float32 sensor frame).
    va, vb = (set(map(tuple, x["lidar_indices"].tolist())) for x in (a, b))
    assert len(va ^ vb) <= 0.001 * len(va), name
    for i, j, c in va ^ vb:
      assert any((i + di, j + dj, c) in (vb if (i, j, c) in va else va)
                 for di in (-1, 0, 1) for dj in (-1, 0, 1)), (name, i, j, c)
    # Actors: the same set, matched by position.
    n = a["actors.xy_m"].shape[0]
    assert b["actors.xy_m"].shape[0] == n, name
    n_actors += n
    if n:
      d = np.linalg.norm(a["actors.xy_m"][:, None] - b["actors.xy_m"][None], axis=-1)
      j = d.argmin(1)
      assert d.min(1).max() < ROUND_TRIP["box_m"] and len(set(j.tolist())) == n
      for key in ("length_m", "width_m"):
        np.testing.assert_allclose(b[f"actors.{key}"][j], a[f"actors.{key}"], atol=ROUND_TRIP["box_m"])
      assert np.abs(geometry.wrap_angle(b["actors.yaw_rad"][j] - a["actors.yaw_rad"])).max() \
          < ROUND_TRIP["yaw_rad"]
      speed_err.append(np.abs(b["actors.speed_mps"][j] - a["actors.speed_mps"]))
      van = CLASS_NAMES.index("van")
      want_cls = np.where(a["actors.class_id"] == van, CLASS_NAMES.index("car"), a["actors.class_id"])
      np.testing.assert_array_equal(b["actors.class_id"][j], want_cls)
      np.testing.assert_array_equal(b["actors.num_points_last"][j], a["actors.num_points_last"])
      fv = a["actors.future_valid"]
      np.testing.assert_array_equal(b["actors.future_valid"][j], fv)
      err = np.linalg.norm(b["actors.future_xy_m"][j] - a["actors.future_xy_m"], axis=-1)
      assert err[fv].max(initial=0) < ROUND_TRIP["box_m"]
      yerr = np.abs(geometry.wrap_angle(b["actors.future_yaw_rad"][j] - a["actors.future_yaw_rad"]))
      assert yerr[fv].max(initial=0) < ROUND_TRIP["yaw_rad"]
      pa, pb = a["actors.past_valid"], b["actors.past_valid"][j]
      assert not (pb & ~pa).any()                         # never invents a past step
      assert (pb[:, [-1, -6]] == pa[:, [-1, -6]]).all()   # t and t - 0.5 s (keyframes)
      perr = np.linalg.norm(b["actors.past_xy_m"][j] - a["actors.past_xy_m"], axis=-1)
      assert perr[:, [-1, -6]][pb[:, [-1, -6]]].max(initial=0) < ROUND_TRIP["box_m"]
      assert perr[pb].max(initial=0) < ROUND_TRIP["past_interp_m"]
    for key in ("past_xy_m", "future_xy_m"):
      np.testing.assert_allclose(b[f"ego.{key}"], a[f"ego.{key}"], atol=ROUND_TRIP["box_m"])
    assert abs(float(b["ego.speed_mps"]) - float(a["ego.speed_mps"])) < ROUND_TRIP["ego_speed_mps"]
    np.testing.assert_array_equal(b["ego.future_valid"], a["ego.future_valid"])
    # Map channels that nuScenes (with our lane types) carries.
    for c in TRIP_CHANNELS:
      k = hdmap.CH[c]
      x, y = a["map_u8"][..., k] > 127, b["map_u8"][..., k] > 127
      far[c][0] += int(((x ^ y) & ~_boundary_near(x)).sum())
      far[c][1] += int(x.sum())
  assert n_actors > 20
  speed_err = np.concatenate(speed_err)
  assert speed_err.max() < ROUND_TRIP["speed_max_mps"]
  assert speed_err.mean() < ROUND_TRIP["speed_mean_mps"], speed_err.mean()
  for c, (bad, total) in far.items():
    assert bad <= ROUND_TRIP["map_far_fraction"] * max(total, 1), (c, bad, total)


def test_train_and_evaluate_on_the_export(round_trip, tmp_path):
  """train.py and evaluate.py with configs/nuscenes.py:test on the converted export."""
  _, out, _, _ = round_trip
  env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""),
             JAX_PLATFORMS="cpu")
  cache = JAX_CACHE
  work = str(tmp_path / "run")
  common = ["--config=configs/nuscenes.py:test", f"--config.data.data_dir={out}",
            f"--workdir={work}", f"--config.train.compilation_cache_dir={cache}"]
  res = subprocess.run([sys.executable, "train.py", *common, "--config.train.num_steps=2",
                        "--config.train.checkpoint_every=2", "--config.train.log_every=1",
                        "--config.train.val_eval_every=0", "--config.train.val_batches=2"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
  assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
  assert "validation at step 2" in res.stdout + res.stderr
  lines = [json.loads(l) for l in open(os.path.join(work, "metrics.jsonl"))]
  assert all(np.isfinite(r["loss"]) for r in lines if "loss" in r)
  res = subprocess.run([sys.executable, "evaluate.py", *common, "--config.eval.max_scenes=2",
                        "--config.eval.use_gt_boxes=True", "--config.eval.num_figures=0"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
  assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
  metrics = json.load(open(os.path.join(work, "eval", "metrics.json")))
  assert metrics["num_scenes"] == 2 and metrics["num_tp_actors"] > 0
  assert metrics["recall_point"] == 0.8
