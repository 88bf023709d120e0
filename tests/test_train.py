"""Training end to end on tiny synthetic data: step, loop, logging, NaN stop, resume, sharding.

Scenes come from `ilvm_jax.data.synthetic` written with `ilvm_jax.data.store` into a temporary
directory (3 networks, so train / val / test are all non-empty), on a 32 m x 16 m, 1 m grid.
The persistent compilation cache is shared by every run of this file (a session temp dir),
so the subprocesses (SIGKILL resume, 2 host devices) mostly skip compilation.
"""
import json
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import test as test_config
from ilvm_jax import checkpoints, distributed, losses, metric_writer, train_lib, train_loop
from ilvm_jax.model import ilvm
from ilvm_jax.data import loader, store, synthetic
from tests.helpers import JAX_CACHE

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
  d = str(tmp_path_factory.mktemp("synth_scenes"))
  rng = np.random.default_rng(0)
  for net in range(3):
    for k in range(2):
      scene = synthetic.make_synthetic_scene(rng, int(rng.integers(1, 6)), (32, 16),
                                             num_map_channels=13)
      meta = synthetic.make_synthetic_meta(scene, network_id=net, scene_index=k)
      store.write_scene(os.path.join(d, f"net{net}_scene{k}.npz"), scene, meta)
  return d


@pytest.fixture(scope="module")
def cache_dir():
  """The persistent test compilation cache (`tests.helpers.JAX_CACHE`)."""
  return JAX_CACHE


CONFIG_OVERRIDES = [  # the synthetic grid, shared by make_config and write_config_file
    "c.data.length_m, c.data.width_m, c.data.cell_m = 32.0, 16.0, 1.0",
    "c.data.height_m, c.data.height_bin_m, c.data.lidar.num_sweeps = 2.0, 1.0, 2",
    "c.data.max_actors = 8",
]


def make_config(data_dir, cache_dir, **train):
  c = test_config.get_config()
  c.data.data_dir = data_dir
  exec("\n".join(CONFIG_OVERRIDES), {"c": c})
  c.train.compilation_cache_dir = cache_dir
  for k, v in train.items():
    c.train[k] = v
  return c


def write_config_file(path, data_dir, cache_dir, **train):
  """A configs/-style file for train.py subprocesses (same values as make_config)."""
  body = ([f"c.data.data_dir = {data_dir!r}"] + CONFIG_OVERRIDES
          + [f"c.train.compilation_cache_dir = {cache_dir!r}"]
          + [f"c.train.{k} = {v!r}" for k, v in train.items()])
  src = ("from configs import test\n\n\ndef get_config():\n  c = test.get_config()\n"
         + "".join(f"  {line}\n" for line in body) + "  return c\n")
  with open(path, "w") as f:
    f.write(src)
  return path


def _batch(config):
  paths = loader.scenes_for_split(config.data.data_dir, "train", config.data)
  ds = loader.SceneDataset(paths, config.data, config.train.batch_size, 0)
  return ds.batch(0)


def _env(**extra):
  env = dict(os.environ)
  env["PYTHONPATH"] = REPO + os.pathsep + env.get("PYTHONPATH", "")
  env.setdefault("JAX_PLATFORMS", "cpu")
  # Same random-number implementation as this process (tests/conftest.py may change it).
  env["JAX_THREEFRY_PARTITIONABLE"] = "1" if jax.config.jax_threefry_partitionable else "0"
  env.update(extra)
  return env


def _flat(tree):
  return {jax.tree_util.keystr(p): np.asarray(x) for p, x in
          jax.tree_util.tree_flatten_with_path(tree)[0]}


# ------------------------------------------------------------------------------ the step


def test_train_step_lowers_loss_on_fixed_batch(synth_dir, cache_dir):
  config = make_config(synth_dir, cache_dir)
  mesh = train_lib.make_mesh()
  host_batch = _batch(config)
  batch = distributed.shard_batch(host_batch, mesh)
  model = ilvm.build_model(config)
  state = distributed.replicate(train_lib.init_state(model, config, host_batch), mesh)
  # The objective at a fixed latent key and beta, before and after training on the batch.
  evaluate = train_lib.make_eval_step(model, config)
  key, beta = jax.random.PRNGKey(7), jnp.float32(config.train.beta)
  before = jax.device_get(evaluate(state.params, batch, key, beta))
  step = train_lib.make_train_step(model, config)
  betas = []
  for _ in range(10):
    state, metrics = step(state, batch)
    betas.append(float(metrics["beta"]))
  after = jax.device_get(evaluate(state.params, batch, key, beta))
  m = jax.device_get(metrics)
  for k in ("loss", "det", "det_cls", "det_reg", "forecast", "huber", "kl", "beta",
            "grad_norm", "param_norm", "update_norm"):
    assert k in m and np.isfinite(m[k]), k
  assert int(state.step) == 10
  # test config: beta_cycle_steps=4, beta_warmup_steps=8, ramp over 2 steps.
  np.testing.assert_allclose(betas, np.array([0, .5, 1, 1, 0, .5, 1, 1, 1, 1]) * config.train.beta,
                             rtol=1e-6)
  assert after["loss"] < before["loss"], (before["loss"], after["loss"])


