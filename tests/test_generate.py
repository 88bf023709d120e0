"""End-to-end data generation: SUMO -> scenes -> files (uses the session's tiny dataset)."""
import os

import numpy as np
import pytest

from ilvm_jax import geometry
from ilvm_jax.data import generate, loader, scenes, store


def _arrays(path):
  arrays, _ = store.read_arrays(path)
  return arrays


def test_tiny_dataset_scenes_are_valid(tiny_dataset, tiny_config):
  d = tiny_config.data
  paths = loader.list_scenes(tiny_dataset)
  assert len(paths) >= 6
  grid = geometry.BevGrid(d.length_m, d.width_m, d.cell_m)
  total_actors = 0
  for p in paths:
    scene, meta = store.read_scene(p)
    assert scene.lidar.shape[:2] == grid.shape and scene.map.shape[:2] == grid.shape
    a = scene.actors
    total_actors += a.valid.sum()
    # Every actor lies in the region at t; the ego is at the origin heading +x.
    assert grid.contains(a.xy_m).all()
    np.testing.assert_allclose(scene.ego.past_xy_m[-1], 0.0, atol=1e-4)
    np.testing.assert_allclose(scene.ego.past_yaw_rad[-1], 0.0, atol=1e-5)
    # The current position closes the past track.
    np.testing.assert_allclose(a.past_xy_m[:, -1][a.past_valid[:, -1]], a.xy_m[a.past_valid[:, -1]],
                               atol=1e-4)
    # The LiDAR sees something, and the map has drivable area around the ego.
    assert scene.lidar.sum() > 0
    assert scene.map[..., 0].sum() > 0
  assert total_actors > 0


def test_splits_by_network_are_disjoint(tiny_dataset, tiny_config):
  d = tiny_config.data
  nets = {}
  for split in ("train", "val", "test"):
    ps = loader.scenes_for_split(tiny_dataset, split, d)
    assert ps, split
    nets[split] = {store.read_meta(p)["network_id"] for p in ps}
  assert not (nets["train"] & nets["val"]) and not (nets["train"] & nets["test"])
  assert not (nets["val"] & nets["test"])


def test_same_seed_same_arrays_and_resume(tiny_dataset, tiny_config, tmp_path):
  """Re-generating network 0 gives identical files; a deleted scene is re-created."""
  d = tiny_config.data.copy_and_resolve_references()
  per = d.scenes_per_network
  out = str(tmp_path / "again")
  generate.generate_dataset(out, per, d, workers=1, progress=False)
  first = sorted(f for f in os.listdir(out) if f.endswith(".npz"))
  assert first
  for f in first:
    with open(os.path.join(out, f), "rb") as a, open(os.path.join(tiny_dataset, f), "rb") as b:
      assert a.read() == b.read(), f
  victim = os.path.join(out, first[0])
  before = _arrays(victim)
  os.remove(victim)
  generate.generate_dataset(out, per, d, workers=1, progress=False)
  after = _arrays(victim)
  assert before.keys() == after.keys()
  for k in before:
    np.testing.assert_array_equal(before[k], after[k], err_msg=k)


def test_manifest_mismatch_is_refused(tiny_dataset, tiny_config):
  d = tiny_config.data.copy_and_resolve_references()
  d.cell_m = 0.25
  with pytest.raises(ValueError, match="data.cell_m"):
    generate.generate_dataset(tiny_dataset, d.num_scenes, d, workers=1, progress=False)


def test_unknown_network_family_is_refused(tiny_config, tmp_path):
  d = tiny_config.data.copy_and_resolve_references()
  d.network = "hexagon"
  with pytest.raises(ValueError, match="data.network"):
    generate.generate_dataset(str(tmp_path), 4, d, workers=1, progress=False)


