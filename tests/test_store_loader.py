"""Scene file format, validation, loader, splits, dataset determinism, stats and show."""
import json
import os
import subprocess
import sys

import jax
import ml_collections
import numpy as np
import pytest

from ilvm_jax.data import loader, show, stats, store, store_format
from ilvm_jax.data.synthetic import make_synthetic_meta, make_synthetic_scene
from ilvm_jax.types import ValidationError

GRID = (32, 16)


def _scene(seed=0, n=5, **kw):
  return make_synthetic_scene(np.random.default_rng(seed), n, GRID, **kw)


def _write(path, seed=0, n=5, network_id=0, scene_index=0, **meta_kw):
  scene = _scene(seed, n)
  meta = make_synthetic_meta(scene, network_id=network_id, scene_index=scene_index,
                             seed=seed, **meta_kw)
  store.write_scene(str(path), scene, meta)
  return scene, meta


def _data_config(**kw):
  c = ml_collections.ConfigDict(dict(max_actors=8, num_past=10, num_future=10,
                                     val_fraction=0.2, test_fraction=0.2,
                                     length_m=32.0, width_m=16.0, cell_m=1.0))
  c.update(kw)
  return c


def _tree_equal(a, b):
  la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
  return len(la) == len(lb) and all(
      x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y)
      for x, y in zip(map(np.asarray, la), map(np.asarray, lb)))


# ---------------------------------------------------------------------------- store


def test_round_trip(tmp_path):
  path = tmp_path / "a.npz"
  scene, meta = _write(path, n=6, extra_key=[1, 2])
  got, got_meta = store.read_scene(str(path))
  assert np.array_equal(got.lidar, scene.lidar) and got.lidar.dtype == np.float32
  assert got.lidar.sum() > 0
  assert got.map.dtype == np.float32
  np.testing.assert_allclose(got.map, scene.map, atol=0.5 / 255 + 1e-7)
  assert not np.array_equal(got.map, np.round(scene.map))  # continuous channel survived
  assert _tree_equal(got.actors, scene.actors)
  assert _tree_equal(got.ego, scene.ego)
  for k, v in meta.items():
    assert got_meta[k] == v
  assert got_meta["format_version"] == store_format.FORMAT_VERSION
  assert got_meta["num_actors"] == 6 and got_meta["num_map_channels"] == 3
  assert store.read_meta(str(path)) == got_meta


def test_sparse_input_and_byte_identical(tmp_path):
  scene, meta = _scene(1), make_synthetic_meta(_scene(1))
  store.write_scene(str(tmp_path / "dense.npz"), scene, meta)
  store.write_scene(str(tmp_path / "dense2.npz"), _scene(1), dict(meta))
  idx = np.argwhere(scene.lidar > 0)[::-1]  # any order, sparse input
  store.write_scene(str(tmp_path / "sparse.npz"), scene.replace(lidar=None), meta,
                    lidar_indices=idx)
  raw = [open(tmp_path / f, "rb").read() for f in ("dense.npz", "dense2.npz", "sparse.npz")]
  assert raw[0] == raw[1] == raw[2]
  z = np.load(tmp_path / "sparse.npz")
  assert z["lidar_indices"].dtype == np.int16 and z["lidar_indices"].shape[1] == 3
  assert z["map_u8"].dtype == np.uint8
  with pytest.raises(ValidationError, match="lidar_indices"):
    store.write_scene(str(tmp_path / "bad.npz"), scene, meta, lidar_indices=idx + 100)


def test_padded_actors_dropped_on_write(tmp_path):
  scene = _scene(2, n=3)
  padded = loader.pad_actors(scene, 7)
  store.write_scene(str(tmp_path / "p.npz"), padded, make_synthetic_meta(scene))
  got, meta = store.read_scene(str(tmp_path / "p.npz"))
  assert meta["num_actors"] == 3 and _tree_equal(got.actors, scene.actors)


def test_zero_actors(tmp_path):
  path = tmp_path / "empty.npz"
  scene, _ = _write(path, n=0)
  got, meta = store.read_scene(str(path))
  assert got.actors.xy_m.shape == (0, 2) and got.actors.past_xy_m.shape == (0, 10, 2)
  assert meta["num_actors"] == 0
  padded = loader.pad_actors(got, 4)
  assert padded.actors.xy_m.shape == (4, 2) and not padded.actors.valid.any()
  assert (padded.actors.track_id == -1).all()


