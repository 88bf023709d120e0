"""Dataset statistics: `python -m ilvm_jax.data.stats DIR [--json]`.

Reads (and validates) every scene of DIR and prints a human summary; with `--json` the
LAST line is one JSON object (see `dataset_stats` for the keys).
"""
from __future__ import annotations

import argparse
import collections
import json
import sys

import numpy as np
import shapely

from ilvm_jax.data import loader, store
from ilvm_jax.geometry import box_corners
from ilvm_jax.types import CLASS_NAMES

MOVING_SPEED_MPS = 0.5
OVERLAP_IOU = 1e-3


def future_overlap_counts(future_xy_m, future_yaw_rad, length_m, width_m, future_valid,
                          iou_threshold: float = OVERLAP_IOU) -> tuple[int, int]:
  """Counts ground-truth future waypoints whose box overlaps another actor's box.

  A valid waypoint (actor a, step t) overlaps when some other actor valid at t has a
  rotated-box IoU with it above `iou_threshold` (shapely polygons of
  `geometry.box_corners`; pairs farther apart than the sum of half-diagonals are skipped).

  Args:
    future_xy_m: (N, T, 2). future_yaw_rad: (N, T). length_m, width_m: (N,).
    future_valid: (N, T) bool.
  Returns:
    (num_overlapping, num_valid) waypoints.
  """
  xy = np.asarray(future_xy_m, np.float64)
  valid = np.asarray(future_valid, bool)
  n, t = valid.shape
  num_valid = int(valid.sum())
  if n < 2 or num_valid == 0:
    return 0, num_valid
  length = np.broadcast_to(np.asarray(length_m, np.float64)[:, None], (n, t))
  width = np.broadcast_to(np.asarray(width_m, np.float64)[:, None], (n, t))
  corners = box_corners(xy, np.asarray(future_yaw_rad, np.float64), length, width)  # (N,T,4,2)
  radius = 0.5 * np.hypot(length[:, 0], width[:, 0])  # (N,)
  ii, jj = np.triu_indices(n, 1)
  dist = np.linalg.norm(xy[ii] - xy[jj], axis=-1)  # (pairs, T)
  cand = valid[ii] & valid[jj] & (dist < (radius[ii] + radius[jj])[:, None])
  p_idx, t_idx = np.nonzero(cand)
  overlap = np.zeros((n, t), bool)
  if p_idx.size:
    a, b = ii[p_idx], jj[p_idx]
    poly_a = shapely.polygons(corners[a, t_idx])
    poly_b = shapely.polygons(corners[b, t_idx])
    inter = shapely.area(shapely.intersection(poly_a, poly_b))
    union = shapely.area(poly_a) + shapely.area(poly_b) - inter
    hit = inter / np.maximum(union, 1e-12) > iou_threshold
    overlap[a[hit], t_idx[hit]] = True
    overlap[b[hit], t_idx[hit]] = True
  return int((overlap & valid).sum()), num_valid


