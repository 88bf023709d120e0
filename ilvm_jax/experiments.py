"""Experiment suites: ILVM vs baselines (Table 1), ablations M1-M5 (Table 4), the beta sweep,
motion planning on the forecasts (Table 3).

    python -m ilvm_jax.experiments --suite table1|ablations|beta|planning|all --workdir W \
        [--config configs/default.py] [--config.train.num_steps=600 ...]

Protocol (the CPU version of the paper's "all baselines share the same backbone and actor
features")
------------------------------------------------------------------------------------------
Every stage writes its output and a record W/stages/STAGE.json (wall time, UTC end time;
heads and eval per suite: heads_SUITE.json, eval_SUITE.json); a stage whose record exists is
skipped, and within heads / eval every run whose output file exists is skipped, so a killed
run resumes by re-running the command. Changing the e2e training (e.g. train.num_steps) in
an existing W needs its downstream records and outputs removed (they are not invalidated).

1. data:     `ensure_dataset(config.data)` (SUMO scenes, generated once; splits by network),
             sizes from `ilvm_jax.data.stats.dataset_stats` plus scenes / actors / networks
             per split.
2. e2e:      ILVM trained END TO END (`train_lib.train_and_evaluate`) into W/ilvm_e2e (orbax
             checkpoints, resumable) and evaluated with `eval_lib.evaluate` (detection AP,
             recall operating point, its own metrics.json under W/ilvm_e2e/eval).
3. cache:    its parameters are frozen; actor features are pooled once per scene into
             W/cache/{split}.npz: at the GROUND-TRUTH boxes for train / val / test (x, poses,
             actor-frame targets and masks, sizes, pasts for the constant-velocity row), and
             for test ALSO at the DETECTIONS thresholded at `eval.recall_point` (threshold
             calibrated on val, `eval_detection.calibrate_threshold`), with the greedy IoU > 0.5
             matching to ground truth (`metrics.match_detections`).
4. heads:    every forecasting head (`ilvm_jax.heads.make_head`) is trained on the train
             cache: Adam (`experiments.head_learning_rate`, clipped at
             `train.grad_clip_norm`), `experiments.head_steps` steps of
             `experiments.head_batch_size` scenes, cyclic beta (Fu et al.) with peak
             `train.beta` (the beta sweep: each of `experiments.betas`) over
             `experiments.head_beta_cycle_steps` / `head_beta_warmup_steps`. Parameters go to
             W/heads/RUN.msgpack (flax.serialization), the loss log to W/heads/RUN.json.
5. eval:     every run on the test cache with S = `experiments.num_samples` (15): SCR_5s %,
             minSFDE, minSADE, meanSFDE, meanSADE, minADE, minFDE (`eval_lib.scene_rows` /
             `reduce_rows`, the metric code of the full evaluation), on the detections'
             true positives ("detections" table) and on the ground-truth boxes ("oracle
             perception" table); plus the end-to-end ILVM (its own prior and decoder on the
             same cached features) and the reference rows constant_velocity and
             ground_truth. One W/eval/RUN.json per run.
6. planning: (suites planning and all; record W/stages/planning.json) the table1 runs
             (end-to-end ILVM, ILVM head, the table1 baselines; suite planning trains
             missing heads through stage heads_planning and skips the forecasting eval)
             each draw S = `planning.num_samples` (50) scene samples of every test scene
             (`sample_test`, the same keys for every run), in BOTH perception modes:
             * detections: the real system; the planner's obstacles are all the
               detections above the recall-point threshold (true AND false positives,
               each with its own box and samples); a missed actor is not avoided.
               The detector is weak (AP@0.5 < 0.1; the 300-step one of
               runs/experiments* 0.0004, with about 63 false positives per test scene),
               so this mode mostly measures the detector: the planner brakes for false
               positives and drives into missed actors.
             * gt_boxes: oracle perception; samples of every ground-truth actor from
               the features pooled at its true box: what the forecasts alone do.
             `planning.open_loop.evaluate_planner` plans each scene once (open loop) and
             measures the plan against the logged future: collision rate with the true
             future boxes up to 5 s (%), L2 to the logged ego at 5 s (m), lateral
             acceleration (m/s^2), jerk (m/s^3), progress at 5 s (m). References, on the
             ground-truth actors: the ground-truth future as an oracle forecast,
             constant velocity, static actors. One W/planning/NAME.json per run or
             reference (skipped when it exists; per-scene rows included) and
             W/planning/RUN_figure.npz (the samples of the figure scene,
             `planning_figure_index`).
7. report:   W/results/{suite}.md (markdown tables), W/results/samples_RUN.png (one test
             scene, the two most distinct of the S samples, detections mode) and
             W/results/summary.json (every number and every stage's wall time;
             summary_planning.json for suite planning, so that it does not replace the
             forecasting suites' one). With planning: W/results/planning.md (one
             Table-3 table per perception mode, the references in the oracle-perception
             one; suite all appends it to all.md) and W/results/planning_RUN.png (the
             planned ego trajectory among the forecast samples at t = 0..5 s, both
             modes, one figure per run).

Choices where the paper is silent (or the CPU forces them)
---------------------------------------------------------
* Heads are trained on frozen, cached features of the end-to-end ILVM instead of each end to
  end with its own backbone (the paper trains every model jointly). So baselines and ablations
  see exactly the same actor features; only ILVM is also reported trained end to end.
* All runs use the same sampling keys per test batch (common random numbers).
* The beta sweep's run at beta == train.beta is the 'ilvm' run itself (not trained twice).
* Reference rows are computed on the same true positives as the models (`eval_lib`).
* Planning: both perception modes are planned (sampling S = 50 and planning 80 scenes cost
  about 15-35 s per run on the 2-core CPU). The planning references have no detection
  mode (constant velocity needs the actors' pasts, which detections do not carry): they
  plan on the ground-truth actors. Every run and mode uses the same sampling keys; the
  planner and its candidate set K (`planning.candidates`) are the same for every row.
* The figure scene is chosen from the data only (`planning_figure_index`), not from any
  model's result.
"""
from __future__ import annotations

import datetime
import functools
import json
import math
import os
import sys
import time
import types as pytypes
from typing import Any, Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from ilvm_jax import workdir_lock

SUITES = ("table1", "ablations", "beta", "planning", "all")
STAGES = ("data", "e2e", "cache", "heads", "eval", "planning", "report")
E2E_RUN = "ilvm_e2e"
REFERENCE_ROWS = ("constant_velocity", "ground_truth")
MODES = ("detections", "gt_boxes")
# (markdown header, row key suffix); the SCR key is horizon dependent (`scr_key`).
COLUMNS = (("SCR_{h} %", "scr"), ("minSFDE m", "min_sfde"), ("minSADE m", "min_sade"),
           ("meanSFDE m", "mean_sfde"), ("meanSADE m", "mean_sade"), ("minADE m", "min_ade"),
           ("minFDE m", "min_fde"))
DEFAULT_TABLE1 = ("ilvm", "mtp", "spagnn", "esp", "social_lstm")
DEFAULT_ABLATIONS = ("ilvm", "m1_explicit", "m2_fixed_prior", "m3_mlp_latent",
                     "m4_mlp_decoder", "m5_mlp_both")


# ------------------------------------------------------------------------------ helpers


def _now_utc() -> str:
  return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _log(msg: str) -> None:
  print(f"[experiments {_now_utc()}] {msg}", file=sys.stderr, flush=True)


