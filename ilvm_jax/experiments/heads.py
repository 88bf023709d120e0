"""Stage heads: every forecasting head trained on the frozen, cached train features.

Adam (`experiments.head_learning_rate`, clipped at `train.grad_clip_norm`),
`experiments.head_steps` steps of `experiments.head_batch_size` scenes, cyclic beta (Fu et
al.) with the run's peak over `experiments.head_beta_cycle_steps` / `head_beta_warmup_steps`.
Parameters go to W/heads/RUN.msgpack (flax.serialization), the loss log to W/heads/RUN.json.
"""
from __future__ import annotations

import functools
import os
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import serialization

from ilvm_jax import heads as heads_lib
from ilvm_jax import schedules, train_lib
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


def _make_head_fns(head, learning_rate: float, clip: float):
  """(optimizer, jitted train_step, jitted sample) of a head; beta is a traced argument."""
  tx = train_lib.make_optimizer(ml_collections.ConfigDict(
      dict(learning_rate=learning_rate, grad_clip_norm=clip)))

  def loss_fn(params, batch, beta, key):
    return head.apply({"params": params}, *_loss_args(batch), beta, method="loss",
                      rngs={"sample": key})

  @functools.partial(jax.jit, donate_argnums=(0, 1))
  def step(params, opt_state, batch, beta, key):
    (loss, m), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, beta, key)
    updates, opt_state = tx.update(grads, opt_state, params)
    params = optax.apply_updates(params, updates)
    m = dict(m)
    m.update(loss=loss, grad_norm=optax.tree.norm(grads))
    return params, opt_state, m

  @functools.partial(jax.jit, static_argnames=("num_samples",))
  def sample(params, x, xy, yaw, valid, key, num_samples):
    return head.apply({"params": params}, x, xy, yaw, valid, num_samples, method="sample",
                      rngs={"sample": key})

  return tx, step, sample


# Per (head module, lr, clip): the beta sweep and the later stages compile each head once.
_cached_head_fns = functools.lru_cache(maxsize=None)(_make_head_fns)


def head_fns(config, head):
  """(optimizer, train_step, sample) of `head`, cached when the module is hashable."""
  args = (head, float(config.experiments.head_learning_rate),
          float(config.train.grad_clip_norm))
  try:
    hash(args)
  except TypeError:
    return _make_head_fns(*args)
  return _cached_head_fns(*args)


def head_beta_schedule(config, beta: float) -> Callable:
  """step -> the KL weight of a head run with peak `beta`."""
  e = config.experiments
  return lambda step: schedules.cyclic_beta(
      step, beta_max=float(beta), cycle_steps=int(e.head_beta_cycle_steps),
      warmup_steps=int(e.head_beta_warmup_steps),
      ramp_fraction=float(config.train.beta_ramp_fraction))


def train_head(config, head, cache: ActorFeatureCache, beta: float,
               run: str) -> tuple[Any, dict]:
  """Trains one head on the train cache. Returns (params, log dict).

  Batches: step s takes `head_batch_size` scenes drawn without replacement with
  `np.random.default_rng([seed, s])` (a pure function of the step). A non-finite loss or
  gradient raises train_lib.NonFiniteError naming the run and step.
  """
  e = config.experiments
  params = init_head(head, config, cache)["params"]
  tx, step_fn, _ = head_fns(config, head)
  opt_state = tx.init(params)
  schedule = head_beta_schedule(config, beta)
  m_scenes = cache.num_scenes
  bs = min(int(e.head_batch_size), m_scenes)
  base = jax.random.PRNGKey(int(config.seed) + 7)
  records, t0 = [], time.perf_counter()
  num_steps = int(e.head_steps)
  for s in range(num_steps):
    idx = np.sort(np.random.default_rng([int(config.seed), s]).choice(m_scenes, bs,
                                                                     replace=False))
    beta_s = schedule(s)
    params, opt_state, m = step_fn(params, opt_state, head_inputs(cache, idx), beta_s,
                                   jax.random.fold_in(base, s))
    if (s + 1) % int(e.log_every) == 0 or s + 1 == num_steps:
      m = {k: float(np.asarray(v)) for k, v in jax.device_get(m).items()}
      bad = train_lib.nonfinite_terms(m)
      if bad:
        raise train_lib.NonFiniteError(f"head run {run!r}: non-finite {', '.join(bad)} at "
                                       f"step {s + 1}")
      records.append(dict(step=s + 1, beta=float(beta_s), wall_s=time.perf_counter() - t0,
                          **m))
  return params, dict(run=run, steps=num_steps, batch_size=bs, beta=float(beta),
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


def head_sampler(config, head, params) -> Callable:
  """`sampler(x, xy, yaw, valid, key, S)` -> (S, B, N, T, 2) ego-frame samples of a head."""
  _, _, sample = head_fns(config, head)

  def sampler(x, xy, yaw, valid, key, num_s):
    y = sample(params, x, xy, yaw, valid, key, num_samples=int(num_s))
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
    params, run_log = train_head(config, make_head(config, head_name), cache, beta, run)
    run_log["head"] = head_name
    save_head(path, params)
    write_json(log_path, run_log)
    info[run] = run_log
    log(f"head {run}: done in {run_log['wall_s']:.1f} s, last loss "
        f"{run_log['log'][-1]['loss']:.4g}")
  return {r: dict(wall_s=v["wall_s"], final=v["log"][-1] if v["log"] else None)
          for r, v in info.items()}
