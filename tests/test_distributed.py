"""Multi-process training: the process group from config / environment, each process's rows,
and 2 local CPU processes (gloo) against one process on the same global batch, with a SIGKILL
of one of them and a restart of both.

The 2-process test starts `train.py` twice with `--config.train.distributed=True`, the
coordinator on 127.0.0.1 at a free port, on configs/test.py with the synthetic scenes of
tests/test_train.py (its compilation cache too).
"""
import concurrent.futures
import json
import os
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from configs import test as test_config
from ilvm_jax import checkpoints, distributed, train_lib, train_loop
from ilvm_jax.data import loader
from tests.test_train import (REPO, _env, _flat, cache_dir, make_config,  # noqa: F401
                              synth_dir, write_config_file)


def _train(**keys):
  t = test_config.get_config().train
  for k, v in keys.items():
    t[k] = v
  return t


# ------------------------------------------------------------------------------ the group


def test_config_keys_come_before_the_environment():
  env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "8",
         "JAX_PROCESS_ID": "7", "SLURM_NTASKS": "4", "SLURM_PROCID": "3"}
  s = distributed.resolve(_train(distributed=True, coordinator_address="127.0.0.1:9",
                                 num_processes=2, process_id=1), env)
  assert (s.coordinator_address, s.num_processes, s.process_id) == ("127.0.0.1:9", 2, 1)
  assert s.source == {"coordinator_address": "train.coordinator_address",
                      "num_processes": "train.num_processes", "process_id": "train.process_id"}
  s = distributed.resolve(_train(distributed=True), env)
  assert (s.coordinator_address, s.num_processes, s.process_id) == ("10.0.0.1:1234", 8, 7)


def test_torchrun_and_slurm_environments():
  s = distributed.resolve(_train(distributed=True), {"MASTER_ADDR": "node7", "MASTER_PORT": "29500",
                                                     "WORLD_SIZE": "4", "RANK": "2"})
  assert (s.coordinator_address, s.num_processes, s.process_id) == ("node7:29500", 4, 2)
  # SLURM: count and id from srun's variables; the coordinator is left to jax's SLURM
  # detection (the first node of SLURM_STEP_NODELIST).
  s = distributed.resolve(_train(distributed=True), {"SLURM_NTASKS": "4", "SLURM_PROCID": "3",
                                                     "SLURM_STEP_NODELIST": "n[01-04]"})
  assert (s.coordinator_address, s.num_processes, s.process_id) == (None, 4, 3)
  assert s.source == {"num_processes": "SLURM_NTASKS", "process_id": "SLURM_PROCID"}


