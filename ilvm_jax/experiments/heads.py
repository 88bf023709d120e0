"""Stage heads: every forecasting head trained on the frozen, cached train features.

Through the model's own step and loop (`train_lib.train_step`, `train_loop.fit`): Adam
(`experiments.head_learning_rate`, clipped at `train.grad_clip_norm`),
`experiments.head_steps` steps of `experiments.head_batch_size` scenes, cyclic beta (Fu et
al.) with the run's peak over `experiments.head_beta_cycle_steps` / `head_beta_warmup_steps`
(`head_fit_config`). The run's checkpoint and metrics.jsonl are in W/heads/RUN/; the final
parameters go to W/heads/RUN.msgpack (flax.serialization), the loss log to W/heads/RUN.json.
"""
from __future__ import annotations

import dataclasses
import functools
import os
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import serialization

from ilvm_jax import heads as heads_lib
from ilvm_jax import metric_writer, train_lib, train_loop
from ilvm_jax.experiments.cache import ActorFeatureCache, load_cache
from ilvm_jax.experiments.records import log, read_json, write_json
from ilvm_jax.model.latent import actor_to_ego


def head_path(workdir: str, run: str, ext: str = "msgpack") -> str:
  return os.path.join(workdir, "heads", f"{run}.{ext}")


def make_head(config, head_name: str):
  return heads_lib.make_head(head_name, ml_collections.FrozenConfigDict(config.model),
                             int(config.data.num_future))


def head_inputs(cache: ActorFeatureCache, idx, mode: str = "gt_boxes") -> dict:
  """The head inputs of cache scenes `idx` in perception `mode` (gt_boxes: with the
  actor-frame targets; detections: none)."""
  b = cache.boxes(mode)
  out = dict(x=b.features[idx], xy_m=b.xy_m[idx], yaw_rad=b.yaw_rad[idx], valid=b.valid[idx])
  if mode != "detections":
    out.update(target=cache.motion.target_xy_m[idx], target_valid=cache.motion.target_valid[idx])
  return out


def _loss_args(b: dict) -> tuple:
  return b["x"], b["xy_m"], b["yaw_rad"], b["valid"], b["target"], b["target_valid"]


def init_head(head, config, cache: ActorFeatureCache):
  """Head variables initialised from config.seed on the first train scene."""
  b = head_inputs(cache, np.arange(1))
  k1, k2 = jax.random.split(jax.random.PRNGKey(int(config.seed)))
  return jax.jit(lambda b_, beta: head.init({"params": k1, "sample": k2}, *_loss_args(b_),
                                            beta, method="loss"))(b, jnp.float32(0.0))


@dataclasses.dataclass(frozen=True)
class HeadLoss:
  """A head's 'loss' as the shared step's `loss_fn(params, batch, key, beta)` (`train_lib.
  train_step`); hashable by value, so equal head runs share one compiled step."""
  head: Any

  def __call__(self, params, batch, key, beta):
    return self.head.apply({"params": params}, *_loss_args(batch), beta, method="loss",
                           rngs={"sample": key})


@functools.partial(jax.jit, static_argnames=("head", "num_samples"))
def _sample(head, params, x, xy, yaw, valid, key, num_samples):
  return head.apply({"params": params}, x, xy, yaw, valid, num_samples, method="sample",
                    rngs={"sample": key})


def head_fit_config(config, beta: float) -> ml_collections.ConfigDict:
  """The `train` section `train_loop.fit` runs a head with: Adam at a constant
  `experiments.head_learning_rate`, clipped at `train.grad_clip_norm`, cyclic beta with peak
  `beta` over `experiments.head_beta_cycle_steps` / `head_beta_warmup_steps`,
  `experiments.head_steps` steps, one checkpoint at the end, no TensorBoard."""
  e, t = config.experiments, config.train
  return ml_collections.ConfigDict({"train": dict(
      learning_rate=float(e.head_learning_rate), grad_clip_norm=float(t.grad_clip_norm),
      perception_lr_scale=1.0, ema_decay=0.0,
      lr_warmup_steps=0, lr_decay_steps=0, lr_final_fraction=1.0, beta=float(beta),
      beta_cycle_steps=int(e.head_beta_cycle_steps),
      beta_warmup_steps=int(e.head_beta_warmup_steps),
      beta_ramp_fraction=float(t.beta_ramp_fraction), num_steps=int(e.head_steps),
      log_every=int(e.log_every), checkpoint_every=int(e.head_steps), keep_checkpoints=1,
      tensorboard=False)})


