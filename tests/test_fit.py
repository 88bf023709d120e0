"""train_loop.fit on a toy loss (the loop the model and the heads share) and the shared
chunking of the samplers (sampling.map_chunks / resolve_chunk)."""
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from ilvm_jax import train_lib, train_loop
from ilvm_jax.model import sampling

W_TRUE = np.array([1.5, -2.0, 0.5], np.float32)


@dataclasses.dataclass(frozen=True)
class ToyLoss:
  """Least squares of a linear model (+ a small beta-weighted |w|^2); all NaN with `nan`."""
  nan: bool = False

  def __call__(self, params, batch, key, beta):
    noise = 0.01 * jax.random.normal(key, batch["y"].shape)
    err = batch["x"] @ params["w"] - (batch["y"] + noise)
    loss = jnp.mean(err ** 2) + beta * 0.5 * jnp.sum(params["w"] ** 2) * 1e-3
    if self.nan:
      loss = loss * jnp.nan
    return loss, {"loss": loss, "mse": jnp.mean(err ** 2)}


def toy_batch(step: int) -> dict:
  x = np.random.default_rng([7, step]).normal(size=(16, 3)).astype(np.float32)
  return {"x": x, "y": x @ W_TRUE}


def toy_init():
  return {"w": jnp.zeros(3, jnp.float32)}, jax.random.PRNGKey(3)


def toy_config(num_steps: int) -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict({"train": dict(
      learning_rate=0.2, grad_clip_norm=5.0, perception_lr_scale=1.0, ema_decay=0.0,
      lr_warmup_steps=2, lr_decay_steps=-1,
      lr_final_fraction=0.1, beta=1.0, beta_cycle_steps=4, beta_warmup_steps=8,
      beta_ramp_fraction=0.5, num_steps=num_steps, log_every=5, checkpoint_every=3,
      keep_checkpoints=2, tensorboard=False)})


def _log(workdir):
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [json.loads(line) for line in f]


def test_fit_trains_logs_and_resumes_bitwise(tmp_path):
  whole, _ = train_loop.fit(toy_init, ToyLoss(), toy_batch, toy_config(12),
                            str(tmp_path / "whole"), progress=False)
  w = np.asarray(whole.params["w"])
  assert np.linalg.norm(w - W_TRUE) < 0.5 * np.linalg.norm(W_TRUE), w   # it learns
  log = _log(tmp_path / "whole")
  assert [r["step"] for r in log] == [1, 5, 10, 12]
  assert {"loss", "mse", "beta", "learning_rate", "grad_norm", "wall_s"} <= set(log[-1])
  assert log[-1]["mse"] < 0.3 * log[0]["mse"]
  # Stopped after 6 steps (checkpoint at 6), then rerun to 12: the same parameters, bitwise
  # (lr_decay_steps = -1 follows num_steps, so the short run is given the long run's decay).
  part = str(tmp_path / "part")
  short = toy_config(6)
  short.train.lr_decay_steps = 12
  train_loop.fit(toy_init, ToyLoss(), toy_batch, short, part, progress=False)
  long_ = toy_config(12)
  long_.train.lr_decay_steps = 12
  resumed, records = train_loop.fit(toy_init, ToyLoss(), toy_batch, long_, part,
                                    progress=False)
  assert int(resumed.step) == 12 and records[0]["step"] == 10
  np.testing.assert_array_equal(np.asarray(resumed.params["w"]), w)


def test_fit_keeps_an_ema_that_checkpoints_resume_and_readers_choose(tmp_path):
  """train.ema_decay > 0: the state carries the moving average of every step's parameters
  (with the (1 + s) / (10 + s) warm-up), checkpointed and resumed bitwise; load_params
  returns it with ema=True and the raw parameters otherwise."""
  from ilvm_jax import checkpoints
  cfg = toy_config(8)
  cfg.train.ema_decay = 0.5
  cfg.train.lr_decay_steps = 8
  whole, _ = train_loop.fit(toy_init, ToyLoss(), toy_batch, cfg, str(tmp_path / "whole"),
                            progress=False)
  # Replay the raw trajectory step by step and average it by hand.
  plain = toy_config(8)
  plain.train.lr_decay_steps = 8
  state = train_lib.new_state(*toy_init(), plain.train)
  assert state.ema_params is None
  step_fn = train_lib.make_step(ToyLoss(), train_lib.optimizer_config(plain.train))
  ema = np.zeros(3, np.float32)
  for s in range(8):
    state, _ = step_fn(state, toy_batch(s))
    d = min(0.5, (1.0 + s) / (10.0 + s))
    ema = d * ema + (1 - d) * np.asarray(state.params["w"])
  np.testing.assert_array_equal(np.asarray(whole.params["w"]), np.asarray(state.params["w"]))
  np.testing.assert_allclose(np.asarray(whole.ema_params["w"]), ema, rtol=1e-6)
  assert not np.allclose(ema, np.asarray(state.params["w"]))
  # Stopped at 3 (checkpoint), resumed to 8: the same average, bitwise.
  part = toy_config(3)
  part.train.ema_decay, part.train.lr_decay_steps = 0.5, 8
  train_loop.fit(toy_init, ToyLoss(), toy_batch, part, str(tmp_path / "part"), progress=False)
  resumed, _ = train_loop.fit(toy_init, ToyLoss(), toy_batch, cfg, str(tmp_path / "part"),
                              progress=False)
  np.testing.assert_array_equal(np.asarray(resumed.ema_params["w"]),
                                np.asarray(whole.ema_params["w"]))
  got_ema = checkpoints.load_params(str(tmp_path / "whole"), cfg.train, ema=True)
  got_raw = checkpoints.load_params(str(tmp_path / "whole"), cfg.train, ema=False)
  np.testing.assert_array_equal(np.asarray(got_ema["w"]), np.asarray(whole.ema_params["w"]))
  np.testing.assert_array_equal(np.asarray(got_raw["w"]), np.asarray(whole.params["w"]))
  # A run without an EMA: ema=True falls back to the raw parameters.
  no_ema, _ = train_loop.fit(toy_init, ToyLoss(), toy_batch, toy_config(3),
                             str(tmp_path / "plain"), progress=False)
  got = checkpoints.load_params(str(tmp_path / "plain"), cfg.train, ema=True)
  np.testing.assert_array_equal(np.asarray(got["w"]), np.asarray(no_ema.params["w"]))


