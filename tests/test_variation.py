"""Per-network variation (data.variation = "v1"), stratified splits and per-split statistics."""
import collections
import filecmp
import os

import ml_collections
import numpy as np
import pytest

from configs import many_networks
from configs import test as test_config
from ilvm_jax.data import generate, loader, split_stats, store
from ilvm_jax.data.sumo import simulate, traffic, variation
from ilvm_jax.data.synthetic import make_synthetic_meta, make_synthetic_scene
from ilvm_jax.types import ValidationError


# ---------------------------------------------------------------------------- parameters
def test_parameters_are_drawn_per_network():
  draws = [variation.draw_network_params(generate.network_seed(0, j)) for j in range(200)]
  assert draws[7] == variation.draw_network_params(generate.network_seed(0, 7))
  assert len({repr(sorted(p.items())) for p in draws}) == 200

  def values(key):
    return collections.Counter(str(p[key]) for p in draws)

  assert set(values("family")) == set(variation.FAMILIES)
  assert set(values("max_lanes")) == {"1", "2", "3"}
  assert set(values("speed_kmh")) == {str(s) for s in variation.SPEEDS_KMH}
  assert set(values("junctions")) == set(variation.JUNCTION_SCHEMES)
  assert set(values("tls_type")) == set(variation.TLS_TYPES)
  assert set(values("tls_layout")) == {"opposites", "incoming"}
  assert len(values("tls_cycle_s")) > 20 and len(values("density_vph_km")) > 190
  assert set(values("demand_class")) == {"0", "1", "2"}
  lo, hi = variation.DENSITY_RANGE_VPH_KM
  dens = np.array([p["density_vph_km"] for p in draws])
  assert dens.min() >= lo * min(variation.JUNCTION_DEMAND.values()) - 0.1
  assert dens.max() <= hi + 0.1 and dens.max() > 0.9 * hi
  for p in draws:
    probs = p["fleet_probs"]
    assert set(probs) == {t.type_id for t in traffic.FLEET}
    assert abs(sum(probs.values()) - 1.0) < 1e-3 and min(probs.values()) >= 0
    # Only the drawn family's geometry keys are kept.
    for fam, keys in variation.FAMILY_KEYS.items():
      assert all((k in p) == (fam == p["family"]) for k in keys)
  heavy = np.array([p["fleet_probs"]["truck"] + p["fleet_probs"]["bus"] for p in draws])
  assert heavy.min() < 0.05 and heavy.max() > 0.2
  assert {variation.draw_network_params(generate.network_seed(0, j), ("grid",))["family"]
          for j in range(20)} == {"grid"}


def test_scheme_key():
  assert variation.scheme(ml_collections.ConfigDict({"network": "mixed"})) == "none"
  assert variation.scheme(many_networks.get_config().data) == "v1"
  with pytest.raises(ValueError, match="data.variation"):
    variation.scheme(ml_collections.ConfigDict({"variation": "v9"}))


def test_network_follows_its_parameters(tmp_path):
  import sumolib
  p = variation.draw_network_params(generate.network_seed(0, 3), ("grid",))
  p.update(grid_x=3, grid_y=3, max_lanes=2, random_lanes=False, turn_lanes=0, speed_kmh=60,
           junctions="tls_all", tls_type="actuated", tls_cycle_s=70, bus_fraction=0.0)
  net_file = variation.generate_network(p, str(tmp_path / "a"))
  again = variation.generate_network(p, str(tmp_path / "b"))
  assert filecmp.cmp(net_file, again, shallow=False)
  net = sumolib.net.readNet(net_file)
  edges = [e for e in net.getEdges() if e.allows("passenger")]
  assert edges
  speeds_kmh = {round(e.getSpeed() * 3.6) for e in edges}
  assert speeds_kmh <= {50, 60, 70} and len(speeds_kmh) >= 2
  lanes = {sum(l.allows("passenger") for l in e.getLanes()) for e in edges}
  assert lanes == {2}
  tls = net.getTrafficLights()
  assert tls
  with open(net_file) as f:
    text = f.read()
  assert 'type="actuated"' in text and 'type="static"' not in text
  p.update(junctions="right_before_left")
  rbl = sumolib.net.readNet(variation.generate_network(p, str(tmp_path / "c")))
  assert not rbl.getTrafficLights()
  assert {n.getType() for n in rbl.getNodes()} & {"right_before_left"}


