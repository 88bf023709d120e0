"""The markdown of the reports: forecasting tables (paper Tables 1 and 4, the beta sweep),
the protocol header, and the planning tables (paper Table 3). Pure functions of the stage
records and per-run results."""
from __future__ import annotations

from ilvm_jax.experiments.suites import MODES, scr_key, suite_table_runs
from ilvm_jax.planning import open_loop

# (markdown header, row key); the SCR key is horizon dependent (`scr_key`).
COLUMNS = (("SCR_{h} %", "scr"), ("minSFDE m", "min_sfde"), ("minSADE m", "min_sade"),
           ("meanSFDE m", "mean_sfde"), ("meanSADE m", "mean_sade"), ("minADE m", "min_ade"),
           ("minFDE m", "min_fde"))
SUITE_TITLES = {"table1": "ILVM vs baselines (paper Table 1)",
                "ablations": "Ablations M1-M5 (paper Table 4)",
                "beta": "KL weight beta (paper supplementary, 'Ablation -- KL Term')"}
MODE_TITLES = {"detections": "detections (true positives at the recall operating point)",
               "gt_boxes": "ground-truth boxes (oracle perception)"}
# (reference forecaster of `planning.open_loop`, table label)
PLANNING_REFERENCES = (("oracle", "ground-truth future (oracle forecast)"),
                       ("constant_velocity", "constant velocity (reference)"),
                       ("no_forecast", "static actors (reference)"))
PLANNING_MODE_TITLES = {
    "detections": "detections (the real system: every detection above the recall-point "
                  "threshold is an obstacle, missed actors are not)",
    "gt_boxes": "ground-truth boxes (oracle perception)"}


def _fmt(v) -> str:
  return "n/a" if v is None else f"{v:.2f}"


def markdown_table(config, rows: list[tuple[str, dict]]) -> str:
  """Rows (label, reduce_rows row) -> a markdown table with the paper's columns."""
  h = f"{int(config.data.num_future) * float(config.data.future_dt_s):g}s"
  key_scr = scr_key(config.data)
  head = "| model | " + " | ".join(c.format(h=h) for c, _ in COLUMNS) + " |"
  sep = "|---|" + "---:|" * len(COLUMNS)
  lines = [head, sep]
  for label, r in rows:
    vals = [r.get(key_scr if k == "scr" else k) for _, k in COLUMNS]
    lines.append(f"| {label} | " + " | ".join(_fmt(v) for v in vals) + " |")
  return "\n".join(lines)


def suite_markdown(config, suite: str, evals: dict) -> str:
  """One suite's two markdown tables (detections, ground-truth boxes) from the eval dicts
  {run: W/eval/RUN.json}."""
  parts = []
  table_runs = suite_table_runs(config, suite)
  first_run = table_runs[0][1]
  for mode in MODES:
    rows = [(label, evals[run][mode]["model"]) for label, run in table_runs if run in evals]
    missing = [label for label, run in table_runs if run not in evals]
    if suite != "beta" and first_run in evals:
      ref = evals[first_run][mode]
      rows += [("constant velocity (reference)", ref["constant_velocity"]),
               ("ground truth (reference)", ref["ground_truth"])]
    parts.append(f"### {SUITE_TITLES[suite]}: {MODE_TITLES[mode]}\n")
    parts.append(markdown_table(config, rows))
    if missing:
      parts.append(f"\nNot evaluated (did not finish): {', '.join(missing)}")
    parts.append("")
  return "\n".join(parts)