def _write_json(path: str, obj) -> None:
  from ilvm_jax.eval_lib import _json_default
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path + ".tmp", "w") as f:
    json.dump(obj, f, indent=1, default=_json_default)
  os.replace(path + ".tmp", path)


def _read_json(path: str):
  with open(path) as f:
    return json.load(f)


def scr_key(data_config) -> str:
  """The row key of the collision rate at the full horizon, e.g. 'scr_5s'."""
  return f"scr_{int(data_config.num_future) * float(data_config.future_dt_s):g}s"


def beta_run_name(beta: float) -> str:
  return f"ilvm_beta{float(beta):g}"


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


def validate_experiments_config(config) -> None:
  e = config.get("experiments")
  if e is None:
    raise ValueError("config has no 'experiments' section (see configs/default.py)")
  for key in ("head_steps", "head_batch_size", "num_samples", "eval_batch_size", "log_every"):
    v = e[key]
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
      raise ValueError(f"config key 'experiments.{key}' must be a positive int, got {v!r}")
  if not float(e.head_learning_rate) > 0:
    raise ValueError("config key 'experiments.head_learning_rate' must be positive, got "
                     f"{e.head_learning_rate}")
  if not all(float(b) >= 0 for b in e.betas):
    raise ValueError(f"config key 'experiments.betas' must be >= 0, got {e.betas}")


def validate_planning_config(config) -> None:
  """The planning suite's keys (the planner checks its own weights and steps)."""
  if config.get("planning") is None:
    raise ValueError("config has no 'planning' section (see configs/default.py)")
  v = config.planning.get("num_samples")
  if not isinstance(v, int) or isinstance(v, bool) or v < 1:
    raise ValueError(f"config key 'planning.num_samples' must be a positive int, got {v!r}")


class _Stage:
  """Context manager recording a stage's wall time in W/stages/NAME.json."""

  def __init__(self, workdir: str, name: str):
    self.path = os.path.join(workdir, "stages", f"{name}.json")
    self.name = name

  @property
  def done(self) -> bool:
    return os.path.exists(self.path)

  def record(self) -> dict:
    return _read_json(self.path)

  def finish(self, t0: float, **info) -> dict:
    rec = dict(stage=self.name, wall_s=time.perf_counter() - t0, finished_utc=_now_utc(), **info)
    _write_json(self.path, rec)
    return rec


# ------------------------------------------------------------------------------ 1. data


