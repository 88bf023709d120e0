"""HD-map rasteriser (ilvm_jax.data.hdmap, hdmap_net, hdmap_raster) and buildings
(ilvm_jax.data.buildings).

Networks are generated here with SUMO's netgenerate / netconvert (a 3 x 3 grid with turn
lanes, traffic lights, sidewalks, crossings and bike lanes; a copy with one bus-only lane; a
plain grid without turn lanes for the no-lane-change zone).
"""
import math
import os
import subprocess
import time

import numpy as np
import pytest
import shapely

from ilvm_jax import geometry
from ilvm_jax.data import buildings, hdmap, hdmap_net, hdmap_raster
from ilvm_jax.types import ValidationError

CELL = 0.5


def _sumo_bin(name):
  import sumo
  return os.path.join(sumo.SUMO_HOME, "bin", name), dict(os.environ, SUMO_HOME=sumo.SUMO_HOME)


def _run(name, *args):
  exe, env = _sumo_bin(name)
  subprocess.run([exe, *args], check=True, env=env, capture_output=True)


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
  d = tmp_path_factory.mktemp("hdmap_nets")
  grid = str(d / "grid.net.xml")
  _run("netgenerate", "--grid", "--grid.number", "3", "--grid.length", "120",
       "--default.lanenumber", "2", "--turn-lanes", "1", "--turn-lanes.length", "30",
       "--tls.guess", "--sidewalks.guess", "--crossings.guess", "--bikelanes.guess",
       "--seed", "1", "-o", grid)
  patch = str(d / "bus.edg.xml")
  with open(patch, "w") as f:
    f.write('<edges>\n  <edge id="A0A1"><lane index="2" allow="bus"/></edge>\n</edges>\n')
  bus = str(d / "bus.net.xml")
  _run("netconvert", "-s", grid, "-e", patch, "-o", bus)
  plain = str(d / "plain.net.xml")
  _run("netgenerate", "--grid", "--grid.number", "3", "--grid.length", "120",
       "--default.lanenumber", "2", "--seed", "1", "-o", plain)
  return dict(grid=grid, bus=bus, plain=plain)


@pytest.fixture(scope="module")
def bus_raster(nets):
  return hdmap_raster.MapRasterizer(nets["bus"], CELL)


@pytest.fixture(scope="module")
def grid_raster(nets):
  return hdmap_raster.MapRasterizer(nets["grid"], CELL)


def _near(r, name, xy, tol=1):
  """Whether channel `name` is set in the world cell of `xy` or a neighbour within `tol`."""
  w = r.world_channel(name)
  u, v = r.world_uv(np.asarray(xy, np.float64))
  return bool(w[max(u - tol, 0):u + tol + 1, max(v - tol, 0):v + tol + 1].any())


def _at(r, name, xy):
  return _near(r, name, xy, tol=0)


def _aligned_ego(r, grid, k, m):
  """An ego position whose grid cell (0, 0) centre is world cell (k, m)'s centre."""
  return r.origin_xy + np.array([k * r.cell_m + grid.length_m / 2,
                                 m * r.cell_m + grid.width_m / 2])


def test_channel_list():
  assert len(hdmap.MAP_CHANNELS) == hdmap.NUM_MAP_CHANNELS == 16
  assert len(set(hdmap.MAP_CHANNELS)) == 16
  assert hdmap.MAP_CHANNELS[12] == "ped_crossing"
  assert hdmap.MAP_CHANNELS[13:] == ("tl_red", "tl_yellow", "tl_green")


def test_every_static_channel_non_empty(bus_raster, grid_raster):
  w = bus_raster.world_static()
  assert w.dtype == np.uint8 and set(np.unique(w)) <= {0, 1}
  for k, name in enumerate(hdmap.STATIC_CHANNELS):
    assert w[..., k].sum() > 0, name
  # The net without bus lanes has an empty bus channel; the bus lane is where it was set.
  assert not grid_raster.world_channel("lane_bus").any()
  assert _at(bus_raster, "lane_bus", (8.0, 50.0)) and _at(bus_raster, "drivable", (8.0, 50.0))
  assert not _at(bus_raster, "lane_bus", (4.8, 50.0))