def test_check_finite_names_step_and_term():
  train_lib.check_finite({"loss": 1.0, "kl": 2.0, "grad_norm": 3.0}, 5)
  with pytest.raises(train_lib.NonFiniteError, match=r"step 7: loss, forecast, huber \("):
    train_lib.check_finite({"loss": np.nan, "huber": np.inf, "forecast": np.nan, "kl": 0.0}, 7)
  with pytest.raises(train_lib.NonFiniteError, match="step 3: grad_norm"):
    train_lib.check_finite({"loss": 1.0, "grad_norm": np.nan}, 3)


def test_batch_size_must_divide_devices():
  with pytest.raises(ValueError, match="train.batch_size"):
    train_lib.check_batch_size(3, 2)
  train_lib.check_batch_size(4, 2)


# ------------------------------------------------------------------------------ the loop


def test_loop_writes_metrics_checkpoints_and_validation(synth_dir, cache_dir, tmp_path):
  config = make_config(synth_dir, cache_dir, num_steps=4, log_every=2, checkpoint_every=2)
  out = train_loop.train_and_evaluate(config, str(tmp_path))
  with open(tmp_path / "metrics.jsonl") as f:
    records = [json.loads(line) for line in f]
  val_records = [r for r in records if any(k.startswith("val_") for k in r)]
  records = [r for r in records if r not in val_records]
  assert [r["step"] for r in records] == [1, 2, 4]
  assert [r["step"] for r in val_records] == [4]     # the closing validation's point
  assert 0.0 <= val_records[0]["val_det_ap_iou05"] <= 1.0
  scalars = metric_writer.read_scalars(str(tmp_path / "tensorboard"))
  assert [s for s, _ in scalars["train/loss"]] == [1, 2, 4]
  assert scalars["val/det_ap_iou05"][0][0] == 4
  for r in records:
    for key in ("loss", "det", "huber", "kl", "beta", "grad_norm", "steps_per_s"):
      assert key in r and np.isfinite(r[key]), key
  assert sorted(os.listdir(tmp_path / "checkpoints")) == ["2", "4"]
  assert out["step"] == 4 and out["train"]["loss"] == pytest.approx(records[-1]["loss"])
  assert out["val"] and np.isfinite(out["val"]["loss"])
  # Running again resumes at the end: nothing new is trained or logged.
  again = train_loop.train_and_evaluate(config, str(tmp_path))
  assert again["step"] == 4
  with open(tmp_path / "metrics.jsonl") as f:
    assert len(f.readlines()) == 4


def test_nonfinite_loss_stops_and_keeps_last_good_checkpoint(synth_dir, cache_dir, tmp_path):
  # An absurd learning rate blows the parameters up; the run must stop at the first
  # non-finite step, naming it, and never save the broken state.
  config = make_config(synth_dir, cache_dir, num_steps=6, checkpoint_every=1,
                       learning_rate=1e30)
  with pytest.raises(train_lib.NonFiniteError, match=r"non-finite value at step (\d+): ") as err:
    train_loop.train_and_evaluate(config, str(tmp_path))
  bad_step = int(str(err.value).split("step ")[1].split(":")[0])
  named = str(err.value).split(": ")[1].split(" (")[0].split(", ")
  assert set(named) <= {"loss", "det", "det_cls", "det_reg", "forecast", "huber", "kl",
                        "velocity", "refine", "prior_min", "grad_norm", "update_norm", "param_norm",
                        *(f"refine_err_{t}" for t in losses.REFINE_TERMS)} and named
  saved = sorted(int(s) for s in os.listdir(tmp_path / "checkpoints") if s.isdigit())
  assert saved and max(saved) == bad_step - 1
  params = checkpoints.load_params(str(tmp_path), config.train)
  assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(params))


def test_resume_after_sigkill_is_bitwise_identical(synth_dir, cache_dir, tmp_path):
  # Saves take ~1 s here (orbax, loaded CPU), which leaves seconds between the first
  # checkpoint and the end of the run to kill it in.
  steps = 16
  train = dict(num_steps=steps, log_every=4, checkpoint_every=4, keep_checkpoints=2)
  ref_dir, kill_dir = tmp_path / "ref", tmp_path / "killed"
  cfg_file = write_config_file(str(tmp_path / "cfg.py"), synth_dir, cache_dir, **train)
  cmd = [sys.executable, os.path.join(REPO, "train.py"), f"--config={cfg_file}",
         f"--workdir={kill_dir}"]
  proc = subprocess.Popen(cmd, cwd=REPO, env=_env(), stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT)
  first = kill_dir / "checkpoints" / "4"
  deadline = time.time() + 240
  while not first.exists() and proc.poll() is None and time.time() < deadline:
    time.sleep(0.005)
  proc.send_signal(signal.SIGKILL)
  out = proc.communicate()[0].decode()
  assert proc.returncode == -signal.SIGKILL, f"run ended before it could be killed:\n{out[-3000:]}"
  done = [int(s) for s in os.listdir(kill_dir / "checkpoints") if s.isdigit()]
  assert done and max(done) < steps, done

  # Restart in the killed workdir (resumes from its latest checkpoint) and an uninterrupted
  # run for reference.
  config = make_config(synth_dir, cache_dir, **train)
  resumed = train_loop.train_and_evaluate(config, str(kill_dir))
  ref = train_loop.train_and_evaluate(config, str(ref_dir))
  assert resumed["step"] == ref["step"] == steps
  a = _flat(checkpoints.load_params(str(ref_dir), config.train, steps))
  b = _flat(checkpoints.load_params(str(kill_dir), config.train, steps))
  assert a.keys() == b.keys()
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  assert resumed["train"]["loss"] == ref["train"]["loss"]
  with open(kill_dir / "metrics.jsonl") as f:
    logged = [json.loads(line)["step"] for line in f]
  assert logged[-1] == steps and set(range(4, steps + 1, 4)) <= set(logged)


