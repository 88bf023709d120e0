"""Validation learning curves: detection AP, minSFDE and SCR_5s (ILVM and constant velocity)
against the training step, for one or more runs, as one PNG and a printed table.

    python -m ilvm_jax.curves --config configs/many_networks.py --out curves.png \
        runs/many runs/many_s1
    python -m ilvm_jax.curves ... --from_checkpoints --scenes 60 WORKDIR

By default the points are the `val_*` records training logged in WORKDIR/metrics.jsonl
(`train.val_eval_every`). With --from_checkpoints every checkpoint kept in the workdir is
evaluated instead (`validation.validation_summary` on the first --scenes val scenes), which also
serves runs trained before forecasting metrics were logged.
"""
from __future__ import annotations

import json
import os
import sys

PANELS = (("detection AP (val)", (("det_ap_iou05", "AP@0.5", "-"), ("det_ap_iou07", "AP@0.7", ":"))),
          ("minSFDE (val), m", (("min_sfde", "ILVM", "-"), ("cv_min_sfde", "CV", "--"))),
          ("SCR_5s (val), %", (("scr_5s", "ILVM", "-"), ("cv_scr_5s", "CV", "--"))))


def records_from_jsonl(workdir: str) -> list[dict]:
  """The validation records of WORKDIR/metrics.jsonl: [{'step', key without 'val_': value}]."""
  from ilvm_jax import metric_writer
  out = []
  for r in metric_writer.read_records(workdir):
    vals = {k[4:]: v for k, v in r.items() if k.startswith("val_")}
    if vals:
      out.append({"step": int(r["step"]), **vals})
  return out


def records_from_checkpoints(config, workdir: str, max_scenes: int) -> list[dict]:
  """`validation.validation_summary` of every checkpoint kept in WORKDIR, by step."""
  import jax
  import jax.numpy as jnp

  from ilvm_jax import checkpoints, eval_lib, train_lib, validation
  from ilvm_jax.data import loader
  from ilvm_jax.model.ilvm import build_model
  train_lib.setup_prng(config.train)
  model = build_model(config)
  mngr = checkpoints.manager(workdir, config.train)
  steps = sorted(mngr.all_steps())
  mngr.close()
  if not steps:
    raise FileNotFoundError(f"no checkpoint under {checkpoints.checkpoint_dir(workdir)}")
  paths = loader.scenes_for_split(config.data.data_dir, "val", config.data)
  first = loader.SceneDataset(paths[:1], config.data, 1, 0, shuffle=False).scene(0)
  checkpoints.restore_params(model, config, workdir, eval_lib.batch_of_one(first))  # shape check
  out = []
  for step in steps:
    params = jax.tree.map(jnp.asarray, checkpoints.load_params(
        workdir, config.train, step, ema=bool(config.eval.use_ema)))
    out.append({"step": int(step), **validation.validation_summary(
        model, params, config, config.data.data_dir, max_scenes)})
  return out


def curves_figure(path: str, runs: dict[str, list[dict]]) -> str:
  """Three panels (AP, minSFDE, SCR) against the step, one colour per run."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, axes = plt.subplots(1, 3, figsize=(15, 4))
  for ci, (label, recs) in enumerate(runs.items()):
    colour = f"C{ci}"
    for ax, (title, series) in zip(axes, PANELS):
      for key, name, style in series:
        pts = [(r["step"], r[key]) for r in recs if r.get(key) is not None]
        if pts:
          s, v = zip(*pts)
          ax.plot(s, v, style, marker="o", ms=3, color=colour, label=f"{label} {name}")
      ax.set_title(title)
      ax.set_xlabel("training step")
  for ax in axes:
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def format_table(runs: dict[str, list[dict]]) -> str:
  keys = [k for _, series in PANELS for k, _, _ in series]
  lines = ["| run | step | " + " | ".join(keys) + " |", "|---|---:|" + "---:|" * len(keys)]
  for label, recs in runs.items():
    for r in recs:
      cells = [f"{r[k]:.3f}" if isinstance(r.get(k), float) else "-" for k in keys]
      lines.append(f"| {label} | {r['step']} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


def main(argv=None) -> int:
  from ilvm_jax import cli
  p = cli.ArgumentParser(prog="ilvm_jax.curves", description=__doc__.split("\n\n")[0])
  p.add_argument("workdirs", nargs="+", help="training workdirs (one curve each)")
  p.add_argument("--config", default="configs/default.py",
                 help="the training config (--from_checkpoints); --config.KEY=VALUE overrides it")
  p.add_argument("--out", required=True, help="PNG path")
  p.add_argument("--from_checkpoints", action="store_true")
  p.add_argument("--scenes", type=int, default=-1, help="val scenes per point (-1: all)")
  p.add_argument("--json", default="", help="also write the records here")

  def run(args) -> int:
    config = (cli.load_config(args.config, overrides=args.config_overrides)
              if args.from_checkpoints else None)
    if config is not None:
      from ilvm_jax import train_lib
      train_lib.setup_compilation_cache(config.train.compilation_cache_dir)
    runs = {}
    for w in args.workdirs:
      label = os.path.basename(os.path.normpath(w))
      runs[label] = (records_from_checkpoints(config, w, args.scenes) if args.from_checkpoints
                     else records_from_jsonl(w))
    curves_figure(args.out, runs)
    if args.json:
      with open(args.json, "w") as f:
        json.dump(runs, f, indent=1)
    print(format_table(runs), flush=True)
    return 0
  return cli.argparse_main("ilvm_jax.curves", p, argv, run, config_overrides=True)


if __name__ == "__main__":
  sys.exit(main())
