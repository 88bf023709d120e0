"""Faults and bad input: one clean line each, and no earlier file changed.

One test per kind. Each runs the command a user runs (a subprocess, so the exit status and
stderr are what a user sees; the stats file kinds call `stats.main` in this process, the
same code path without an interpreter start each) and asserts:

* the exit status (2 for an error, 0 for a fault the command recovers from);
* stderr holds ONE line of the project's form, `PROG: error: <what>, <where>` (or
  `PROG: warning: ...` for a recovery) naming the culprit, and no traceback;
* no file that existed before changed (sha256 of every file before and after; a recovery
  may add files, and a checkpoint moved aside keeps its bytes).

Training kinds use the synthetic 32 m x 16 m grid of tests/test_train.py (same config
values, so the persistent compilation cache is shared with it) on one network: no val
split, so a run is init + 4 steps + 2 saves. The two long scenarios (SIGKILL during a
checkpoint save, then the restart; SIGKILL during generation, then the rerun) run in
threads from the start of the module (`background`) while the quick kinds are tested.
"""
import concurrent.futures
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ilvm_jax.data import loader, stats, store, synthetic
from tests.helpers import JAX_CACHE

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = JAX_CACHE
TRAIN = dict(num_steps=4, checkpoint_every=2, log_every=2, keep_checkpoints=3,
             val_eval_every=0)


# ------------------------------------------------------------------------------ helpers


def hashes(root) -> dict:
  """{relative path: sha256} of every file under `root` (a file: just that one)."""
  root = str(root)
  if os.path.isfile(root):
    return {"": hashlib.sha256(open(root, "rb").read()).hexdigest()}
  out = {}
  for d, _, files in os.walk(root):
    for f in files:
      p = os.path.join(d, f)
      with open(p, "rb") as fh:
        out[os.path.relpath(p, root)] = hashlib.sha256(fh.read()).hexdigest()
  return out


def assert_unchanged(before: dict, after: dict) -> None:
  """Every file of `before` is in `after` with the same bytes (new files allowed)."""
  changed = sorted(k for k in before if after.get(k) != before[k])
  assert not changed, f"files changed or removed: {changed[:5]}"


def env(**extra):
  e = dict(os.environ, JAX_PLATFORMS="cpu", JAX_THREEFRY_PARTITIONABLE="0")
  e["PYTHONPATH"] = REPO + os.pathsep + e.get("PYTHONPATH", "")
  e.update(extra)
  return e


def run(args, timeout=180):
  """Runs `python ARGS...` in the repository root; the CompletedProcess (text)."""
  return subprocess.run([sys.executable, *args], cwd=REPO, env=env(), capture_output=True,
                        text=True, timeout=timeout)


def _lines(text, kind):
  return [line for line in text.splitlines() if f": {kind}: " in line]


def assert_one_line(res, prog, kind, *culprits, status=None):
  """Exit status, exactly one `PROG: kind: ...` line on stderr naming every culprit, no
  traceback anywhere; for an error, nothing else on stderr either."""
  status = (2 if kind == "error" else 0) if status is None else status
  out = res.stdout + res.stderr
  assert res.returncode == status, out[-3000:]
  assert "Traceback" not in out, out[-3000:]
  lines = _lines(res.stderr, kind)
  assert len(lines) == 1, res.stderr[-3000:]
  line = lines[0]
  assert line.startswith(f"{prog}: {kind}: "), line
  for c in culprits:
    assert str(c) in line, (c, line)
  if kind == "error":
    assert res.stderr.strip() == line, res.stderr[-3000:]
  return line


def write_config(path, data_dir, **train):
  """A configs/-style file: configs/test.py on the synthetic grid of tests/test_train.py."""
  body = [f"c.data.data_dir = {data_dir!r}",
          "c.data.length_m, c.data.width_m, c.data.cell_m = 32.0, 16.0, 1.0",
          "c.data.height_m, c.data.height_bin_m, c.data.lidar.num_sweeps = 2.0, 1.0, 2",
          "c.data.max_actors = 8",
          f"c.train.compilation_cache_dir = {CACHE!r}"]
  body += [f"c.train.{k} = {v!r}" for k, v in train.items()]
  with open(path, "w") as f:
    f.write("from configs import test\n\n\ndef get_config():\n  c = test.get_config()\n"
            + "".join(f"  {line}\n" for line in body) + "  return c\n")
  return str(path)