def test_lane_centres_drivable_and_typed(nets, grid_raster):
  r, net = grid_raster, hdmap_net.read_net(nets["grid"])
  drivable, centre = r.world_channel("drivable"), r.world_channel("centerline")
  n = 0
  for e in net.getEdges(withInternal=True):
    for lane in e.getLanes():
      if not hdmap_net.is_vehicle_lane(lane):
        continue
      line = shapely.LineString(lane.getShape())
      for s in np.arange(0.0, line.length, 1.0):
        p = line.interpolate(s)
        u, v = r.world_uv(np.array([p.x, p.y]))
        assert drivable[u, v], (lane.getID(), s)
        assert centre[u - 1:u + 2, v - 1:v + 2].any(), (lane.getID(), s)
        n += 1
  assert n > 500
  # Sidewalks are road but not drivable.
  side = net.getLane("A0A1_0")
  mid = shapely.LineString(side.getShape()).interpolate(0.5, normalized=True)
  assert _at(r, "road", (mid.x, mid.y)) and not _at(r, "drivable", (mid.x, mid.y))
  # Turn-lane types at lane midpoints (connection directions printed by SUMO):
  # A0B0.90.00_4 -> {l, t}: dedicated left; A1A2_2 -> {r}: dedicated right;
  # A0A1_3 -> {s}: straight; the bike lane A0A1_1 is bike only.
  for lane_id, want in (("A0B0.90.00_4", "lane_left"), ("A1A2_2", "lane_right"),
                        ("A0A1_3", "lane_straight"), ("A0A1_1", "lane_bike")):
    lane = net.getLane(lane_id)
    mid = shapely.LineString(lane.getShape()).interpolate(0.5, normalized=True)
    for name in ("lane_left", "lane_right", "lane_straight", "lane_bike"):
      assert _at(r, name, (mid.x, mid.y)) == (name == want), (lane_id, name)


def test_intersection_cells_inside_junctions(nets, grid_raster):
  r, net = grid_raster, hdmap_net.read_net(nets["grid"])
  shapes = shapely.union_all([hdmap_net.junction_polygon(n) for n in net.getNodes()
                              if hdmap_net.is_intersection(n)])
  u, v = np.nonzero(r.world_channel("intersection"))
  assert len(u) > 100
  xy = r.origin_xy + (np.stack([u, v], -1) + 0.5) * r.cell_m
  d = shapely.distance(shapes, shapely.points(xy))
  assert d.max() <= r.cell_m * 0.75  # conservative fill: touched cells only
  centre = net.getNode("B1").getCoord()  # 4 arms, traffic light
  corner = net.getNode("A0").getCoord()  # 2 arms: a bend, not an intersection
  split = net.getNode("A0A1.90.00").getCoord()  # where the turn lane starts
  assert _at(r, "intersection", centre)
  assert not _at(r, "intersection", corner) and _at(r, "drivable", corner)
  assert not _at(r, "intersection", split)


def test_dividers(nets, grid_raster):
  r = grid_raster
  # A0A1 runs north on x = 1.6..11.6; vehicle lanes A0A1_2 (x=8.0) and A0A1_3 (x=4.8).
  assert _near(r, "divider_crossable", (6.4, 50.0))         # two straight lanes
  assert not _near(r, "divider_might_cross", (6.4, 50.0))
  assert _near(r, "divider_not_crossable", (3.2, 50.0))     # towards the other direction
  assert _near(r, "divider_might_cross", (9.6, 50.0))       # car lane | bike lane
  assert not _near(r, "divider_crossable", (9.6, 50.0))
  # After the split a dedicated turn lane (A0A1.90.00_4, x=1.6) opens on the left.
  assert _near(r, "divider_might_cross", (3.2, 102.0))
  # Plain grid without turn lanes: crossable far from the intersection, "might" within the
  # last 20 m before it. Edge A1B1 runs east from A1 (x=0) to B1 (x=120) at y=120-ish.
  p = hdmap_raster.MapRasterizer(nets["plain"], CELL)
  net = hdmap_net.read_net(nets["plain"])
  e = net.getEdge("A1B1")
  lanes = sorted(e.getLanes(), key=lambda l: l.getIndex())
  bound = shapely.LineString(lanes[0].getShape()).offset_curve(lanes[0].getWidth() / 2)
  start, end = bound.interpolate(10.0), bound.interpolate(bound.length - 8.0)
  assert _near(p, "divider_crossable", (start.x, start.y))
  assert not _near(p, "divider_might_cross", (start.x, start.y))
  assert _near(p, "divider_might_cross", (end.x, end.y))
  assert not _near(p, "divider_crossable", (end.x, end.y))