@pytest.mark.parametrize("keys, env, key, words", [
    (dict(distributed=True, num_processes=2, process_id=2), {}, "train.process_id",
     "below train.num_processes=2"),
    (dict(distributed=True), {"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "5"},
     "train.process_id", "JAX_PROCESS_ID=5"),
    (dict(distributed=True, coordinator_address="localhost"), {}, "train.coordinator_address",
     "HOST:PORT"),
    (dict(distributed=True), {"WORLD_SIZE": "two"}, "train.num_processes", "WORLD_SIZE='two'"),
    (dict(num_processes=2), {}, "train.distributed", "--config.train.distributed=True"),
    (dict(distributed=True, heartbeat_timeout_s=0), {}, "train.heartbeat_timeout_s", ">= 1"),
])
def test_bad_group_names_the_key(keys, env, key, words):
  with pytest.raises(ValueError, match=f"config key '{key}'") as err:
    distributed.resolve(_train(**keys), env)
  assert words in str(err.value)


def test_train_py_refuses_a_process_id_out_of_range(tmp_path):
  """Bad input on the command line: one line naming the key, exit status 2, no workdir."""
  res = subprocess.run(
      [sys.executable, "train.py", "--config=configs/test.py", f"--workdir={tmp_path / 'w'}",
       "--config.train.distributed=True", "--config.train.num_processes=2",
       "--config.train.process_id=2"], cwd=REPO, env=_env(), capture_output=True, text=True,
      timeout=120)
  assert res.returncode == 2, res.stderr[-2000:]
  lines = res.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("train.py: error: "), res.stderr
  assert lines[0].endswith("config key 'train.process_id'") and "below" in lines[0]
  assert not os.path.exists(tmp_path / "w")


# ------------------------------------------------------------------------------ the rows


def test_rows_of_the_processes_make_the_batch(synth_dir, cache_dir):
  """Two processes' rows (what `local_rows` gives each) together are the one-process batch,
  every step; one process holds the whole batch."""
  config = make_config(synth_dir, cache_dir, batch_size=4)
  paths = loader.scenes_for_split(synth_dir, "train", config.data)
  whole = loader.SceneDataset(paths, config.data, 4, 0)
  halves = [loader.SceneDataset(paths, config.data, 4, 0, rows=slice(0, 2)),
            loader.SceneDataset(paths, config.data, 4, 0, rows=slice(2, 4))]
  for step in (0, 1, 5):
    a = whole.batch(step)
    b = jax.tree.map(lambda *xs: np.concatenate(xs), *[h.batch(step) for h in halves])
    jax.tree.map(np.testing.assert_array_equal, a, b)
  assert distributed.local_rows(train_lib.make_mesh(), 4) == slice(0, 4)
  with pytest.raises(ValueError, match="rows"):
    loader.SceneDataset(paths, config.data, 4, 0, rows=slice(2, 6))


# ------------------------------------------------------------------------------ 2 processes


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _start(cfg_file, workdir, num):
  port = _free_port()
  procs = []
  for i in range(num):
    cmd = [sys.executable, os.path.join(REPO, "train.py"), f"--config={cfg_file}",
           f"--workdir={workdir}", "--config.train.distributed=True",
           f"--config.train.coordinator_address=127.0.0.1:{port}",
           f"--config.train.num_processes={num}", f"--config.train.process_id={i}"]
    procs.append(subprocess.Popen(cmd, cwd=REPO, env=_env(), stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True))
  return procs


def _steps(ckpt_dir):
  return sorted(int(s) for s in os.listdir(ckpt_dir) if s.isdigit()) if os.path.isdir(
      ckpt_dir) else []


STEPS = 8
TRAIN = dict(num_steps=STEPS, log_every=2, checkpoint_every=2, heartbeat_timeout_s=15,
             val_eval_scenes=1)


def test_two_processes_match_one_and_resume_after_sigkill(synth_dir, cache_dir, tmp_path):
  """2 processes x 1 CPU device (batch rows 0:1 and 1:2) vs 1 process on the same global
  batch of 2: the same losses and parameters to float tolerance. Process 1 is SIGKILLed after
  the step-4 checkpoint; process 0 then ends by itself (non-zero) within the heartbeat
  timeout; both restarted resume from the last checkpoint, process 0 alone printing."""
  work = tmp_path / "two"
  cfg_file = write_config_file(str(tmp_path / "cfg.py"), synth_dir, cache_dir, **TRAIN)
  procs = _start(cfg_file, work, 2)
  # The one-process reference runs here meanwhile (process 0 idles while process 1 compiles:
  # jax writes persistent-cache entries from process 0 only, and on CPU the processes' cache
  # keys differ, so process 1 compiles its programs in every run).
  config = make_config(synth_dir, cache_dir, **TRAIN)
  pool = concurrent.futures.ThreadPoolExecutor(1)
  reference = pool.submit(train_loop.train_and_evaluate, config, str(tmp_path / "one"))
  deadline = time.time() + 420   # a generous bound: a loaded 2-core host compiles slowly
  while 4 not in _steps(work / "checkpoints") and all(p.poll() is None for p in procs) and (
      time.time() < deadline):
    time.sleep(0.005)
  procs[1].send_signal(signal.SIGKILL)
  killed_at = time.time()
  try:
    out0 = procs[0].communicate(timeout=60)
  except subprocess.TimeoutExpired:
    procs[0].kill()
    pytest.fail("process 0 kept running after process 1 was killed")
  _, err1 = procs[1].communicate()
  assert procs[1].returncode == -signal.SIGKILL, ("process 1 ended before it could be killed",
                                                  err1[-3000:])
  assert procs[0].returncode != 0 and time.time() - killed_at < 45, out0[1][-3000:]
  committed = _steps(work / "checkpoints")
  assert 4 in committed and max(committed) < STEPS, committed
  ref = reference.result(timeout=420)
  pool.shutdown()
  procs = _start(cfg_file, work, 2)
  (_, err0), (out1, err1) = [p.communicate(timeout=420) for p in procs]
  assert [p.returncode for p in procs] == [0, 0], err0[-3000:] + err1[-3000:]
  assert f"resumed from the checkpoint at step {max(committed)}" in err0, err0[-3000:]
  assert "distributed: process 0 of 2" in err0 and "batch rows 0:1" in err0
  # Process 1 prints neither progress, nor the resume line, nor the validation.
  for text in ("train:", "resumed", "validation", "distributed:"):
    assert text not in out1 + err1, (text, err1[-2000:])

  with open(work / "metrics.jsonl") as f:   # the training records (not the val_* points)
    two = {r["step"]: r for r in map(json.loads, f) if "loss" in r}
  with open(tmp_path / "one" / "metrics.jsonl") as f:
    one = {r["step"]: r for r in map(json.loads, f) if "loss" in r}
  assert sorted(two) == sorted(one) == [1, 2, 4, 6, 8]
  for step in one:  # the same loss curve, to float tolerance
    np.testing.assert_allclose(two[step]["loss"], one[step]["loss"], rtol=1e-5)
    # The best-of-K prior term's gradient follows one sample per scene: where two samples'
    # errors tie within float noise, the summation order may pick the other (measured:
    # 1e-6 to 4e-6 relative at steps 1-6, 1.3e-4 at step 8).
    np.testing.assert_allclose(two[step]["grad_norm"], one[step]["grad_norm"], rtol=1e-3)
  a = _flat(checkpoints.load_params(str(tmp_path / "one"), config.train, STEPS))
  b = _flat(checkpoints.load_params(str(work), config.train, STEPS))
  assert a.keys() == b.keys() and ref["step"] == STEPS
  diff = np.sqrt(sum(np.sum((a[k] - b[k]) ** 2) for k in a))
  norm = np.sqrt(sum(np.sum(a[k] ** 2) for k in a))
  # Float summation order differs (per-device partial sums, then gloo's all-reduce); Adam
  # turns that into at most ~2 learning rates per element over the run (measured: relative
  # norm 1.9e-4, max 5.3e-3 after 8 steps; 2 processes = 1 process on 2 devices, bitwise).
  assert diff / norm < 1e-3, diff / norm
  lr = float(config.train.learning_rate)
  for k in a:
    np.testing.assert_allclose(b[k], a[k], atol=2 * lr * STEPS, rtol=0, err_msg=k)
