"""Writes a SUMO dataset (`python -m ilvm_jax.data.generate`) in the nuScenes format.

    python -m ilvm_jax.data.export_nuscenes SUMO_DIR OUT [--version v1.0-sumo]
        [--location boston-seaport] [--workers K]

OUT is a nuScenes dataroot that the official devkit loads (`NuScenes(version, OUT)`,
`NuScenesMap(OUT, location)`), so other tools that read nuScenes can use the benchmark;
`python -m ilvm_jax.data.nuscenes --dataroot OUT --version v1.0-sumo --out_dir SCENES`
reads it back into scene files (the round trip is tested in tests/test_nuscenes.py).

What is written
---------------
The scene files hold ego-frame voxels and rasters only, so the exporter re-runs each
network's simulation and ray casting from the dataset's `manifest.json` (the generator is
deterministic: same seeds, same tracks, same windows, same LiDAR noise) and checks that
every scene file's ego and time are reproduced (a dataset made by other code is refused,
naming the file). Then, per network: one `log` (location `--location`: NuScenesMap only
accepts its four map names; the networks are laid out side by side on that canvas, each
translated to its own tile) and, per scene file, one nuScenes `scene`:

* keyframes (`sample`) every 0.5 s from t - 1 s (t - 0.5 s when the ego is not in the
  simulation then) to t + 5 s, so the keyframe at t has the past the adapter interpolates
  and the 10 future keyframes;
* a LIDAR_TOP sweep at every simulation step (0.1 s: the sweeps are timestamped at 10 Hz,
  not nuScenes' 20 Hz) from the first keyframe on, as float32 `.pcd.bin` (x, y, z,
  intensity = 0: the ray caster has none, ring = beam index) in the sensor frame. The 10
  sweeps ending at t are the generator's own (its random stream), so converting the
  keyframe at t gives back the scene file's voxels; the others are cast with a stream of
  their own. Sensor: `calibrated_sensor` at (0, 0, `data.lidar.sensor_height_m`) in the
  ego frame, rotated by SENSOR_YAW_RAD (-90 deg about z, like nuScenes' LIDAR_TOP);
  `ego_pose` = the ego's box centre and heading, z = 0;
* annotations (`sample_annotation`) of every vehicle whose centre is in the BEV region at
  one of the scene's keyframes, at every keyframe where it is in the simulation:
  `translation` (centre, z = height / 2), `size` (w, l, h), `rotation` (yaw quaternion),
  `num_lidar_pts` = the ray caster's returns on its box in the keyframe sweep,
  `num_radar_pts` = 0, attribute vehicle.moving / vehicle.stopped (speed above / below
  MOVING_MPS), `visibility_token` "" (visibility is camera-based; there is no camera).
  Categories (`CATEGORY_OF_CLASS`): car and van -> vehicle.car (nuScenes files vans as
  cars), truck -> vehicle.truck, bus -> vehicle.bus.rigid;
* the map (`maps/expansion/<location>.json`, version 1.3) from the SUMO network itself:
  drivable_area = the `drivable` channel's geometry; road_segment = junction shapes
  (is_intersection as the `intersection` channel) and each edge's lanes; lane (lane_type
  CAR, BUS or BIKE) per normal vehicle / bus / bike lane, with its shape as arcline path;
  lane_connector per connection through a junction (its internal lanes merged), with
  `connectivity` lane -> connector -> lane; walkway = sidewalks and walking areas;
  ped_crossing = crossings; lane_divider lines from `hdmap`'s dividers with segment type
  DOUBLE_DASHED_WHITE (crossable), SINGLE_SOLID_WHITE (not crossable) or NIL (might
  cross); no traffic lights (the states are what the channels need, and nuScenes has
  none), stop lines or car parks. Plus the `map` table's semantic prior PNG;
* `VERSION/splits.json`: custom splits sumo_train / sumo_val / sumo_test, the loader's
  split by network with `--val_fraction` / `--test_fraction` (nuScenes' own train / val
  lists name nuScenes scenes, so they select nothing here);
* `OUT/ilvm_export.json`: per nuScenes scene, its source scene file and the index of the
  keyframe at t.

Modules: `export_nuscenes_network` re-simulates a network and writes its sweeps (in worker
processes), `export_nuscenes_map` turns the networks into map records; this module
tabulates them with `nuscenes_writer`.
"""
from __future__ import annotations