def write_synthetic(d, networks, per_network=2, seed=0):
  os.makedirs(d, exist_ok=True)
  rng = np.random.default_rng(seed)
  for net in range(networks):
    for k in range(per_network):
      scene = synthetic.make_synthetic_scene(rng, int(rng.integers(1, 6)), (32, 16),
                                             num_map_channels=13)
      meta = synthetic.make_synthetic_meta(scene, network_id=net, scene_index=k)
      store.write_scene(os.path.join(d, f"net{net}_scene{k}.npz"), scene, meta)
  return str(d)


def rewrite(src, dst, change):
  """Copies scene file `src` to `dst` with `change(arrays)` applied (no validation)."""
  with np.load(src, allow_pickle=False) as z:
    arrays = {k: z[k] for k in z.files}
  change(arrays)
  np.savez_compressed(dst, **arrays)
  os.replace(dst if dst.endswith(".npz") else dst + ".npz", dst)


def truncate_files(root, fraction=0.5):
  for d, _, files in os.walk(root):
    for f in files:
      p = os.path.join(d, f)
      os.truncate(p, int(os.path.getsize(p) * fraction))


# ------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def one_net(tmp_path_factory):
  """Synthetic scenes of one network (train split only) and a training config file."""
  root = tmp_path_factory.mktemp("faults_one_net")
  data = write_synthetic(str(root / "data"), networks=1)
  return data, write_config(root / "cfg.py", data, **TRAIN)


@pytest.fixture(scope="module")
def three_nets(tmp_path_factory):
  """Synthetic scenes of three networks (train, val and test splits) and a config file."""
  root = tmp_path_factory.mktemp("faults_three_nets")
  data = write_synthetic(str(root / "data"), networks=3, seed=1)
  return data, write_config(root / "cfg.py", data, **TRAIN)


def _kill_during_save(cfg, workdir):
  """train.py SIGKILLed during its step-4 checkpoint save (a random moment in it), then the
  same command again; what the kill-during-save and stale-lock tests check."""
  cmd = [sys.executable, "train.py", f"--config={cfg}", f"--workdir={workdir}"]
  proc = subprocess.Popen(cmd, cwd=REPO, env=env(), stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT)
  ckpt, owner = os.path.join(workdir, "checkpoints"), None
  deadline = time.time() + 300
  while proc.poll() is None and time.time() < deadline:
    if owner is None and os.path.exists(os.path.join(workdir, "LOCK")):
      lock = open(os.path.join(workdir, "LOCK")).read().split()
      owner = int(lock[0]) if lock else None
    names = os.listdir(ckpt) if os.path.isdir(ckpt) else []
    if "2" in names and [n for n in names if n.startswith("4.orbax-checkpoint-tmp")]:
      time.sleep(random.Random(17).uniform(0.0, 0.02))
      proc.send_signal(signal.SIGKILL)
      break
    time.sleep(0.002)
  out = proc.communicate()[0].decode()
  assert proc.returncode == -signal.SIGKILL, f"not killed during the save:\n{out[-3000:]}"
  committed = sorted(int(s) for s in os.listdir(ckpt) if s.isdigit())
  before = hashes(workdir)
  restart = run(cmd[1:], timeout=300)
  return dict(workdir=workdir, pid=proc.pid, owner=owner, committed=committed,
              before=before, restart=restart, cfg=cfg)


