"""Sharded generation: 3 shards (two of them at once into one directory, one into its own)
merged are byte-identical to the unsharded session dataset; `check` names what is missing;
a shard's cleanup and lock leave the other shards alone; bad shard flags are one line."""
import hashlib
import os
import shutil
import subprocess
import sys

import pytest

from ilvm_jax import workdir_lock
from ilvm_jax.data import generate, shards

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GENERATE = [sys.executable, "-m", "ilvm_jax.data.generate"]
FLAGS = ["--config", "configs/test.py", "--network", "grid", "--seed", "0", "--num_scenes", "12"]


def _hashes(d):
  return {f: hashlib.sha256(open(os.path.join(d, f), "rb").read()).hexdigest()
          for f in sorted(os.listdir(d))}


def _run(args, **kw):
  return subprocess.run(GENERATE + args, cwd=REPO, capture_output=True, text=True,
                        timeout=300, **kw)


def _one_line(res, where):
  lines = res.stderr.strip().splitlines()
  assert res.returncode == 2 and len(lines) == 1, res.stderr[-2000:]
  assert lines[0].startswith("ilvm_jax.data.generate") and lines[0].endswith(where), lines[0]
  return lines[0]


@pytest.fixture(scope="module")
def merged(tiny_dataset, tiny_config, tmp_path_factory):
  """Shards 0 and 2 of 3 run at once into one directory (command line), shard 1 into its own
  (in process); then `merge`. Returns (shared dir, shard-1 dir, merged dir)."""
  root = tmp_path_factory.mktemp("shards")
  shared, own, out = str(root / "shared"), str(root / "own"), str(root / "merged")
  procs = [subprocess.Popen(GENERATE + FLAGS + ["--out_dir", shared, "--workers", "1",
                                                "--shard_index", str(i), "--num_shards", "3"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True) for i in (0, 2)]
  d = tiny_config.data.copy_and_resolve_references()
  generate.generate_dataset(own, d.num_scenes, d, workers=1, progress=False, shard=(1, 3))
  for p in procs:
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err[-2000:]
  res = _run(["merge", "--out_dir", out, shared, own])
  assert res.returncode == 0, res.stderr[-2000:]
  return shared, own, out


def test_union_of_three_shards_is_the_unsharded_run(merged, tiny_dataset):
  shared, own, out = merged
  assert _hashes(out) == _hashes(tiny_dataset)          # every file, the manifest included
  nets = lambda d: sorted({f[:7] for f in os.listdir(d) if f.startswith("net")})  # noqa: E731
  assert nets(shared) == ["net0000", "net0002"] and nets(own) == ["net0001"]
  for d in (shared, own):   # a shard writes the unsharded manifest and removes its lock
    assert _hashes(d)["manifest.json"] == _hashes(tiny_dataset)["manifest.json"]
    assert not [f for f in os.listdir(d) if f.startswith("LOCK")]
  res = _run(["check", "--out_dir", out, "--compare"] + FLAGS)
  assert res.returncode == 0 and '"scene_files": 12' in res.stdout, res.stderr


def test_check_names_the_unfinished_shard_and_stray_files(merged, tmp_path):
  d = str(tmp_path / "d")
  shutil.copytree(merged[2], d)
  os.remove(os.path.join(d, "net0002_scene001.npz"))
  line = _one_line(_run(["check", "--out_dir", d, "--num_shards", "3"]), d)
  assert "net0002" in line and "run shard 2 of 3 again" in line
  shutil.copy(os.path.join(merged[2], "net0002_scene001.npz"), d)
  open(os.path.join(d, "net0001_scene000.npz.tmp"), "w").close()
  _one_line(_run(["check", "--out_dir", d]), os.path.join(d, "net0001_scene000.npz.tmp"))
  os.remove(os.path.join(d, "net0001_scene000.npz.tmp"))
  with workdir_lock.WorkdirLock(d, "generating a dataset", name=shards.lock_name(1, 3)):
    line = _one_line(_run(["check", "--out_dir", d]), os.path.join(d, "LOCK.shard-1-of-3"))
    assert f"pid {os.getpid()} is still generating" in line
  line = _one_line(_run(["check", "--out_dir", d, "--compare"] + FLAGS[:-1] + ["8"]),
                   os.path.join(d, "manifest.json"))
  assert "data.num_scenes=12" in line


def test_a_shard_removes_only_its_own_partial_files(tmp_path):
  names = ["net0000_scene000.npz.tmp", "net0001_scene002.npz.tmp", "net0001.done.tmp",
           "manifest.json.tmp", "manifest.json.shard-1-of-3.tmp", "manifest.json.shard-0-of-3.tmp",
           "net0001_scene000.npz"]
  for n in names:
    open(tmp_path / n, "w").close()
  generate._remove_partial_files(str(tmp_path), (1, 3))
  assert sorted(os.listdir(tmp_path)) == sorted(
      ["net0000_scene000.npz.tmp", "manifest.json.tmp", "manifest.json.shard-0-of-3.tmp",
       "net0001_scene000.npz"])
  generate._remove_partial_files(str(tmp_path))          # unsharded: every partial file
  assert sorted(os.listdir(tmp_path)) == ["net0001_scene000.npz"]


@pytest.mark.parametrize("flags, where", [(["--shard_index", "3", "--num_shards", "3"],
                                           "flag --shard_index"),
                                          (["--shard_index", "-1", "--num_shards", "2"],
                                           "flag --shard_index"),
                                          (["--num_shards", "0"], "flag --num_shards")])
def test_bad_shard_flags_are_one_line(flags, where, tmp_path):
  line = _one_line(_run(FLAGS + ["--out_dir", str(tmp_path / "d")] + flags), where)
  assert "shard" in line
  assert not os.path.exists(tmp_path / "d")


def test_merge_refuses_shards_of_another_dataset(merged, tmp_path):
  other = str(tmp_path / "other")
  shutil.copytree(merged[1], other)
  with open(os.path.join(other, "manifest.json")) as f:
    text = f.read()
  with open(os.path.join(other, "manifest.json"), "w") as f:
    f.write(text.replace('"generate_seed": 0', '"generate_seed": 1'))
  line = _one_line(_run(["merge", "--out_dir", str(tmp_path / "m"), merged[0], other]),
                   os.path.join(other, "manifest.json"))
  assert "generate_seed" in line