def test_resuming_a_run_without_ema_with_ema_on_names_the_mismatch(tmp_path):
  from ilvm_jax import checkpoints
  train_loop.fit(toy_init, ToyLoss(), toy_batch, toy_config(3), str(tmp_path), progress=False)
  cfg = toy_config(6)
  cfg.train.ema_decay = 0.5
  with pytest.raises(checkpoints.CheckpointError, match=r"ema_params"):
    train_loop.fit(toy_init, ToyLoss(), toy_batch, cfg, str(tmp_path), progress=False)


@dataclasses.dataclass(frozen=True)
class TwoGroupLoss:
  """Least squares on a 'backbone' (perception group) and a 'decoder' (forecast) weight."""

  def __call__(self, params, batch, key, beta):
    w = params["backbone"]["w"] + params["decoder"]["w"]
    loss = jnp.mean((batch["x"] @ w - batch["y"]) ** 2)
    return loss, {"loss": loss}


def test_perception_lr_scale_multiplies_only_the_perception_updates():
  updates = {}
  for scale in (1.0, 3.0):
    params = {"backbone": {"w": jnp.zeros(3)}, "decoder": {"w": jnp.zeros(3)}}  # donated
    cfg = toy_config(4)
    cfg.train.perception_lr_scale = scale
    state = train_lib.new_state(params, jax.random.PRNGKey(0), cfg.train)
    step_fn = train_lib.make_step(TwoGroupLoss(), train_lib.optimizer_config(cfg.train))
    new, _ = step_fn(state, toy_batch(0))
    updates[scale] = jax.tree.map(np.asarray, new.params)
  np.testing.assert_allclose(updates[3.0]["backbone"]["w"], 3.0 * updates[1.0]["backbone"]["w"],
                             rtol=1e-6)
  np.testing.assert_array_equal(updates[3.0]["decoder"]["w"], updates[1.0]["decoder"]["w"])
  assert np.all(np.abs(updates[1.0]["backbone"]["w"]) > 0)


def test_fit_stops_on_a_non_finite_loss_naming_the_step(tmp_path):
  with pytest.raises(train_lib.NonFiniteError, match=r"non-finite value at step 1: loss, grad_norm"):
    train_loop.fit(toy_init, ToyLoss(nan=True), toy_batch, toy_config(4), str(tmp_path),
                   progress=False)


def test_fit_calls_on_step_and_logs_what_it_returns(tmp_path):
  seen = []

  def on_step(done, state):
    seen.append((done, int(state.step)))
    return {"val_probe": float(done)} if done == 2 else None

  train_loop.fit(toy_init, ToyLoss(), toy_batch, toy_config(3), str(tmp_path),
                 on_step=on_step, progress=False)
  assert seen == [(1, 1), (2, 2), (3, 3)]
  assert {"step": 2, "val_probe": 2.0} in _log(tmp_path)


@pytest.mark.parametrize("s,chunk", [(7, 3), (6, 3), (5, 8), (1, 1)])
def test_map_chunks_equals_one_pass(s, chunk):
  xs = {"a": jnp.arange(s * 2, dtype=jnp.float32).reshape(s, 2), "b": jnp.arange(s) * 1.0}
  fn = lambda t: {"y": t["a"] * 2.0 + t["b"][:, None], "n": t["b"] ** 2}
  got = sampling.map_chunks(fn, xs, chunk)
  want = fn(xs)
  for k in want:
    np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]))
    assert got[k].shape[0] == s


def test_resolve_chunk_balances_and_names_the_config_key():
  assert sampling.resolve_chunk(14, 15, 8) == 8          # two chunks of 8, not 14 + 1
  assert sampling.resolve_chunk(4, 3, 8) == 3
  assert sampling.resolve_chunk(0, 15, 8) >= 1           # auto
  with pytest.raises(ValueError, match="model.sample_chunk"):
    sampling.resolve_chunk(-1, 4, 8)
  with pytest.raises(ValueError, match="num_samples=0"):
    sampling.resolve_chunk(2, 0, 8)