def _kill_during_generation(d):
  """`python -m ilvm_jax.data.generate` (one network, a pool of 2 workers) SIGKILLed while
  its worker writes the scenes, then the same command again."""
  cmd = [sys.executable] + GENERATE + ["--out_dir", d, "--num_scenes", "4", "--workers", "2"]
  proc = subprocess.Popen(cmd, cwd=REPO, env=env(), stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT)
  deadline = time.time() + 240
  while proc.poll() is None and time.time() < deadline and not [
      f for f in (os.listdir(d) if os.path.isdir(d) else []) if ".npz" in f]:
    time.sleep(0.001)
  # The 4 scenes are written within ~0.1 s after a ~6 s simulation: a moment in that window.
  time.sleep(random.Random(3).uniform(0.0, 0.02))
  children = _children(proc.pid)
  proc.send_signal(signal.SIGKILL)
  out = proc.communicate()[0].decode()
  assert proc.returncode == -signal.SIGKILL, f"generation ended before the kill:\n{out}"
  deadline = time.time() + 10
  while any(_alive(c) for c in children) and time.time() < deadline:
    time.sleep(0.05)
  orphans = [c for c in children if _alive(c)]
  # Partial *.tmp files and the dead generator's LOCK are not files of the dataset.
  before = {k: v for k, v in hashes(d).items() if not k.endswith(".tmp") and k != "LOCK"}
  rerun = subprocess.run(cmd, cwd=REPO, env=env(), capture_output=True, text=True,
                         timeout=300)
  return dict(pid=proc.pid, children=children, orphans=orphans, before=before, rerun=rerun,
              out_dir=d)


@pytest.fixture(scope="module", autouse=True)
def background(request, one_net, tmp_path_factory):
  """The two long scenarios (SIGKILL during a checkpoint save, SIGKILL during generation)
  start in threads when this module starts, if a selected test needs them, and run while
  the quick kinds are tested; those tests wait for them. Values: Futures of their dicts."""
  selected = [i for i in request.session.items if i.module is request.module]
  pool = concurrent.futures.ThreadPoolExecutor(2)
  futures = {}
  if any("killed_run" in i.fixturenames for i in selected):
    futures["save"] = pool.submit(_kill_during_save, one_net[1],
                                  str(tmp_path_factory.mktemp("faults_killed") / "run"))
  if any(i.name.startswith("test_kill_during_generation") for i in selected):
    futures["generate"] = pool.submit(_kill_during_generation,
                                      str(tmp_path_factory.mktemp("faults_generate") / "d"))
  yield futures
  pool.shutdown(wait=True)


@pytest.fixture(scope="module")
def killed_run(background):
  return background["save"].result(timeout=900)


# ------------------------------------------------------------------------------ scene files
# python -m ilvm_jax.data.stats on bad files: in process (stats.main), one as a subprocess.


def _stats_error(capsys, argv):
  with pytest.raises(SystemExit) as e:
    stats.main(argv)
  res = subprocess.CompletedProcess(argv, e.value.code, *capsys.readouterr())
  return res


@pytest.fixture
def scenes_copy(one_net, tmp_path):
  d = str(tmp_path / "scenes")
  shutil.copytree(one_net[0], d)
  return d, sorted(loader.list_scenes(d))


