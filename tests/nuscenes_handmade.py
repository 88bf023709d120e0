"""The hand-made nuScenes-format dataset of tests/test_nuscenes.py (`write_handmade`): a
turning ego at 20 Hz sweeps / 2 Hz keyframes, a LiDAR rotated and offset in the ego frame,
static poles, instances with a chain gap, one that leaves, non-vehicle categories, and a map
with every layer the adapter reads. Positions are given in the ego frame of keyframe KEY."""
import math

import numpy as np
import shapely

from ilvm_jax import geometry
from ilvm_jax.data import nuscenes_writer as nw
from ilvm_jax.data.nuscenes_map_writer import MapBuilder

V, W0, YAW0 = 8.0, 0.2, 1.0      # ego speed (m/s), yaw rate (rad/s), initial yaw
X0, Y0 = 300.0, 400.0
SWEEP_US, KEY_EVERY, NUM_SWEEPS_TOTAL = 50_000, 10, 81   # 20 Hz sweeps, 2 Hz keyframes, 4 s
T0_US = 1_535_000_000_000_000
SENSOR_T = np.array([0.94, 0.0, 1.84])                  # nuScenes-like LIDAR_TOP mount
SENSOR_ROT = (-math.pi / 2, math.radians(2.0))           # yaw, then pitch about y
KEY = 4                          # the keyframe most checks look at (t = 2.0 s)
POLES = np.array([[10.5, 5.5], [-20.5, -10.5], [30.5, 22.5], [-60.5, 30.5]])


def ego_pose(t):
  yaw = YAW0 + W0 * t
  x = X0 + V / W0 * (math.sin(yaw) - math.sin(YAW0))
  y = Y0 - V / W0 * (math.cos(yaw) - math.cos(YAW0))
  return np.array([x, y]), yaw


def _rot(yaw, pitch):
  cz, sz, cy, sy = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
  rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
  ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
  return rz @ ry


def _quat(r):
  from scipy.spatial.transform import Rotation
  x, y, z, w = Rotation.from_matrix(r).as_quat()
  return [w, x, y, z]


def key_frame_xy(xy_ego):
  """Ego frame of keyframe KEY -> world."""
  p, yaw = ego_pose(KEY * 0.5)
  return geometry.from_frame(np.asarray(xy_ego, np.float64), p, yaw)


def _world_to_sensor(points_w, t):
  p, yaw = ego_pose(t)
  ego = np.concatenate([geometry.to_frame(points_w[:, :2], p, yaw), points_w[:, 2:]], 1)
  return (ego - SENSOR_T) @ _rot(*SENSOR_ROT)   # R^T (x - t) per row


def _handmade_map() -> dict:
  """Layers in the ego frame of keyframe KEY (moved to the world), see test_map_channels."""
  m = MapBuilder("handmade")

  def poly(g):
    return shapely.Polygon(key_frame_xy(np.asarray(g.exterior.coords)),
                           [key_frame_xy(np.asarray(r.coords)) for r in g.interiors])

  def line(xy):
    return key_frame_xy(np.asarray(xy, np.float64))

  m.add_drivable_area(poly(shapely.box(-60, -30, 60, 30).difference(shapely.box(20, 10, 30, 20))))
  m.add_road_segment(poly(shapely.box(0, -12, 20, 10)), is_intersection=True)
  m.add_road_segment(poly(shapely.box(-60, -12, 0, 10)), is_intersection=False)
  arc = [(10 * math.sin(a), 10 * (1 - math.cos(a))) for a in np.linspace(0, math.pi / 2, 12)]
  l1 = m.add_lane(poly(shapely.box(-50, -2, 0, 2)), line([(-50, 0), (0, 0)]))
  cl = m.add_lane_connector(poly(shapely.LineString(arc).buffer(1.5, cap_style="flat")), line(arc))
  l2 = m.add_lane(poly(shapely.box(8, 10, 12, 30)), line([(10, 10), (10, 30)]))
  l3 = m.add_lane(poly(shapely.box(-50, -8, 0, -4)), line([(-50, -6), (0, -6)]))
  cs = m.add_lane_connector(poly(shapely.box(0, -8, 20, -4)), line([(0, -6), (20, -6)]))
  rarc = [(10 * math.sin(a), -6 - 10 * (1 - math.cos(a))) for a in np.linspace(0, math.pi / 2, 12)]
  cr = m.add_lane_connector(poly(shapely.LineString(rarc).buffer(1.5, cap_style="flat")),
                            line(rarc))
  l5 = m.add_lane(poly(shapely.box(8, -40, 12, -16)), line([(10, -16), (10, -40)]))
  l6 = m.add_lane(poly(shapely.box(20, -8, 50, -4)), line([(20, -6), (50, -6)]))
  m.add_lane(poly(shapely.box(-50, 4, 0, 8)), line([(-50, 6), (0, 6)]), lane_type="BUS")
  for a, b in ((l1, cl), (cl, l2), (l3, cs), (cs, l6), (l3, cr), (cr, l5)):
    m.connect(a, b)
  m.add_ped_crossing(poly(shapely.box(-10, -12, -7, 10)))
  m.add_walkway(poly(shapely.box(-50, 32, 0, 36)))
  lt, nodes = m.line(line([(-50, 2), (-25, 2), (0, 2)]))
  m.layers["lane_divider"].append({"token": "divider-two-types", "line_token": lt,
                                   "lane_divider_segments": [
                                       {"node_token": nodes[0], "segment_type": "DOUBLE_DASHED_WHITE"},
                                       {"node_token": nodes[1], "segment_type": "SINGLE_SOLID_WHITE"}]})
  m.add_road_divider(line([(-50, -3), (0, -3)]))
  m.add_lane_divider(line([(-50, -10), (0, -10)]), "NIL")
  return m.to_json()


