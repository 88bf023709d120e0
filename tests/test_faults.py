"""Faults and bad input: one clean line each, and no earlier file changed.

One test per kind. Each runs the command a user runs (a subprocess, so the exit status and
stderr are what a user sees) and asserts (helpers: tests/fault_helpers.py; the bad scene
file and benchmark-flag kinds are tests/test_faults_files.py):

* the exit status (2 for an error, 0 for a fault the command recovers from);
* stderr holds ONE line of the project's form, `PROG: error: <what>, <where>` (or
  `PROG: warning: ...` for a recovery) naming the culprit, and no traceback;
* no file that existed before changed (sha256 of every file before and after; a recovery
  may add files, and a checkpoint moved aside keeps its bytes).

Training kinds use the synthetic 32 m x 16 m grid of tests/test_train.py (same config
values, so the persistent compilation cache is shared with it) on one network: no val
split, so a run is init + 4 steps + 2 saves. The two long scenarios (SIGKILL during a
checkpoint save, then the restart; SIGKILL during generation, then the rerun) run in
threads from the start of the module (`background`) while the command-line kinds are
tested.
"""
import concurrent.futures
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

from ilvm_jax.data import loader
from tests.fault_helpers import (REPO, TRAIN, assert_one_line, assert_unchanged, env, hashes,
                                 make_one_net, rewrite, run, truncate_files, write_config,
                                 write_synthetic)


# ------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def one_net(tmp_path_factory):
  return make_one_net(tmp_path_factory)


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
