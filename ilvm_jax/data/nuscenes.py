"""nuScenes -> scene files (format version 2), read with the official `nuscenes-devkit`.

    python -m ilvm_jax.data.nuscenes --dataroot DIR --version v1.0-mini --out_dir OUT \
        [--split all|train|val|mini_train|...|CUSTOM] [--workers K] \
        [--config configs/nuscenes.py] [--label_radius_m 50]

Every keyframe (nuScenes `sample`, 2 Hz) of the selected scenes with enough history becomes
one scene file, with the paper's nuScenes protocol (supplementary, "Datasets"); every read
goes through the devkit: the `NuScenes` tables (`nusc.get`, `box_velocity`), LiDAR files
through `LidarPointCloud.from_file`, sweeps through `sample_data.prev`, the transforms
through `transform_matrix` / `Quaternion`, yaw through `quaternion_yaw`, box point counts
through `points_in_box`, the map through `NuScenesMap` (`extract_polygon`, `extract_line`,
`discretize_lanes`, `connectivity`) and the splits through `get_scenes_of_split`.

Modules: `nuscenes_devkit` opens the tables, maps and splits (and says how to install the
devkit); `nuscenes_keyframe` converts one keyframe (frame, ego, meta) with
`nuscenes_lidar` (sweeps, voxels), `nuscenes_actors` (boxes, past, future, point counts)
and `nuscenes_map` (the map channels); this module converts whole scenes and datasets,
resumably. Each module's docstring is the reference for its part.

Output and resuming
-------------------
`OUT/<scene name>_<keyframe index>.npz` (`ilvm_jax.data.store.write_scene`, atomic), a
`<scene name>.done` marker with the scene's counts once all its keyframes are done, and
`manifest.json` (conversion settings; converting into a directory whose manifest
disagrees is refused, naming the key). A rerun converts only what is missing. Bad input
(missing dataroot, table directory, table file, map-expansion file or `.pcd.bin`) raises
one `ValidationError` naming the path; the files already written stay.
"""
from __future__ import annotations

import json
import multiprocessing
import os
import re
import sys
import time

from tqdm import tqdm

from ilvm_jax import cli
from ilvm_jax.data import store, store_format
from ilvm_jax.data.nuscenes_devkit import open_nuscenes, scenes_of_split
from ilvm_jax.data.nuscenes_keyframe import Converter, SkipKeyframe, options_from_config
from ilvm_jax.types import ValidationError

MANIFEST = "manifest.json"


def _safe(name: str) -> str:
  return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def scene_file(out_dir: str, scene_name: str, k: int) -> str:
  return os.path.join(out_dir, f"{_safe(scene_name)}_{k:03d}.npz")


def _done_marker(out_dir: str, scene_name: str) -> str:
  return os.path.join(out_dir, f"{_safe(scene_name)}.done")


def check_manifest(out_dir: str, want: dict) -> None:
  """Writes OUT/manifest.json, or refuses when an existing one disagrees (naming the key)."""
  path = os.path.join(out_dir, MANIFEST)
  if os.path.exists(path):
    try:
      with open(path) as f:
        have = json.load(f)
    except (OSError, json.JSONDecodeError) as err:
      raise ValidationError(f"{path}: field 'manifest': unreadable ({err})") from None
    for key in sorted(set(want) | set(have)):
      if json.dumps(have.get(key), sort_keys=True) != json.dumps(want.get(key), sort_keys=True):
        raise ValidationError(
            f"{path}: field '{key}': the directory was converted with {have.get(key)!r}, "
            f"this run asks for {want.get(key)!r}; use another --out_dir")
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    json.dump(want, f, indent=1, sort_keys=True)
  os.replace(tmp, path)


def convert_scene(converter: Converter, scene: dict, out_dir: str) -> dict:
  """Converts the keyframes of one scene that are not on disk yet. Returns its counts."""
  marker = _done_marker(out_dir, scene["name"])
  if os.path.exists(marker):
    with open(marker) as f:
      return dict(json.load(f), resumed=True)
  samples = converter.scene_samples(scene)
  counts = {"scene": scene["name"], "keyframes": len(samples), "converted": 0, "skipped": {}}
  for k in range(len(samples)):
    path = scene_file(out_dir, scene["name"], k)
    if os.path.exists(path):
      counts["converted"] += 1
      continue
    try:
      sc, meta, indices = converter.convert(scene, samples, k)
    except SkipKeyframe as skip:
      counts["skipped"][skip.reason] = counts["skipped"].get(skip.reason, 0) + 1
      continue
    store.write_scene(path, sc, meta, lidar_indices=indices)
    counts["converted"] += 1
  tmp = marker + ".tmp"
  with open(tmp, "w") as f:
    json.dump(counts, f, sort_keys=True)
  os.replace(tmp, marker)
  return counts