def vehicle_states(t):
  """World (xy, yaw) per instance name at time t (the instance plan of `handmade`)."""
  def ego_rel(dx, dy):
    return key_frame_xy([dx, dy])
  return {
      "A": (ego_rel(15 + 10 * (t - 2.0), 3.0), 2.5 + 0.1 * t),          # large yaw, moving
      "B": (ego_rel(-15 + 5 * (t - 2.0), -6.0), -2.9),                  # gap at keyframe 5
      "C": (ego_rel(20.0, 30 + 25 * (t - 2.0)), 1.0),                   # leaves, chain ends at 5
      "D": (ego_rel(5.0, -5.0), 0.0),                                   # pedestrian
      "E": (ego_rel(100.0, 0.0), 0.0),                                  # outside the region
      "F": (ego_rel(-5.0, 8.0), 0.0),                                   # police: not labelled
  }


INSTANCES = {"A": ("vehicle.car", range(0, 9)), "B": ("vehicle.truck", [0, 1, 2, 3, 4, 6, 7, 8]),
             "C": ("vehicle.bus.rigid", range(0, 6)), "D": ("human.pedestrian.adult", range(9)),
             "E": ("vehicle.car", range(9)), "F": ("vehicle.emergency.police", range(9))}
SIZE = {"A": (1.9, 4.6, 1.6), "B": (2.5, 8.0, 3.2), "C": (2.6, 12.0, 3.2), "D": (0.6, 0.6, 1.8),
        "E": (1.9, 4.6, 1.6), "F": (1.9, 4.8, 1.6)}


def write_handmade(root: str, version: str = "v1.0-handmade") -> None:
  w = nw.NuScenesWriter(root, version, token_prefix="handmade")
  log = w.add_log("n000-handmade", "singapore-onenorth", vehicle="n000")
  cs = w.add_calibrated_sensor(SENSOR_T, _quat(_rot(*SENSOR_ROT)))
  sc = w.add_scene("scene-handmade", log)
  samples = {}
  for i in range(NUM_SWEEPS_TOTAL):
    if i % KEY_EVERY == 0:
      samples[i // KEY_EVERY] = w.add_sample(sc, T0_US + i * SWEEP_US)
  poles = np.array([[*key_frame_xy(p), z] for p in POLES for z in (0.5, 1.5, 2.5)])
  for i in range(NUM_SWEEPS_TOTAL):
    t = i * SWEEP_US * 1e-6
    pts = [_world_to_sensor(poles, t), np.array([[0.3, -0.4, 0.1]])]  # a return within 1 m
    if i == (KEY - 1) * KEY_EVERY + 1:  # the oldest of keyframe KEY's 10 sweeps only
      pts.append(_world_to_sensor(np.array([[*key_frame_xy([40.5, -20.5]), 3.5]]), t))
    p, yaw = ego_pose(t)
    w.add_lidar(sc, T0_US + i * SWEEP_US, [p[0], p[1], 0.0], nw.quaternion_from_yaw(yaw), cs,
                np.concatenate(pts), sample_token=samples.get(i // KEY_EVERY)
                if i % KEY_EVERY == 0 else None)
  for name, (cat, keys) in INSTANCES.items():
    inst = w.add_instance(cat)
    for k in keys:
      xy, yaw = vehicle_states(k * 0.5)[name]
      wd, ln, ht = SIZE[name]
      w.add_annotation(samples[k], inst, [xy[0], xy[1], ht / 2], [wd, ln, ht],
                       nw.quaternion_from_yaw(yaw), num_lidar_pts=10 + k,
                       attribute_names=("vehicle.moving",) if cat.startswith("vehicle") else ())
  w.set_map("singapore-onenorth", _handmade_map())
  w.close()
