"""Dataset statistics: `python -m ilvm_jax.data.stats DIR [--json] [--check]`.

Reads (and validates) every scene of DIR and prints a human summary; with `--json` the
LAST line is one JSON object (see `dataset_stats` for the keys). A bad file (or a DIR
without scenes) ends the command with one line `ilvm_jax.data.stats: error: <what>, <file>`
and exit status 2.

`--check` is the full validation pass instead of the summary: every file is read in full
(`store.read_scene`: CRCs, dtypes, shapes, ranges, finiteness, meta consistency), one error
line per bad file (all of them, not only the first), exit status 2 if any; otherwise one
line saying how many files were checked. (Training checks only headers and meta before
step 1, `ilvm_jax.data.preflight`.)
"""
from __future__ import annotations

import collections
import json
import sys

import numpy as np

from ilvm_jax import cli
from ilvm_jax.data import loader, store
from ilvm_jax.geometry import box_iou, pack_boxes
from ilvm_jax.metrics.detection import DISTANCE_BANDS_M, RETURN_COUNT_BANDS, in_band
from ilvm_jax.types import CLASS_NAMES

MOVING_SPEED_MPS = 0.5
OVERLAP_IOU = 1e-3
# Latest-sweep return counts: no return, then the detection metrics' bands.
POINTS_BANDS = {"0": (0, 1), **RETURN_COUNT_BANDS}


def visibility_shares(num_points_last, dist_m) -> dict:
  """Shares of actors per latest-sweep return-count band, overall and per distance band.

  Args:
    num_points_last: (A,) returns on each labelled actor at t. dist_m: (A,) distance of its
      box centre from the ego.
  Returns:
    dict(points_last_shares {band: share}, points_last_shares_by_distance {distance band:
    {band: share} or None without actors}, actors_by_distance {distance band: count}).
  """
  pts = np.asarray(num_points_last)
  dist = np.asarray(dist_m)

  def shares(p):
    return ({b: float(in_band(p, r).mean()) for b, r in POINTS_BANDS.items()} if p.size
            else None)

  by_dist = {name: in_band(dist, band) for name, band in DISTANCE_BANDS_M.items()}
  return dict(points_last_shares=shares(pts),
              points_last_shares_by_distance={k: shares(pts[m]) for k, m in by_dist.items()},
              actors_by_distance={k: int(m.sum()) for k, m in by_dist.items()})


