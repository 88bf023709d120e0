"""The experiments runner: every stage of a suite, resumable, under one workdir lock.

Every stage writes its output and a record W/stages/STAGE.json (`records.Stage`; heads and
eval per suite: heads_SUITE.json, eval_SUITE.json); a stage whose record exists is skipped,
and within heads / eval / planning every run whose output file exists is skipped, so a
killed run resumes by re-running the command. Changing the e2e training (e.g.
train.num_steps) in an existing W needs its downstream records and outputs removed (they
are not invalidated).
"""
from __future__ import annotations

import os
import sys
import time
from typing import Any

from absl import app, flags
from absl import logging as absl_logging
from ml_collections import config_flags

from ilvm_jax import cli, train_lib, workdir_lock
from ilvm_jax.experiments.cache import stage_cache
from ilvm_jax.experiments.e2e import stage_data, stage_e2e
from ilvm_jax.experiments.evaluation import stage_eval
from ilvm_jax.experiments.heads import stage_heads
from ilvm_jax.experiments.planning import stage_planning
from ilvm_jax.experiments.records import Stage, log, write_json
from ilvm_jax.experiments.report import stage_report, summary_name
from ilvm_jax.experiments.suites import (SUITES, planning_runs, suite_runs,
                                         validate_experiments_config,
                                         validate_planning_config)


@workdir_lock.exclusive_workdir("running experiments", validate=validate_experiments_config)
def run_experiments(config, workdir: str, suite: str = "all") -> dict:
  """Runs (or resumes) every stage of `suite` in `workdir` (holding WORKDIR/LOCK: one run
  per workdir); returns summary.json's dict."""
  validate_experiments_config(config)
  runs = suite_runs(config, suite)
  if suite in ("planning", "all"):
    validate_planning_config(config)
  train_lib.setup_prng(config.train)
  os.makedirs(workdir, exist_ok=True)
  timings: dict[str, Any] = {}

  def run_stage(name, fn, key=None):
    """Runs stage `name` unless its record exists; its wall time goes to timings[key]."""
    key = key or name
    st = Stage(workdir, name)
    if st.done:
      log(f"stage {name}: skipped ({st.path} exists)")
      timings[key] = "skipped"
      return st.record()
    log(f"stage {name}: running")
    t0 = time.perf_counter()
    rec = st.finish(t0, info=fn())
    timings[key] = time.perf_counter() - t0
    log(f"stage {name}: done in {timings[key]:.1f} s")
    return rec

  run_stage("data", lambda: stage_data(config, workdir))
  run_stage("e2e", lambda: stage_e2e(config, workdir))
  run_stage("cache", lambda: stage_cache(config, workdir))
  # heads / eval: one record per suite content; per-run outputs make them resumable too.
  run_stage(f"heads_{suite}", lambda: stage_heads(config, workdir, runs), key="heads")
  if suite != "planning":
    run_stage(f"eval_{suite}", lambda: stage_eval(config, workdir, runs), key="eval")
  if suite in ("planning", "all"):
    run_stage("planning", lambda: stage_planning(config, workdir, planning_runs(config)))
  t0 = time.perf_counter()
  summary = stage_report(config, workdir, suite, runs, timings)
  timings["report"] = time.perf_counter() - t0
  summary["this_invocation"] = timings
  write_json(os.path.join(workdir, "results", summary_name(suite)), summary)
  for p in summary["tables"]:
    log(f"wrote {os.path.join(workdir, 'results', p)}")
  return summary


def main(argv=None) -> int:
  """python -m ilvm_jax.experiments --suite S --workdir W [--config C] [--config.K=V ...];
  prints the suite's tables."""
  config_flags.DEFINE_config_file("config", "configs/default.py",
                                  "Configuration file (a get_config() module).",
                                  lock_config=True)
  flags.DEFINE_enum("suite", "all", list(SUITES), "Which suite to run.")
  flags.DEFINE_string("workdir", "runs/experiments", "Output directory (resumable).")
  FLAGS = flags.FLAGS
  for name in ("config", "suite", "workdir"):  # --help lists the program's key flags
    FLAGS.register_key_flag_for_module(sys.argv[0], FLAGS[name])

  def _main(argv_):
    if len(argv_) > 1:
      raise app.UsageError(f"unexpected arguments: {argv_[1:]}")
    if not FLAGS["verbosity"].present:
      absl_logging.set_verbosity(absl_logging.WARNING)
    train_lib.setup_compilation_cache(FLAGS.config.train.compilation_cache_dir)
    s = run_experiments(FLAGS.config, FLAGS.workdir, FLAGS.suite)
    for t in s["tables"]:
      with open(os.path.join(FLAGS.workdir, "results", t)) as fh:
        print(fh.read())
  app.run(cli.absl_main(_main, "ilvm_jax.experiments"), argv=argv,
          flags_parser=cli.parse_flags)
  return 0