def test_sumo_options_replace_or_extend():
  base = simulate.sumo_args("n.xml", "r.xml", step_s=0.1, end_s=5.0, seed=1)
  args = simulate.sumo_args("n.xml", "r.xml", step_s=0.1, end_s=5.0, seed=1,
                            options={"time-to-teleport": "30", "max-depart-delay": "10"})
  assert len(args) == len(base) + 2 and args.count("--time-to-teleport") == 1
  assert args[args.index("--time-to-teleport") + 1] == "30"
  assert args[-2:] == ["--max-depart-delay", "10"]


def test_manifest_keeps_old_datasets_and_names_the_scheme(tmp_path):
  old = generate._manifest(test_config.get_config().data, 12)
  assert "variation" not in old
  assert generate._manifest(many_networks.get_config().data, 12)["variation"] == "v1"
  new = test_config.get_config().data
  new.variation = "v1"
  generate.check_manifest(str(tmp_path), test_config.get_config().data, 12)
  with pytest.raises(ValidationError, match="data.variation"):
    generate.check_manifest(str(tmp_path), new, 12)


# ---------------------------------------------------------------------------- generation
def _tiny_v1_config():
  d = test_config.get_config().data
  d.network = "mixed"
  d.variation = "v1"
  d.scenes_per_network = 2
  d.split_strata = ("disp5_class", "speed_class")
  d.sim.warmup_s = 10.0
  d.sim.duration_s = 12.0
  d.lidar.azimuth_steps = 180
  d.lidar.num_beams = 8
  return d


@pytest.fixture(scope="module")
def tiny_v1(tmp_path_factory):
  """Two v1 networks x 2 scenes, generated with 1 worker and with 2 (reused) workers."""
  d = _tiny_v1_config()
  one, two = (str(tmp_path_factory.mktemp(n)) for n in ("one_worker", "two_workers"))
  generate.generate_dataset(one, 4, d, workers=1, progress=False)
  d2 = d.copy_and_resolve_references()
  d2.networks_per_worker = 2
  generate.generate_dataset(two, 4, d2, workers=2, progress=False)
  return d, one, two