def stage_data(config, workdir: str) -> dict:
  """Generates the dataset once; its size overall and per split."""
  from ilvm_jax.data import generate, loader, stats, store
  d = config.data.data_dir
  num_nets = -(-int(config.data.num_scenes) // int(config.data.scenes_per_network))
  finished = all(os.path.exists(os.path.join(d, f"net{j:04d}.done")) for j in range(num_nets))
  if finished:  # every network simulated: no worker pool needed
    generate.check_manifest(d, config.data, int(config.data.num_scenes))
  else:
    generate.ensure_dataset(config.data)
  s = stats.dataset_stats(d)
  splits = {}
  for split in loader.SPLITS:
    paths = loader.scenes_for_split(d, split, config.data)
    nets = sorted({int(store.read_meta(p)["network_id"]) for p in paths})
    splits[split] = dict(num_scenes=len(paths), networks=nets)
  return dict(data_dir=os.path.abspath(d), stats=s, splits=splits)


# ------------------------------------------------------------------------------ 2. e2e


def e2e_config(config):
  """The end-to-end run's config: `config` with eval.num_samples = experiments.num_samples."""
  c = config.copy_and_resolve_references()
  with c.unlocked():
    c.eval.num_samples = int(config.experiments.num_samples)
    c.eval.use_gt_boxes = False
  return c


def stage_e2e(config, workdir: str) -> dict:
  from ilvm_jax import eval_lib, train_lib
  run_dir = os.path.join(workdir, E2E_RUN)
  c = e2e_config(config)
  t0 = time.perf_counter()
  train = train_lib.train_and_evaluate(c, run_dir)
  t_train = time.perf_counter() - t0
  res = eval_lib.evaluate(c, run_dir, progress=False)
  keep = ("checkpoint_step", "num_scenes", "num_samples", "num_tp_actors", "num_fp", "num_fn",
          "num_gt", "det_ap_iou05", "det_ap_iou07", "recall_point", "score_threshold",
          "recall_point_achieved", "mode")
  return dict(train_step=train["step"], train_last=train["train"], val=train["val"],
              train_wall_s=t_train, eval={k: res.get(k) for k in keep},
              eval_rows={k: {c_: v for c_, v in r.items() if c_ != "hit_rate"}
                         for k, r in res["rows"].items()})


# ------------------------------------------------------------------------------ 3. cache


def cache_path(workdir: str, split: str) -> str:
  return os.path.join(workdir, "cache", f"{split}.npz")


def _e2e_model_and_params(config, workdir: str):
  from ilvm_jax import eval_lib
  from ilvm_jax.data import loader
  from ilvm_jax.model.ilvm import build_model
  model = build_model(config)
  paths = loader.scenes_for_split(config.data.data_dir, "train", config.data)
  first = loader.SceneDataset(paths[:1], config.data, 1, 0, shuffle=False).scene(0)
  params, step = eval_lib.restore_params(model, config, os.path.join(workdir, E2E_RUN),
                                         jax.tree.map(lambda a: np.asarray(a)[None], first))
  return model, {"params": params}, step


def _gt_arrays(scene, min_points: int) -> dict:
  """Per-scene ground-truth arrays of the cache (numpy, padded to max_actors); `valid` marks
  the visible actors (`Actors.visible`), the ones the heads train and are scored on."""
  from ilvm_jax.model.latent import ego_to_actor
  a = scene.actors
  valid = np.asarray(a.visible(min_points), bool)
  xy = np.where(valid[:, None], np.asarray(a.xy_m, np.float32), 0.0)
  yaw = np.where(valid, np.asarray(a.yaw_rad, np.float32), 0.0)
  tv = np.asarray(a.future_valid, bool) & valid[:, None]
  fut = np.where(tv[..., None], np.asarray(a.future_xy_m, np.float32), 0.0)
  target = np.where(tv[..., None], np.asarray(ego_to_actor(fut, xy, yaw)), 0.0)
  return dict(xy=xy, yaw=yaw, valid=valid, target=target.astype(np.float32), target_valid=tv,
              length=np.asarray(a.length_m, np.float32), width=np.asarray(a.width_m, np.float32),
              past_xy=np.asarray(a.past_xy_m, np.float32),
              past_valid=np.asarray(a.past_valid, bool),
              future_xy=np.asarray(a.future_xy_m, np.float32),
              future_yaw=np.asarray(a.future_yaw_rad, np.float32), future_valid=tv)


def build_cache(config, workdir: str, model, variables, split: str,
                score_threshold: float | None = None) -> dict:
  """Actor features of the frozen model for every scene of `split` (see module docstring).

  Returns the arrays written to W/cache/{split}.npz (leading axis = scenes M):
    x (M, N, F), xy (M, N, 2), yaw (M, N), valid (M, N), target (M, N, T, 2) actor frame,
    target_valid (M, N, T), length / width (M, N), past_xy (M, N, P, 2), past_valid,
    future_xy (M, N, T, 2) ego frame, future_yaw, future_valid, paths (M,);
    with `score_threshold`: det_x (M, D, F), det_xy, det_yaw, det_valid, det_length,
    det_width, det_tp, det_matched (M, D), det_num_fp, det_num_fn (M,).
  """
  from ilvm_jax import eval_detection, inference, metrics
  from ilvm_jax.data import loader
  paths = loader.scenes_for_split(config.data.data_dir, split, config.data)
  ds = loader.SceneDataset(paths, config.data, 1, 0, shuffle=False, cache_bytes=0)
  rows: dict[str, list] = {}
  for i in range(len(ds)):
    scene = ds.scene(i)
    g = _gt_arrays(scene, int(config.data.min_points))
    det_all, feats = inference.perceive(model, variables, scene.lidar[None], scene.map[None])
    g["x"] = np.asarray(inference.pool_actor_features(
        model, variables, feats, g["xy"][None], g["yaw"][None], g["valid"][None]))[0]
    if score_threshold is not None:
      det = inference.apply_score_threshold(eval_detection.unbatch(det_all), score_threshold)
      dv = det["valid"]
      dxy = np.where(dv[:, None], det["xy_m"], 0.0).astype(np.float32)
      dyaw = np.where(dv, det["yaw_rad"], 0.0).astype(np.float32)
      boxes = eval_detection.det_boxes(det)
      gt_boxes, gt_real, gt_ignore = eval_detection.gt_record(scene.actors,
                                                         int(config.data.min_points))
      tp, matched, ignored = metrics.match_detections(boxes, det["score"], dv, gt_boxes,
                                                      gt_real, eval_detection.MATCH_IOU,
                                                      gt_ignore=gt_ignore)
      g.update(
          det_x=np.asarray(inference.pool_actor_features(
              model, variables, feats, dxy[None], dyaw[None], dv[None]))[0],
          det_xy=dxy, det_yaw=dyaw, det_valid=dv,
          det_length=np.where(dv, det["length_m"], 0.0).astype(np.float32),
          det_width=np.where(dv, det["width_m"], 0.0).astype(np.float32),
          det_tp=tp, det_matched=matched.astype(np.int32),
          det_num_fp=np.int32(np.sum(dv & ~tp & ~ignored)),
          det_num_fn=np.int32(np.sum(g["valid"]) - np.sum(tp)))
    for k, v in g.items():
      rows.setdefault(k, []).append(v)
  out = {k: np.stack(v) for k, v in rows.items()}
  out["paths"] = np.asarray(paths)
  return out


def stage_cache(config, workdir: str) -> dict:
  from ilvm_jax import eval_detection
  model, variables, step = _e2e_model_and_params(config, workdir)
  c = e2e_config(config)
  if float(c.eval.get("score_threshold", -1.0)) >= 0:
    calib = dict(score_threshold=float(c.eval.score_threshold), recall_point_achieved=None)
  else:
    calib = eval_detection.calibrate_threshold(model, variables, c, progress=False)
  info = dict(checkpoint_step=step, calibration=calib, splits={})
  for split in ("train", "val", "test"):
    path = cache_path(workdir, split)
    if os.path.exists(path):
      arrays = dict(np.load(path))
    else:
      arrays = build_cache(config, workdir, model, variables, split,
                           calib["score_threshold"] if split == "test" else None)
      os.makedirs(os.path.dirname(path), exist_ok=True)
      np.savez(path + ".tmp.npz", **arrays)
      os.replace(path + ".tmp.npz", path)
    s = dict(num_scenes=int(arrays["valid"].shape[0]),
             num_actors=int(arrays["valid"].sum()),
             num_actors_with_future=int(arrays["target_valid"].any(-1).sum()))
    if "det_valid" in arrays:
      s.update(num_detections=int(arrays["det_valid"].sum()),
               num_tp=int(arrays["det_tp"].sum()), num_fp=int(arrays["det_num_fp"].sum()),
               num_fn=int(arrays["det_num_fn"].sum()))
    info["splits"][split] = s
  return info


GT_ACTOR_KEYS = ("x", "xy", "yaw", "valid", "target", "target_valid", "length", "width",
                 "past_xy", "past_valid", "future_xy", "future_yaw", "future_valid")
DET_KEYS = ("det_x", "det_xy", "det_yaw", "det_valid", "det_length", "det_width", "det_tp",
            "det_matched")


def _keep(valid) -> int:
  """1 + the last actor index valid in any scene (>= 1): the padding all scenes share."""
  v = np.asarray(valid, bool).any(0)
  return max(1, int(np.nonzero(v)[0][-1]) + 1) if v.any() else 1


def load_cache(workdir: str, split: str, trim: bool = True) -> dict:
  """The arrays of W/cache/{split}.npz (see `build_cache`).

  trim: drop the trailing actor (and detection) slots that are padding in EVERY scene of the
  split. Heads and metrics are invariant to padding, and the SIM's cost grows with N^2, so
  this only saves time (real actors come first: `loader.pad_actors`; matched indices stay
  valid since only padding is dropped).
  """
  path = cache_path(workdir, split)
  if not os.path.exists(path):
    raise FileNotFoundError(f"no feature cache {path} (stage 'cache' has not run)")
  c = dict(np.load(path))
  if trim:
    n = _keep(c["valid"])
    for k in GT_ACTOR_KEYS:
      c[k] = c[k][:, :n]
    if "det_valid" in c:
      d = _keep(c["det_valid"])
      for k in DET_KEYS:
        c[k] = c[k][:, :d]
  return c


# ------------------------------------------------------------------------------ 4. heads


def head_path(workdir: str, run: str, ext: str = "msgpack") -> str:
  return os.path.join(workdir, "heads", f"{run}.{ext}")


def make_head(config, head_name: str):
  from ilvm_jax import heads
  return heads.make_head(head_name, ml_collections.FrozenConfigDict(config.model),
                         int(config.data.num_future))


def _batch_of(cache: dict, idx, det: bool = False) -> dict:
  """The head inputs of cache scenes `idx` (det: at the detections, no target)."""
  if det:
    return dict(x=cache["det_x"][idx], xy=cache["det_xy"][idx], yaw=cache["det_yaw"][idx],
                valid=cache["det_valid"][idx])
  return {k: cache[k][idx] for k in ("x", "xy", "yaw", "valid", "target", "target_valid")}


def init_head(head, config, cache: dict):
  """Head variables initialised from config.seed on the first train scene."""
  b = _batch_of(cache, np.arange(1))
  key = jax.random.PRNGKey(int(config.seed))
  k1, k2 = jax.random.split(key)
  return jax.jit(lambda b_, beta: head.init({"params": k1, "sample": k2}, b_["x"], b_["xy"],
                                            b_["yaw"], b_["valid"], b_["target"],
                                            b_["target_valid"], beta, method="loss"))(
                                                b, jnp.float32(0.0))


_HEAD_FNS: dict = {}


def _head_fns(head, tx_lr: float, clip: float):
  """Cached `_make_head_fns` (per head module, when the module is hashable)."""
  try:
    key = (head, tx_lr, clip)
    hash(key)
  except TypeError:
    return _make_head_fns(head, tx_lr, clip)
  if key not in _HEAD_FNS:
    _HEAD_FNS[key] = _make_head_fns(head, tx_lr, clip)
  return _HEAD_FNS[key]


def _make_head_fns(head, tx_lr: float, clip: float):
  """Jitted (train_step, sample) of a head (cached per head, so the beta sweep compiles once;
  beta is a traced argument)."""
  from ilvm_jax import train_lib
  tx = train_lib.make_optimizer(ml_collections.ConfigDict(
      dict(learning_rate=tx_lr, grad_clip_norm=clip)))

  def loss_fn(params, batch, beta, key):
    loss, m = head.apply({"params": params}, batch["x"], batch["xy"], batch["yaw"],
                         batch["valid"], batch["target"], batch["target_valid"], beta,
                         method="loss", rngs={"sample": key})
    return loss, m

  @functools.partial(jax.jit, donate_argnums=(0, 1))
  def step(params, opt_state, batch, beta, key):
    import optax
    (loss, m), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, beta, key)
    updates, opt_state = tx.update(grads, opt_state, params)
    params = optax.apply_updates(params, updates)
    gn = optax.tree.norm(grads)
    m = dict(m)
    m.update(loss=loss, grad_norm=gn)
    return params, opt_state, m

  @functools.partial(jax.jit, static_argnames=("num_samples",))
  def sample(params, x, xy, yaw, valid, key, num_samples):
    return head.apply({"params": params}, x, xy, yaw, valid, num_samples, method="sample",
                      rngs={"sample": key})

  return tx, step, sample