def test_crop_yaw0_is_translation(grid_raster):
  r = grid_raster
  grid = geometry.BevGrid(60.0, 40.0, CELL)
  nx, ny = grid.shape
  w = r.world_static()
  nu, nv = r.shape
  for k, m in ((40, 30), (nu - 50, nv - 20), (-10, 5)):  # inside, over the edge, before it
    out = r.crop(_aligned_ego(r, grid, k, m), 0.0, grid, on_value=1)
    assert out.shape == (nx, ny, hdmap.NUM_MAP_CHANNELS) and out.dtype == np.uint8
    want = np.zeros((nx, ny, hdmap.NUM_STATIC_CHANNELS), np.uint8)
    i0, j0 = max(0, -k), max(0, -m)
    i1, j1 = min(nx, nu - k), min(ny, nv - m)
    want[i0:i1, j0:j1] = w[k + i0:k + i1, m + j0:m + j1]
    np.testing.assert_array_equal(out[..., :hdmap.NUM_STATIC_CHANNELS], want)
    assert not out[..., hdmap.NUM_STATIC_CHANNELS:].any()  # no lights given
    # The default is the store's uint8 quantisation of {0, 1}: {0, 255}.
    np.testing.assert_array_equal(r.crop(_aligned_ego(r, grid, k, m), 0.0, grid), 255 * out)
  assert want.sum() > 0
  # Far away: zeros.
  assert not r.crop((5000.0, -3000.0), 0.3, grid).any()


def test_crop_yaw90_rotates(grid_raster):
  r = grid_raster
  grid = geometry.BevGrid(40.0, 40.0, CELL)
  n = grid.shape[0]
  # Ego on a world cell corner: cell centres land on world cell centres at 0 and 90 deg.
  ego = r.origin_xy + np.floor((np.array([6.4, 50.0]) - r.origin_xy) / CELL) * CELL
  c0 = r.crop(ego, 0.0, grid, on_value=1)
  c90 = r.crop(ego, math.pi / 2, grid, on_value=1)
  # Heading +y: ego-frame (x, y) is world (-y, x), so cell (i, j) reads (n - 1 - j, i).
  np.testing.assert_array_equal(c90, np.rot90(c0, -1, axes=(0, 1)))
  # Known asymmetric feature: heading north on A0A1 (x = 6.4), the bike lane (x = 10.1) is
  # on the right (ego y < 0) and, within 8 m, not on the left; the road runs along ego x.
  ys = grid.cell_centres()[0, :, 1]
  bike = c90[:, :, hdmap.CH["lane_bike"]].any(0)
  assert bike[(ys < 0) & (ys > -8)].any() and not bike[(ys > 0) & (ys < 8)].any()
  jc = int(np.argmin(np.abs(ys)))
  assert c90[:, jc, hdmap.CH["drivable"]].mean() > 0.9
  assert c0[:, jc, hdmap.CH["drivable"]].mean() < 0.5


def test_traffic_light_channels(nets, grid_raster):
  r, net = grid_raster, hdmap_net.read_net(nets["grid"])
  assert len(r.tl_lane_ids) > 4
  lane_a, lane_b = r.tl_lane_ids[0], r.tl_lane_ids[-1]
  poly_a = hdmap_net.lane_polygon(net.getLane(lane_a))
  grid = geometry.BevGrid(280.0, 280.0, CELL)  # the whole network

  def mid(lid):
    p = shapely.LineString(net.getLane(lid).getShape()).interpolate(0.5, normalized=True)
    return (np.array([p.x, p.y]) - ego) / CELL + np.array(grid.shape) / 2

  ego = np.array([120.0, 120.0])
  out = r.crop(ego, 0.0, grid, {lane_a: "g"}, on_value=1)
  ia, ib = mid(lane_a).astype(int), mid(lane_b).astype(int)
  red, yellow, green = (hdmap.CH[c] for c in hdmap.TL_CHANNELS)
  assert out[ia[0], ia[1], green] == 1 and out[ia[0], ia[1], red] == 0
  assert not out[ib[0], ib[1], red:].any()
  assert not out[..., red].any() and not out[..., yellow].any()
  i, j = np.nonzero(out[..., green])
  xy = grid.cell_centres()[i, j] + ego
  assert shapely.distance(poly_a, shapely.points(xy)).max() <= CELL * 0.75
  # Codes aligned with tl_lane_ids, and SUMO signal strings per junction.
  codes = np.full(len(r.tl_lane_ids), hdmap.TL_RED)
  out = r.crop(ego, 0.0, grid, codes, on_value=1)
  assert out[ia[0], ia[1], red] == 1 and out[ib[0], ib[1], red] == 1
  tls = net.getTrafficLights()[0]
  n_links = max(link for _, _, link in tls.getConnections()) + 1
  states = r.lane_states_from_tls({tls.getID(): "y" * n_links})
  ctrl = {l.getID() for l, _, _ in tls.getConnections()}
  for lid, code in zip(r.tl_lane_ids, states):
    assert code == (hdmap.TL_YELLOW if lid in ctrl else hdmap.TL_OFF), lid
  walk = next(l.getID() for l, _, _ in tls.getConnections()
              if l.getEdge().getFunction() == "walkingarea")
  np.testing.assert_array_equal(r.crop(ego, 0.0, grid, {walk: "g", lane_a: "r"}),
                                r.crop(ego, 0.0, grid, {lane_a: 1}))
  with pytest.raises(ValidationError, match="not controlled"):
    r.crop(ego, 0.0, grid, {"no_such_lane": "g"})
  with pytest.raises(ValidationError, match="tls_state"):
    r.crop(ego, 0.0, grid, {lane_a: "x"})