def train_head(config, head, cache: ActorFeatureCache, beta: float,
               run: str, workdir: str) -> tuple[Any, dict]:
  """Trains one head on the train cache with `train_loop.fit` in WORKDIR/heads/RUN
  (checkpoint, metrics.jsonl; a killed run resumes). Returns (params, log dict).

  Batches: step s takes `head_batch_size` scenes drawn without replacement with
  `np.random.default_rng([seed, s])` (a pure function of the step); step keys fold the step
  into PRNGKey(seed + 7). A non-finite loss or gradient raises train_lib.NonFiniteError
  naming the run and step.
  """
  m_scenes = cache.num_scenes
  bs = min(int(config.experiments.head_batch_size), m_scenes)
  seed = int(config.seed)

  def batch_fn(s):
    idx = np.sort(np.random.default_rng([seed, s]).choice(m_scenes, bs, replace=False))
    return head_inputs(cache, idx)

  run_dir = os.path.join(workdir, "heads", run)
  fit_config = head_fit_config(config, beta)
  t0 = time.perf_counter()
  try:
    state, _ = train_loop.fit(
        lambda: (init_head(head, config, cache)["params"], jax.random.PRNGKey(seed + 7)),
        HeadLoss(head), batch_fn, fit_config, run_dir, progress=False)
  except train_lib.NonFiniteError as err:
    raise train_lib.NonFiniteError(f"head run {run!r}: {err}") from None
  records = [r for r in metric_writer.read_records(run_dir) if "loss" in r]
  return jax.device_get(state.params), dict(
      run=run, steps=int(fit_config.train.num_steps), batch_size=bs, beta=float(beta),
      wall_s=time.perf_counter() - t0, log=records)


def save_head(path: str, params) -> None:
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path + ".tmp", "wb") as f:
    f.write(serialization.to_bytes(jax.device_get(params)))
  os.replace(path + ".tmp", path)


def load_head(path: str, template):
  """Params of W/heads/RUN.msgpack restored into the structure of `template`."""
  with open(path, "rb") as f:
    return serialization.from_bytes(jax.device_get(template), f.read())


def head_sampler(head, params) -> Callable:
  """`sampler(x, xy, yaw, valid, key, S)` -> (S, B, N, T, 2) ego-frame samples of a head."""
  def sampler(x, xy, yaw, valid, key, num_s):
    y = _sample(head, params, x, xy, yaw, valid, key, num_samples=int(num_s))
    return actor_to_ego(y, jnp.asarray(xy), jnp.asarray(yaw))
  return sampler


def stage_heads(config, workdir: str, runs) -> dict:
  """Trains every (run, head, beta) of `runs` whose W/heads/RUN.{msgpack,json} is missing."""
  cache = load_cache(workdir, "train")
  info = {}
  for run, head_name, beta in runs:
    path, log_path = head_path(workdir, run), head_path(workdir, run, "json")
    if os.path.exists(path) and os.path.exists(log_path):
      log(f"head {run}: skipped ({path} exists)")
      info[run] = read_json(log_path)
      continue
    log(f"head {run}: training {head_name} (beta peak {beta:g}, "
        f"{config.experiments.head_steps} steps)")
    params, run_log = train_head(config, make_head(config, head_name), cache, beta, run,
                                 workdir)
    run_log["head"] = head_name
    save_head(path, params)
    write_json(log_path, run_log)
    info[run] = run_log
    log(f"head {run}: done in {run_log['wall_s']:.1f} s, last loss "
        f"{run_log['log'][-1]['loss']:.4g}")
  return {r: dict(wall_s=v["wall_s"], final=v["log"][-1] if v["log"] else None)
          for r, v in info.items()}