def dataset_stats(data_dir: str) -> dict:
  """Statistics of all scenes in `data_dir` (every file is validated).

  Returns:
    dict with num_scenes, num_networks, network_families {family: scenes}, mean_actors,
    p10_actors, p90_actors, max_actors, num_actors_total, moving_fraction (actors with
    speed > 0.5 m/s), gt_overlap_rate (see `future_overlap_counts`; 0 when no valid
    waypoint), class_histogram {name: actors}, mean_lidar_occupancy (occupied voxels /
    all voxels, mean over scenes), map_coverage (per channel, fraction of cells > 0),
    past_valid_fraction, future_valid_fraction, mean_ego_speed_mps.
  """
  paths = loader.list_scenes(data_dir)
  counts, networks, families = [], set(), collections.Counter()
  speeds, classes, occupancy, coverage = [], [], [], []
  overlap, waypoints = 0, 0
  past_v, fut_v, ego_speed = [], [], []
  for path in paths:
    a, meta = store.read_arrays(path)
    scene = store.scene_from_arrays(a)
    scene.validate(source=path)
    counts.append(a["actors.xy_m"].shape[0])
    networks.add(int(meta["network_id"]))
    families[str(meta["network_family"])] += 1
    speeds.append(a["actors.speed_mps"])
    classes.append(a["actors.class_id"])
    occupancy.append(a["lidar_indices"].shape[0] / float(np.prod(a["lidar_shape"])))
    coverage.append((a["map_u8"] > 0).mean(axis=(0, 1)))
    o, w = future_overlap_counts(a["actors.future_xy_m"], a["actors.future_yaw_rad"],
                                 a["actors.length_m"], a["actors.width_m"],
                                 a["actors.future_valid"])
    overlap, waypoints = overlap + o, waypoints + w
    past_v.append(a["actors.past_valid"].ravel())
    fut_v.append(a["actors.future_valid"].ravel())
    ego_speed.append(float(a["ego.speed_mps"]))
  counts = np.asarray(counts, np.float64)
  speeds = np.concatenate(speeds)
  classes = np.concatenate(classes)
  hist = np.bincount(classes, minlength=len(CLASS_NAMES))
  past_v, fut_v = np.concatenate(past_v), np.concatenate(fut_v)
  same_channels = len({len(c) for c in coverage}) == 1
  return {
      "num_scenes": len(paths),
      "num_networks": len(networks),
      "network_families": dict(sorted(families.items())),
      "mean_actors": float(counts.mean()),
      "p10_actors": float(np.percentile(counts, 10)),
      "p90_actors": float(np.percentile(counts, 90)),
      "max_actors": int(counts.max()),
      "num_actors_total": int(counts.sum()),
      "moving_fraction": float((speeds > MOVING_SPEED_MPS).mean()) if speeds.size else 0.0,
      "gt_overlap_rate": overlap / waypoints if waypoints else 0.0,
      "gt_overlap_waypoints": int(overlap),
      "gt_valid_waypoints": int(waypoints),
      "class_histogram": {name: int(c) for name, c in zip(CLASS_NAMES, hist)},
      "mean_lidar_occupancy": float(np.mean(occupancy)),
      "map_coverage": ([float(v) for v in np.mean(coverage, 0)] if same_channels else None),
      "past_valid_fraction": float(past_v.mean()) if past_v.size else 0.0,
      "future_valid_fraction": float(fut_v.mean()) if fut_v.size else 0.0,
      "mean_ego_speed_mps": float(np.mean(ego_speed)),
  }


def format_summary(s: dict) -> str:
  """Human-readable multi-line summary of `dataset_stats`."""
  fam = ", ".join(f"{k}: {v}" for k, v in s["network_families"].items())
  cls = ", ".join(f"{k}: {v}" for k, v in s["class_histogram"].items())
  cov = s["map_coverage"]
  return "\n".join([
      f"scenes            {s['num_scenes']} on {s['num_networks']} networks ({fam})",
      f"actors / scene    mean {s['mean_actors']:.1f}, p10 {s['p10_actors']:.1f}, "
      f"p90 {s['p90_actors']:.1f}, max {s['max_actors']} (total {s['num_actors_total']})",
      f"classes           {cls}",
      f"moving (>{MOVING_SPEED_MPS} m/s)  {100 * s['moving_fraction']:.1f} %",
      f"GT overlap        {100 * s['gt_overlap_rate']:.3f} % of {s['gt_valid_waypoints']} "
      f"valid future waypoints (IoU > {OVERLAP_IOU})",
      f"valid steps       past {100 * s['past_valid_fraction']:.1f} %, "
      f"future {100 * s['future_valid_fraction']:.1f} %",
      f"LiDAR occupancy   {100 * s['mean_lidar_occupancy']:.3f} % of voxels",
      "map coverage      " + (" ".join(f"{v:.2f}" for v in cov) if cov else "channels differ"),
      f"ego speed         mean {s['mean_ego_speed_mps']:.2f} m/s",
  ])


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("data_dir")
  parser.add_argument("--json", action="store_true", help="print one JSON line last")
  args = parser.parse_args(argv)
  s = dataset_stats(args.data_dir)
  print(format_summary(s))
  if args.json:
    print(json.dumps(s, sort_keys=True))
  return 0


if __name__ == "__main__":
  sys.exit(main())
