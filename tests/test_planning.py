"""Tests of the sampling-based planner and its open-loop evaluation (ilvm_jax/planning)."""
import math

import numpy as np
import pytest

from configs import test as test_config
from ilvm_jax.geometry import BevGrid
from ilvm_jax.planning import candidates as cand_lib
from ilvm_jax.planning import open_loop
from ilvm_jax.planning.planner import Forecast
from ilvm_jax.types import Actors, Ego, Scene, ValidationError

CFG = test_config.get_config()
GRID = BevGrid(CFG.data.length_m, CFG.data.width_m, CFG.data.cell_m)
LANE_M = float(CFG.planning.lane_width_m)
T = int(CFG.data.num_future)


def road_scene(ego_speed, actors=(), lanes=(1, 1), map_=None):
  """A straight road (lanes right, left of the ego's) with constant-velocity actors.

  actors: dicts x, y, yaw (default 0), speed (default 0), length (4.5), width (1.9).
  """
  n, p = len(actors), 10
  f32 = lambda a: np.asarray(a, np.float32)
  xy = f32([[a["x"], a["y"]] for a in actors]).reshape(n, 2)
  yaw = f32([a.get("yaw", 0.0) for a in actors]).reshape(n)
  speed = f32([a.get("speed", 0.0) for a in actors]).reshape(n)
  vel = np.stack([np.cos(yaw), np.sin(yaw)], -1) * speed[:, None]
  tp = (np.arange(p) - (p - 1)) * 0.1
  tf = (np.arange(T) + 1) * 0.5
  act = Actors(
      xy_m=xy, yaw_rad=yaw, length_m=f32([a.get("length", 4.5) for a in actors]).reshape(n),
      width_m=f32([a.get("width", 1.9) for a in actors]).reshape(n), speed_mps=speed,
      class_id=np.zeros(n, np.int32), track_id=np.arange(n, dtype=np.int32),
      valid=np.ones(n, bool), past_xy_m=f32(xy[:, None] + vel[:, None] * tp[None, :, None]),
      past_yaw_rad=f32(np.repeat(yaw[:, None], p, 1)), past_valid=np.ones((n, p), bool),
      future_xy_m=f32(xy[:, None] + vel[:, None] * tf[None, :, None]),
      future_yaw_rad=f32(np.repeat(yaw[:, None], T, 1)), future_valid=np.ones((n, T), bool),
      num_points_last=np.full(n, 50, np.int32), num_points_all=np.full(n, 500, np.int32))
  ego = Ego(length_m=np.float32(4.5), width_m=np.float32(1.9), speed_mps=np.float32(ego_speed),
            past_xy_m=f32(np.stack([tp * ego_speed, 0 * tp], -1)),
            past_yaw_rad=np.zeros(p, np.float32),
            future_xy_m=f32(np.stack([tf * ego_speed, 0 * tf], -1)),
            future_yaw_rad=np.zeros(T, np.float32), future_valid=np.ones(T, bool))
  if map_ is None:
    map_ = cand_lib.make_road_map(GRID, LANE_M, *lanes)
  return Scene(lidar=np.zeros(GRID.shape + (1,), np.float32), map=map_, actors=act, ego=ego)


def scene_candidates(scene):
  return cand_lib.build_candidates(scene, GRID, CFG.planning, CFG.data.future_dt_s)


def row(cand, path_id, accel):
  a = list(CFG.planning.accels_mps2).index(accel)
  return int(np.flatnonzero((cand.path_id == path_id) & (cand.profile_id == a))[0])


# --------------------------------------------------------------------------- geometry


