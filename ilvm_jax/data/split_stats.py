"""Per-split motion statistics: do train, val and test see the same traffic?

    python -m ilvm_jax.data.stats DIR --by_split [--config configs/many_networks.py] [--json]

Splits are the loader's (`loader.scenes_for_split` with the config's `data.val_fraction`,
`data.test_fraction`, `data.split_strata`). Per split, over the labelled (real) actors at t:

  scenes, networks      counts
  actors / scene        mean labelled actors; visible / scene: with >= min_points returns at t
  moving                share with speed > `stats.MOVING_SPEED_MPS` at t
  speed                 mean speed at t, m/s
  disp 5 s              mean |position at t + 5 s - position at t| over actors whose last
                        waypoint is valid, m; > 40 m: the share of those moving more than 40 m
  KS vs train           two-sample Kolmogorov-Smirnov distance between the split's and the
                        training split's 5 s displacements (0: same distribution, 1: disjoint)
  GT overlap            share of valid future waypoints whose box overlaps another actor's
                        (`stats.future_overlap_counts`: the ground truth's own collision rate)
"""
from __future__ import annotations

import numpy as np

from ilvm_jax.data import loader, store

DISP_THRESHOLD_M = 40.0


def ks_distance(a, b) -> float:
  """Two-sample Kolmogorov-Smirnov statistic sup_x |F_a(x) - F_b(x)| (0 if either is empty)."""
  a, b = np.sort(np.asarray(a, np.float64)), np.sort(np.asarray(b, np.float64))
  if a.size == 0 or b.size == 0:
    return 0.0
  x = np.concatenate([a, b])
  fa = np.searchsorted(a, x, side="right") / a.size
  fb = np.searchsorted(b, x, side="right") / b.size
  return float(np.abs(fa - fb).max())


def scene_motion(arrays: dict, min_points: int) -> dict:
  """Per-actor motion of one scene (compact arrays of `store.read_arrays`).

  Returns dict of (N,) arrays speed_mps, visible (bool), and (M,) disp5_m: the 5 s (last
  waypoint) displacement of the M actors whose last waypoint is valid.
  """
  xy = np.asarray(arrays["actors.xy_m"], np.float64)
  fut = np.asarray(arrays["actors.future_xy_m"], np.float64)
  last_valid = np.asarray(arrays["actors.future_valid"], bool)[:, -1] if len(xy) else (
      np.zeros(0, bool))
  disp = np.linalg.norm(fut[:, -1] - xy, axis=-1) if len(xy) else np.zeros(0)
  pts = np.asarray(arrays["actors.num_points_last"])
  visible = np.ones(len(xy), bool) if min_points <= 0 else pts >= min_points
  return dict(speed_mps=np.asarray(arrays["actors.speed_mps"], np.float64),
              visible=visible, disp5_m=disp[last_valid])


def split_stats(data_dir: str, data_config, min_points: int) -> dict:
  """{split: statistics (see the module docstring)} for train, val and test of data_dir."""
  from ilvm_jax.data.stats import MOVING_SPEED_MPS, future_overlap_counts
  out, disp_by_split = {}, {}
  for split in loader.SPLITS:
    paths = loader.scenes_for_split(data_dir, split, data_config, allow_empty=True)
    nets, actors, visible, speeds, disp = set(), [], [], [], []
    overlap = waypoints = 0
    for path in paths:
      a, meta = store.read_arrays(path)
      nets.add(int(meta["network_id"]))
      m = scene_motion(a, min_points)
      actors.append(m["speed_mps"].size)
      visible.append(int(m["visible"].sum()))
      speeds.append(m["speed_mps"])
      disp.append(m["disp5_m"])
      o, w = future_overlap_counts(a["actors.future_xy_m"], a["actors.future_yaw_rad"],
                                   a["actors.length_m"], a["actors.width_m"],
                                   a["actors.future_valid"])
      overlap, waypoints = overlap + o, waypoints + w
    speeds = np.concatenate(speeds) if speeds else np.zeros(0)
    disp = np.concatenate(disp) if disp else np.zeros(0)
    disp_by_split[split] = disp
    out[split] = {
        "num_scenes": len(paths), "num_networks": len(nets),
        "mean_actors": float(np.mean(actors)) if actors else 0.0,
        "mean_visible_actors": float(np.mean(visible)) if visible else 0.0,
        "moving_fraction": float((speeds > MOVING_SPEED_MPS).mean()) if speeds.size else 0.0,
        "mean_speed_mps": float(speeds.mean()) if speeds.size else 0.0,
        "mean_disp5_m": float(disp.mean()) if disp.size else 0.0,
        "disp5_over_40m_fraction": (float((disp > DISP_THRESHOLD_M).mean()) if disp.size
                                    else 0.0),
        "gt_overlap_rate": overlap / waypoints if waypoints else 0.0,
    }
  for split in loader.SPLITS:
    out[split]["ks_disp5_vs_train"] = ks_distance(disp_by_split[split], disp_by_split["train"])
  return out


def format_table(s: dict) -> str:
  """Markdown table of `split_stats`."""
  rows = ["| split | scenes | networks | actors / scene | visible / scene | moving | "
          "speed (m/s) | disp 5 s (m) | > 40 m | KS vs train | GT overlap |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
  for split, r in s.items():
    rows.append(
        f"| {split} | {r['num_scenes']} | {r['num_networks']} | {r['mean_actors']:.1f} | "
        f"{r['mean_visible_actors']:.1f} | {100 * r['moving_fraction']:.1f} % | "
        f"{r['mean_speed_mps']:.2f} | {r['mean_disp5_m']:.1f} | "
        f"{100 * r['disp5_over_40m_fraction']:.1f} % | {r['ks_disp5_vs_train']:.3f} | "
        f"{100 * r['gt_overlap_rate']:.2f} % |")
  return "\n".join(rows)


def load_data_config(config_file: str | None):
  """The data section of a configs/*.py file (None: configs/default.py)."""
  if not config_file:
    from configs import default
    return default.get_config().data
  from ilvm_jax import cli
  return cli.load_config(config_file).data
