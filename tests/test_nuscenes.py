"""The nuScenes adapter (ilvm_jax.data.nuscenes) and the SUMO benchmark in nuScenes format
(ilvm_jax.data.export_nuscenes), on nuScenes-format data written here (nuScenes itself
cannot be downloaded on these machines).

Tests marked by the `devkit` fixture need the official nuscenes-devkit and are SKIPPED
without it (pytest prints the reason): it cannot be part of `pip install -e ".[test]"`
because it pins numpy<2 while jax needs numpy>=2; install it with
`pip install -e ".[nuscenes]" && pip install --no-deps nuscenes-devkit==1.2.0`.

* Conventions on a hand-made dataset (`handmade`, built by tests/nuscenes_handmade.py): a
  turning ego at 20 Hz sweeps / 2 Hz keyframes, a LiDAR rotated and offset in the ego
  frame, static poles that must land in one voxel column in every sweep, box yaw from
  quaternions, an annotation chain with a gap, an instance that leaves the region and whose
  chain ends, non-vehicle categories, keyframes without 10 prior sweeps or 0.9 s of ego
  history (skipped, counted), and a map with every layer the adapter reads.
* Bad input: missing dataroot / table / map / .pcd.bin name the path; what was converted
  stays and a rerun completes it.
The round trip SUMO -> nuScenes -> SUMO is tests/test_nuscenes_roundtrip.py; the `devkit`
and `data_config` fixtures are in tests/conftest.py.
"""
import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from ilvm_jax import geometry
from ilvm_jax.data import hdmap, store, store_format
from ilvm_jax.data import nuscenes as nu
from ilvm_jax.data import nuscenes_actors, nuscenes_devkit, nuscenes_format, nuscenes_map
from ilvm_jax.data import nuscenes_writer as nw
from ilvm_jax.types import CLASS_NAMES, ValidationError
from tests.nuscenes_handmade import (KEY, KEY_EVERY, POLES, SIZE, V, ego_pose, vehicle_states,
                                     write_handmade)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# ------------------------------------------------------------------------------ pure parts


def test_turn_divider_and_interpolation_rules():
  arc = [(10 * math.sin(a), 10 * (1 - math.cos(a)), a) for a in np.linspace(0, math.pi / 2, 20)]
  assert nuscenes_map.turn_of(arc) == "left"
  assert nuscenes_map.turn_of([(x, -y, -a) for x, y, a in arc]) == "right"
  assert nuscenes_map.turn_of([(0, 0, 0.1), (5, 0.3, 0.2), (10, 0.5, 0.3)]) == "straight"  # 11 deg
  # A U-turn across +-pi is a 180 deg left turn, not 0.
  u = [(0, 0, 0.0), (1, 1, math.pi / 2), (0, 2, math.pi - 0.01), (-1, 2, -math.pi + 0.01)]
  assert nuscenes_map.signed_turn_rad(u) == pytest.approx(math.pi, abs=0.02)
  assert nuscenes_map.divider_channel("DOUBLE_DASHED_WHITE") == "divider_crossable"
  for t in ("SINGLE_SOLID_WHITE", "DOUBLE_SOLID_WHITE", "SINGLE_SOLID_YELLOW"):
    assert nuscenes_map.divider_channel(t) == "divider_not_crossable"
  for t in ("NIL", "SINGLE_ZIGZAG_WHITE"):
    assert nuscenes_map.divider_channel(t) == "divider_might_cross"
  times, xy, yaw = [-1.0, -0.5, 0.0], np.array([[0.0, 0], [1, 0], [2, 0]]), [3.0, -3.0, -3.0]
  interp = nuscenes_actors.interp_pose
  p, a = interp(times, xy, yaw, [True, True, False], -0.75)
  np.testing.assert_allclose(p, [0.5, 0])
  assert abs(geometry.wrap_angle(a - math.pi)) < 1e-6  # 3.0 -> -3.0 through pi, not 0
  assert interp(times, xy, yaw, [False, True, False], -0.75) is None  # chain gap
  assert interp(times, xy, yaw, [False, True, False], -1.0) is not None  # on a keyframe
  assert interp(times, xy, yaw, [True, True, False], -1.2) is None


