"""Faults and bad input, the quick kinds: bad scene files given to the stats / show command
lines (in process, `stats.main`, the same code path without an interpreter start each) and
bad benchmark flags. One clean line each, no traceback, no earlier file changed
(tests/test_faults.py has the protocol and the training, generation and checkpoint kinds).
"""
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from ilvm_jax.data import loader, stats
from tests.fault_helpers import (assert_one_line, assert_unchanged, hashes, make_one_net,
                                 rewrite, run)


@pytest.fixture(scope="module")
def one_net(tmp_path_factory):
  return make_one_net(tmp_path_factory)


# ------------------------------------------------------------------------------ scene files
# python -m ilvm_jax.data.stats on bad files: in process (stats.main), one as a subprocess.


def _stats_error(capsys, argv):
  with pytest.raises(SystemExit) as e:
    stats.main(argv)
  res = subprocess.CompletedProcess(argv, e.value.code, *capsys.readouterr())
  return res


def _stats_fails_on(capsys, d, *culprits):
  """stats on `d` ends in one error line naming every culprit; no file of `d` changed."""
  before = hashes(d)
  res = _stats_error(capsys, [d])
  assert_one_line(res, "ilvm_jax.data.stats", "error", *culprits)
  assert_unchanged(before, hashes(d))


@pytest.fixture
def scenes_copy(one_net, tmp_path):
  d = str(tmp_path / "scenes")
  shutil.copytree(one_net[0], d)
  return d, sorted(loader.list_scenes(d))


def test_stats_truncated_file(scenes_copy, capsys):
  d, paths = scenes_copy
  os.truncate(paths[1], os.path.getsize(paths[1]) // 2)
  _stats_fails_on(capsys, d, paths[1], "not a readable npz")


def test_stats_junk_file(scenes_copy, capsys):
  d, paths = scenes_copy
  with open(paths[0], "wb") as f:
    f.write(b"not a scene\n" * 50)
  _stats_fails_on(capsys, d, paths[0], "field 'file'")


def test_stats_nan_coordinate(scenes_copy, capsys):
  d, paths = scenes_copy

  def nan(a):
    a["actors.xy_m"] = a["actors.xy_m"].copy()
    a["actors.xy_m"][0, 0] = np.nan
  rewrite(paths[1], paths[1], nan)
  _stats_fails_on(capsys, d, paths[1], "actors.xy_m")


def test_stats_wrong_dtype(scenes_copy, capsys):
  d, paths = scenes_copy
  rewrite(paths[0], paths[0],
          lambda a: a.update({"actors.class_id": a["actors.class_id"].astype(np.float32)}))
  _stats_fails_on(capsys, d, paths[0], "actors.class_id", "dtype float32")


def test_stats_empty_directory(tmp_path):
  """The module entry point itself (a subprocess)."""
  (tmp_path / "notes.txt").write_text("a user's file\n")
  before = hashes(tmp_path)
  res = run(["-m", "ilvm_jax.data.stats", str(tmp_path)])
  assert_one_line(res, "ilvm_jax.data.stats", "error", str(tmp_path), "no scene files")
  assert_unchanged(before, hashes(tmp_path))


def test_stats_check_names_every_bad_file(scenes_copy, capsys):
  """--check reads every file in full: one error line per bad file, exit status 2."""
  d, paths = scenes_copy
  os.truncate(paths[0], 100)

  def nan(a):
    a["ego.past_xy_m"] = np.full_like(a["ego.past_xy_m"], np.inf)
  rewrite(paths[1], paths[1], nan)
  before = hashes(d)
  assert stats.main([d, "--check"]) == 2
  err = capsys.readouterr().err
  lines = err.strip().splitlines()
  assert len(lines) == 2 and "Traceback" not in err, err
  assert paths[0] in lines[0] and paths[1] in lines[1] and "ego.past_xy_m" in lines[1]
  assert all(line.startswith("ilvm_jax.data.stats: error: field '") for line in lines)
  assert_unchanged(before, hashes(d))


def test_show_bad_file(scenes_copy, capsys, tmp_path):
  from ilvm_jax.data import show
  d, paths = scenes_copy
  os.truncate(paths[0], 10)
  before = hashes(d)
  with pytest.raises(SystemExit) as e:
    show.main([paths[0], "--out", str(tmp_path / "s.png")])
  res = subprocess.CompletedProcess([], e.value.code, *capsys.readouterr())
  assert_one_line(res, "ilvm_jax.data.show", "error", paths[0])
  assert_unchanged(before, hashes(d))
  assert not (tmp_path / "s.png").exists()


def test_traceback_only_in_debug_mode_and_for_bugs(scenes_copy, capsys):
  """--verbosity=1 shows the project error's traceback (the exception propagates); an
  exception that is not the project's (a bug) always does."""
  from ilvm_jax import cli
  from ilvm_jax.types import ValidationError
  d, paths = scenes_copy
  os.truncate(paths[0], 10)
  with pytest.raises(ValidationError, match="not a readable npz"):
    stats.main([d, "--verbosity=1"])
  with pytest.raises(ZeroDivisionError):
    cli.run(lambda: 1 / 0)
  with pytest.raises(ValueError, match="a bug"):   # a ValueError naming no config key
    cli.run(lambda: (_ for _ in ()).throw(ValueError("a bug")))
  assert capsys.readouterr().err == ""


# ------------------------------------------------------------------------------ bench


def test_bench_unknown_benchmark_and_bad_flag():
  res = run(["-m", "ilvm_jax.bench", "no_such_bench"], timeout=120)
  assert_one_line(res, "ilvm_jax.bench", "error", "'no_such_bench'", "command line")
  res = run(["-m", "ilvm_jax.bench", "train_step", "--steps", "abc"], timeout=120)
  assert_one_line(res, "ilvm_jax.bench train_step", "error", "--steps", "'abc'")


def test_bench_missing_config_file(tmp_path):
  missing = tmp_path / "nope.py"
  res = run(["-m", "ilvm_jax.bench", "train_step", "--config", str(missing)], timeout=120)
  assert_one_line(res, "ilvm_jax.bench train_step", "error", "no such config file",
                  str(missing))
  assert not missing.exists()


def test_bench_sampling_bad_peer(tmp_path):
  """A peer interpreter that is missing, or cannot import torch, fails in one line before any
  timing; so does a missing peer script."""
  script = tmp_path / "peer.py"
  res = run(["-m", "ilvm_jax.bench", "sampling", "--peer", sys.executable, "--peer_script",
             str(script)], timeout=120)
  assert_one_line(res, "ilvm_jax.bench sampling", "error", "no peer script", "--peer_script")
  script.write_text("")
  missing = tmp_path / "no_python"
  res = run(["-m", "ilvm_jax.bench", "sampling", "--peer", str(missing), "--peer_script",
             str(script)], timeout=120)
  assert_one_line(res, "ilvm_jax.bench sampling", "error", "cannot run", "--peer")
  fake = tmp_path / "python_without_torch"
  fake.write_text("#!/bin/sh\nexec python3 -S -c 'import torch'\n")
  fake.chmod(0o755)
  res = run(["-m", "ilvm_jax.bench", "sampling", "--peer", str(fake), "--peer_script",
             str(script)], timeout=120)
  assert_one_line(res, "ilvm_jax.bench sampling", "error", "cannot import torch", "--peer")
