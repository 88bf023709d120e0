"""Tests of the SUMO layer: networks, fleet, libsumo recording (tiny durations)."""
import os
import re

import numpy as np
import pytest

from ilvm_jax.data.sumo import network, simulate as sim, traffic
from ilvm_jax.types import CLASS_NAMES

TRACK_FIELDS = ("time_s", "vehicle_ids", "class_id", "length_m", "width_m", "height_m", "xy_m",
                "yaw_rad", "speed_mps", "present", "tls_lane_ids", "tls_state", "collision")


@pytest.fixture(scope="module")
def grid_run(tmp_path_factory):
  d = str(tmp_path_factory.mktemp("grid"))
  net = network.generate_network("grid", 3, d)
  rou = traffic.generate_routes(net, 3, d, duration_s=45.0, insertion_period_s=0.3)
  tracks = sim.simulate(net, rou, step_s=0.1, warmup_s=25.0, duration_s=15.0, seed=3)
  return net, rou, tracks


# ----------------------------------------------------------------------------- networks
def test_same_seed_same_network_file(tmp_path):
  a = network.generate_network("grid", 7, str(tmp_path / "a"))
  b = network.generate_network("grid", 7, str(tmp_path / "b"))
  c = network.generate_network("grid", 8, str(tmp_path / "c"))
  with open(a, "rb") as fa, open(b, "rb") as fb, open(c, "rb") as fc:
    ba, bb, bc = fa.read(), fb.read(), fc.read()
  assert ba == bb
  assert ba != bc
  assert b"generated on" not in ba  # timestamp header stripped
  assert sorted(os.listdir(tmp_path / "a")) == ["grid_7.net.xml"]  # no leftovers


@pytest.mark.parametrize("family", network.FAMILIES)
def test_each_family_loads(family, tmp_path):
  import sumolib
  path = network.generate_network(family, 1, str(tmp_path))
  net = sumolib.net.readNet(path)
  xmin, ymin, xmax, ymax = net.getBoundary()
  assert 300.0 < max(xmax - xmin, ymax - ymin) < 1000.0
  edges = net.getEdges()
  assert len(edges) > 20
  assert len(net.getTrafficLights()) > 0
  lanes = [l for e in edges for l in e.getLanes()]
  only = lambda l, c: l.allows(c) and not l.allows("passenger")
  assert any(only(l, "pedestrian") for l in lanes)                      # sidewalks
  assert any(only(l, "bicycle") and not l.allows("pedestrian") for l in lanes)  # bike lanes
  assert any(only(l, "bus") for l in lanes)                             # bus lanes
  with open(path, encoding="utf-8") as f:
    assert 'function="crossing"' in f.read()


def test_grid_has_several_lane_numbers(grid_run):
  import sumolib
  net = sumolib.net.readNet(grid_run[0])
  counts = {sum(l.allows("passenger") for l in e.getLanes()) for e in net.getEdges()}
  assert {1, 2, 3} <= counts


def test_unknown_family_names_value(tmp_path):
  with pytest.raises(ValueError, match="highway"):
    network.generate_network("highway", 0, str(tmp_path))


# ----------------------------------------------------------------------------- fleet
def test_fleet_has_several_sizes(grid_run):
  with open(grid_run[1], encoding="utf-8") as f:
    text = f.read()
  vtypes = re.findall(r'<vType id="([^"]+)" vClass="([^"]+)" length="([^"]+)"', text)
  assert len(vtypes) >= 5
  assert len({float(v[2]) for v in vtypes}) >= 5
  assert {v[1] for v in vtypes} <= set(traffic.CLASS_OF_VCLASS)
  assert {t.class_name for t in traffic.FLEET} == set(CLASS_NAMES)
  assert abs(sum(t.probability for t in traffic.FLEET) - 1.0) < 1e-9
  assert len(re.findall(r"<trip ", text)) > 50