def head_fns(config, head):
  return _head_fns(head, float(config.experiments.head_learning_rate),
                   float(config.train.grad_clip_norm))


def head_beta_schedule(config, beta: float) -> Callable:
  from ilvm_jax import schedules
  e = config.experiments
  return lambda step: schedules.cyclic_beta(
      step, beta_max=float(beta), cycle_steps=int(e.head_beta_cycle_steps),
      warmup_steps=int(e.head_beta_warmup_steps),
      ramp_fraction=float(config.train.get("beta_ramp_fraction", 0.5)))


def train_head(config, head, cache: dict, beta: float, run: str) -> tuple[Any, dict]:
  """Trains one head on the train cache. Returns (params, log dict).

  Batches: step s takes `head_batch_size` scenes drawn without replacement with
  `np.random.default_rng([seed, s])` (a pure function of the step). A non-finite loss or
  gradient raises train_lib.NonFiniteError naming the run and step.
  """
  from ilvm_jax import train_lib
  e = config.experiments
  variables = init_head(head, config, cache)
  params = variables["params"]
  tx, step_fn, _ = head_fns(config, head)
  opt_state = tx.init(params)
  schedule = head_beta_schedule(config, beta)
  m_scenes = cache["valid"].shape[0]
  bs = min(int(e.head_batch_size), m_scenes)
  base = jax.random.PRNGKey(int(config.seed) + 7)
  log, t0 = [], time.perf_counter()
  num_steps = int(e.head_steps)
  for s in range(num_steps):
    idx = np.sort(np.random.default_rng([int(config.seed), s]).choice(m_scenes, bs,
                                                                     replace=False))
    batch = _batch_of(cache, idx)
    beta_s = schedule(s)
    params, opt_state, m = step_fn(params, opt_state, batch, beta_s, jax.random.fold_in(base, s))
    if (s + 1) % int(e.log_every) == 0 or s + 1 == num_steps:
      m = {k: float(np.asarray(v)) for k, v in jax.device_get(m).items()}
      bad = train_lib.nonfinite_terms(m)
      if bad:
        raise train_lib.NonFiniteError(f"head run {run!r}: non-finite {', '.join(bad)} at "
                                       f"step {s + 1}")
      log.append(dict(step=s + 1, beta=float(beta_s), wall_s=time.perf_counter() - t0, **m))
  return params, dict(run=run, steps=num_steps, batch_size=bs, beta=float(beta),
                      wall_s=time.perf_counter() - t0, log=log)


def save_head(path: str, params) -> None:
  from flax import serialization
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path + ".tmp", "wb") as f:
    f.write(serialization.to_bytes(jax.device_get(params)))
  os.replace(path + ".tmp", path)


def load_head(path: str, template):
  """Params of W/heads/RUN.msgpack restored into the structure of `template`."""
  from flax import serialization
  with open(path, "rb") as f:
    return serialization.from_bytes(jax.device_get(template), f.read())


def stage_heads(config, workdir: str, runs) -> dict:
  cache = load_cache(workdir, "train")
  info = {}
  for run, head_name, beta in runs:
    path = head_path(workdir, run)
    if os.path.exists(path) and os.path.exists(head_path(workdir, run, "json")):
      _log(f"head {run}: skipped ({path} exists)")
      info[run] = _read_json(head_path(workdir, run, "json"))
      continue
    _log(f"head {run}: training {head_name} (beta peak {beta:g}, "
         f"{config.experiments.head_steps} steps)")
    head = make_head(config, head_name)
    params, log = train_head(config, head, cache, beta, run)
    log["head"] = head_name
    save_head(path, params)
    _write_json(head_path(workdir, run, "json"), log)
    info[run] = log
    _log(f"head {run}: done in {log['wall_s']:.1f} s, last loss {log['log'][-1]['loss']:.4g}")
  return {r: dict(wall_s=v["wall_s"], final=v["log"][-1] if v["log"] else None)
          for r, v in info.items()}


# ------------------------------------------------------------------------------ 5. eval


def _actors_view(cache: dict, i: int):
  """The fields of the scene's padded ground truth `eval_lib.scene_rows` reads."""
  return pytypes.SimpleNamespace(
      future_valid=cache["future_valid"][i], future_xy_m=cache["future_xy"][i],
      future_yaw_rad=cache["future_yaw"][i], past_xy_m=cache["past_xy"][i],
      past_valid=cache["past_valid"][i], length_m=cache["length"][i], width_m=cache["width"][i])


def mode_inputs(cache: dict, mode: str, i: int) -> dict:
  """boxes (D, 5) float64 packed (`geometry.BOX_COLUMNS`), tp, matched, num_fp, num_fn of
  scene i in `mode`."""
  from ilvm_jax.geometry import pack_boxes
  boxes_of = lambda *a: np.asarray(pack_boxes(*(np.asarray(x, np.float64) for x in a)))
  if mode == "detections":
    boxes = boxes_of(cache["det_xy"][i], cache["det_yaw"][i], cache["det_length"][i],
                     cache["det_width"][i])
    return dict(boxes=boxes, tp=cache["det_tp"][i], matched=cache["det_matched"][i],
                num_fp=int(cache["det_num_fp"][i]), num_fn=int(cache["det_num_fn"][i]))
  v = cache["valid"][i]
  boxes = boxes_of(cache["xy"][i], cache["yaw"][i], cache["length"][i], cache["width"][i])
  return dict(boxes=boxes, tp=v.copy(), matched=np.where(v, np.arange(v.size), -1),
              num_fp=0, num_fn=0)