class _FakeTracks:
  """Two vehicles on a straight road, one collision step: a hand-built Tracks."""

  def __init__(self, num_steps=80):
    t = np.arange(num_steps) * 0.1
    self.time_s = t
    self.vehicle_ids = np.array(["ego", "lead"])
    self.class_id = np.array([0, 2], np.int32)
    self.length_m = np.array([4.5, 10.0], np.float32)
    self.width_m = np.array([1.8, 2.5], np.float32)
    self.height_m = np.array([1.5, 3.5], np.float32)
    xy = np.zeros((num_steps, 2, 2))
    xy[:, 0, 0] = 10.0 * t          # ego drives east at 10 m/s
    xy[:, 1, 0] = 20.0 + 5.0 * t    # a truck 20 m ahead at 5 m/s
    xy[:, :, 1] = 100.0
    self.xy_m = xy
    self.yaw_rad = np.zeros((num_steps, 2), np.float32)
    self.speed_mps = np.tile(np.array([10.0, 5.0], np.float32), (num_steps, 1))
    self.present = np.ones((num_steps, 2), bool)
    self.tls_lane_ids = np.array([], str)
    self.tls_state = np.zeros((num_steps, 0), np.uint8)
    self.collision = np.zeros(num_steps, bool)


def test_extract_actors_ego_frame_and_future(tiny_config):
  d = tiny_config.data
  tracks = _FakeTracks()
  grid = geometry.BevGrid(d.length_m, d.width_m, d.cell_m)
  window = scenes.Window(t_index=20, ego=0)
  actors, ego = scenes.extract_actors(tracks, window, d, grid, np.array([0, 7]),
                                      np.array([0, 70]))
  assert actors.valid.shape == (1,)
  assert actors.num_points_last.tolist() == [7] and actors.num_points_all.tolist() == [70]
  # At t = 2 s the truck is 20 + 10 - 20 = 10 m ahead; in the (fixed) ego frame at t its
  # waypoints advance at 5 m/s.
  np.testing.assert_allclose(actors.xy_m[0], [10.0, 0.0], atol=1e-5)
  expected = 10.0 + 5.0 * 0.5 * np.arange(1, d.num_future + 1)
  np.testing.assert_allclose(actors.future_xy_m[0, :, 0], expected, atol=1e-4)
  np.testing.assert_allclose(ego.future_xy_m[:, 0], 5.0 * np.arange(1, d.num_future + 1), atol=1e-4)
  assert actors.class_id[0] == 2 and actors.length_m[0] == 10.0


def test_windows_with_collisions_are_dropped(tiny_config):
  d = tiny_config.data
  tracks = _FakeTracks()
  rng = np.random.default_rng(0)
  clean = scenes.candidate_windows(tracks, d, rng, max_windows=100)
  assert clean
  tracks.collision[clean[0].t_index] = True
  dirty = scenes.candidate_windows(tracks, d, np.random.default_rng(0), max_windows=100)
  horizon = scenes.steps_per_waypoint(d) * d.num_future
  for w in dirty:
    assert not (w.t_index - d.num_past + 1 <= clean[0].t_index <= w.t_index + horizon)
  assert len(dirty) < len(clean)


def test_a_dead_worker_restarts_the_pool_and_the_files_are_unchanged(tiny_dataset, tiny_config,
                                                                      tmp_path, monkeypatch,
                                                                      capsys):
  """A worker that dies (BrokenProcessPool) restarts the pool with one warning; the finished
  files equal the uninterrupted dataset's; a pool that keeps dying is one clear error."""
  import concurrent.futures.process
  d = tiny_config.data.copy_and_resolve_references()
  per = d.scenes_per_network
  real = generate._run_pool
  calls = []

  def dies_once(tasks, workers, data_config, bar):
    calls.append(len(tasks))
    if len(calls) == 1:
      generate.generate_network_scenes(tasks[0])       # one network finished, then a death
      raise concurrent.futures.process.BrokenProcessPool("a worker died")
    return real(tasks, workers, data_config, bar)

  monkeypatch.setattr(generate, "_run_pool", dies_once)
  out = str(tmp_path / "restarted")
  generate.generate_dataset(out, 2 * per, d, workers=2, progress=False)
  assert len(calls) == 2
  assert "a generation worker died; restarting the pool" in capsys.readouterr().err
  names = sorted(f for f in os.listdir(out) if f.endswith(".npz"))
  assert len(names) == 2 * per
  for f in names:
    with open(os.path.join(out, f), "rb") as a, open(os.path.join(tiny_dataset, f), "rb") as b:
      assert a.read() == b.read(), f

  def always_dies(tasks, workers, data_config, bar):
    raise concurrent.futures.process.BrokenProcessPool("a worker died")

  monkeypatch.setattr(generate, "_run_pool", always_dies)
  with pytest.raises(RuntimeError, match="died 3 times"):
    generate.generate_dataset(str(tmp_path / "dead"), per, d, workers=2, progress=False)