def test_bad_route_arguments(tmp_path, grid_run):
  with pytest.raises(FileNotFoundError):
    traffic.generate_routes(str(tmp_path / "none.net.xml"), 0, str(tmp_path), duration_s=10,
                            insertion_period_s=1)
  with pytest.raises(ValueError, match="insertion_period_s"):
    traffic.generate_routes(grid_run[0], 0, str(tmp_path), duration_s=10, insertion_period_s=0)


# ----------------------------------------------------------------------------- geometry
def _straight_net(d):
  """Two unconnected single-lane edges: 'east' along y = 0, 'north' along x = 500."""
  nod = os.path.join(d, "s.nod.xml")
  edg = os.path.join(d, "s.edg.xml")
  with open(nod, "w") as f:
    f.write('<nodes><node id="a" x="0" y="0"/><node id="b" x="300" y="0"/>'
            '<node id="c" x="500" y="0"/><node id="e" x="500" y="300"/></nodes>\n')
  with open(edg, "w") as f:
    f.write('<edges><edge id="east" from="a" to="b" numLanes="1" speed="10"/>'
            '<edge id="north" from="c" to="e" numLanes="1" speed="10"/></edges>\n')
  net = os.path.join(d, "s.net.xml")
  network.run_sumo_tool([network.sumo_binary("netconvert"), "-n", nod, "-e", edg,
                         "-o", net, "--no-warnings"], "netconvert")
  rou = os.path.join(d, "s.rou.xml")
  with open(rou, "w") as f:
    f.write('<routes><vType id="t" vClass="truck" length="8" width="2.5" height="3.4"/>'
            '<vehicle id="ve" type="t" depart="0"><route edges="east"/></vehicle>'
            '<vehicle id="vn" type="t" depart="0"><route edges="north"/></vehicle></routes>\n')
  return net, rou


def test_geometry_on_straight_edges(tmp_path):
  import libsumo
  net, rou = _straight_net(str(tmp_path))
  tracks = sim.simulate(net, rou, step_s=0.1, warmup_s=1.0, duration_s=3.0, seed=0)
  assert list(tracks.vehicle_ids) == ["ve", "vn"]
  assert tracks.present.all()
  np.testing.assert_array_equal(tracks.class_id, [CLASS_NAMES.index("truck")] * 2)
  np.testing.assert_allclose(tracks.length_m, 8.0)
  np.testing.assert_allclose(tracks.height_m, 3.4)
  np.testing.assert_allclose(tracks.yaw_rad[:, 0], 0.0, atol=1e-6)
  np.testing.assert_allclose(tracks.yaw_rad[:, 1], np.pi / 2, atol=1e-6)
  # Independent replay: SUMO's front bumper and angle at the same steps.
  libsumo.start(sim.sumo_args(net, rou, step_s=0.1, end_s=10.0, seed=0))
  try:
    fronts, angles = [], []
    for _ in range(40):
      libsumo.simulationStep()
      if libsumo.simulation.getTime() > 1.0 + 1e-6:
        fronts.append([libsumo.vehicle.getPosition(v) for v in ("ve", "vn")])
        angles.append([libsumo.vehicle.getAngle(v) for v in ("ve", "vn")])
  finally:
    libsumo.close()
  fronts, angles = np.array(fronts), np.array(angles)
  np.testing.assert_allclose(angles[:, 0], 90.0, atol=1e-6)   # east
  np.testing.assert_allclose(angles[:, 1], 0.0, atol=1e-6)    # north
  np.testing.assert_allclose(tracks.xy_m[:, 0], fronts[:, 0] - [4.0, 0.0], atol=1e-6)
  np.testing.assert_allclose(tracks.xy_m[:, 1], fronts[:, 1] - [0.0, 4.0], atol=1e-6)
  assert (np.diff(tracks.xy_m[:, 0, 0]) > 0).all()            # it drives east
  np.testing.assert_allclose(tracks.speed_mps[1:, 0], np.linalg.norm(
      np.diff(fronts[:, 0], axis=0), axis=-1) / 0.1, atol=1e-4)