def test_stats_truncated_file(scenes_copy, capsys):
  d, paths = scenes_copy
  os.truncate(paths[1], os.path.getsize(paths[1]) // 2)
  before = hashes(d)
  res = _stats_error(capsys, [d])
  assert_one_line(res, "ilvm_jax.data.stats", "error", paths[1], "not a readable npz")
  assert_unchanged(before, hashes(d))


def test_stats_junk_file(scenes_copy, capsys):
  d, paths = scenes_copy
  with open(paths[0], "wb") as f:
    f.write(b"not a scene\n" * 50)
  before = hashes(d)
  res = _stats_error(capsys, [d])
  assert_one_line(res, "ilvm_jax.data.stats", "error", paths[0], "field 'file'")
  assert_unchanged(before, hashes(d))


def test_stats_nan_coordinate(scenes_copy, capsys):
  d, paths = scenes_copy

  def nan(a):
    a["actors.xy_m"] = a["actors.xy_m"].copy()
    a["actors.xy_m"][0, 0] = np.nan
  rewrite(paths[1], paths[1], nan)
  before = hashes(d)
  res = _stats_error(capsys, [d])
  assert_one_line(res, "ilvm_jax.data.stats", "error", paths[1], "actors.xy_m")
  assert_unchanged(before, hashes(d))


def test_stats_wrong_dtype(scenes_copy, capsys):
  d, paths = scenes_copy
  rewrite(paths[0], paths[0],
          lambda a: a.update({"actors.class_id": a["actors.class_id"].astype(np.float32)}))
  before = hashes(d)
  res = _stats_error(capsys, [d])
  assert_one_line(res, "ilvm_jax.data.stats", "error", paths[0], "actors.class_id",
                  "dtype float32")
  assert_unchanged(before, hashes(d))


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


# ------------------------------------------------------------------------------ command-line input


def test_train_bad_flag_value(one_net, tmp_path):
  res = run(["train.py", f"--config={one_net[1]}", "--config.train.num_steps=abc",
             f"--workdir={tmp_path / 'w'}"])
  assert_one_line(res, "train.py", "error", "flag --config.train.num_steps=abc", "'abc'")
  assert not (tmp_path / "w").exists()


def test_train_unknown_config_key(one_net, tmp_path):
  res = run(["train.py", f"--config={one_net[1]}", "--config.train.bogus=1",
             f"--workdir={tmp_path / 'w'}"])
  assert_one_line(res, "train.py", "error", "unknown config key 'train.bogus'",
                  "flag --config.train.bogus=1")
  assert not (tmp_path / "w").exists()


def test_train_padding_budget_before_step_1(one_net, tmp_path):
  data, cfg = one_net
  before = hashes(data)
  res = run(["train.py", f"--config={cfg}", "--config.data.max_actors=1",
             f"--workdir={tmp_path / 'w'}"])
  line = assert_one_line(res, "train.py", "error", "data.max_actors=1", data)
  assert line.endswith(".npz")
  assert_unchanged(before, hashes(data))
  assert os.listdir(tmp_path / "w") == []   # no step, no checkpoint, no metrics, no lock


def test_train_workdir_is_a_file(one_net, tmp_path):
  target = tmp_path / "a_file"
  target.write_text("a user's file\n")
  before = hashes(target)
  res = run(["train.py", f"--config={one_net[1]}", f"--workdir={target}"])
  assert_one_line(res, "train.py", "error", "not a directory", str(target))
  assert_unchanged(before, hashes(target))


def test_bad_file_found_before_step_1(three_nets, tmp_path):
  """A val-split file whose `actors.class_id` has the wrong dtype: training reads the val
  split only after its last step, but the header check stops the run before step 1,
  naming the file and the field."""
  data, _ = three_nets
  d = str(tmp_path / "data")
  shutil.copytree(data, d)
  bad = loader.scenes_for_split(d, "val", {})[0]
  rewrite(bad, bad,
          lambda a: a.update({"actors.class_id": a["actors.class_id"].astype(np.float32)}))
  cfg = write_config(tmp_path / "cfg.py", d, **TRAIN)
  before = hashes(d)
  t0 = time.perf_counter()
  res = run(["train.py", f"--config={cfg}", f"--workdir={tmp_path / 'w'}"])
  took = time.perf_counter() - t0
  assert_one_line(res, "train.py", "error", bad, "actors.class_id", "dtype float32")
  assert_unchanged(before, hashes(d))
  assert os.listdir(tmp_path / "w") == [] and took < 60, took


def test_evaluate_without_checkpoint(one_net, tmp_path):
  res = run(["evaluate.py", f"--config={one_net[1]}", f"--workdir={tmp_path / 'none'}"])
  assert_one_line(res, "evaluate.py", "error", "no checkpoint",
                  str(tmp_path / "none" / "checkpoints"))
  assert not (tmp_path / "none").exists()


def test_two_experiment_runs(one_net, tmp_path):
  """python -m ilvm_jax.experiments on a workdir that a live run holds refuses at once."""
  w = str(tmp_path / "exp")
  holder = subprocess.Popen(
      [sys.executable, "-c", "import time\nfrom ilvm_jax import workdir_lock\n"
       f"workdir_lock.WorkdirLock({w!r}, 'running experiments').acquire()\n"
       "print('held', flush=True)\ntime.sleep(600)\n"], cwd=REPO, env=env(),
      stdout=subprocess.PIPE, text=True)
  try:
    assert holder.stdout.readline().strip() == "held"
    before = hashes(w)
    res = run(["-m", "ilvm_jax.experiments", f"--config={one_net[1]}", "--suite=table1",
               f"--workdir={w}"])
    assert_one_line(res, "ilvm_jax.experiments", "error", f"pid {holder.pid}",
                    "is running experiments", os.path.join(w, "LOCK"))
    assert hashes(w) == before
  finally:
    holder.kill()
    holder.wait()


# ------------------------------------------------------------------------------ generation


GENERATE = ["-m", "ilvm_jax.data.generate", "--config", "configs/test.py", "--network", "grid",
            "--seed", "0"]


def test_generate_next_to_another_dataset(tiny_dataset, tmp_path):
  """Generating into a directory that holds a dataset of another configuration (and a user's
  file) is refused, naming the manifest key; nothing there changes."""
  d = str(tmp_path / "d")
  os.makedirs(d)
  shutil.copy(os.path.join(tiny_dataset, "manifest.json"), d)
  (tmp_path / "d" / "notes.txt").write_text("a user's file\n")
  before = hashes(d)
  res = run(GENERATE[:-1] + ["1", "--out_dir", d, "--num_scenes", "4", "--workers", "1"])
  assert_one_line(res, "ilvm_jax.data.generate", "error", "data.generate_seed",
                  os.path.join(d, "manifest.json"))
  assert hashes(d) == before


def test_kill_during_generation_resumes_byte_identical(background, tiny_dataset):
  """SIGKILL at a random moment while a pool worker writes the scenes of network 0, then
  the same command: every file is byte-identical to the uninterrupted run's (the session
  dataset, generated without a pool), the manifest too; files of the killed run are kept as
  they were and no worker outlived it."""
  r = background["generate"].result(timeout=900)
  assert r["children"] and not r["orphans"], r
  assert "manifest.json" in r["before"] and "net0000.done" not in r["before"], r["before"]
  res = r["rerun"]
  assert_one_line(res, "ilvm_jax.data.generate", "warning", "stale lock",
                  f"pid {r['pid']}", os.path.join(r["out_dir"], "LOCK"))
  after = hashes(r["out_dir"])
  assert_unchanged(r["before"], after)
  want = {k: v for k, v in hashes(tiny_dataset).items() if k.startswith("net0000")}
  with open(os.path.join(tiny_dataset, "manifest.json")) as f:
    manifest = dict(json.load(f), num_scenes=4)
  with open(os.path.join(r["out_dir"], "manifest.json")) as f:
    assert json.load(f) == manifest
  assert {k: v for k, v in after.items() if k != "manifest.json"} == want


# ------------------------------------------------------------------------------ checkpoints


def test_kill_during_save_resumes(killed_run):
  """SIGKILL during the step-4 save: the restart resumes from the newest committed step and
  finishes; the committed checkpoint files are untouched."""
  r = killed_run
  res = r["restart"]
  assert res.returncode == 0 and "Traceback" not in res.stdout + res.stderr, res.stderr[-3000:]
  assert r["committed"] in ([2], [2, 4]), r["committed"]
  assert f"resumed from the checkpoint at step {r['committed'][-1]}" in res.stderr
  assert "validation at step 4" in res.stdout
  done = sorted(int(s) for s in os.listdir(os.path.join(r["workdir"], "checkpoints"))
                if s.isdigit())
  assert done == [2, 4]
  assert not [n for n in os.listdir(os.path.join(r["workdir"], "checkpoints"))
              if "tmp" in n]
  assert_unchanged({k: v for k, v in r["before"].items() if k.startswith("checkpoints/2/")},
                   hashes(r["workdir"]))


def test_stale_lock_taken_over(killed_run):
  """The killed trainer held WORKDIR/LOCK (its pid in it); the restart takes it over with one
  warning line naming that pid, and releases it at the end."""
  r = killed_run
  assert r["owner"] == r["pid"]
  assert_one_line(r["restart"], "train.py", "warning", f"stale lock of pid {r['pid']}",
                  os.path.join(r["workdir"], "LOCK"))
  assert not os.path.exists(os.path.join(r["workdir"], "LOCK"))


def test_two_writers(killed_run, tmp_path):
  """A second train.py on a workdir that a live process holds refuses at once, naming the
  owner's pid; nothing in the workdir changes."""
  from ilvm_jax import workdir_lock
  w = str(tmp_path / "w")
  shutil.copytree(killed_run["workdir"], w)
  holder = subprocess.Popen(
      [sys.executable, "-c", "import sys, time\nfrom ilvm_jax import workdir_lock\n"
       f"workdir_lock.WorkdirLock({w!r}, 'training').acquire()\nprint('held', flush=True)\n"
       "time.sleep(600)\n"], cwd=REPO, env=env(), stdout=subprocess.PIPE, text=True)
  try:
    assert holder.stdout.readline().strip() == "held"
    before = hashes(w)
    res = run(["train.py", f"--config={killed_run['cfg']}", f"--workdir={w}"])
    assert_one_line(res, "train.py", "error", f"pid {holder.pid}", "is training",
                    os.path.join(w, workdir_lock.LOCK_NAME))
    assert_unchanged(before, hashes(w))
    assert hashes(w).keys() == before.keys()
  finally:
    holder.kill()
    holder.wait()


def test_corrupt_newest_checkpoint_falls_back(killed_run, tmp_path):
  """The newest checkpoint's files truncated (a crash or a full disk): one warning line
  names it, it is moved aside with its bytes, training resumes from the intact step 2."""
  w = str(tmp_path / "w")
  shutil.copytree(killed_run["workdir"], w)
  truncate_files(os.path.join(w, "checkpoints", "4"))
  before = hashes(w)
  res = run(["train.py", f"--config={killed_run['cfg']}", f"--workdir={w}"], timeout=300)
  assert_one_line(res, "train.py", "warning", "checkpoint step 4 cannot be read",
                  os.path.join(w, "checkpoints", "4"), "resuming from step 2")
  assert "resumed from the checkpoint at step 2" in res.stderr
  assert "validation at step 4" in res.stdout
  after = hashes(w)
  moved = {k.replace("checkpoints/4/", "checkpoints_unreadable/4/"): v
           for k, v in before.items() if k.startswith("checkpoints/4/")}
  assert_unchanged(moved, after)   # renamed, never deleted
  assert_unchanged({k: v for k, v in before.items() if k.startswith("checkpoints/2/")}, after)
  with open(os.path.join(w, "metrics.jsonl")) as f:
    assert [json.loads(x)["step"] for x in f][-1] == 4


def test_no_intact_checkpoint(killed_run, tmp_path):
  w = str(tmp_path / "w")
  shutil.copytree(killed_run["workdir"], w)
  truncate_files(os.path.join(w, "checkpoints"))
  before = hashes(w)
  res = run(["train.py", f"--config={killed_run['cfg']}", f"--workdir={w}"])
  assert_one_line(res, "train.py", "error", "no checkpoint can be read", "steps 4, 2",
                  os.path.join(w, "checkpoints"))
  assert hashes(w) == before   # nothing moved, nothing added


# ------------------------------------------------------------------------------ evaluate.py


def test_evaluate_mismatched_checkpoint(killed_run):
  w = killed_run["workdir"]
  before = hashes(w)
  res = run(["evaluate.py", f"--config={killed_run['cfg']}", f"--workdir={w}",
             "--config.model.sim_hidden=8", "--config.eval.split=all"])
  assert_one_line(res, "evaluate.py", "error", "parameter shapes differ from the config",
                  "(16,) in the checkpoint but (8,)", os.path.join(w, "checkpoints"))
  assert_unchanged(before, hashes(w))
  assert hashes(w).keys() == before.keys()


def test_evaluate_missing_data_dir(killed_run, tmp_path):
  w = killed_run["workdir"]
  before = hashes(w)
  res = run(["evaluate.py", f"--config={killed_run['cfg']}", f"--workdir={w}",
             f"--config.eval.data_dir={tmp_path / 'nope'}"])
  assert_one_line(res, "evaluate.py", "error", "no such directory", str(tmp_path / "nope"))
  assert_unchanged(before, hashes(w))
  assert hashes(w).keys() == before.keys()


def _children(pid):
  """Pids of the direct children of `pid` (Linux /proc)."""
  out = []
  for p in os.listdir("/proc"):
    if p.isdigit():
      try:
        with open(f"/proc/{p}/stat") as f:
          fields = f.read().rsplit(")", 1)[1].split()
      except OSError:
        continue
      if int(fields[1]) == pid:
        out.append(int(p))
  return out


def _alive(pid):
  try:
    with open(f"/proc/{pid}/stat") as f:
      return f.read().rsplit(")", 1)[1].split()[0] != "Z"
  except OSError:
    return False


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