_WORKER: dict = {}


def _worker_scene(args):
  token, out_dir = args
  conv = _WORKER["converter"]
  return convert_scene(conv, conv.nusc.get("scene", token), out_dir)


def convert_dataset(dataroot: str, version: str, out_dir: str, data_config, *,
                    split: str = "all", workers: int = 1, label_radius_m: float = 0.0,
                    progress: bool = True) -> dict:
  """Converts the keyframes of `split` into `out_dir` (resumable). Returns the summary:
  {scenes, keyframes, converted, skipped: {reason: n}, seconds, ...}."""
  opts = options_from_config(data_config, label_radius_m)
  start = time.time()
  nusc = open_nuscenes(dataroot, version)
  scenes = scenes_of_split(nusc, split)
  os.makedirs(out_dir, exist_ok=True)
  want = dict(format="ilvm_jax.data.store", format_version=store_format.FORMAT_VERSION,
              source="nuscenes", version=version, split=split, **opts.manifest())
  check_manifest(out_dir, want)
  converter = Converter(nusc, opts)
  for loc in sorted({nusc.get("log", s["log_token"])["location"] for s in scenes}):
    converter.map_index(loc)  # once, before forking; a missing map fails here
  bar = tqdm(total=len(scenes), desc="nuScenes scenes", unit="scene", disable=not progress,
             file=sys.stderr)
  results = []
  tasks = [(s["token"], out_dir) for s in scenes]
  if workers <= 1 or len(tasks) <= 1:
    for s in scenes:
      results.append(convert_scene(converter, s, out_dir))
      bar.update(1)
  else:
    # fork: the workers share the loaded tables and map indices (loading the trainval
    # tables takes long and much memory; spawn would repeat it per worker).
    _WORKER["converter"] = converter
    ctx = multiprocessing.get_context("fork")
    try:
      with ctx.Pool(int(workers)) as pool:
        for r in pool.imap_unordered(_worker_scene, tasks):
          results.append(r)
          bar.update(1)
    finally:
      _WORKER.clear()
  bar.close()
  skipped: dict = {}
  for r in results:
    for reason, n in r["skipped"].items():
      skipped[reason] = skipped.get(reason, 0) + n
  seconds = time.time() - start
  converted = sum(r["converted"] for r in results)
  return dict(out_dir=out_dir, version=version, split=split, scenes=len(scenes),
              keyframes=sum(r["keyframes"] for r in results), converted=converted,
              skipped=skipped, resumed_scenes=sum(1 for r in results if r.get("resumed")),
              seconds=round(seconds, 3))


def main(argv=None) -> int:
  p = cli.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--dataroot", required=True,
                 help="nuScenes dataroot (holds VERSION/, samples/, sweeps/, maps/)")
  p.add_argument("--version", required=True, help="table folder: v1.0-mini, v1.0-trainval, ...")
  p.add_argument("--out_dir", required=True)
  p.add_argument("--split", default="all",
                 help="all | train | val | test | mini_train | mini_val | train_detect | "
                      "train_track | a split of VERSION/splits.json")
  p.add_argument("--workers", type=int, default=1)
  p.add_argument("--config", default=os.path.join(os.path.dirname(__file__), "..", "..",
                                                   "configs", "nuscenes.py"),
                 help="configs/*.py[:ARG] whose data section sets the grid and sweeps")
  p.add_argument("--label_radius_m", type=float, default=0.0,
                 help="> 0: label only actors within this distance (paper: 50)")
  return cli.argparse_main("ilvm_jax.data.nuscenes", p, argv, _main)


def _main(args) -> int:
  summary = convert_dataset(args.dataroot, args.version, args.out_dir,
                            cli.load_config(os.path.abspath(args.config)).data,
                            split=args.split, workers=args.workers,
                            label_radius_m=args.label_radius_m)
  summary["keyframes_per_s"] = round(summary["converted"] / max(summary["seconds"], 1e-9), 3)
  print(json.dumps(summary, sort_keys=True))
  return 0


if __name__ == "__main__":
  sys.exit(main())