def test_lane_following_tracks_a_curved_centerline():
  # A road bending left on a 60 m radius circle tangent to ego x at the origin.
  r = 60.0
  xy = GRID.cell_centres()
  dist = np.hypot(xy[..., 0], xy[..., 1] - r)
  m = np.zeros(GRID.shape + (16,), np.float32)
  from ilvm_jax.data.hdmap import CH
  m[..., CH["drivable"]] = np.abs(dist - r) < 1.6 * 3
  m[..., CH["centerline"]] = np.abs(dist - r) <= GRID.cell_m / 2 + 1e-6
  cand = scene_candidates(road_scene(8.0, map_=m))
  k = row(cand, 0, 0.0)
  err = np.abs(np.hypot(cand.xy_m[k, :, 0], cand.xy_m[k, :, 1] - r) - r)
  assert cand.progress_m[k, -1] > 35.0
  assert err.max() < 0.6, err.max()
  straight = np.abs(np.hypot(cand.progress_m[k], -r) - r)  # a straight line's distance
  assert straight[-1] > 8.0  # the curve is real: ignoring it would be far off
  # Lane changes end one lane width to each side of the followed lane.
  for pid, sign in ((1, 1.0), (2, -1.0)):
    kk = row(cand, pid, 0.0)
    d_end = np.hypot(cand.xy_m[kk, -1, 0], cand.xy_m[kk, -1, 1] - r) - r
    assert abs(d_end - (-sign * LANE_M)) < 0.7, (pid, d_end)


def test_candidate_set_size_and_speed_profiles():
  cand = scene_candidates(road_scene(10.0))
  pc = CFG.planning
  m = 3 + 2 * len(pc.turn_start_m) * len(pc.turn_radii_m)
  assert cand.num_candidates == m * len(pc.accels_mps2)
  tf = int(round(pc.horizon_s / (CFG.data.future_dt_s / pc.fine_steps_per_waypoint)))
  assert cand.xy_m.shape == (cand.num_candidates, tf, 2)
  wp, wyaw = cand.waypoints()
  assert wp.shape == (cand.num_candidates, T, 2) and wyaw.shape == (cand.num_candidates, T)
  assert (cand.speed_mps >= 0).all() and (cand.speed_mps <= pc.max_speed_mps + 1e-3).all()
  hard, cruise = row(cand, 0, -3.0), row(cand, 0, 0.0)
  assert cand.progress_m[hard, -1] < 25.0 < cand.progress_m[cruise, -1]
  np.testing.assert_allclose(cand.progress_m[cruise, -1], 50.0, atol=0.5)
  # Lateral acceleration only where the path bends.
  assert np.abs(cand.lat_accel_mps2[cruise]).max() < 0.05
  assert np.abs(cand.lat_accel_mps2[row(cand, 1, 0.0)]).max() > 1.0


# --------------------------------------------------------------------------- costs


def _static_forecast(scene, num_s=1, noise_m=0.0, seed=0):
  fc = open_loop.reference_forecast(scene, "no_forecast", CFG.data)
  rng = np.random.default_rng(seed)
  traj = np.repeat(fc.traj_m, num_s, 0) + rng.normal(0, noise_m, (num_s,) + fc.traj_m.shape[1:])
  return Forecast(traj_m=traj, valid=fc.valid, xy_m=fc.xy_m, yaw_rad=fc.yaw_rad,
                  length_m=fc.length_m, width_m=fc.width_m)


def test_driving_through_a_stationary_actor_collides_and_stopping_behind_does_not():
  scene = road_scene(10.0, [dict(x=30.0, y=0.0)])
  fc = _static_forecast(scene, num_s=4)
  p = open_loop.plan_scene(scene, fc, None, CFG)
  cand, c = p.candidates, p.costs["collision"]
  through, behind = row(cand, 0, 0.0), row(cand, 0, -3.0)
  assert cand.progress_m[through, -1] > 30.0 + 4.5  # passes the actor's position
  assert c[through] == 1.0
  assert cand.progress_m[behind, -1] < 30.0 - 4.5  # stops short of it
  assert c[behind] == 0.0
  # Changing into the free left lane passes it without a collision.
  assert c[row(cand, 1, 0.0)] == 0.0
  # The planner picks a collision-free candidate.
  assert c[p.index] == 0.0
  assert p.costs["proximity"][through] > p.costs["proximity"][behind]