TWO_DEVICE_SCRIPT = """
import json, sys
import jax
sys.path.insert(0, {repo!r})
from tests import test_train as t
from ilvm_jax import train_lib
cfg = t.make_config({data!r}, {cache!r})
print(json.dumps(t.two_step_losses(cfg)))
"""


def two_step_losses(config):
  """Losses of two train steps on batch 0 and the number of devices the batch spans."""
  train_lib.setup_compilation_cache(config.train.compilation_cache_dir)
  mesh = train_lib.make_mesh()
  train_lib.check_batch_size(config.train.batch_size, mesh.size)
  host_batch = _batch(config)
  batch = distributed.shard_batch(host_batch, mesh)
  model = ilvm.build_model(config)
  state = distributed.replicate(train_lib.init_state(model, config, host_batch), mesh)
  step = train_lib.make_train_step(model, config)
  out = []
  for _ in range(2):
    state, m = step(state, batch)
    out.append(float(m["loss"]))
  return {"losses": out, "devices": len(batch.lidar.sharding.device_set),
          "param_norm": float(m["param_norm"])}


def test_two_devices_match_one(synth_dir, cache_dir):
  script = TWO_DEVICE_SCRIPT.format(repo=REPO, data=synth_dir, cache=cache_dir)
  res = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True,
                       timeout=300,
                       env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))
  assert res.returncode == 0, res.stderr[-3000:]
  two = json.loads(res.stdout.strip().splitlines()[-1])
  one = two_step_losses(make_config(synth_dir, cache_dir))
  assert two["devices"] == 2 and one["devices"] == 1
  np.testing.assert_allclose(two["losses"], one["losses"], rtol=2e-4)
  np.testing.assert_allclose(two["param_norm"], one["param_norm"], rtol=1e-5)


# ------------------------------------------------------------------------------ train.py


@pytest.mark.parametrize("flag, key", [("--config.train.bogus=1", "train.bogus"),
                                       ("--config.trian.batch_size=2", "trian"),
                                       ("--config.train.batch_size=abc", "batch_size"),
                                       ("--config.train.ema_decay=1.5", "train.ema_decay")])
def test_train_py_refuses_bad_config(flag, key, tmp_path):
  res = subprocess.run([sys.executable, "train.py", "--config=configs/test.py", flag,
                        f"--workdir={tmp_path}"], cwd=REPO, env=_env(), capture_output=True,
                       text=True, timeout=120)
  assert res.returncode != 0
  assert key in res.stderr, res.stderr[-2000:]
  assert not os.path.exists(tmp_path / "checkpoints")


@pytest.mark.parametrize("key, value", [("ema_decay", 1.0), ("ema_decay", -0.1),
                                        ("perception_lr_scale", 0.0)])
def test_validate_train_config_names_the_optimiser_key(key, value):
  from configs import test as test_config
  config = test_config.get_config()
  train_lib.validate_train_config(config)   # the test config itself passes
  config.train[key] = value
  with pytest.raises(ValueError, match=rf"'train\.{key}'"):
    train_lib.validate_train_config(config)


def test_projection_line_projects_the_remaining_steps(monkeypatch):
  """20 timed steps in 10 s (0.5 s/step): the 2000 steps left take ~17 min."""
  now = 1000.0
  monkeypatch.setattr(train_loop.time, "perf_counter", lambda: now)
  first, last = train_loop.PROJECT_AFTER_STEPS
  line = train_loop.projection_line(now - 0.5 * (last - first), 0, last, last + 2000)
  assert "0.50 s/step" in line and "2000 steps take ~17 min" in line
  assert "--config.train.num_steps" in line


def test_setup_prng_follows_the_config_key():
  config = test_config.get_config()
  before = jax.config.jax_threefry_partitionable
  try:
    config.train.threefry_partitionable = True
    train_lib.setup_prng(config.train)
    assert jax.config.jax_threefry_partitionable is True
    config.train.threefry_partitionable = False
    train_lib.setup_prng(config.train)
    assert jax.config.jax_threefry_partitionable is False
  finally:
    jax.config.update("jax_threefry_partitionable", before)