import json
import multiprocessing
import os
import sys
import time

from tqdm import tqdm

from ilvm_jax import cli
from ilvm_jax.data import generate, loader, store
from ilvm_jax.data import nuscenes_writer as nw
from ilvm_jax.data.export_nuscenes_map import add_map, layout
from ilvm_jax.data.export_nuscenes_network import SENSOR_YAW_RAD, export_network, scene_name
from ilvm_jax.data.nuscenes_format import LOCATIONS
from ilvm_jax.data.nuscenes_map_writer import MapBuilder
from ilvm_jax.types import ValidationError

CATEGORY_OF_CLASS = {"car": "vehicle.car", "van": "vehicle.car", "truck": "vehicle.truck",
                     "bus": "vehicle.bus.rigid"}
MOVING_MPS = 0.3
EXPORT_INFO = "ilvm_export.json"


def data_config_from_manifest(sumo_dir: str):
  """(config.data of the generator as recorded in SUMO_DIR/manifest.json, manifest)."""
  from configs import default
  path = os.path.join(sumo_dir, generate.MANIFEST)
  if not os.path.isfile(path):
    raise ValidationError(f"{path}: field 'manifest': missing; the exporter re-simulates the "
                          "networks from the generating configuration")
  with open(path) as f:
    manifest = json.load(f)
  d = default.get_config().data
  for key in generate._MANIFEST_KEYS:
    if key not in manifest:
      continue
    if isinstance(manifest[key], dict):
      for sub, value in manifest[key].items():
        d[key][sub] = value
    else:
      d[key] = manifest[key]
  d.num_scenes = int(manifest["num_scenes"])
  return d, manifest