def test_writer_links_chains_and_sweeps(tmp_path):
  w = nw.NuScenesWriter(str(tmp_path), "v1.0-x")
  log = w.add_log("log", "boston-seaport")
  cs = w.add_calibrated_sensor([0, 0, 2], nw.quaternion_from_yaw(0.0))
  sc = w.add_scene("a", log)
  s0, s1 = w.add_sample(sc, 1_000_000), w.add_sample(sc, 1_500_000)
  sd = [w.add_lidar(sc, t, [0, 0, 0], [1, 0, 0, 0], cs, np.zeros((1, 3)),
                    sample_token={1_000_000: s0, 1_500_000: s1}.get(t))
        for t in (1_000_000, 1_250_000, 1_500_000, 1_600_000)]
  inst = w.add_instance("vehicle.car")
  a0 = w.add_annotation(s0, inst, [0, 0, 0], [2, 4, 1.5], [1, 0, 0, 0], 3)
  a1 = w.add_annotation(s1, inst, [1, 0, 0], [2, 4, 1.5], [1, 0, 0, 0], 3)
  with pytest.raises(ValueError, match="category"):
    w.add_instance("vehicle.spaceship")
  w.close()
  t = {n: json.load(open(tmp_path / "v1.0-x" / f"{n}.json")) for n in nuscenes_format.TABLES}
  sds = {r["token"]: r for r in t["sample_data"]}
  assert [sds[x]["prev"] for x in sd] == ["", sd[0], sd[1], sd[2]]
  assert [sds[x]["sample_token"] for x in sd] == [s0, s1, s1, s1]  # sweeps -> next keyframe
  assert [sds[x]["is_key_frame"] for x in sd] == [True, False, True, False]
  anns = {r["token"]: r for r in t["sample_annotation"]}
  assert anns[a0]["next"] == a1 and anns[a1]["prev"] == a0
  assert t["instance"][0]["nbr_annotations"] == 2
  assert t["scene"][0]["nbr_samples"] == 2 and t["map"][0]["log_tokens"] == [log]
  assert len(t["category"]) == 23
  pts = np.fromfile(tmp_path / sds[sd[0]]["filename"], np.float32)
  assert pts.shape == (5,)


def test_missing_devkit_is_one_clear_error(monkeypatch):
  monkeypatch.setitem(sys.modules, "nuscenes.nuscenes", None)  # import raises ImportError
  with pytest.raises(nuscenes_devkit.DevkitMissingError) as err:
    nuscenes_devkit.devkit()
  assert err.value.where == "nuscenes-devkit"
  assert 'pip install --no-deps "nuscenes-devkit==1.2.0"' in err.value.what


def test_command_lines_end_with_one_line(devkit, tmp_path):
  env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""),
             JAX_PLATFORMS="cpu")
  for cmd, where in (
      (["-m", "ilvm_jax.data.nuscenes", "--dataroot", str(tmp_path / "none"), "--version",
        "v1.0-mini", "--out_dir", str(tmp_path / "o")], str(tmp_path / "none")),
      (["-m", "ilvm_jax.data.export_nuscenes", str(tmp_path), str(tmp_path / "o")],
       str(tmp_path / "manifest.json"))):
    res = subprocess.run([sys.executable, *cmd], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=120)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith(cmd[1] + ": error: ") and lines[0].endswith(", " + where)


# ------------------------------------------------------------------------------ hand-made


@pytest.fixture(scope="module")
def handmade(tmp_path_factory, devkit):
  root = str(tmp_path_factory.mktemp("handmade_nuscenes"))
  write_handmade(root)
  return root


@pytest.fixture(scope="module")
def handmade_converted(handmade, data_config, tmp_path_factory):
  out = str(tmp_path_factory.mktemp("handmade_scenes"))
  summary = nu.convert_dataset(handmade, "v1.0-handmade", out, data_config, progress=False)
  return out, summary


def _read(out, k):
  return store.read_arrays(nu.scene_file(out, "scene-handmade", k))


