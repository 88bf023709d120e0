"""Which runs a suite trains and tabulates, and the checks of its config sections.

The head lists and betas come from `config.experiments` (configs/default.py); nothing here
repeats them.
"""
from __future__ import annotations

import math

from ilvm_jax import eval_lib

SUITES = ("table1", "ablations", "beta", "planning", "all")
E2E_RUN = "ilvm_e2e"
MODES = ("detections", "gt_boxes")
REFERENCE_ROWS = ("constant_velocity", "ground_truth")
ILVM_HEAD_LABEL = "ILVM (head on cached features)"
E2E_LABEL = "ILVM (end to end)"


def scr_key(data_config) -> str:
  """The row key of the collision rate at the full horizon, e.g. 'scr_5s'."""
  return f"scr_{int(data_config.num_future) * float(data_config.future_dt_s):g}s"


def beta_run_name(beta: float) -> str:
  return f"ilvm_beta{float(beta):g}"


def _beta_run(beta: float, beta0: float) -> str:
  """The run of peak `beta`: 'ilvm' itself at train.beta (not trained twice)."""
  return "ilvm" if math.isclose(float(beta), beta0) else beta_run_name(beta)


def suite_runs(config, suite: str) -> list[tuple[str, str, float]]:
  """The (run name, head name, beta peak) triples a suite trains, each once.

  table1 and planning: `experiments.table1_heads`; ablations: `experiments.ablation_heads`;
  beta: the 'ilvm' head at every `experiments.betas` (the one equal to train.beta is the
  'ilvm' run); all: the union.
  """
  if suite not in SUITES:
    raise ValueError(f"--suite {suite!r}, want one of {SUITES}")
  e, beta0 = config.experiments, float(config.train.beta)
  runs: list[tuple[str, str, float]] = []
  if suite in ("table1", "planning", "all"):
    runs += [(h, h, beta0) for h in e.table1_heads]
  if suite in ("ablations", "all"):
    runs += [(h, h, beta0) for h in e.ablation_heads]
  if suite in ("beta", "all"):
    for b in e.betas:
      runs.append(("ilvm", "ilvm", beta0) if math.isclose(float(b), beta0)
                  else (beta_run_name(b), "ilvm", float(b)))
  seen, out = set(), []
  for r in runs:
    if r[0] not in seen:
      seen.add(r[0])
      out.append(r)
  return out


def planning_runs(config) -> list[tuple[str, str, float]]:
  """The (run, head, beta) triples planned on: the table1 runs (the e2e ILVM is added)."""
  return suite_runs(config, "table1")


def suite_table_runs(config, suite: str) -> list[tuple[str, str]]:
  """(label, run) rows of one suite's table (before the reference rows)."""
  e = config.experiments
  heads = {"table1": e.table1_heads, "ablations": e.ablation_heads}.get(suite)
  if heads is not None:
    return [(E2E_LABEL, E2E_RUN)] + [((ILVM_HEAD_LABEL if h == "ilvm" else h), h)
                                     for h in heads]
  if suite == "beta":
    beta0 = float(config.train.beta)
    return [(f"beta = {float(b):g}", _beta_run(b, beta0)) for b in e.betas]
  raise ValueError(suite)


def _positive_int(section: str, key: str, v) -> None:
  if not isinstance(v, int) or isinstance(v, bool) or v < 1:
    raise ValueError(f"config key '{section}.{key}' must be a positive int, got {v!r}")


def validate_experiments_config(config) -> None:
  e = config.get("experiments")
  if e is None:
    raise ValueError("config has no 'experiments' section (see configs/default.py)")
  for key in ("head_steps", "head_batch_size", "num_samples", "eval_batch_size", "log_every"):
    _positive_int("experiments", key, e[key])
  if not float(e.head_learning_rate) > 0:
    raise ValueError("config key 'experiments.head_learning_rate' must be positive, got "
                     f"{e.head_learning_rate}")
  if not all(float(b) >= 0 for b in e.betas):
    raise ValueError(f"config key 'experiments.betas' must be >= 0, got {e.betas}")
  # The e2e stage's eval.* keys and the sampler's model.* keys (the latent heads sample with
  # model.sample_correlation too).
  eval_lib.validate_eval_config(config)


def validate_planning_config(config) -> None:
  """The planning suite's keys (the planner checks its own weights and steps)."""
  if config.get("planning") is None:
    raise ValueError("config has no 'planning' section (see configs/default.py)")
  _positive_int("planning", "num_samples", config.planning.get("num_samples"))