def export_dataset(sumo_dir: str, out_dir: str, *, version: str = "v1.0-sumo",
                   location: str = "boston-seaport", workers: int = 1,
                   val_fraction: float = 0.1, test_fraction: float = 0.1,
                   progress: bool = True) -> dict:
  """Writes SUMO_DIR's scenes as a nuScenes dataroot OUT. Returns a summary dict."""
  if location not in LOCATIONS:
    raise ValidationError(f"field 'location': {location!r}; NuScenesMap accepts {LOCATIONS}")
  d, _ = data_config_from_manifest(sumo_dir)
  paths = loader.list_scenes(sumo_dir)
  by_net: dict[int, list] = {}
  for p in paths:
    meta = store.read_meta(p)
    by_net.setdefault(int(meta["network_id"]), []).append((int(meta["scene_index"]), p, meta))
  os.makedirs(out_dir, exist_ok=True)
  tasks = [(out_dir, j, sorted(v), d) for j, v in sorted(by_net.items())]
  bar = tqdm(total=len(tasks), desc="networks", unit="net", disable=not progress,
             file=sys.stderr)
  results = []
  if workers <= 1 or len(tasks) <= 1:
    for t in tasks:
      results.append(export_network(t))
      bar.update(1)
  else:
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(int(workers), maxtasksperchild=1) as pool:
      for r in pool.imap_unordered(export_network, tasks):
        results.append(r)
        bar.update(1)
  bar.close()
  results.sort(key=lambda r: r["net_index"])

  offsets = layout({r["net_index"]: r["bounds"] for r in results})
  writer = nw.NuScenesWriter(out_dir, version, token_prefix="ilvm-sumo")
  builder = MapBuilder("ilvm-sumo-map")
  info = {"version": version, "location": location, "source": os.path.abspath(sumo_dir),
          "scenes": {}, "offsets": {}}
  for r in results:
    j = r["net_index"]
    dx, dy = offsets[j]
    info["offsets"][scene_name(j, 0).rsplit("-", 1)[0]] = [dx, dy]
    add_map(builder, r["prims"], (dx, dy))
    log = writer.add_log(f"sumo-net{j:04d}", location, vehicle="sumo-ego")
    cs = writer.add_calibrated_sensor([0.0, 0.0, r["sensor_height_m"]],
                                      nw.quaternion_from_yaw(SENSOR_YAW_RAD))
    for sc in r["scenes"]:
      tok = writer.add_scene(sc["name"], log, description=(
          f"SUMO {r['family']} network {j}, ego {sc['ego_id']}, t = {sc['time_s']:.1f} s "
          f"(ilvm_jax scene file {sc['source']})"))
      sample_of = {}
      for s in sc["sweeps"]:
        if s["is_key"]:
          sample_of[s["step"]] = writer.add_sample(tok, s["timestamp"])
      for s in sc["sweeps"]:
        x, y, a = s["pose"]
        writer.add_lidar(tok, s["timestamp"], [x + dx, y + dy, 0.0], nw.quaternion_from_yaw(a),
                         cs, None, sample_token=sample_of.get(s["step"]),
                         filename_stem=f"{sc['name']}__{s['timestamp']}")
      for v, anns in sc["annotations"].items():
        inst = writer.add_instance(CATEGORY_OF_CLASS[sc["classes"][v]])
        w_m, l_m, h_m = sc["sizes"][v]
        for a in anns:
          writer.add_annotation(
              sample_of[sc["key_steps"][a["key"]]], inst, [a["x"] + dx, a["y"] + dy, h_m / 2],
              [w_m, l_m, h_m], nw.quaternion_from_yaw(a["yaw"]), a["num_lidar_pts"],
              attribute_names=("vehicle.moving" if a["speed"] > MOVING_MPS
                               else "vehicle.stopped",))
      info["scenes"][sc["name"]] = {"source": sc["source"], "keyframe_at_t": sc["keyframe_at_t"],
                                    "network_id": j, "scene_index": sc["scene_index"]}
  writer.set_map(location, builder.to_json())
  splits = loader.split_networks([r["net_index"] for r in results], val_fraction, test_fraction)
  writer.set_splits({f"sumo_{k}": sorted(n for n, s in info["scenes"].items()
                                         if s["network_id"] in v) for k, v in splits.items()})
  writer.close()
  with open(os.path.join(out_dir, EXPORT_INFO), "w") as f:
    json.dump(info, f, indent=1, sort_keys=True)
  return dict(out_dir=out_dir, version=version, networks=len(results),
              scenes=len(info["scenes"]), samples=len(writer.t["sample"]),
              sweeps=len(writer.t["sample_data"]),
              annotations=len(writer.t["sample_annotation"]),
              lanes=len(builder.layers["lane"]),
              lane_connectors=len(builder.layers["lane_connector"]))


def main(argv=None) -> int:
  p = cli.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("sumo_dir")
  p.add_argument("out_dir")
  p.add_argument("--version", default="v1.0-sumo")
  p.add_argument("--location", default="boston-seaport", choices=LOCATIONS)
  p.add_argument("--workers", type=int, default=1)
  p.add_argument("--val_fraction", type=float, default=0.1)
  p.add_argument("--test_fraction", type=float, default=0.1)
  return cli.argparse_main("ilvm_jax.data.export_nuscenes", p, argv, _main)


def _main(args) -> int:
  start = time.time()
  summary = export_dataset(args.sumo_dir, args.out_dir, version=args.version,
                           location=args.location, workers=args.workers,
                           val_fraction=args.val_fraction, test_fraction=args.test_fraction)
  summary["seconds"] = round(time.time() - start, 3)
  print(json.dumps(summary, sort_keys=True))
  return 0


if __name__ == "__main__":
  sys.exit(main())
