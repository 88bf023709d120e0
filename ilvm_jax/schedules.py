"""Schedules as pure functions of the training step (no mutable schedule objects).

The KL weight beta follows the cyclical annealing of Fu et al. (2019), "Cyclical Annealing
Schedule: A Simple Approach to Mitigating KL Vanishing", as the paper's supplementary
("Optimization Details") prescribes: "we perform warmup for 40k steps in 10k step cycles".

Within each cycle of `cycle_steps` steps beta ramps linearly from 0 (the first step of the
cycle) to `beta_max` over the first `ramp_fraction` of the cycle, then stays at `beta_max`
for the rest of the cycle. Once `warmup_steps` steps have passed, beta stays at `beta_max`.
The paper is silent on the ramp fraction; 0.5 is Fu et al.'s default (R = 0.5).
"""
from __future__ import annotations

from typing import Callable

import jax.numpy as jnp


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
  ramp = float(train_config.get("beta_ramp_fraction", 0.5))

  def schedule(step):
    return cyclic_beta(step, beta_max=beta_max, cycle_steps=cycle, warmup_steps=warmup,
                       ramp_fraction=ramp)

  # Validate eagerly so a bad config fails at build time, naming the key.
  if warmup > 0 and cycle <= 0:
    raise ValueError(f"train.beta_cycle_steps must be > 0 when train.beta_warmup_steps > 0, got {cycle}")
  if not 0.0 < ramp <= 1.0:
    raise ValueError(f"train.beta_ramp_fraction must be in (0, 1], got {ramp}")
  return schedule
