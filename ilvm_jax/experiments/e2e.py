"""Stages data and e2e: the dataset, and the end-to-end ILVM whose frozen features every
head of the later stages shares."""
from __future__ import annotations

import os
import time
from typing import Callable

import jax
import numpy as np

from ilvm_jax import checkpoints, eval_lib, inference, train_loop
from ilvm_jax.data import generate, loader, stats, store
from ilvm_jax.experiments.suites import E2E_RUN
from ilvm_jax.model.ilvm import build_model

# The keys of eval_lib.evaluate's result kept in the e2e stage record.
_EVAL_KEYS = ("checkpoint_step", "num_scenes", "num_samples", "num_tp_actors", "num_fp",
              "num_fn", "num_gt", "det_ap_iou05", "det_ap_iou07", "recall_point",
              "score_threshold", "recall_point_achieved", "mode")


def stage_data(config, workdir: str) -> dict:
  """Generates the dataset once; its size overall and per split."""
  d = config.data.data_dir
  num_nets = -(-int(config.data.num_scenes) // int(config.data.scenes_per_network))
  finished = all(os.path.exists(os.path.join(d, f"net{j:04d}.done")) for j in range(num_nets))
  if finished:  # every network simulated: no worker pool needed
    generate.check_manifest(d, config.data, int(config.data.num_scenes))
  else:
    generate.ensure_dataset(config.data)
  splits = {}
  for split in loader.SPLITS:
    paths = loader.scenes_for_split(d, split, config.data)
    nets = sorted({int(store.read_meta(p)["network_id"]) for p in paths})
    splits[split] = dict(num_scenes=len(paths), networks=nets)
  return dict(data_dir=os.path.abspath(d), stats=stats.dataset_stats(d), splits=splits)


def e2e_config(config):
  """The end-to-end run's config: `config` with eval.num_samples = experiments.num_samples,
  on the detections."""
  c = config.copy_and_resolve_references()
  with c.unlocked():
    c.eval.num_samples = int(config.experiments.num_samples)
    c.eval.use_gt_boxes = False
  return c


def stage_e2e(config, workdir: str) -> dict:
  """Trains ILVM end to end into W/ilvm_e2e (resumable) and evaluates it there."""
  run_dir = os.path.join(workdir, E2E_RUN)
  c = e2e_config(config)
  t0 = time.perf_counter()
  train = train_loop.train_and_evaluate(c, run_dir)
  t_train = time.perf_counter() - t0
  res = eval_lib.evaluate(c, run_dir, progress=False)
  return dict(train_step=train["step"], train_last=train["train"], val=train["val"],
              train_wall_s=t_train, eval={k: res.get(k) for k in _EVAL_KEYS},
              eval_rows={k: {c_: v for c_, v in r.items() if c_ != "hit_rate"}
                         for k, r in res["rows"].items()})


def e2e_model_and_params(config, workdir: str):
  """(model, variables, checkpoint step) of the trained end-to-end ILVM in W/ilvm_e2e."""
  model = build_model(config)
  paths = loader.scenes_for_split(config.data.data_dir, "train", config.data)
  first = loader.SceneDataset(paths[:1], config.data, 1, 0, shuffle=False).scene(0)
  params, step = checkpoints.restore_params(model, config, os.path.join(workdir, E2E_RUN),
                                         jax.tree.map(lambda a: np.asarray(a)[None], first))
  return model, {"params": params}, step


def e2e_sampler(config, model, variables) -> Callable:
  """`sampler(x, xy, yaw, valid, key, S)` -> (S, B, N, T, 2) ego-frame samples of the
  end-to-end ILVM's own prior and decoder on given actor features."""
  chunk = int(config.model.sample_chunk)

  def sampler(x, xy, yaw, valid, key, num_s):
    return inference.sample_ego_trajectories(model, variables, x, xy, yaw, valid, key, num_s,
                                             chunk)
  return sampler