def test_deterministic_and_bad_file(nets, grid_raster, tmp_path):
  again = hdmap_raster.MapRasterizer(nets["grid"], CELL)
  np.testing.assert_array_equal(again.packed_vu, grid_raster.packed_vu)
  np.testing.assert_array_equal(again.tl_index_vu, grid_raster.tl_index_vu)
  with pytest.raises(ValidationError, match="not found"):
    hdmap_raster.MapRasterizer(str(tmp_path / "missing.net.xml"), CELL)
  bad = tmp_path / "bad.net.xml"
  bad.write_text("<net><edge")
  with pytest.raises(ValidationError, match="bad.net.xml"):
    hdmap_raster.MapRasterizer(str(bad), CELL)


def test_paper_cell_size_and_timing(nets, grid_raster):
  t0 = time.perf_counter()
  fine = hdmap_raster.MapRasterizer(nets["grid"], 0.2)
  build_s = time.perf_counter() - t0
  grid = geometry.BevGrid(144.0, 80.0, 0.2)
  out = fine.crop((120.0, 120.0), 0.4, grid)
  assert out.shape == (720, 400, 16) and out[..., hdmap.CH["drivable"]].any()
  g5 = geometry.BevGrid(144.0, 80.0, CELL)
  grid_raster.crop((120.0, 120.0), 0.4, g5)
  ts = []
  for k in range(10):
    t0 = time.perf_counter()
    grid_raster.crop((100.0 + k, 120.0), 0.4 + k, g5)
    ts.append(time.perf_counter() - t0)
  print(f"world raster 0.2 m build {build_s:.2f} s; crop 0.5 m {1e3 * min(ts):.2f} ms")
  assert min(ts) < 0.05  # budget 15 ms on an idle core; loose for a loaded machine


def test_buildings(nets):
  net = hdmap_net.read_net(nets["grid"])
  b = buildings.buildings_from_net(nets["grid"], np.random.default_rng(0))
  assert b.dtype == np.float32 and b.ndim == 2 and b.shape[1] == 7 and len(b) > 8
  assert np.all(b[:, 5] == 0) and np.all((b[:, 6] >= 4) & (b[:, 6] <= 30))
  assert np.all(b[:, 3] >= b[:, 4]) and np.all(b[:, 4] > 0)
  corners = geometry.box_corners(b[:, :2].astype(np.float64), b[:, 2].astype(np.float64),
                                 b[:, 3].astype(np.float64), b[:, 4].astype(np.float64))
  boxes = shapely.polygons(corners)
  lanes = shapely.union_all([hdmap_net.lane_polygon(l) for e in net.getEdges(withInternal=True)
                             for l in e.getLanes() if hdmap_net.is_vehicle_lane(l)])
  road = shapely.union_all(hdmap_net.road_geometries(net))
  assert not shapely.intersects(boxes, lanes).any()
  assert shapely.distance(boxes, road).min() >= 3.0 - 1e-3  # the setback
  # Boxes do not overlap each other.
  assert abs(shapely.union_all(boxes).area - shapely.area(boxes).sum()) < 1e-3 * boxes.size
  # Deterministic for a seed, different for another.
  np.testing.assert_array_equal(b, buildings.buildings_from_net(net, np.random.default_rng(0)))
  assert not np.array_equal(b, buildings.buildings_from_net(net, np.random.default_rng(1)))