def test_skipped_keyframes_are_counted(handmade_converted):
  out, summary = handmade_converted
  assert summary["keyframes"] == 9
  # keyframe 0: no earlier sweep; keyframe 1: 10 sweeps but 0.5 s of ego poses (< 0.9 s).
  assert summary["skipped"] == {"too_few_sweeps": 1, "short_ego_history": 1}
  assert summary["converted"] == 7
  assert not os.path.exists(nu.scene_file(out, "scene-handmade", 0))
  assert os.path.exists(nu.scene_file(out, "scene-handmade", 2))


def test_sensor_ego_global_chain_and_ego_motion_compensation(handmade_converted, data_config):
  """Static poles land in one voxel column in each of the 10 sweeps; a point seen only in
  the oldest sweep lands in sweep 0's channels; the point within 1 m of the sensor is
  dropped. Nothing else is occupied."""
  out, _ = handmade_converted
  a, meta = _read(out, KEY)
  grid = geometry.BevGrid(data_config.length_m, data_config.width_m, data_config.cell_m)
  bins = store_format.num_height_bins(meta["grid"])
  want = set()
  for p in POLES:
    i, j = np.floor(grid.xy_to_ij(p)).astype(int)
    want |= {(i, j, s * bins + hb) for s in range(10) for hb in (0, 1, 2)}
  i, j = np.floor(grid.xy_to_ij(np.array([40.5, -20.5]))).astype(int)
  want.add((i, j, 0 * bins + 3))
  assert set(map(tuple, a["lidar_indices"].tolist())) == want
  np.testing.assert_allclose(meta["sweep_offsets_s"], -0.05 * np.arange(9, -1, -1), atol=1e-6)
  # Ego: at the origin, its past on the circle it drives, speed V.
  np.testing.assert_allclose(a["ego.past_xy_m"][-1], 0.0, atol=1e-6)
  for k, tau in enumerate(-0.1 * np.arange(9, -1, -1)):
    p, yaw = ego_pose(KEY * 0.5 + tau)
    ref, ref_yaw = ego_pose(KEY * 0.5)
    np.testing.assert_allclose(a["ego.past_xy_m"][k], geometry.to_frame(p, ref, ref_yaw), atol=0.01)
  assert float(a["ego.speed_mps"]) == pytest.approx(V, rel=1e-3)
  assert a["ego.future_valid"].sum() == 8 - KEY    # the scene ends at keyframe 8


def _actor(a, xy):
  d = np.linalg.norm(a["actors.xy_m"] - np.asarray(xy, np.float32), axis=-1)
  assert d.min() < 1e-3, (d.min(), a["actors.xy_m"])
  return int(d.argmin())


def test_actors_classes_yaw_gap_and_leaving_instance(handmade_converted):
  out, _ = handmade_converted
  a, meta = _read(out, KEY)
  assert meta["network_family"] == "nuscenes:singapore-onenorth"
  assert a["actors.xy_m"].shape[0] == 3           # A, B, C (not D, E, F)
  ref, ref_yaw = ego_pose(KEY * 0.5)
  states = vehicle_states(KEY * 0.5)
  ia, ib, ic = (_actor(a, geometry.to_frame(states[n][0], ref, ref_yaw)) for n in "ABC")
  assert [CLASS_NAMES[c] for c in a["actors.class_id"][[ia, ib, ic]]] == ["car", "truck", "bus"]
  # Quaternion -> yaw (2.5 + 0.1 t rad: beyond pi / 2, where sign errors show).
  assert geometry.wrap_angle(a["actors.yaw_rad"][ia] - (states["A"][1] - ref_yaw)) == \
      pytest.approx(0.0, abs=1e-5)
  np.testing.assert_allclose([a["actors.width_m"][ia], a["actors.length_m"][ia]], SIZE["A"][:2])
  assert a["actors.num_points_last"][ia] == 10 + KEY
  assert a["actors.speed_mps"][ia] == pytest.approx(10.0, rel=1e-3)
  # Waypoints of A: the following keyframes until the scene ends (keyframe 8).
  fv = a["actors.future_valid"]
  assert fv[ia].tolist() == [True] * (8 - KEY) + [False] * (10 - 8 + KEY)
  for j in range(1, 8 - KEY + 1):
    xy, _ = vehicle_states((KEY + j) * 0.5)["A"]
    np.testing.assert_allclose(a["actors.future_xy_m"][ia, j - 1],
                               geometry.to_frame(xy, ref, ref_yaw), atol=1e-3)
  # B has no annotation at keyframe 5: waypoint 1 invalid, the others valid.
  assert fv[ib].tolist() == [False, True, True, True] + [False] * 6
  # C leaves the region (still labelled: the region applies at t) and its chain ends at 5.
  assert fv[ic].tolist() == [True] + [False] * 9
  xy5, _ = vehicle_states(2.5)["C"]
  assert not geometry.BevGrid(144.0, 80.0, 1.0).contains(
      geometry.to_frame(xy5, ref, ref_yaw)[None])[0]
  # Past: interpolated between keyframes KEY-2, KEY-1, KEY (every step bracketed).
  assert a["actors.past_valid"][ia].all()
  for k, tau in enumerate(-0.1 * np.arange(9, -1, -1)):
    xy, _ = vehicle_states(KEY * 0.5 + tau)["A"]   # A moves linearly: interpolation exact
    np.testing.assert_allclose(a["actors.past_xy_m"][ia, k], geometry.to_frame(xy, ref, ref_yaw),
                               atol=1e-3)