def test_body_pose_smooths_a_kink():
  """A 90-degree kink in SUMO's angle turns the body over one length, not in one step."""
  n, step = 60, 0.5
  odo = np.arange(n) * step
  angle = np.where(odo < 10.0, 90.0, 0.0)                     # east, then north
  front = np.stack([np.minimum(odo, 10.0), np.maximum(odo - 10.0, 0.0)], -1)
  centre, yaw = sim.body_pose(front, angle, odo, 6.0)
  np.testing.assert_allclose(yaw[:20], 0.0, atol=1e-9)
  np.testing.assert_allclose(yaw[-10:], np.pi / 2, atol=1e-9)
  assert np.abs(np.diff(yaw)).max() < np.deg2rad(20)
  np.testing.assert_allclose(np.linalg.norm(front - centre, axis=-1), 3.0)


# ----------------------------------------------------------------------------- recording
def test_tracks_shapes_and_types(grid_run):
  t = grid_run[2]
  s, v, l = t.num_steps, t.num_vehicles, len(t.tls_lane_ids)
  assert s == 150 and v > 20 and l > 0
  np.testing.assert_allclose(t.time_s, 25.0 + 0.1 * np.arange(1, s + 1), atol=1e-6)
  assert t.xy_m.shape == (s, v, 2) and t.yaw_rad.shape == (s, v)
  assert t.speed_mps.shape == (s, v) and t.present.shape == (s, v)
  assert t.present.dtype == np.bool_ and t.present.any(axis=0).all()
  assert t.collision.shape == (s,) and t.collision.dtype == np.bool_
  assert t.tls_state.shape == (s, l) and t.tls_state.dtype == np.uint8
  assert set(np.unique(t.tls_state)) <= {sim.TLS_OFF, sim.TLS_RED, sim.TLS_YELLOW, sim.TLS_GREEN}
  assert {sim.TLS_RED, sim.TLS_GREEN} <= set(np.unique(t.tls_state))
  assert t.class_id.dtype == np.int32 and set(t.class_id) <= set(range(len(CLASS_NAMES)))
  assert len(set(t.class_id)) >= 2 and len(set(t.length_m)) >= 3
  assert (t.length_m > 0).all() and (t.width_m > 0).all() and (t.height_m > 0).all()
  assert np.isfinite(t.xy_m[t.present]).all()
  assert (np.abs(t.yaw_rad) <= np.pi + 1e-6).all()
  # Presence is one contiguous run per vehicle (no teleports).
  steps = np.diff(t.present.astype(np.int8), axis=0)
  assert ((steps == 1).sum(0) + t.present[0] <= 1).all()


def test_no_lateral_jumps(grid_run):
  t = grid_run[2]
  both = t.present[1:] & t.present[:-1]
  d = t.xy_m[1:] - t.xy_m[:-1]
  yaw = t.yaw_rad[:-1]
  lateral = np.abs(-np.sin(yaw) * d[..., 0] + np.cos(yaw) * d[..., 1])
  assert both.sum() > 1000
  assert lateral[both].max() < 1.0
  assert np.linalg.norm(d, axis=-1)[both].max() < 3.0   # < 30 m/s


def test_same_seed_same_tracks(grid_run):
  net, rou, a = grid_run
  b = sim.simulate(net, rou, step_s=0.1, warmup_s=25.0, duration_s=15.0, seed=3)
  for name in TRACK_FIELDS:
    np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_simulate_network_wires_config(tmp_path):
  import ml_collections
  cfg = ml_collections.ConfigDict(dict(step_s=0.2, warmup_s=4.0, duration_s=2.0,
                                       insertion_period_s=1.0))
  net, tracks = sim.simulate_network("random", 2, str(tmp_path), cfg)
  assert os.path.exists(net) and net.endswith("random_2.net.xml")
  assert tracks.num_steps == 10
  np.testing.assert_allclose(np.diff(tracks.time_s), 0.2, atol=1e-6)
  del cfg["insertion_period_s"]
  with pytest.raises(KeyError, match="insertion_period_s"):
    sim.simulate_network("random", 2, str(tmp_path), cfg)