def sample_test(config, sampler: Callable, cache: dict, mode: str,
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
  m_scenes = cache["valid"].shape[0]
  base = jax.random.PRNGKey(int(config.seed) + 11)
  out = []
  for k, s0 in enumerate(range(0, m_scenes, bs)):
    idx = np.arange(s0, s0 + bs) % m_scenes
    b = _batch_of(cache, idx, det=(mode == "detections"))
    y = np.asarray(sampler(b["x"], b["xy"], b["yaw"], b["valid"], jax.random.fold_in(base, k),
                           num_s))
    out.append(np.moveaxis(y, 1, 0)[: min(bs, m_scenes - s0)])
  return np.concatenate(out, 0)


def evaluate_samples(config, cache: dict, mode: str, samples: np.ndarray) -> dict:
  """Rows {run: row, ground_truth: row, constant_velocity: row} of `eval_lib.reduce_rows`
  for (M, S, N, T, 2) ego-frame samples; the run's row is under 'model'."""
  from ilvm_jax import eval_lib
  c = e2e_config(config)
  per_scene = []
  for i in range(samples.shape[0]):
    m = mode_inputs(cache, mode, i)
    per_scene.append(eval_lib.scene_rows(samples[i], m["boxes"], m["tp"], m["matched"],
                                         _actors_view(cache, i), c, m["num_fp"], m["num_fn"]))
  rows = eval_lib.reduce_rows(per_scene, c)
  out = {"model": rows["ilvm"]}
  out.update({k: rows[k] for k in REFERENCE_ROWS})
  for r in out.values():
    r.pop("hit_rate", None)
  return out


def e2e_sampler(config, model, variables) -> Callable:
  from ilvm_jax import inference
  chunk = int(config.model.sample_chunk)

  def sampler(x, xy, yaw, valid, key, num_s):
    return inference.sample_ego_trajectories(model, variables, x, xy, yaw, valid, key, num_s,
                                             chunk)
  return sampler


def head_sampler(config, head, params) -> Callable:
  from ilvm_jax.model.latent import actor_to_ego
  _, _, sample = head_fns(config, head)

  def sampler(x, xy, yaw, valid, key, num_s):
    y = sample(params, x, xy, yaw, valid, key, num_samples=int(num_s))
    return actor_to_ego(y, jnp.asarray(xy), jnp.asarray(yaw))
  return sampler


def run_sampler(config, workdir: str, run: str, head_name: str | None,
                train_cache: dict | None) -> Callable:
  """The sampler of a run: the end-to-end ILVM (run == E2E_RUN) or a trained head
  (W/heads/RUN.msgpack; its parameter template initialised on `train_cache`)."""
  if run == E2E_RUN:
    model, variables, _ = _e2e_model_and_params(config, workdir)
    return e2e_sampler(config, model, variables)
  head = make_head(config, head_name)
  template = init_head(head, config, train_cache)["params"]
  return head_sampler(config, head, load_head(head_path(workdir, run), template))


def eval_run(config, cache: dict, sampler: Callable) -> dict:
  """{mode: rows} for both modes, plus the detection-mode samples of the figure scene."""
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


def figure_scene_index(cache: dict) -> int:
  """The test scene drawn: the one with the most true-positive detections (first on ties)."""
  return int(np.argmax(cache["det_tp"].sum(-1)))


def stage_eval(config, workdir: str, runs) -> dict:
  cache = load_cache(workdir, "test")
  train_cache = None
  info = {}
  todo = [(E2E_RUN, None, None)] + list(runs)
  for run, head_name, _ in todo:
    path = os.path.join(workdir, "eval", f"{run}.json")
    if os.path.exists(path):
      _log(f"eval {run}: skipped ({path} exists)")
      info[run] = _read_json(path)["wall_s"]
      continue
    if run != E2E_RUN and train_cache is None:
      train_cache = load_cache(workdir, "train")
    sampler = run_sampler(config, workdir, run, head_name, train_cache)
    res, fig = eval_run(config, cache, sampler)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if fig:
      np.savez(os.path.join(workdir, "eval", f"{run}_figure.npz"), **fig)
    _write_json(path, res)
    info[run] = res["wall_s"]
    _log(f"eval {run}: done in {res['wall_s']:.1f} s")
  return info


# ------------------------------------------------------------------------------ 6. report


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


def _suite_table_runs(config, suite: str) -> list[tuple[str, str]]:
  """(label, run) rows of one suite's table (before the reference rows)."""
  e, beta0 = config.experiments, float(config.train.beta)
  if suite == "table1":
    return ([("ILVM (end to end)", E2E_RUN)] +
            [(("ILVM (head on cached features)" if h == "ilvm" else h), h)
             for h in e.table1_heads])
  if suite == "ablations":
    return ([("ILVM (end to end)", E2E_RUN)] +
            [(("ILVM (head on cached features)" if h == "ilvm" else h), h)
             for h in e.ablation_heads])
  if suite == "beta":
    return [(f"beta = {float(b):g}", "ilvm" if math.isclose(float(b), beta0)
             else beta_run_name(b)) for b in e.betas]
  raise ValueError(suite)


def suite_markdown(config, suite: str, evals: dict) -> str:
  """One suite's two markdown tables (detections, ground-truth boxes) from the eval dicts."""
  parts = []
  titles = {"table1": "ILVM vs baselines (paper Table 1)",
            "ablations": "Ablations M1-M5 (paper Table 4)",
            "beta": "KL weight beta (paper supplementary, 'Ablation -- KL Term')"}
  table_runs = _suite_table_runs(config, suite)
  names = {"detections": "detections (true positives at the recall operating point)",
           "gt_boxes": "ground-truth boxes (oracle perception)"}
  first_run = table_runs[0][1]
  for mode in MODES:
    rows = [(label, evals[run][mode]["model"]) for label, run in table_runs if run in evals]
    missing = [label for label, run in table_runs if run not in evals]
    if suite != "beta" and first_run in evals:
      ref = evals[first_run][mode]
      rows += [("constant velocity (reference)", ref["constant_velocity"]),
               ("ground truth (reference)", ref["ground_truth"])]
    parts.append(f"### {titles[suite]}: {names[mode]}\n")
    parts.append(markdown_table(config, rows))
    if missing:
      parts.append(f"\nNot evaluated (did not finish): {', '.join(missing)}")
    parts.append("")
  return "\n".join(parts)


def write_figure(config, workdir: str, run: str, cache: dict) -> str | None:
  """W/results/samples_RUN.png: the two most distinct samples of the figure scene."""
  from ilvm_jax import eval_detection, eval_lib, viz
  from ilvm_jax.data import loader
  fig_path = os.path.join(workdir, "eval", f"{run}_figure.npz")
  if not os.path.exists(fig_path):
    return None
  f = dict(np.load(fig_path))
  i = int(f["index"])
  path = str(cache["paths"][i])
  scene = loader.SceneDataset([path], config.data, 1, 0, shuffle=False).scene(0)
  m = mode_inputs(cache, "detections", i)
  valid = cache["det_valid"][i]
  fan = f["samples"]
  sc = dict(path=f"{run}: {os.path.basename(path)}", lidar=np.asarray(scene.lidar),
            map=np.asarray(scene.map), boxes=m["boxes"], valid=valid, tp=m["tp"],
            gt_boxes=eval_detection.gt_boxes(scene.actors),
            gt_valid=np.asarray(scene.actors.valid),
            gt_future=np.asarray(scene.actors.future_xy_m),
            gt_future_valid=np.asarray(scene.actors.future_valid), fan=fan,
            pair=eval_lib.most_distinct_pair(fan, valid))
  out = os.path.join(workdir, "results", f"samples_{run}.png")
  return viz.scene_samples_figure(out, sc, config.data)


def summary_name(suite: str) -> str:
  """summary.json; summary_planning.json for the planning suite (which adds a table to a
  workdir whose forecasting suites' summary.json it must not replace)."""
  return "summary_planning.json" if suite == "planning" else "summary.json"


def stage_report(config, workdir: str, suite: str, runs, timings: dict) -> dict:
  evals = {}
  for run in [E2E_RUN] + [r[0] for r in runs]:
    p = os.path.join(workdir, "eval", f"{run}.json")
    if os.path.exists(p):
      evals[run] = _read_json(p)
  stages = {}
  for name in STAGES[:-1]:
    p = os.path.join(workdir, "stages", f"{name}.json")
    if os.path.exists(p):
      stages[name] = _read_json(p)
  data_info = stages.get("data", {}).get("info", {})
  cache_info = stages.get("cache", {}).get("info", {})
  out_dir = os.path.join(workdir, "results")
  os.makedirs(out_dir, exist_ok=True)
  suites = {"all": ("table1", "ablations", "beta"), "planning": ()}.get(suite, (suite,))
  test = load_cache(workdir, "test")
  header = protocol_header(config, data_info, cache_info)
  written = []
  for s in suites:
    md = f"# {s}\n\n{header}\n\n" + suite_markdown(config, s, evals)
    p = os.path.join(out_dir, f"{s}.md")
    with open(p, "w") as fh:
      fh.write(md)
    written.append(p)
  planning = None
  if suite in ("planning", "all"):
    planning = planning_report(config, workdir, planning_runs(config), cache_info)
  if suite == "all":
    md = "# all suites\n\n" + header + "\n\n" + "\n".join(
        suite_markdown(config, s, evals) for s in suites)
    md += "\n" + planning["markdown"].replace("# planning", "## planning", 1)
    p = os.path.join(out_dir, "all.md")
    with open(p, "w") as fh:
      fh.write(md)
    written.append(p)
  if planning is not None:
    written.append(planning["table"])
  # Forecast sample figures belong to the forecasting suites (planning has its own).
  figures = [write_figure(config, workdir, run, test) for run in evals] if suites else []
  if planning is not None:
    figures += planning["figures"]
  heads = {}
  for run, _, _ in runs:
    p = head_path(workdir, run, "json")
    if os.path.exists(p):
      h = _read_json(p)
      heads[run] = dict(head=h.get("head"), beta=h["beta"], steps=h["steps"],
                        batch_size=h["batch_size"], wall_s=h["wall_s"], final=h["log"][-1])
  summary = dict(suite=suite, workdir=os.path.abspath(workdir), written_utc=_now_utc(),
                 config=json.loads(config.to_json_best_effort()), stages=stages,
                 this_invocation=timings, heads=heads,
                 results={run: {m: ev[m] for m in MODES} for run, ev in evals.items()},
                 eval_wall_s={run: ev["wall_s"] for run, ev in evals.items()},
                 planning=None if planning is None else planning["tables"],
                 tables=[os.path.basename(p) for p in written],
                 figures=[os.path.basename(p) for p in figures if p])
  _write_json(os.path.join(out_dir, summary_name(suite)), summary)
  return summary


def protocol_header(config, data_info: dict, cache_info: dict) -> str:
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


# ------------------------------------------------------------------------------ 7. planning

# (reference forecaster of `planning.open_loop`, table label)
PLANNING_REFERENCES = (("oracle", "ground-truth future (oracle forecast)"),
                       ("constant_velocity", "constant velocity (reference)"),
                       ("no_forecast", "static actors (reference)"))
PLANNING_MODE_SHORT = {"detections": "detections (green TP, orange FP)",
                       "gt_boxes": "ground-truth boxes (oracle perception)"}
PLANNING_MODE_TITLES = {
    "detections": "detections (the real system: every detection above the recall-point "
                  "threshold is an obstacle, missed actors are not)",
    "gt_boxes": "ground-truth boxes (oracle perception)"}


def planning_runs(config) -> list[tuple[str, str, float]]:
  """The (run, head, beta) triples planned on: the table1 runs (the e2e ILVM is added)."""
  return suite_runs(config, "table1")


def planning_path(workdir: str, run: str, ext: str = "json") -> str:
  return os.path.join(workdir, "planning", f"{run}.{ext}")


def planning_scene(config, path: str, keep_lidar: bool = False):
  """Test scene `path` as the loader pads it (the cache's actor order); lidar replaced by a
  (1, 1, 1) placeholder unless `keep_lidar` (the planner reads map, ego and actors only)."""
  from ilvm_jax.data import loader
  scene = loader.SceneDataset([path], config.data, 1, 0, shuffle=False,
                              cache_bytes=0).scene(0)
  return scene if keep_lidar else scene.replace(lidar=np.zeros((1, 1, 1), np.float32))


def mode_forecast(cache: dict, mode: str, i: int, samples):
  """`planning.Forecast` of test scene i: (S, N, T, 2) ego-frame samples of the actors of
  `mode` (detections: the detected boxes, true and false positives; gt_boxes: the
  ground-truth boxes), headings by finite differences of the samples."""
  from ilvm_jax.planning.planner import Forecast
  p = "det_" if mode == "detections" else ""
  return Forecast(traj_m=np.asarray(samples), valid=cache[p + "valid"][i],
                  xy_m=cache[p + "xy"][i], yaw_rad=cache[p + "yaw"][i],
                  length_m=cache[p + "length"][i], width_m=cache[p + "width"][i])


def logged_ego_progress_m(scene) -> float:
  """Path length (m) of the logged ego future up to 5 s (nan if its last waypoint is not
  valid): the human's progress, the yardstick of the planner's."""
  fv = np.asarray(scene.ego.future_valid, bool)
  if not fv[-1]:
    return float("nan")
  pts = np.concatenate([np.zeros((1, 2)), np.asarray(scene.ego.future_xy_m, np.float64)[fv]])
  return float(np.linalg.norm(np.diff(pts, axis=0), axis=-1).sum())


def planning_figure_index(cache: dict, ego_progress_m, near_m: float = 30.0,
                          moving_m: float = 2.0, ego_moving_m: float = 15.0) -> int:
  """The test scene drawn in planning_RUN.png: among the scenes whose logged ego moves at
  least `ego_moving_m` in 5 s (all scenes if none does), the one with the most
  ground-truth actors within `near_m` of the ego that move more than `moving_m` over the
  horizon (first on ties). ego_progress_m: (M,) `logged_ego_progress_m` per scene."""
  v = cache["future_valid"][..., -1] & cache["valid"]
  moved = np.linalg.norm(cache["future_xy"][:, :, -1] - cache["xy"], axis=-1) > moving_m
  near = np.linalg.norm(cache["xy"], axis=-1) < near_m
  score = (v & moved & near).sum(-1).astype(np.float64)
  ok = np.nan_to_num(np.asarray(ego_progress_m, np.float64), nan=0.0) >= ego_moving_m
  if ok.any():
    score = np.where(ok, score, -1.0)
  return int(np.argmax(score))


def _planning_json(res: dict) -> dict:
  """evaluate_planner output with per-scene rows as plain python values."""
  out = dict(res)
  out["per_scene"] = [{k: (v.item() if hasattr(v, "item") else v) for k, v in r.items()}
                      for r in res.get("per_scene", [])]
  return out


def stage_planning(config, workdir: str, runs) -> dict:
  """Plans every test scene from every run's S = planning.num_samples scene samples, in
  both perception modes, and from the reference forecasters; one W/planning/NAME.json per
  run or reference (skipped when it exists) and W/planning/RUN_figure.npz (the figure
  scene's samples of both modes)."""
  from ilvm_jax.planning import open_loop
  cache = load_cache(workdir, "test")
  num_s = int(config.planning.num_samples)
  scenes = [planning_scene(config, str(p)) for p in cache["paths"]]
  ego_prog = np.asarray([logged_ego_progress_m(sc) for sc in scenes])
  fig_i = planning_figure_index(cache, ego_prog)
  _write_json(planning_path(workdir, "logged_ego"), dict(
      progress_5s_m=float(np.nanmean(ego_prog)), per_scene_progress_5s_m=ego_prog.tolist(),
      num_scenes_valid_5s=int(np.isfinite(ego_prog).sum())))
  info, train_cache = {}, None
  for name, _ in PLANNING_REFERENCES:
    path = planning_path(workdir, f"reference_{name}")
    if os.path.exists(path):
      info[name] = _read_json(path)["wall_s"]
      continue
    t0 = time.perf_counter()
    res = _planning_json(open_loop.evaluate_planner(scenes, name, config,
                                                    return_per_scene=True))
    res["wall_s"] = time.perf_counter() - t0
    _write_json(path, res)
    info[name] = res["wall_s"]
    _log(f"planning reference {name}: done in {res['wall_s']:.1f} s")
  for run, head_name, _ in [(E2E_RUN, None, None)] + list(runs):
    path = planning_path(workdir, run)
    if os.path.exists(path):
      _log(f"planning {run}: skipped ({path} exists)")
      info[run] = _read_json(path)["wall_s"]
      continue
    if run != E2E_RUN and train_cache is None:
      train_cache = load_cache(workdir, "train")
    sampler = run_sampler(config, workdir, run, head_name, train_cache)
    t0 = time.perf_counter()
    res, fig = {}, dict(index=fig_i)
    for mode in MODES:
      ts = time.perf_counter()
      samples = sample_test(config, sampler, cache, mode, num_samples=num_s)
      t_sample = time.perf_counter() - ts
      fcs = [mode_forecast(cache, mode, i, samples[i]) for i in range(len(scenes))]
      res[mode] = _planning_json(open_loop.evaluate_planner(scenes, fcs, config,
                                                            return_per_scene=True))
      res[mode].update(sample_wall_s=t_sample, plan_wall_s=time.perf_counter() - ts - t_sample)
      fig[mode] = samples[fig_i]
    res["wall_s"] = time.perf_counter() - t0
    os.makedirs(os.path.dirname(path), exist_ok=True)
    np.savez(planning_path(workdir, f"{run}_figure", "npz"), **fig)
    _write_json(path, res)
    info[run] = res["wall_s"]
    _log(f"planning {run}: done in {res['wall_s']:.1f} s")
  return dict(wall_s=info, num_samples=num_s, num_scenes=len(scenes), figure_scene=fig_i)


def planning_figure(out: str, config, scene, title: str, panels: list[dict]) -> str:
  """One panel per perception mode: the map, the other actors' boxes at t, their S forecast
  samples (waypoints coloured by time, red 0 s -> pink 5 s, as paper Fig. 4), the planned
  ego trajectory (fine steps, same colours, black edge), the ego box at t and at 5 s, and
  the logged ego future (black dashed). Zoomed to the plan's neighbourhood.

  panels: dicts title, samples (S, N, T, 2), valid (N,), boxes (N, 5) metric order,
  colours (N,) of the boxes, plan_xy (Tf, 2), plan_yaw (Tf,), dt_s (fine step).
  """
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from ilvm_jax import viz
  horizon_s = int(config.data.num_future) * float(config.data.future_dt_s)
  ego_future = np.asarray(scene.ego.future_xy_m)[np.asarray(scene.ego.future_valid, bool)]
  pts = np.concatenate([np.zeros((1, 2))] + [p["plan_xy"] for p in panels] + [ego_future], 0)
  x0, x1 = min(-15.0, pts[:, 0].min() - 15.0), max(45.0, pts[:, 0].max() + 15.0)
  y0, y1 = min(-18.0, pts[:, 1].min() - 12.0), max(18.0, pts[:, 1].max() + 12.0)
  sc_scene = dict(map=np.asarray(scene.map), lidar=np.asarray(scene.lidar))
  fig, axes = plt.subplots(1, len(panels), figsize=(7.2 * len(panels), 5.0), squeeze=False)
  sc = None
  for ax, p in zip(axes[0], panels):
    viz._background(ax, sc_scene, config.data)
    valid = np.asarray(p["valid"], bool)
    fan = np.asarray(p["samples"])[:, valid]  # (S, n, T, 2)
    num_t = fan.shape[2]
    times = np.broadcast_to(float(config.data.future_dt_s) * np.arange(1, num_t + 1),
                            fan.shape[:3])
    sc = ax.scatter(fan[..., 0].ravel(), fan[..., 1].ravel(), c=times.ravel(), s=3,
                    cmap="gist_rainbow", vmin=0.0, vmax=horizon_s, alpha=0.3, linewidths=0)
    viz._boxes(ax, p["boxes"], valid, None, lw=1.0, colours=p["colours"])
    ego_len, ego_wid = float(scene.ego.length_m), float(scene.ego.width_m)
    viz._boxes(ax, np.asarray([[0.0, 0.0, 0.0, ego_len, ego_wid]]), [True], "tab:blue",
               lw=1.5, fill=True)
    xy, yaw = np.asarray(p["plan_xy"]), np.asarray(p["plan_yaw"])
    viz._boxes(ax, np.asarray([[xy[-1, 0], xy[-1, 1], yaw[-1], ego_len, ego_wid]]), [True],
               "tab:blue", lw=1.5)
    if ego_future.size:
      f = np.concatenate([np.zeros((1, 2)), ego_future], 0)
      ax.plot(f[:, 0], f[:, 1], "k--", lw=1.2, label="logged ego (human)")
    t_plan = float(p["dt_s"]) * np.arange(1, xy.shape[0] + 1)
    ax.plot(np.r_[0.0, xy[:, 0]], np.r_[0.0, xy[:, 1]], "-", color="tab:blue", lw=1.0,
            label="planned ego")
    ax.scatter(xy[:, 0], xy[:, 1], c=t_plan, cmap="gist_rainbow", vmin=0.0, vmax=horizon_s,
               s=16, edgecolors="k", linewidths=0.4, zorder=5)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_title(p["title"], fontsize=9)
    ax.legend(loc="lower left", fontsize=7)
  fig.colorbar(sc, ax=list(axes[0]), label="time (s)", fraction=0.02, pad=0.01)
  fig.suptitle(title, fontsize=10)
  os.makedirs(os.path.dirname(out), exist_ok=True)
  fig.savefig(out, dpi=120, bbox_inches="tight")
  plt.close(fig)
  return out


def write_planning_figure(config, workdir: str, run: str, cache: dict) -> str | None:
  """W/results/planning_RUN.png from W/planning/RUN_figure.npz (re-planned: exact, the
  planner is deterministic)."""
  from ilvm_jax.planning import open_loop
  fig_path = planning_path(workdir, f"{run}_figure", "npz")
  if not os.path.exists(fig_path):
    return None
  f = dict(np.load(fig_path))
  i = int(f["index"])
  scene = planning_scene(config, str(cache["paths"][i]), keep_lidar=True)
  panels = []
  for mode in MODES:
    fc = mode_forecast(cache, mode, i, f[mode])
    p = open_loop.plan_scene(scene, fc, None, config)
    met = open_loop.scene_metrics(scene, p, config.planning)
    m = mode_inputs(cache, mode, i)
    colours = (np.where(m["tp"], "tab:green", "tab:orange") if mode == "detections"
               else np.full(m["tp"].shape, "k"))
    n_obst = int(np.sum(fc.valid))
    panels.append(dict(
        title=(f"{PLANNING_MODE_SHORT[mode]}: {n_obst} actors x {fc.num_samples} samples\n"
               f"plan {'COLLIDES' if met['collision'] else 'does not collide'} with the "
               f"true future; L2 @ 5 s {met['l2_5s_m']:.1f} m; progress "
               f"{met['progress_5s_m']:.1f} m"),
        samples=f[mode], valid=fc.valid, boxes=m["boxes"], colours=colours,
        plan_xy=np.asarray(p.trajectory.xy_m[0]), plan_yaw=np.asarray(p.trajectory.yaw_rad[0]),
        dt_s=float(p.trajectory.dt_s)))
  out = os.path.join(workdir, "results", f"planning_{run}.png")
  title = (f"{run}, {os.path.basename(str(cache['paths'][i]))}: planned ego (blue: box at t, "
           "outline at 5 s) among the forecast samples")
  return planning_figure(out, config, scene, title, panels)


def planning_markdown(config, workdir: str, runs, cache_info: dict) -> tuple[str, dict]:
  """W/results/planning.md's text (one table per perception mode, references in the oracle
  perception table) and {row label: evaluate_planner dict without per-scene rows}."""
  from ilvm_jax.planning import open_loop
  res = {}
  for run in [E2E_RUN] + [r[0] for r in runs]:
    if os.path.exists(planning_path(workdir, run)):
      res[run] = _read_json(planning_path(workdir, run))
  refs = {}
  for name, label in PLANNING_REFERENCES:
    if os.path.exists(planning_path(workdir, f"reference_{name}")):
      refs[label] = _read_json(planning_path(workdir, f"reference_{name}"))
  labels = dict(_suite_table_runs(config, "table1"))
  labels = {run: label for label, run in labels.items()}
  strip = lambda d: {k: v for k, v in d.items() if k != "per_scene"}
  any_row = next(iter(refs.values()), None) or next(
      (r[m] for r in res.values() for m in MODES), None)
  t = cache_info.get("splits", {}).get("test", {})
  lines = [f"# planning (paper Table 3): open-loop ego planning on the forecasts\n"]
  if any_row:
    lines.append(
        f"- {any_row['num_scenes']} test scenes; K = {any_row['num_candidates']} candidate "
        f"ego trajectories per scene; S = {config.planning.num_samples} scene samples per "
        "model (references: one sample); metrics against the logged future "
        "(`ilvm_jax.planning.open_loop`).")
    lines.append(f"- Some candidate avoids every logged actor in {any_row['free_path_pct']:.1f}"
                 " % of scenes (the collision floor of any forecaster is 100 minus that).")
  ego_path = planning_path(workdir, "logged_ego")
  if os.path.exists(ego_path):
    eg = _read_json(ego_path)
    lines.append(f"- The logged (human) ego progresses {eg['progress_5s_m']:.2f} m in 5 s on "
                 f"average ({eg['num_scenes_valid_5s']} scenes with a logged 5 s waypoint).")
  if t:
    lines.append(f"- Detections on test: {t.get('num_detections')} boxes, {t.get('num_tp')} "
                 f"true positives, {t.get('num_fp')} false positives, {t.get('num_fn')} "
                 "missed actors (the planner cannot avoid a missed actor).")
  lines.append("- References plan on the ground-truth actors (oracle perception).\n")
  tables = {}
  for mode in MODES:
    rows = {labels.get(run, run): strip(r[mode]) for run, r in res.items()}
    if mode == "gt_boxes":
      rows.update({label: strip(r) for label, r in refs.items()})
    tables[mode] = rows
    lines.append(f"### Planning on {PLANNING_MODE_TITLES[mode]}\n")
    lines.append(open_loop.planning_table(rows))
  missing = [run for run in [E2E_RUN] + [r[0] for r in runs] if run not in res]
  if missing:
    lines.append(f"Not planned (did not finish): {', '.join(missing)}\n")
  return "\n".join(lines), tables


def planning_report(config, workdir: str, runs, cache_info: dict) -> dict:
  """Writes W/results/planning.md and planning_RUN.png; returns paths and the tables."""
  md, tables = planning_markdown(config, workdir, runs, cache_info)
  out_dir = os.path.join(workdir, "results")
  os.makedirs(out_dir, exist_ok=True)
  path = os.path.join(out_dir, "planning.md")
  with open(path, "w") as fh:
    fh.write(md)
  cache = load_cache(workdir, "test")
  figures = [write_planning_figure(config, workdir, run, cache)
             for run in [E2E_RUN] + [r[0] for r in runs]]
  return dict(table=path, markdown=md, tables=tables, figures=[f for f in figures if f])


# ------------------------------------------------------------------------------ main


@workdir_lock.exclusive_workdir("running experiments", validate=validate_experiments_config)
def run_experiments(config, workdir: str, suite: str = "all") -> dict:
  """Runs (or resumes) every stage of `suite` in `workdir` (holding WORKDIR/LOCK: one run
  per workdir); returns summary.json's dict."""
  from ilvm_jax import train_lib
  validate_experiments_config(config)
  runs = suite_runs(config, suite)
  if suite in ("planning", "all"):
    validate_planning_config(config)
  train_lib.setup_compilation_cache(config.train.get("compilation_cache_dir", ""))
  train_lib.setup_prng(config.train)
  os.makedirs(workdir, exist_ok=True)
  timings: dict[str, Any] = {}

  def run_stage(name, fn, key=None):
    """Runs stage `name` unless its record exists; its wall time goes to timings[key]."""
    key = key or name
    st = _Stage(workdir, name)
    if st.done:
      _log(f"stage {name}: skipped ({st.path} exists)")
      timings[key] = "skipped"
      return st.record()
    _log(f"stage {name}: running")
    t0 = time.perf_counter()
    info = fn()
    rec = st.finish(t0, info=info)
    timings[key] = time.perf_counter() - t0
    _log(f"stage {name}: done in {timings[key]:.1f} s")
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
  _write_json(os.path.join(workdir, "results", summary_name(suite)), summary)
  for p in summary["tables"]:
    _log(f"wrote {os.path.join(workdir, 'results', p)}")
  return summary


def main(argv=None) -> int:
  from absl import app, flags
  from ml_collections import config_flags
  config_flags.DEFINE_config_file("config", "configs/default.py",
                                  "Configuration file (a get_config() module).",
                                  lock_config=True)
  flags.DEFINE_enum("suite", "all", list(SUITES), "Which suite to run.")
  flags.DEFINE_string("workdir", "runs/experiments", "Output directory (resumable).")
  FLAGS = flags.FLAGS

  def _main(argv_):
    if len(argv_) > 1:
      raise app.UsageError(f"unexpected arguments: {argv_[1:]}")
    from absl import logging
    if not FLAGS["verbosity"].present:
      logging.set_verbosity(logging.WARNING)
    s = run_experiments(FLAGS.config, FLAGS.workdir, FLAGS.suite)
    for t in s["tables"]:
      with open(os.path.join(FLAGS.workdir, "results", t)) as fh:
        print(fh.read())
  from ilvm_jax import cli
  app.run(cli.absl_main(_main, "ilvm_jax.experiments"), argv=argv,
          flags_parser=cli.parse_flags)
  return 0


if __name__ == "__main__":
  sys.exit(main())