def test_atomic_write(tmp_path, monkeypatch):
  path = tmp_path / "a.npz"
  old_scene, _ = _write(path, seed=0)
  before = open(path, "rb").read()
  calls = []

  def flaky(zf, key, arr, _orig=store._write_member):
    calls.append(key)
    if key == "actors.xy_m":  # dies mid-way, after several members were written
      assert os.path.exists(str(path) + ".tmp") or os.path.exists(tmp_path / "new.npz.tmp")
      raise RuntimeError("disk died")
    _orig(zf, key, arr)

  monkeypatch.setattr(store, "_write_member", flaky)
  with pytest.raises(RuntimeError, match="disk died"):
    _write(path, seed=1)
  with pytest.raises(RuntimeError, match="disk died"):
    _write(tmp_path / "new.npz", seed=1)
  assert len(calls) > 4
  monkeypatch.undo()
  assert open(path, "rb").read() == before  # old file untouched
  assert not (tmp_path / "new.npz").exists()
  assert not any(f.endswith(".tmp") for f in os.listdir(tmp_path))
  # A leftover temp file (crash before cleanup) is ignored by list_scenes.
  (tmp_path / "b.npz.tmp").write_bytes(before[: len(before) // 2])
  assert loader.list_scenes(str(tmp_path)) == [str(path)]


def _rewrite(src, dst, change):
  with np.load(src) as z:
    d = {k: z[k] for k in z.files}
  change(d)
  np.savez_compressed(dst, **d)


def _set(key, fn):
  def change(d):
    d[key] = fn(d[key])
  return change


def _meta(fn):
  def change(d):
    m = json.loads(str(d["meta"][()]))
    fn(m)
    d["meta"] = np.asarray(json.dumps(m))
  return change


def _nan_first(a):
  a = a.copy()
  a.reshape(-1)[0] = np.nan
  return a


BAD_CASES = {
    "missing_key": ("actors.xy_m", lambda d: d.pop("actors.xy_m")),
    "wrong_dtype": ("actors.class_id", _set("actors.class_id", lambda a: a.astype(np.float32))),
    "wrong_dtype_map": ("map_u8", _set("map_u8", lambda a: a.astype(np.float32))),
    "wrong_shape": ("actors.past_xy_m", _set("actors.past_xy_m", lambda a: a[..., :1])),
    "wrong_shape_ego": ("ego.future_valid", _set("ego.future_valid", lambda a: a[:-1])),
    "nan_xy": ("actors.xy_m", _set("actors.xy_m", _nan_first)),
    "nan_future": ("actors.future_xy_m", _set("actors.future_xy_m", lambda a: np.full_like(a, np.nan))),
    "nan_ego": ("ego.past_xy_m", _set("ego.past_xy_m", _nan_first)),
    "index_range": ("lidar_indices", _set("lidar_indices", lambda a: a + 1000)),
    "bad_class": ("actors.class_id", _set("actors.class_id", lambda a: a + 10)),
    "version": ("format_version", _meta(lambda m: m.update(format_version=1))),
    "meta_missing": ("meta.network_id", _meta(lambda m: m.pop("network_id"))),
    "meta_grid": ("lidar_shape", _meta(lambda m: m["grid"].update(cell_m=0.5))),
    "meta_json": ("meta", lambda d: d.update(meta=np.asarray("{not json"))),
}


@pytest.fixture(scope="module")
def good_file(tmp_path_factory):
  path = tmp_path_factory.mktemp("good") / "good.npz"
  _write(path, n=4)
  return str(path)


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_names_file_and_field(tmp_path, good_file, case):
  field, change = BAD_CASES[case]
  bad = str(tmp_path / f"{case}.npz")
  _rewrite(good_file, bad, change)
  with pytest.raises(ValidationError) as e:
    store.read_scene(bad)
  msg = str(e.value)
  assert bad in msg and field in msg, msg
  assert e.value.__cause__ is None


@pytest.mark.parametrize("how", ["truncated", "corrupt", "garbage", "missing"])
def test_damaged_file(tmp_path, good_file, how):
  raw = open(good_file, "rb").read()
  bad = str(tmp_path / f"{how}.npz")
  if how == "truncated":
    open(bad, "wb").write(raw[: len(raw) // 2])
  elif how == "corrupt":  # flip bytes inside the compressed payload, keep the directory
    b = bytearray(raw)
    for k in range(200, len(raw) // 2, 97):
      b[k] ^= 0xFF
    open(bad, "wb").write(bytes(b))
  elif how == "garbage":
    open(bad, "wb").write(b"hello world" * 10)
  with pytest.raises(ValidationError) as e:
    store.read_scene(bad)
  assert bad in str(e.value) and "field '" in str(e.value), str(e.value)


# ---------------------------------------------------------------------------- loader


def test_list_scenes_errors(tmp_path):
  with pytest.raises(ValidationError, match="nope"):
    loader.list_scenes(str(tmp_path / "nope"))
  (tmp_path / "x.npz.tmp").write_bytes(b"")
  with pytest.raises(ValidationError, match=str(tmp_path)):
    loader.list_scenes(str(tmp_path))


def test_pad_actors_and_budget():
  scene = _scene(3, n=5)
  p = loader.pad_actors(scene, 8)
  assert p.actors.valid.sum() == 5 and p.actors.xy_m.shape == (8, 2)
  assert np.array_equal(p.actors.xy_m[:5], scene.actors.xy_m)
  assert (p.actors.xy_m[5:] == 0).all() and (p.actors.track_id[5:] == -1).all()
  assert not p.actors.past_valid[5:].any() and not p.actors.future_valid[5:].any()
  p.validate()
  assert _tree_equal(loader.pad_actors(p, 5).actors, scene.actors)  # compacts back
  with pytest.raises(ValidationError) as e:
    loader.pad_actors(scene, 3, source="f.npz")
  assert "f.npz" in str(e.value) and "data.max_actors" in str(e.value)


def test_stack_scenes():
  scenes = [loader.pad_actors(_scene(s, n=s), 6) for s in range(3)]
  b = loader.stack_scenes(scenes)
  assert b.lidar.shape == (3,) + GRID + (4,) and b.actors.past_xy_m.shape == (3, 6, 10, 2)
  assert np.array_equal(b.actors.valid.sum(-1), [0, 1, 2])
  with pytest.raises(ValueError, match="pad"):
    loader.stack_scenes([_scene(0, 1), _scene(0, 2)])


def test_split_networks():
  ids = [7, 3, 3, 9, 1, 5, 7, 2, 8, 4, 6, 0]
  s = loader.split_networks(ids, 0.2, 0.2)
  assert s == loader.split_networks(list(reversed(ids)), 0.2, 0.2)
  assert set().union(*s.values()) == set(ids)
  assert not (s["train"] & s["val"] or s["train"] & s["test"] or s["val"] & s["test"])
  assert len(s["val"]) == 2 and len(s["test"]) == 2
  three = loader.split_networks([10, 11, 12], 0.1, 0.1)
  assert all(len(v) == 1 for v in three.values())
  one = loader.split_networks([4], 0.1, 0.1)
  assert one["train"] == {4}
  with pytest.raises(ValidationError, match="data.val_fraction"):
    loader.split_networks(ids, 0.6, 0.5)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
  d = tmp_path_factory.mktemp("scenes")
  for k in range(8):
    _write(d / f"scene_{k:03d}.npz", seed=k, n=k % 4, network_id=k // 2, scene_index=k)
  return str(d)


def test_scenes_for_split(data_dir):
  c = _data_config(val_fraction=0.25, test_fraction=0.25)
  parts = {s: loader.scenes_for_split(data_dir, s, c) for s in loader.SPLITS}
  assert sorted(sum(parts.values(), [])) == loader.list_scenes(data_dir)
  nets = {s: {store.read_meta(p)["network_id"] for p in ps} for s, ps in parts.items()}
  assert all(nets.values())
  assert not (nets["train"] & nets["val"] or nets["train"] & nets["test"]
              or nets["val"] & nets["test"])
  assert parts == {s: loader.scenes_for_split(data_dir, s, c) for s in loader.SPLITS}


def test_dataset_deterministic(data_dir):
  paths = loader.list_scenes(data_dir)
  c = _data_config()
  a = loader.SceneDataset(paths, c, batch_size=3, seed=5)
  b = loader.SceneDataset(paths, c, batch_size=3, seed=5, cache_bytes=0)
  for step in (0, 1, 2, 7, 3):
    assert _tree_equal(a.batch(step), b.batch(step))
  batch = a.batch(4)
  assert batch.lidar.shape == (3,) + GRID + (4,) and batch.actors.xy_m.shape == (3, 8, 2)
  # Every epoch visits every scene exactly once (24 samples = 3 epochs of 8).
  seen = [i for step in range(8) for i in a.indices(step)]
  for e in range(3):
    assert sorted(seen[8 * e:8 * e + 8]) == list(range(8))
  assert seen[:8] != seen[8:16]  # a fresh permutation each epoch
  assert a.indices(1) != loader.SceneDataset(paths, c, 3, seed=6).indices(1)
  # Resuming from a step gives the same stream.
  it = a.iterate(start_step=5)
  for step in (5, 6):
    assert _tree_equal(next(it), b.batch(step))
  unshuffled = loader.SceneDataset(paths, c, 4, seed=0, shuffle=False)
  assert unshuffled.indices(1) == [4, 5, 6, 7]


def test_dataset_validates(data_dir, tmp_path):
  paths = loader.list_scenes(data_dir)
  with pytest.raises(ValidationError) as e:
    loader.SceneDataset(paths, _data_config(max_actors=2), 8, 0).batch(0)
  assert "data.max_actors" in str(e.value) and data_dir in str(e.value)
  with pytest.raises(ValidationError, match="data.cell_m"):
    loader.SceneDataset(paths, _data_config(cell_m=0.5), 1, 0).batch(0)
  bad = str(tmp_path / "bad.npz")
  _rewrite(paths[3], bad, _set("actors.xy_m", lambda a: np.full_like(a, np.nan)))
  with pytest.raises(ValidationError) as e:
    loader.SceneDataset([bad], _data_config(), 1, 0).batch(0)
  assert bad in str(e.value) and "actors.xy_m" in str(e.value)


# ---------------------------------------------------------------------------- stats / show


def _two_actor_dir(d, offset_m):
  scene = _scene(0, n=2)
  a = scene.actors
  xy = np.stack([a.xy_m[0], a.xy_m[0] + np.float32([0.0, offset_m])])
  fut = np.stack([a.future_xy_m[0], a.future_xy_m[0] + np.float32([0.0, offset_m])])
  one = lambda x: np.stack([x[0], x[0]])
  actors = a.replace(xy_m=xy, future_xy_m=fut, yaw_rad=one(a.yaw_rad),
                     length_m=one(a.length_m), width_m=one(a.width_m),
                     future_yaw_rad=one(a.future_yaw_rad),
                     future_valid=np.ones_like(a.future_valid))
  scene = scene.replace(actors=actors)
  os.makedirs(d, exist_ok=True)
  store.write_scene(os.path.join(d, "s.npz"), scene, make_synthetic_meta(scene))
  return d


def test_stats_overlap(tmp_path, capsys):
  far = _two_actor_dir(str(tmp_path / "far"), 50.0)
  same = _two_actor_dir(str(tmp_path / "same"), 0.0)
  assert stats.dataset_stats(far)["gt_overlap_rate"] == 0.0
  s = stats.dataset_stats(same)
  assert s["gt_overlap_rate"] == 1.0 and s["gt_valid_waypoints"] == 20
  # Touching side by side (gap 0.05 m) does not count, a 0.5 m overlap does.
  w = float(_scene(0, 2).actors.width_m[0])
  near = stats.dataset_stats(_two_actor_dir(str(tmp_path / "near"), w + 0.05))
  half = stats.dataset_stats(_two_actor_dir(str(tmp_path / "half"), w - 0.5))
  assert near["gt_overlap_rate"] == 0.0 and half["gt_overlap_rate"] == 1.0


def test_stats_cli(data_dir, capsys):
  assert stats.main([data_dir, "--json"]) == 0
  out = capsys.readouterr().out.strip().splitlines()
  s = json.loads(out[-1])
  assert len(out) > 3
  assert s["num_scenes"] == 8 and s["num_networks"] == 4
  assert s["mean_actors"] == pytest.approx(np.mean([k % 4 for k in range(8)]))
  assert s["p10_actors"] <= s["mean_actors"] <= s["p90_actors"]
  assert sum(s["class_histogram"].values()) == sum(k % 4 for k in range(8))
  assert 0 < s["moving_fraction"] <= 1 and 0 < s["mean_lidar_occupancy"] < 1
  assert s["gt_overlap_rate"] == 0.0  # synthetic lanes never collide


def test_stats_module_entry_point(data_dir):
  r = subprocess.run([sys.executable, "-m", "ilvm_jax.data.stats", data_dir, "--json"],
                     capture_output=True, text=True, timeout=120)
  assert r.returncode == 0, r.stderr
  assert json.loads(r.stdout.strip().splitlines()[-1])["num_scenes"] == 8


def test_show_writes_png(tmp_path):
  path = tmp_path / "s.npz"
  _write(path, n=4)
  out = str(tmp_path / "s.png")
  assert show.main([str(path), "--out", out]) == 0
  raw = open(out, "rb").read()
  assert raw[:8] == b"\x89PNG\r\n\x1a\n" and len(raw) > 10_000