def test_expected_collision_is_the_fraction_of_colliding_samples():
  scene = road_scene(10.0, [dict(x=30.0, y=0.0)])
  fc = _static_forecast(scene, num_s=4)
  traj = fc.traj_m.copy()
  traj[1:, 0, :, 1] = 2 * LANE_M  # 3 of 4 samples put the actor two lanes to the left
  fc = Forecast(traj_m=traj, valid=fc.valid, xy_m=fc.xy_m, yaw_rad=fc.yaw_rad,
                length_m=fc.length_m, width_m=fc.width_m)
  p = open_loop.plan_scene(scene, fc, None, CFG)
  assert p.costs["collision"][row(p.candidates, 0, 0.0)] == pytest.approx(0.25)
  # An invalid actor is never an obstacle.
  p2 = open_loop.plan_scene(scene, fc.traj_m, np.zeros(1, bool), CFG)
  assert (p2.costs["collision"] == 0).all()


def test_costs_are_invariant_to_sample_order():
  scene = road_scene(9.0, [dict(x=25.0, y=0.0, speed=3.0), dict(x=15.0, y=LANE_M, speed=8.0),
                           dict(x=60.0, y=-LANE_M, yaw=math.pi, speed=8.0)])
  cv = open_loop.reference_forecast(scene, "constant_velocity", CFG.data)
  rng = np.random.default_rng(3)
  traj = cv.traj_m + np.cumsum(rng.normal(0, 0.8, (8,) + cv.traj_m.shape[1:]), 2)
  fc = Forecast(traj_m=traj, valid=cv.valid, xy_m=cv.xy_m, yaw_rad=cv.yaw_rad,
                length_m=cv.length_m, width_m=cv.width_m)
  perm = rng.permutation(8)
  fc_p = Forecast(traj_m=traj[perm], valid=cv.valid, xy_m=cv.xy_m, yaw_rad=cv.yaw_rad,
                  length_m=cv.length_m, width_m=cv.width_m)
  a = open_loop.plan_scene(scene, fc, None, CFG)
  b = open_loop.plan_scene(scene, fc_p, None, CFG)
  assert 0 < a.costs["collision"].mean() < 1  # some but not all samples collide
  for k in a.costs:
    np.testing.assert_allclose(a.costs[k], b.costs[k], rtol=1e-5, atol=1e-5, err_msg=k)
  assert a.index == b.index
  # ... but not to the content of the samples.
  traj2 = traj.copy()
  traj2[:, 0] = traj2[:, 0, :1]  # the slow actor ahead stops
  c = open_loop.plan_scene(scene, Forecast(traj_m=traj2, valid=cv.valid, xy_m=cv.xy_m,
                                           yaw_rad=cv.yaw_rad, length_m=cv.length_m,
                                           width_m=cv.width_m), None, CFG)
  assert not np.allclose(a.costs["collision"], c.costs["collision"])


def test_off_road_and_red_light_costs():
  scene = road_scene(8.0, lanes=(0, 0))  # a single lane: lane changes leave the road
  p = open_loop.plan_scene(scene, _static_forecast(road_scene(8.0, [dict(x=-60.0, y=30.0)])),
                           None, CFG)
  d = p.costs["drivable"]
  assert d[row(p.candidates, 0, 0.0)] == 0.0
  assert d[row(p.candidates, 1, 0.0)] > 0.2 and d[row(p.candidates, 2, 0.0)] > 0.2
  assert p.candidates.path_id[p.index] == 0
  # Red light: the ego on a red lane 20 m before an intersection.
  from ilvm_jax.data.hdmap import CH
  m = cand_lib.make_road_map(GRID, LANE_M, 1, 1)
  x = GRID.cell_centres()[..., 0]
  m[..., CH["intersection"]] = (x > 20) & (x < 35)
  m[..., CH["tl_red"]] = (x < 20) & (m[..., CH["drivable"]] > 0)
  red = road_scene(8.0, map_=m)
  empty = _static_forecast(road_scene(8.0, [dict(x=-60.0, y=30.0)]))
  p = open_loop.plan_scene(red, empty, None, CFG)
  assert p.costs["red_light"][p.index] == 0.0
  assert p.costs["red_light"][row(p.candidates, 0, 0.0)] == 1.0
  assert p.candidates.xy_m[p.index, :, 0].max() < 20.0  # stops before the intersection


