"""Schedules as pure functions of the training step (no mutable schedule objects).

The KL weight beta follows the cyclical annealing of Fu et al. (2019), "Cyclical Annealing
Schedule: A Simple Approach to Mitigating KL Vanishing", as the paper's supplementary
("Optimization Details") prescribes: "we perform warmup for 40k steps in 10k step cycles".

Within each cycle of `cycle_steps` steps beta ramps linearly from 0 (the first step of the
cycle) to `beta_max` over the first `ramp_fraction` of the cycle, then stays at `beta_max`
for the rest of the cycle. Once `warmup_steps` steps have passed, beta stays at `beta_max`.
The paper is silent on the ramp fraction; 0.5 is Fu et al.'s default (R = 0.5).

The learning rate (`warmup_cosine_lr`) is a function of the step too: a linear warmup then a
cosine decay to a fraction of the peak. The paper trains with a constant 1.25e-5 for a long
time on GPUs; on the CPU budget (about a thousand steps) a decaying rate reaches a lower loss
in the same steps (our choice; `train.lr_decay_steps = 0` gives the constant rate).
"""
from __future__ import annotations

from typing import Callable

import jax.numpy as jnp


# Train-config keys the schedules read (make_beta_schedule, make_lr_schedule; num_steps only
# through lr_decay_steps = -1, which step configs resolve).
TRAIN_KEYS = ("beta", "beta_cycle_steps", "beta_warmup_steps", "beta_ramp_fraction",
              "learning_rate", "lr_warmup_steps", "lr_decay_steps", "lr_final_fraction")


def cyclic_beta(step, *, beta_max: float, cycle_steps: int, warmup_steps: int,
                ramp_fraction: float = 0.5):
  """Cyclical KL-weight annealing (Fu et al. 2019).

  Args:
    step: () int training step (0-based; a python int, numpy or jax scalar, or an array).
    beta_max: the peak (and final) KL weight (paper: 0.05).
    cycle_steps: length of one annealing cycle, steps (paper: 10k).
    warmup_steps: number of steps with cycling; from this step on beta == beta_max
      (paper: 40k). 0 disables annealing (constant beta_max).
    ramp_fraction: fraction of each cycle over which beta rises linearly from 0, in (0, 1].
  Returns:
    float32 array of the shape of `step`: beta at that step. At the first step of every
    cycle (step % cycle_steps == 0, step < warmup_steps) beta is exactly 0; at
    step % cycle_steps >= ramp_fraction * cycle_steps it is exactly beta_max.
  """
  if warmup_steps > 0 and cycle_steps <= 0:
    raise ValueError(f"train.beta_cycle_steps must be > 0 when warmup_steps > 0, got {cycle_steps}")
  if not 0.0 < ramp_fraction <= 1.0:
    raise ValueError(f"ramp_fraction must be in (0, 1], got {ramp_fraction}")
  step = jnp.asarray(step)
  if warmup_steps <= 0:
    return jnp.full(step.shape, beta_max, jnp.float32)
  ramp_steps = ramp_fraction * cycle_steps
  phase = jnp.mod(step, cycle_steps).astype(jnp.float32)
  beta = beta_max * jnp.minimum(phase / ramp_steps, 1.0)
  return jnp.where(step >= warmup_steps, jnp.float32(beta_max), beta).astype(jnp.float32)


def make_beta_schedule(train_config) -> Callable:
  """The beta schedule of a `config.train` ConfigDict: `step -> beta`.

  Reads train.beta (peak), train.beta_cycle_steps, train.beta_warmup_steps and
  train.beta_ramp_fraction (0.5 when absent).
  """
  beta_max = float(train_config.beta)
  cycle = int(train_config.beta_cycle_steps)
  warmup = int(train_config.beta_warmup_steps)
  ramp = float(train_config.beta_ramp_fraction)

  def schedule(step):
    return cyclic_beta(step, beta_max=beta_max, cycle_steps=cycle, warmup_steps=warmup,
                       ramp_fraction=ramp)

  # Validate eagerly so a bad config fails at build time, naming the key.
  if warmup > 0 and cycle <= 0:
    raise ValueError(f"train.beta_cycle_steps must be > 0 when train.beta_warmup_steps > 0, got {cycle}")
  if not 0.0 < ramp <= 1.0:
    raise ValueError(f"train.beta_ramp_fraction must be in (0, 1], got {ramp}")
  return schedule


def warmup_cosine_lr(step, *, peak: float, warmup_steps: int, decay_steps: int,
                     final_fraction: float = 0.05):
  """Learning rate at `step`: linear warmup, then cosine decay, then constant.

  Args:
    step: () int training step (0-based), python / numpy / jax scalar or array.
    peak: the rate after warmup (train.learning_rate).
    warmup_steps: steps of linear rise from peak / warmup_steps (step 0) to peak (step
      warmup_steps - 1); 0: no warmup.
    decay_steps: the step where the cosine decay ends (counted from 0, warmup included);
      0: no decay (constant peak after warmup). Must be 0 or > warmup_steps.
    final_fraction: the rate from decay_steps on is final_fraction * peak.
  Returns:
    float32 array of the shape of `step`.
  """
  if warmup_steps < 0 or decay_steps < 0:
    raise ValueError(f"lr warmup_steps / decay_steps must be >= 0, got {warmup_steps}, {decay_steps}")
  if decay_steps and decay_steps <= warmup_steps:
    raise ValueError(f"lr decay_steps ({decay_steps}) must exceed warmup_steps ({warmup_steps})")
  step = jnp.asarray(step).astype(jnp.float32)
  lr = jnp.full(step.shape, peak, jnp.float32)
  if decay_steps:
    frac = jnp.clip((step - warmup_steps) / (decay_steps - warmup_steps), 0.0, 1.0)
    lr = peak * (final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + jnp.cos(jnp.pi * frac)))
  if warmup_steps:
    lr = jnp.where(step < warmup_steps, peak * (step + 1.0) / warmup_steps, lr)
  return lr.astype(jnp.float32)


def lr_decay_steps(train_config) -> int:
  """train.lr_decay_steps, where -1 means train.num_steps."""
  d = int(train_config.lr_decay_steps)
  return int(train_config.num_steps) if d == -1 else d


def make_lr_schedule(train_config) -> Callable:
  """The learning-rate schedule of a `config.train`: `step -> lr`.

  Reads train.learning_rate (peak), train.lr_warmup_steps, train.lr_decay_steps (0: constant
  after the warmup; -1: train.num_steps) and train.lr_final_fraction.
  Validates eagerly, naming the key.
  """
  peak = float(train_config.learning_rate)
  warmup = int(train_config.lr_warmup_steps)
  decay = lr_decay_steps(train_config)
  final = float(train_config.lr_final_fraction)
  if warmup < 0:
    raise ValueError(f"config key 'train.lr_warmup_steps' must be >= 0, got {warmup}")
  if decay < 0 or (decay and decay <= warmup):
    raise ValueError(f"config key 'train.lr_decay_steps' must be 0, -1 or > "
                     f"train.lr_warmup_steps ({warmup}), got {decay}")
  if not 0.0 <= final <= 1.0:
    raise ValueError(f"config key 'train.lr_final_fraction' must be in [0, 1], got {final}")

  def schedule(step):
    return warmup_cosine_lr(step, peak=peak, warmup_steps=warmup, decay_steps=decay,
                            final_fraction=final)

  return schedule