def test_past_across_a_chain_gap_is_invalid(handmade_converted):
  out, _ = handmade_converted
  a, _ = _read(out, 6)  # B is missing at keyframe 5 = t - 0.5 s
  ref, ref_yaw = ego_pose(3.0)
  ib = _actor(a, geometry.to_frame(vehicle_states(3.0)["B"][0], ref, ref_yaw))
  assert a["actors.past_valid"][ib].tolist() == [False] * 9 + [True]


def test_label_radius_keeps_only_near_actors(handmade, data_config, tmp_path):
  out = str(tmp_path / "r")
  nu.convert_dataset(handmade, "v1.0-handmade", out, data_config, label_radius_m=18.0,
                     progress=False)
  a, meta = _read(out, KEY)
  assert meta["label_radius_m"] == 18.0
  assert (np.linalg.norm(a["actors.xy_m"], axis=-1) <= 18.0).all()
  assert a["actors.xy_m"].shape[0] == 2          # A (~15.3 m) and B (~16.2 m); C is ~36 m
  with pytest.raises(ValidationError, match="label_radius_m"):  # same dir, other settings
    nu.convert_dataset(handmade, "v1.0-handmade", out, data_config, progress=False)


def test_map_channels(handmade_converted, data_config):
  out, _ = handmade_converted
  a, meta = _read(out, KEY)
  m = a["map_u8"] > 127
  grid = geometry.BevGrid(data_config.length_m, data_config.width_m, data_config.cell_m)

  def at(name, x, y):
    i, j = np.floor(grid.xy_to_ij(np.array([x, y], np.float64))).astype(int)
    return bool(m[i, j, hdmap.CH[name]])

  def near(name, x, y):  # a line on a cell boundary may be drawn on either side
    i, j = np.floor(grid.xy_to_ij(np.array([x, y], np.float64))).astype(int)
    return bool(m[i - 1:i + 2, j - 1:j + 2, hdmap.CH[name]].any())

  assert at("drivable", -40.5, -20.5) and not at("drivable", 25.5, 15.5)   # the hole
  assert not at("drivable", 65.5, 0.5)
  assert at("intersection", 10.5, 0.5) and not at("intersection", -30.5, 0.5)
  assert at("road", -30.5, 34.5) and not at("drivable", -30.5, 34.5)       # walkway
  assert at("ped_crossing", -8.5, -11.5)
  assert at("lane_left", -30.5, 0.5) and not at("lane_straight", -30.5, 0.5)  # only turns left
  assert at("lane_left", 7.1, 2.9)                                         # the left connector
  assert at("lane_straight", -30.5, -6.5)      # l3: a straight and a right connector
  assert at("lane_straight", 14.5, -5.5) and at("lane_right", 7.1, -8.9)
  assert at("lane_straight", 10.5, 25.5)       # l2 has no outgoing connector
  assert at("lane_bus", -30.5, 6.5) and at("lane_straight", -30.5, 6.5)
  assert near("centerline", -30, 0) and near("centerline", 10, 25)
  assert not near("centerline", -30, 3.5)
  assert near("divider_crossable", -40, 2) and not near("divider_not_crossable", -40, 2)
  assert near("divider_not_crossable", -10, 2) and not near("divider_crossable", -10, 2)
  assert near("divider_not_crossable", -30, -3)                            # road_divider
  assert near("divider_might_cross", -30, -10)                             # NIL
  assert not near("divider_might_cross", -30, -3)
  assert not m[..., [hdmap.CH[c] for c in hdmap.TL_CHANNELS]].any()
  assert meta["map_channels_absent"] == ["lane_bike", "tl_red", "tl_yellow", "tl_green"]