def protocol_header(config, data_info: dict, cache_info: dict) -> str:
  """Bullets naming the dataset, splits, detection threshold and head recipe."""
  e = config.experiments
  lines = []
  st = data_info.get("stats", {})
  sp = data_info.get("splits", {})
  if st:
    lines.append(f"Dataset: {st['num_scenes']} scenes, {st['num_actors_total']} actors, "
                 f"{st['num_networks']} road networks ({data_info.get('data_dir')}).")
  cs = cache_info.get("splits", {})
  if sp:
    lines.append("Splits (disjoint networks): " + "; ".join(
        f"{k} {v['num_scenes']} scenes / {cs.get(k, {}).get('num_actors', '?')} actors / "
        f"{len(v['networks'])} networks" for k, v in sp.items()) + ".")
  cal = cache_info.get("calibration", {})
  t = cs.get("test", {})
  if cal:
    lines.append(f"Detections: score threshold {cal.get('score_threshold')} for recall "
                 f"{config.eval.recall_point} on val (achieved "
                 f"{cal.get('recall_point_achieved')}); test TP {t.get('num_tp')}, FP "
                 f"{t.get('num_fp')}, FN {t.get('num_fn')}.")
  lines.append(f"S = {e.num_samples} scene samples. Heads trained for {e.head_steps} steps "
               f"(batch {e.head_batch_size} scenes, Adam lr {e.head_learning_rate}) on frozen "
               f"actor features of the end-to-end ILVM (checkpoint step "
               f"{cache_info.get('checkpoint_step')}); 'ILVM (end to end)' is that model's own "
               "prior and decoder.")
  return "\n".join("- " + l for l in lines)


def planning_markdown(config, run_names, results: dict, references: dict,
                      logged_ego: dict | None, cache_info: dict) -> tuple[str, dict]:
  """planning.md's text (one table per perception mode, references in the oracle
  perception table) and {mode: {row label: evaluate_planner dict without per-scene rows}}.

  run_names: the runs planned on, in table order; results: {run: W/planning/RUN.json} of
  those that finished; references: {label: W/planning/reference_NAME.json}; logged_ego:
  W/planning/logged_ego.json (or None).
  """
  labels = {run: label for label, run in suite_table_runs(config, "table1")}
  strip = lambda d: {k: v for k, v in d.items() if k != "per_scene"}
  any_row = next(iter(references.values()), None) or next(
      (r[m] for r in results.values() for m in MODES), None)
  t = cache_info.get("splits", {}).get("test", {})
  lines = ["# planning (paper Table 3): open-loop ego planning on the forecasts\n"]
  if any_row:
    lines.append(
        f"- {any_row['num_scenes']} test scenes; K = {any_row['num_candidates']} candidate "
        f"ego trajectories per scene; S = {config.planning.num_samples} scene samples per "
        "model (references: one sample); metrics against the logged future "
        "(`ilvm_jax.planning.open_loop`).")
    lines.append(f"- Some candidate avoids every logged actor in {any_row['free_path_pct']:.1f}"
                 " % of scenes (the collision floor of any forecaster is 100 minus that).")
  if logged_ego is not None:
    lines.append(f"- The logged (human) ego progresses {logged_ego['progress_5s_m']:.2f} m in "
                 f"5 s on average ({logged_ego['num_scenes_valid_5s']} scenes with a logged "
                 "5 s waypoint).")
  if t:
    lines.append(f"- Detections on test: {t.get('num_detections')} boxes, {t.get('num_tp')} "
                 f"true positives, {t.get('num_fp')} false positives, {t.get('num_fn')} "
                 "missed actors (the planner cannot avoid a missed actor).")
  lines.append("- References plan on the ground-truth actors (oracle perception).\n")
  tables = {}
  for mode in MODES:
    rows = {labels.get(run, run): strip(r[mode]) for run, r in results.items()}
    if mode == "gt_boxes":
      rows.update({label: strip(r) for label, r in references.items()})
    tables[mode] = rows
    lines.append(f"### Planning on {PLANNING_MODE_TITLES[mode]}\n")
    lines.append(open_loop.planning_table(rows))
  missing = [run for run in run_names if run not in results]
  if missing:
    lines.append(f"Not planned (did not finish): {', '.join(missing)}\n")
  return "\n".join(lines), tables

