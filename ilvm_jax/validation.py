"""What training logs at validation, on the first scenes of the val split: detection AP
(`validation_detection`) and, with the forecasts at the recall point, ILVM's and constant
velocity's minSFDE and SCR_5s (`validation_summary`, the same numbers `evaluate.py` gives on
those scenes)."""
from __future__ import annotations

import jax

from ilvm_jax import eval_detection, eval_lib, eval_rows
from ilvm_jax.data import loader
from ilvm_jax.types import ValidationError


def validation_detection(model, config, params, data_dir: str, max_scenes: int) -> dict:
  """Detection AP (IoU 0.5 / 0.7, visible actors) and the highest recall on the first
  `max_scenes` (-1: all) validation scenes; {} when the split has no scene."""
  try:
    records = eval_detection.detection_records(model, {"params": params}, config, data_dir,
                                               "val", max_scenes=max_scenes, progress=False)
  except ValidationError:
    return {}
  return eval_detection.detection_summary(records)


def validation_summary(model, params, config, data_dir: str, max_scenes: int) -> dict:
  """Detection AP and, at the recall point calibrated
  on the same scenes, the ILVM and constant-velocity minSFDE and SCR_5s (S =
  eval.num_samples) of the first `max_scenes` (-1: all) val scenes; {} without val scenes.

  Keys: det_ap_iou05, det_ap_iou07, det_max_recall_iou05, score_threshold,
  recall_point_achieved, min_sfde, mean_sfde, scr_5s, cv_min_sfde, cv_scr_5s.
  """
  variables = {"params": params}
  try:
    records = eval_detection.detection_records(model, variables, config, data_dir, "val",
                                               max_scenes=max_scenes, progress=False)
  except ValidationError:
    return {}
  out = eval_detection.detection_summary(records)
  calib = eval_detection.threshold_at_recall(records, float(config.eval.recall_point))
  out.update(score_threshold=calib["score_threshold"],
             recall_point_achieved=calib["recall_point_achieved"])
  paths = loader.scenes_for_split(data_dir, "val", config.data)
  if max_scenes >= 0:
    paths = paths[:max_scenes]
  ds = loader.SceneDataset(paths, config.data, 1, int(config.seed), shuffle=False)
  run = eval_lib.forecast_scenes(model, variables, config, ds, calib["score_threshold"],
                                 jax.random.PRNGKey(int(config.seed) + 2))
  rows = eval_rows.reduce_rows(run["per_scene"], config)
  for prefix, name in (("", "ilvm"), ("cv_", "constant_velocity")):
    for k in ("min_sfde", "mean_sfde", "scr_5s") if name == "ilvm" else ("min_sfde", "scr_5s"):
      v = rows[name].get(k)
      if v is not None:
        out[prefix + k] = float(v)
  return out