def test_splits(handmade, data_config, tmp_path):
  with pytest.raises(ValidationError, match="split 'mini_train'"):
    nu.convert_dataset(handmade, "v1.0-handmade", str(tmp_path / "s"), data_config,
                       split="mini_train", progress=False)
  assert nuscenes_devkit.official_splits_of("scene-0061") == ["mini_train", "train",
                                                             "train_detect"]
  assert nuscenes_devkit.official_splits_of("scene-handmade") == []


def test_bad_input_names_the_path_and_resumes(handmade, data_config, tmp_path):
  with pytest.raises(ValidationError, match="nowhere.*dataroot"):
    nu.convert_dataset(str(tmp_path / "nowhere"), "v1.0-handmade", str(tmp_path / "o"),
                       data_config, progress=False)
  with pytest.raises(ValidationError, match="v1.0-mini.*versions there: \\['v1.0-handmade'\\]"):
    nu.convert_dataset(handmade, "v1.0-mini", str(tmp_path / "o"), data_config, progress=False)
  root = str(tmp_path / "copy")
  shutil.copytree(handmade, root)
  table = os.path.join(root, "v1.0-handmade", "ego_pose.json")
  os.rename(table, table + ".away")
  with pytest.raises(ValidationError, match=f"{table}.*missing nuScenes table 'ego_pose'"):
    nu.convert_dataset(root, "v1.0-handmade", str(tmp_path / "o"), data_config, progress=False)
  os.rename(table + ".away", table)
  expansion = os.path.join(root, "maps", "expansion", "singapore-onenorth.json")
  os.rename(expansion, expansion + ".away")
  with pytest.raises(ValidationError, match=f"{expansion}.*missing map expansion"):
    nu.convert_dataset(root, "v1.0-handmade", str(tmp_path / "o"), data_config, progress=False)
  os.rename(expansion + ".away", expansion)
  # A missing sweep of keyframe 6: keyframes 2..5 are written, then one error naming it.
  sds = json.load(open(os.path.join(root, "v1.0-handmade", "sample_data.json")))
  lost = os.path.join(root, sorted(sds, key=lambda r: r["timestamp"])[6 * KEY_EVERY - 1]["filename"])
  os.rename(lost, lost + ".away")
  out = str(tmp_path / "o")
  with pytest.raises(ValidationError, match=f"{lost}.*missing LiDAR file"):
    nu.convert_dataset(root, "v1.0-handmade", out, data_config, progress=False)
  done = sorted(f for f in os.listdir(out) if f.endswith(".npz"))
  assert done == [f"scene-handmade_{k:03d}.npz" for k in (2, 3, 4, 5)]
  mtimes = {f: os.stat(os.path.join(out, f)).st_mtime_ns for f in done}
  os.rename(lost + ".away", lost)
  summary = nu.convert_dataset(root, "v1.0-handmade", out, data_config, progress=False)
  assert summary["converted"] == 7
  assert {f: os.stat(os.path.join(out, f)).st_mtime_ns for f in done} == mtimes  # kept
  again = nu.convert_dataset(root, "v1.0-handmade", out, data_config, progress=False)
  assert again["resumed_scenes"] == 1 and again["converted"] == 7
