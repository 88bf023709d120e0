"""Stage eval: every run's S scene samples of the test cache, scored in both perception
modes with the metric code of the full evaluation (`eval_rows.scene_rows` / `reduce_rows`).

detections: the true positives at the recall operating point; gt_boxes: oracle perception
(every visible ground-truth actor). Every run uses the same sampling keys per test batch
(common random numbers), and the reference rows are computed on the same true positives.
"""
from __future__ import annotations

import os
import time
from typing import Callable

import jax
import numpy as np

from ilvm_jax import eval_rows
from ilvm_jax.experiments.cache import ActorFeatureCache, load_cache
from ilvm_jax.experiments.e2e import e2e_config, e2e_model_and_params, e2e_sampler
from ilvm_jax.experiments.heads import (head_inputs, head_path, head_sampler, init_head,
                                        load_head, make_head)
from ilvm_jax.experiments.records import log, read_json, write_json
from ilvm_jax.experiments.suites import E2E_RUN, MODES, REFERENCE_ROWS
from ilvm_jax.geometry import pack_boxes


def eval_path(workdir: str, run: str, ext: str = "json") -> str:
  """W/eval/RUN.json (the rows) or W/eval/RUN_figure.npz (the figure scene's samples)."""
  name = run if ext == "json" else f"{run}_figure"
  return os.path.join(workdir, "eval", f"{name}.{ext}")


def mode_inputs(cache: ActorFeatureCache, mode: str, i: int) -> dict:
  """boxes (D, 5) float64 packed (`geometry.BOX_COLUMNS`), tp, matched, num_fp, num_fn of
  scene i in `mode`."""
  b = cache.boxes(mode)
  boxes = np.asarray(pack_boxes(*(np.asarray(a[i], np.float64)
                                  for a in (b.xy_m, b.yaw_rad, b.length_m, b.width_m))))
  if mode == "detections":
    m = cache.matches
    return dict(boxes=boxes, tp=m.tp[i], matched=m.matched[i], num_fp=int(m.num_fp[i]),
                num_fn=int(m.num_fn[i]))
  v = b.valid[i]
  return dict(boxes=boxes, tp=v.copy(), matched=np.where(v, np.arange(v.size), -1),
              num_fp=0, num_fn=0)


def sample_test(config, sampler: Callable, cache: ActorFeatureCache, mode: str,
                num_samples: int | None = None) -> np.ndarray:
  """(M, S, N, T, 2) ego-frame samples of every test scene.

  `sampler(x, xy, yaw, valid, key, S)` returns (S, B, N, T, 2) ego-frame waypoints. Scenes
  go in batches of `experiments.eval_batch_size` (the last completed by repeats and
  dropped); batch k uses key fold_in(PRNGKey(seed + 11), k) for every run. S is
  `num_samples` (default `experiments.num_samples`).
  """
  e = config.experiments
  num_s = int(e.num_samples if num_samples is None else num_samples)
  bs = int(e.eval_batch_size)
  m_scenes = cache.num_scenes
  base = jax.random.PRNGKey(int(config.seed) + 11)
  out = []
  for k, s0 in enumerate(range(0, m_scenes, bs)):
    b = head_inputs(cache, np.arange(s0, s0 + bs) % m_scenes, mode)
    y = np.asarray(sampler(b["x"], b["xy_m"], b["yaw_rad"], b["valid"],
                           jax.random.fold_in(base, k), num_s))
    out.append(np.moveaxis(y, 1, 0)[: min(bs, m_scenes - s0)])
  return np.concatenate(out, 0)


def evaluate_samples(config, cache: ActorFeatureCache, mode: str, samples: np.ndarray) -> dict:
  """Rows {model, ground_truth, constant_velocity} of `eval_rows.reduce_rows` for
  (M, S, N, T, 2) ego-frame samples; the run's own row is under 'model'."""
  c = e2e_config(config)
  per_scene = []
  for i in range(samples.shape[0]):
    m = mode_inputs(cache, mode, i)
    per_scene.append(eval_rows.scene_rows(samples[i], m["boxes"], m["tp"], m["matched"],
                                         cache.scene_truth(i), c, m["num_fp"], m["num_fn"]))
  rows = eval_rows.reduce_rows(per_scene, c)
  out = {"model": rows["ilvm"]}
  out.update({k: rows[k] for k in REFERENCE_ROWS})
  for r in out.values():
    r.pop("hit_rate", None)
  return out


def run_sampler(config, workdir: str, run: str, head_name: str | None,
                train_cache: ActorFeatureCache | None) -> Callable:
  """The sampler of a run: the end-to-end ILVM (run == E2E_RUN) or a trained head
  (W/heads/RUN.msgpack; its parameter template initialised on `train_cache`)."""
  if run == E2E_RUN:
    model, variables, _ = e2e_model_and_params(config, workdir)
    return e2e_sampler(config, model, variables)
  head = make_head(config, head_name)
  template = init_head(head, config, train_cache)["params"]
  return head_sampler(head, load_head(head_path(workdir, run), template))


def figure_scene_index(cache: ActorFeatureCache) -> int:
  """The test scene drawn: the one with the most true-positive detections (first on ties)."""
  return int(np.argmax(cache.matches.tp.sum(-1)))


def eval_run(config, cache: ActorFeatureCache, sampler: Callable) -> tuple[dict, dict]:
  """({mode: rows} for both modes and wall_s, the detection-mode samples of the figure
  scene)."""
  out, t0 = {}, time.perf_counter()
  fig = None
  for mode in MODES:
    samples = sample_test(config, sampler, cache, mode)
    out[mode] = evaluate_samples(config, cache, mode, samples)
    if mode == "detections":
      i = figure_scene_index(cache)
      fig = dict(index=i, samples=samples[i])
  out["wall_s"] = time.perf_counter() - t0
  return out, fig


def pending_runs(config, workdir: str, runs, out_path: Callable[[str], str], what: str,
                 wall_s: dict):
  """Yields (run, output path, sampler) for the e2e ILVM and every run of `runs` whose
  output file `out_path(run)` does not exist yet; a finished run's recorded wall time goes
  to wall_s[run] instead. The train cache (the heads' parameter template) is loaded once,
  when the first head is due."""
  train_cache = None
  for run, head_name, _ in [(E2E_RUN, None, None)] + list(runs):
    path = out_path(run)
    if os.path.exists(path):
      log(f"{what} {run}: skipped ({path} exists)")
      wall_s[run] = read_json(path)["wall_s"]
      continue
    if run != E2E_RUN and train_cache is None:
      train_cache = load_cache(workdir, "train")
    yield run, path, run_sampler(config, workdir, run, head_name, train_cache)


def write_run(path: str, res: dict, figure_path: str, figure: dict | None, what: str,
              run: str, wall_s: dict) -> None:
  """Writes one run's result (and its figure samples, if any); records its wall time."""
  os.makedirs(os.path.dirname(path), exist_ok=True)
  if figure:
    np.savez(figure_path, **figure)
  write_json(path, res)
  wall_s[run] = res["wall_s"]
  log(f"{what} {run}: done in {res['wall_s']:.1f} s")


def stage_eval(config, workdir: str, runs) -> dict:
  """W/eval/RUN.json for the e2e ILVM and every run of `runs` (skipped when it exists)."""
  cache = load_cache(workdir, "test")
  info = {}
  for run, path, sampler in pending_runs(config, workdir, runs,
                                         lambda r: eval_path(workdir, r), "eval", info):
    res, fig = eval_run(config, cache, sampler)
    write_run(path, res, eval_path(workdir, run, "npz"), fig, "eval", run, info)
  return info