def test_same_seed_same_files_whatever_the_worker_count(tiny_v1):
  _, one, two = tiny_v1
  names = sorted(f for f in os.listdir(one) if f != "LOCK")
  assert names == sorted(f for f in os.listdir(two) if f != "LOCK")
  scenes = [f for f in names if f.endswith(".npz")]
  assert len(scenes) >= 3
  for f in names:
    assert filecmp.cmp(os.path.join(one, f), os.path.join(two, f), shallow=False), f
  disp = collections.defaultdict(list)
  for f in scenes:
    a, m = store.read_arrays(os.path.join(one, f))
    p = m["network_params"]
    assert p == variation.draw_network_params(generate.network_seed(0, m["network_id"]))
    assert m["network_family"] == p["family"]
    disp[m["network_id"]].append((split_stats.scene_motion(a, 0)["disp5_m"],
                                  m["network_traffic"]))
  for rows in disp.values():  # the traffic summary is the network's scenes' own statistic
    d = np.concatenate([r[0] for r in rows])
    traffic = rows[0][1]
    assert all(r[1] == traffic for r in rows)
    assert traffic["mean_disp5_m"] == pytest.approx(d.mean() if d.size else 0.0, abs=2e-3)
    assert traffic["disp5_class"] == int(traffic["mean_disp5_m"] // 5)


def test_split_stats_on_generated_scenes(tiny_v1):
  d, one, _ = tiny_v1
  s = split_stats.split_stats(one, d, 1)
  assert sum(r["num_scenes"] for r in s.values()) == len(loader.list_scenes(one))
  assert s["train"]["ks_disp5_vs_train"] == 0.0
  for r in s.values():
    assert 0 <= r["moving_fraction"] <= 1 and r["mean_visible_actors"] <= r["mean_actors"]
  table = split_stats.format_table(s)
  assert table.count("\n") == 4 and "| train |" in table


# ---------------------------------------------------------------------------- splits
def test_stratified_split_sends_every_stratum_its_share():
  ids = list(range(100))
  strata = {i: (i % 4, "a" if i % 3 else "b") for i in ids}   # 8 strata of 12-13
  s = loader.split_networks(ids, 0.1, 0.2, strata=strata)
  assert s == loader.split_networks(ids[::-1], 0.1, 0.2, strata=strata)
  assert len(s["test"]) == 20 and len(s["val"]) == 10 and len(s["train"]) == 70
  assert set().union(*s.values()) == set(ids)
  assert not (s["train"] & s["val"] or s["train"] & s["test"] or s["val"] & s["test"])
  for k in range(4):     # each speed-like stratum: its share of test (5) and val (2-3)
    assert len([i for i in s["test"] if i % 4 == k]) == 5
    assert len([i for i in s["val"] if i % 4 == k]) in (2, 3)
  # A random split of the same ids does not balance the strata this well.
  plain = loader.split_networks(ids, 0.1, 0.2)
  assert plain != s
  assert sorted(len(v) for v in plain.values()) == [10, 20, 70]
  with pytest.raises(ValidationError, match="split_strata"):
    loader.split_networks(ids, 0.1, 0.2, strata={0: (0,)})


def test_scenes_for_split_reads_strata_from_meta(tmp_path):
  rng = np.random.default_rng(0)
  for j in range(12):
    scene = make_synthetic_scene(rng, 2, (32, 16))
    meta = make_synthetic_meta(scene, network_id=j,
                               network_params={"speed_class": 30 + 10 * (j % 3)})
    store.write_scene(str(tmp_path / f"net{j:04d}_scene000.npz"), scene, meta)
  c = ml_collections.ConfigDict(dict(val_fraction=0.25, test_fraction=0.25,
                                     split_strata=("speed_class",)))
  parts = {s: loader.scenes_for_split(str(tmp_path), s, c) for s in loader.SPLITS}
  for split in ("val", "test"):
    speeds = sorted(store.read_meta(p)["network_params"]["speed_class"] for p in parts[split])
    assert speeds == [30, 40, 50]
  c.split_strata = ("density",)
  with pytest.raises(ValidationError, match="network_params.density"):
    loader.scenes_for_split(str(tmp_path), "val", c)


def test_scene_motion_and_ks():
  arrays = {
      "actors.xy_m": np.array([[0, 0], [10, 0], [0, 5]], np.float32),
      "actors.future_xy_m": np.stack([np.full((10, 2), v, np.float32)
                                      for v in ((30, 40), (10, 0), (0, 0))]),
      "actors.future_valid": np.array([[True] * 10, [True] * 10, [True] * 9 + [False]]),
      "actors.speed_mps": np.array([10.0, 0.0, 1.0], np.float32),
      "actors.num_points_last": np.array([0, 3, 1], np.int32),
  }
  m = split_stats.scene_motion(arrays, 1)
  np.testing.assert_allclose(m["disp5_m"], [50.0, 0.0])   # the third's last waypoint invalid
  assert m["visible"].tolist() == [False, True, True]
  assert split_stats.ks_distance([1, 2, 3], [1, 2, 3]) == 0.0
  assert split_stats.ks_distance([1, 2], [5, 6]) == 1.0
  assert split_stats.ks_distance([1, 2, 3, 4], [3, 4, 5, 6]) == pytest.approx(0.5)


def test_windows_over_the_actor_budget_are_dropped():
  """Three vehicles in a row: every region holds the other two; a budget of 1 drops every
  window, a budget of 2 none, and the kept windows' egos do not depend on the budget."""
  from ilvm_jax import geometry
  from ilvm_jax.data import scenes
  d = test_config.get_config().data
  n = 80
  t = np.arange(n) * 0.1
  xy = np.zeros((n, 3, 2))
  xy[:, :, 0] = np.array([0.0, 15.0, 30.0]) + 10.0 * t[:, None]
  tracks = simulate.Tracks(
      time_s=t, vehicle_ids=np.array(["a", "b", "c"]), class_id=np.zeros(3, np.int32),
      length_m=np.full(3, 4.5, np.float32), width_m=np.full(3, 1.8, np.float32),
      height_m=np.full(3, 1.5, np.float32), xy_m=xy, yaw_rad=np.zeros((n, 3), np.float32),
      speed_mps=np.full((n, 3), 10.0, np.float32), present=np.ones((n, 3), bool),
      tls_lane_ids=np.array([], str), tls_state=np.zeros((n, 0), np.uint8),
      collision=np.zeros(n, bool))
  grid = geometry.BevGrid(d.length_m, d.width_m, d.cell_m)
  plain = scenes.candidate_windows(tracks, d, np.random.default_rng(0), 100)
  assert plain
  assert scenes.candidate_windows(tracks, d, np.random.default_rng(0), 100, grid, 2) == plain
  assert scenes.candidate_windows(tracks, d, np.random.default_rng(0), 100, grid, 1) == []