def future_overlap_counts(future_xy_m, future_yaw_rad, length_m, width_m, future_valid,
                          iou_threshold: float = OVERLAP_IOU) -> tuple[int, int]:
  """Counts ground-truth future waypoints whose box overlaps another actor's box.

  A valid waypoint (actor a, step t) overlaps when some other actor valid at t has a
  rotated-box IoU (`geometry.box_iou`, float64) with it above `iou_threshold` (pairs
  farther apart than the sum of half-diagonals are skipped).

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
  boxes = pack_boxes(xy, np.asarray(future_yaw_rad, np.float64), length, width)  # (N, T, 5)
  radius = 0.5 * np.hypot(length[:, 0], width[:, 0])  # (N,)
  ii, jj = np.triu_indices(n, 1)
  dist = np.linalg.norm(xy[ii] - xy[jj], axis=-1)  # (pairs, T)
  cand = valid[ii] & valid[jj] & (dist < (radius[ii] + radius[jj])[:, None])
  p_idx, t_idx = np.nonzero(cand)
  overlap = np.zeros((n, t), bool)
  if p_idx.size:
    a, b = ii[p_idx], jj[p_idx]
    hit = box_iou(boxes[a, t_idx], boxes[b, t_idx]) > iou_threshold
    overlap[a[hit], t_idx[hit]] = True
    overlap[b[hit], t_idx[hit]] = True
  return int((overlap & valid).sum()), num_valid


def dataset_stats(data_dir: str, min_points: int | None = None) -> dict:
  """Statistics of all scenes in `data_dir` (every file is validated).

  min_points: the visibility rule (`Actors.visible`); None: `data.min_points` of
  configs/default.py.

  Returns:
    dict with num_scenes, num_networks, network_families {family: scenes}, mean_actors,
    p10_actors, p90_actors, max_actors, num_actors_total, moving_fraction (actors with
    speed > 0.5 m/s), gt_overlap_rate (see `future_overlap_counts`; 0 when no valid
    waypoint), class_histogram {name: actors}, mean_lidar_occupancy (occupied voxels /
    all voxels, mean over scenes), map_coverage (per channel, fraction of cells > 0),
    past_valid_fraction, future_valid_fraction, mean_ego_speed_mps, the visibility
    distribution of the labelled actors (`visibility_shares`: points_last_shares,
    points_last_shares_by_distance, actors_by_distance), visible_fraction (share with >=
    visible_min_points returns at t), visible_min_points.
  """
  if min_points is None:
    from configs import default
    min_points = int(default.get_config().data.min_points)
  paths = loader.list_scenes(data_dir)
  counts, networks, families = [], set(), collections.Counter()
  speeds, classes, occupancy, coverage = [], [], [], []
  overlap, waypoints = 0, 0
  past_v, fut_v, ego_speed = [], [], []
  points_last, dist, visible = [], [], []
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
    v = np.asarray(scene.actors.valid)
    points_last.append(np.asarray(scene.actors.num_points_last)[v])
    dist.append(np.hypot(*np.asarray(scene.actors.xy_m, np.float64)[v].T))
    visible.append(np.asarray(scene.actors.visible(min_points))[v])
  counts = np.asarray(counts, np.float64)
  speeds = np.concatenate(speeds)
  classes = np.concatenate(classes)
  hist = np.bincount(classes, minlength=len(CLASS_NAMES))
  past_v, fut_v = np.concatenate(past_v), np.concatenate(fut_v)
  same_channels = len({len(c) for c in coverage}) == 1
  visible = np.concatenate(visible) if visible else np.zeros(0, bool)
  vis = visibility_shares(np.concatenate(points_last) if points_last else np.zeros(0, int),
                          np.concatenate(dist) if dist else np.zeros(0))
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
      **vis,
      "visible_fraction": float(visible.mean()) if visible.size else 0.0,
      "visible_min_points": int(min_points),
  }


def format_summary(s: dict) -> str:
  """Human-readable multi-line summary of `dataset_stats`."""
  fam = ", ".join(f"{k}: {v}" for k, v in s["network_families"].items())
  cls = ", ".join(f"{k}: {v}" for k, v in s["class_histogram"].items())
  cov = s["map_coverage"]

  def shares(d):
    return ", ".join(f"{k}: {100 * v:.1f} %" for k, v in d.items()) if d else "no actors"

  by_dist = [f"  {k:<15} {shares(v)} ({s['actors_by_distance'][k]} actors)"
             for k, v in s["points_last_shares_by_distance"].items()]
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
      f"returns at t      {shares(s['points_last_shares'])}",
      *by_dist,
      f"visible           {100 * s['visible_fraction']:.1f} % of actors "
      f"(>= {s['visible_min_points']} returns at t)",
  ])


def check_dataset(data_dir: str) -> list[tuple[str, str]]:
  """Reads every scene file of `data_dir` in full; [(path, error message)] of the bad ones.

  Raises ValidationError naming the directory when it is missing or holds no scene file.
  """
  from ilvm_jax.types import ValidationError
  bad = []
  for path in loader.list_scenes(data_dir):
    try:
      store.read_scene(path)
    except ValidationError as err:
      bad.append((path, str(err)))
  return bad


def main(argv=None) -> int:
  parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("data_dir")
  parser.add_argument("--json", action="store_true", help="print one JSON line last")
  parser.add_argument("--check", action="store_true",
                      help="read every file in full; one error line per bad file")
  parser.add_argument("--min_points", type=int, default=None,
                      help="visibility rule (default: data.min_points of configs/default.py)")
  parser.add_argument("--by_split", action="store_true",
                      help="per-split motion table instead (ilvm_jax/data/split_stats.py)")
  parser.add_argument("--config", default=None,
                      help="--by_split: the configs/*.py whose data keys split DIR "
                           "(default: configs/default.py)")

  def body(args):
    if args.check:
      from ilvm_jax.types import ValidationError
      bad = check_dataset(args.data_dir)
      for _, msg in bad:
        print(cli.error_line(ValidationError(msg)), file=sys.stderr)
      if bad:
        return cli.EXIT_ERROR
      print(f"{len(loader.list_scenes(args.data_dir))} scene files in {args.data_dir}: all "
            "valid")
      return 0
    if args.by_split:
      from ilvm_jax.data import split_stats
      d = split_stats.load_data_config(args.config)
      s = split_stats.split_stats(args.data_dir, d, int(
          d.min_points if args.min_points is None else args.min_points))
      print(split_stats.format_table(s))
      if args.json:
        print(json.dumps(s, sort_keys=True))
      return 0
    s = dataset_stats(args.data_dir, args.min_points)
    print(format_summary(s))
    if args.json:
      print(json.dumps(s, sort_keys=True))
    return 0
  return cli.argparse_main("ilvm_jax.data.stats", parser, argv, body)


if __name__ == "__main__":
  sys.exit(main())