# --------------------------------------------------------------------------- planning


def _blocked_scenes():
  """Hand-built scenes where the ego lane is blocked but some candidate is free."""
  return [
      # Stationary car ahead; the left lane is occupied alongside: brake or go right.
      road_scene(10.0, [dict(x=28.0, y=0.0), dict(x=2.0, y=LANE_M, speed=10.0),
                        dict(x=12.0, y=LANE_M, speed=10.0)]),
      # Slow car ahead, oncoming traffic on the left lane, right lane free.
      road_scene(12.0, [dict(x=20.0, y=0.0, speed=2.0),
                        dict(x=50.0, y=LANE_M, yaw=math.pi, speed=10.0)]),
      # Car cutting across the ego lane from the right.
      road_scene(10.0, [dict(x=30.0, y=-LANE_M - 5.0, yaw=math.pi / 2, speed=3.0)]),
  ]


def test_oracle_planner_never_collides_when_a_free_path_exists():
  pc = CFG.planning
  collided_somewhere = False
  scenes = _blocked_scenes()
  for scene in scenes:
    fc = open_loop.reference_forecast(scene, "oracle", CFG.data)
    p = open_loop.plan_scene(scene, fc, None, CFG)
    free = ~open_loop.candidate_collisions(scene, p.candidates, pc)  # the evaluation's metric
    assert free.any()
    collided_somewhere |= not free.all()
    assert open_loop.scene_metrics(scene, p, pc)["collision"] is False
    assert free[p.index]
  assert collided_somewhere  # the scenes are not trivially free
  m = open_loop.evaluate_planner(scenes, "oracle", CFG)
  assert m["collision_rate_pct"] == 0.0 and m["num_scenes"] == len(scenes)
  # Ignoring the actors (they are static in no_forecast) collides in the crossing scene.
  m_nf = open_loop.evaluate_planner(scenes, "no_forecast", CFG)
  assert m_nf["collision_rate_pct"] > 0.0


def test_bad_inputs_raise_clear_errors():
  scene = road_scene(10.0, [dict(x=30.0, y=0.0)])
  with pytest.raises(ValidationError, match="map"):
    open_loop.plan_scene(scene.replace(map=scene.map[..., :3]), np.zeros((2, 1, T, 2)), None, CFG)
  with pytest.raises(ValidationError, match="forecast"):
    open_loop.plan_scene(scene, np.zeros((2, 0, T, 2)), None, CFG)
  with pytest.raises(ValidationError, match="valid"):
    open_loop.plan_scene(scene, np.zeros((2, 3, T, 2)), np.ones(3, bool), CFG)
  # Samples padded beyond the scene's actors are accepted; the padding is ignored.
  fc = _static_forecast(scene)
  padded = np.concatenate([fc.traj_m, np.zeros((1, 2, T, 2))], 1)
  a = open_loop.plan_scene(scene, padded, None, CFG)
  b = open_loop.plan_scene(scene, fc, None, CFG)
  np.testing.assert_allclose(a.costs["total"], b.costs["total"], rtol=1e-6)
  with pytest.raises(ValidationError, match="planning"):
    open_loop.plan_scene(scene, np.zeros((2, 1, T, 2)), None, CFG.data)


def test_evaluate_planner_on_the_tiny_sumo_dataset(tiny_dataset):
  from ilvm_jax.data import loader
  paths = loader.list_scenes(tiny_dataset)[:6]
  rows = {name: open_loop.evaluate_planner(paths, name, CFG, return_per_scene=True)
          for name in ("oracle", "constant_velocity")}
  for m in rows.values():
    assert m["num_scenes"] == len(paths)
    assert all(np.isfinite(m[k]) for k in open_loop.METRIC_KEYS)
    assert 0.0 <= m["collision_rate_pct"] <= 100.0 and m["progress_5s_m"] >= 0.0
  # With the ground-truth future, the planner collides only where every candidate does.
  for r in rows["oracle"]["per_scene"]:
    assert not (r["collision"] and r["free_path"])
  table = open_loop.planning_table(rows)
  assert "| oracle |" in table and "Progress" in table and len(table.splitlines()) == 4
