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
"""
from __future__ import annotations

import json
import math
import multiprocessing
import os
import shutil
import sys
import tempfile

import numpy as np

from ilvm_jax.data import nuscenes_writer as nw
from ilvm_jax.types import CLASS_NAMES, ValidationError

CATEGORY_OF_CLASS = {"car": "vehicle.car", "van": "vehicle.car", "truck": "vehicle.truck",
                     "bus": "vehicle.bus.rigid"}
SENSOR_YAW_RAD = -math.pi / 2
MOVING_MPS = 0.3
BASE_TIMESTAMP_US = 1_600_000_000_000_000   # 2020-09-13; network j starts 10^4 s * j later
NETWORK_TIME_STRIDE_US = 10_000 * 1_000_000
TILE_MARGIN_M = 50.0
LANE_TYPE_OF_KIND = {"vehicle": "CAR", "bus": "BUS", "bike": "BIKE"}
SEGMENT_TYPE = {"divider_crossable": "DOUBLE_DASHED_WHITE",
                "divider_not_crossable": "SINGLE_SOLID_WHITE",
                "divider_might_cross": "NIL"}
EXPORT_INFO = "ilvm_export.json"


def scene_name(net_index: int, scene_index: int) -> str:
  return f"sumo-net{net_index:04d}-s{scene_index:03d}"


def timestamp_us(net_index: int, time_s: float) -> int:
  return BASE_TIMESTAMP_US + net_index * NETWORK_TIME_STRIDE_US + int(round(time_s * 1e6))


def data_config_from_manifest(sumo_dir: str):
  """(config.data of the generator as recorded in SUMO_DIR/manifest.json, manifest)."""
  from configs import default
  from ilvm_jax.data import generate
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


# ------------------------------------------------------------------------------ map


def _lane_kind(lane) -> str:
  from ilvm_jax.data import hdmap
  if hdmap.is_bus_lane(lane):
    return "bus"
  if hdmap.is_vehicle_lane(lane):
    return "vehicle"
  if hdmap.is_bike_lane(lane):
    return "bike"
  return "ped"


def _ordered_union(items):
  """Geometry of [(polygon, fill)] drawn in order (fill 0 erases)."""
  import shapely
  acc, run, fill = None, [], None
  for p, f in list(items) + [(None, None)]:
    if f != fill and run:
      g = shapely.union_all(run)
      acc = (g if acc is None else acc.union(g)) if fill else (
          acc.difference(g) if acc is not None else None)
      run = []
    fill = f
    if p is not None:
      run.append(p)
  return acc


def map_primitives(net_file: str) -> list[tuple]:
  """The nuScenes map records of one SUMO network, in network coordinates (see the module
  docstring): a list of tuples (kind, ...)."""
  import shapely
  from ilvm_jax.data import hdmap
  net = hdmap.read_net(net_file)
  polys, lines, _ = hdmap.collect_primitives(net, net_file)
  out = []
  drivable = _ordered_union(polys[hdmap.CH["drivable"]])
  if drivable is not None and not drivable.is_empty:
    out.append(("drivable_area", drivable))
  for n in net.getNodes():
    p = hdmap.junction_polygon(n)
    if p is not None:
      out.append(("road_segment", p, bool(hdmap.is_intersection(n))))
  for e in net.getEdges(withInternal=True):
    fn = e.getFunction()
    lane_polys = [(l, hdmap.lane_polygon(l)) for l in e.getLanes()]
    lane_polys = [(l, p) for l, p in lane_polys if p is not None]
    if fn == "walkingarea":
      out += [("walkway", p) for _, p in lane_polys]
    elif fn == "crossing":
      out += [("ped_crossing", p) for _, p in lane_polys]
    elif fn == "":
      if lane_polys:
        out.append(("road_segment", shapely.union_all([p for _, p in lane_polys]), False))
      for l, p in lane_polys:
        kind = _lane_kind(l)
        if kind == "ped":
          out.append(("walkway", p))
        else:
          out.append(("lane", l.getID(), p, np.asarray(l.getShape())[:, :2],
                      LANE_TYPE_OF_KIND[kind]))
  for e in net.getEdges(withInternal=False):
    if e.getFunction() != "":
      continue
    for l in e.getLanes():
      if _lane_kind(l) == "ped":
        continue
      for c in l.getOutgoing():
        to = c.getToLane()
        if to.getEdge().getFunction() != "" or _lane_kind(to) == "ped":
          continue
        chain, via = [], c.getViaLaneID()
        while via and len(chain) < 16:
          lane = net.getLane(via)
          chain.append(lane)
          nxt = [k.getViaLaneID() for k in lane.getOutgoing()]
          via = nxt[0] if nxt else ""
        if not chain:
          out.append(("connect", l.getID(), to.getID()))
          continue
        parts = [hdmap.lane_polygon(v) for v in chain]
        parts = [p for p in parts if p is not None]
        shape = np.concatenate([np.asarray(v.getShape())[:, :2] for v in chain])
        keep = np.r_[True, np.any(np.abs(np.diff(shape, axis=0)) > 1e-6, axis=1)]
        shape = shape[keep]
        if not parts or len(shape) < 2:
          out.append(("connect", l.getID(), to.getID()))
          continue
        cid = chain[0].getID()
        out.append(("lane_connector", cid, shapely.union_all(parts), shape))
        out.append(("connect", l.getID(), cid))
        out.append(("connect", cid, to.getID()))
  for name, seg in SEGMENT_TYPE.items():
    out += [("lane_divider", g, seg) for g in lines[hdmap.CH[name]] if g.length > 0]
  return out


def _primitive_bounds(prims) -> tuple[float, float, float, float]:
  import shapely
  geoms = [p[1] if p[0] in ("drivable_area", "road_segment", "walkway", "ped_crossing",
                            "lane_divider") else p[2] for p in prims if p[0] != "connect"]
  b = shapely.bounds(np.asarray(geoms, dtype=object))
  return float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max())


def add_map(builder: nw.MapBuilder, prims, offset) -> None:
  """Adds one network's primitives, translated by `offset`, to a MapBuilder."""
  import shapely.affinity
  dx, dy = float(offset[0]), float(offset[1])

  def tr(g):
    return shapely.affinity.translate(g, dx, dy)

  ids = {}
  for p in prims:
    kind = p[0]
    if kind == "drivable_area":
      builder.add_drivable_area(tr(p[1]))
    elif kind == "road_segment":
      builder.add_road_segment(tr(p[1]), p[2])
    elif kind == "walkway":
      builder.add_walkway(tr(p[1]))
    elif kind == "ped_crossing":
      builder.add_ped_crossing(tr(p[1]))
    elif kind == "lane":
      ids[p[1]] = builder.add_lane(tr(p[2]), p[3] + (dx, dy), lane_type=p[4])
    elif kind == "lane_connector":
      ids[p[1]] = builder.add_lane_connector(tr(p[2]), p[3] + (dx, dy))
    elif kind == "lane_divider":
      builder.add_lane_divider(tr(p[1]), p[2])
  for p in prims:
    if p[0] == "connect" and ids.get(p[1]) and ids.get(p[2]):
      builder.connect(ids[p[1]], ids[p[2]])


# ------------------------------------------------------------------------------ scenes


def _ring_index(points_sensor, elevations_rad) -> np.ndarray:
  """Beam index of each return from its elevation in the sensor frame."""
  p = np.asarray(points_sensor, np.float64)
  elev = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
  return np.abs(elev[:, None] - np.asarray(elevations_rad)[None]).argmin(1)


def _export_network(task) -> dict:
  """Re-simulates one network and writes its sweeps; returns the records to tabulate.

  Runs in a worker process (libsumo: one simulation per process)."""
  out_dir, net_index, scene_list, d = task
  from ilvm_jax import geometry
  from ilvm_jax.data import buildings, generate, lidar, scenes
  from ilvm_jax.data.sumo import simulate

  seed = generate.network_seed(d.generate_seed, net_index)
  family = generate.network_family(d.network, net_index)
  per = int(d.scenes_per_network)
  num_for_net = min(per, int(d.num_scenes) - net_index * per)
  grid = geometry.BevGrid(d.length_m, d.width_m, d.cell_m)
  params = lidar.lidar_params(d.lidar)
  elevations = params.elevations_rad
  h = float(params.sensor_height_m)
  cs_rot = np.array([[math.cos(SENSOR_YAW_RAD), -math.sin(SENSOR_YAW_RAD)],
                     [math.sin(SENSOR_YAW_RAD), math.cos(SENSOR_YAW_RAD)]])
  work = tempfile.mkdtemp(prefix=f"ilvm_export_net{net_index:04d}_")
  try:
    net_file, tracks = simulate.simulate_network(family, seed, work, d.sim)
    rng = np.random.default_rng([seed, 1])
    building_boxes = buildings.buildings_from_net(net_file, np.random.default_rng([seed, 2]))
    windows = scenes.candidate_windows(tracks, d, rng, max_windows=num_for_net)
    prims = map_primitives(net_file)
    xy, yaw = np.asarray(tracks.xy_m, np.float64), np.asarray(tracks.yaw_rad, np.float64)
    present = np.asarray(tracks.present)
    spw = scenes.steps_per_waypoint(d)
    num_sweeps = int(d.lidar.num_sweeps)
    out_scenes = []
    for scene_index, path, meta in scene_list:
      if scene_index >= len(windows):
        raise ValidationError(f"{path}: field 'meta.scene_index': re-simulating network "
                              f"{net_index} gives only {len(windows)} windows")
      w = windows[scene_index]
      k, e = w.t_index, w.ego
      if str(tracks.vehicle_ids[e]) != meta["ego_id"] or \
          abs(float(tracks.time_s[k]) - float(meta["time_s"])) > 1e-6:
        raise ValidationError(
            f"{path}: field 'meta.ego_id' / 'meta.time_s': re-simulation gives ego "
            f"{tracks.vehicle_ids[e]!r} at {tracks.time_s[k]:.1f} s, the file says "
            f"{meta['ego_id']!r} at {meta['time_s']} s (was the dataset made by other code?)")
      first = k
      for back in (2 * spw, spw):
        if k - back >= 0 and present[k - back:k + 1, e].all():
          first = k - back
          break
      last = k + spw * int(d.num_future)
      key_steps = list(range(first, last + 1, spw))
      name = scene_name(net_index, scene_index)
      gen_steps = list(range(k - num_sweeps + 1, k + 1))
      other_steps = [s for s in range(first, last + 1) if s not in gen_steps]

      def cast(steps, stream):
        poses = np.stack([[xy[s, e, 0], xy[s, e, 1], yaw[s, e]] for s in steps])
        boxes = [np.concatenate([scenes.vehicle_boxes(tracks, s, exclude=e), building_boxes])
                 for s in steps]
        return dict(zip(steps, lidar.simulate_sweeps_hits(poses, boxes, d.lidar, stream)))

      hits = cast(gen_steps, np.random.default_rng([seed, 3, scene_index]))
      hits.update(cast(other_steps, np.random.default_rng([seed, 4, scene_index])))
      sweeps = []
      key_counts = {}
      for s in range(first, last + 1):
        pts, box_index = hits[s]
        p = np.asarray(pts, np.float64)
        ego_p = np.concatenate([geometry.to_frame(p[:, :2], xy[s, e], yaw[s, e]), p[:, 2:]], 1)
        sensor = ego_p - np.array([0.0, 0.0, h])
        sensor[:, :2] = sensor[:, :2] @ cs_rot  # R^T v for each row v
        ring = _ring_index(sensor, elevations)
        ts = timestamp_us(net_index, float(tracks.time_s[s]))
        is_key = s in key_steps
        rel = nw.lidar_filename(f"{name}__{ts}", is_key)
        nw.write_points(os.path.join(out_dir, rel),
                        np.concatenate([sensor, np.zeros((len(sensor), 1)), ring[:, None]], 1))
        sweeps.append(dict(step=s, timestamp=ts, pose=(float(xy[s, e, 0]), float(xy[s, e, 1]),
                                                       float(yaw[s, e])), is_key=is_key))
        if is_key:
          cols = scenes.vehicle_columns(tracks, s, exclude=e)
          n = np.bincount(np.asarray(box_index)[np.asarray(box_index) >= 0],
                          minlength=len(cols) + len(building_boxes))[:len(cols)]
          key_counts[s] = dict(zip(cols.tolist(), n.tolist()))
      labelled = set()
      for s in key_steps:
        cols = np.flatnonzero(present[s])
        cols = cols[cols != e]
        inside = grid.contains(geometry.to_frame(xy[s, cols], xy[s, e], yaw[s, e]))
        labelled.update(cols[inside].tolist())
      annotations = {}
      for v in sorted(labelled):
        annotations[v] = [
            dict(key=m, x=float(xy[s, v, 0]), y=float(xy[s, v, 1]), yaw=float(yaw[s, v]),
                 speed=float(tracks.speed_mps[s, v]), num_lidar_pts=int(key_counts[s].get(v, 0)))
            for m, s in enumerate(key_steps) if present[s, v]]
      out_scenes.append(dict(
          name=name, source=os.path.basename(path), scene_index=int(scene_index),
          keyframe_at_t=key_steps.index(k), key_steps=key_steps, sweeps=sweeps,
          ego_id=str(tracks.vehicle_ids[e]), time_s=float(tracks.time_s[k]),
          classes={v: CLASS_NAMES[int(tracks.class_id[v])] for v in labelled},
          sizes={v: (float(tracks.width_m[v]), float(tracks.length_m[v]),
                     float(tracks.height_m[v])) for v in labelled},
          annotations=annotations))
    return dict(net_index=int(net_index), family=family, prims=prims,
                bounds=_primitive_bounds(prims), scenes=out_scenes, sensor_height_m=h)
  finally:
    shutil.rmtree(work, ignore_errors=True)


def _layout(bounds: dict) -> dict:
  """Tile offsets {net index: (dx, dy)} placing the networks on a square-ish grid of
  equal tiles, all coordinates positive."""
  nets = sorted(bounds)
  size = max(max(b[2] - b[0], b[3] - b[1]) for b in bounds.values()) + 2 * TILE_MARGIN_M
  cols = max(1, int(math.ceil(math.sqrt(len(nets)))))
  out = {}
  for i, j in enumerate(nets):
    b = bounds[j]
    out[j] = ((i % cols) * size + TILE_MARGIN_M - b[0], (i // cols) * size + TILE_MARGIN_M - b[1])
  return out


def export_dataset(sumo_dir: str, out_dir: str, *, version: str = "v1.0-sumo",
                   location: str = "boston-seaport", workers: int = 1,
                   val_fraction: float = 0.1, test_fraction: float = 0.1,
                   progress: bool = True) -> dict:
  """Writes SUMO_DIR's scenes as a nuScenes dataroot OUT. Returns a summary dict."""
  from ilvm_jax.data import loader, store
  if location not in nw.LOCATIONS:
    raise ValidationError(f"field 'location': {location!r}; NuScenesMap accepts {nw.LOCATIONS}")
  d, _ = data_config_from_manifest(sumo_dir)
  paths = loader.list_scenes(sumo_dir)
  by_net: dict[int, list] = {}
  for p in paths:
    meta = store.read_meta(p)
    by_net.setdefault(int(meta["network_id"]), []).append((int(meta["scene_index"]), p, meta))
  os.makedirs(out_dir, exist_ok=True)
  tasks = [(out_dir, j, sorted(v), d) for j, v in sorted(by_net.items())]
  from tqdm import tqdm
  bar = tqdm(total=len(tasks), desc="networks", unit="net", disable=not progress,
             file=sys.stderr)
  results = []
  if workers <= 1 or len(tasks) <= 1:
    for t in tasks:
      results.append(_export_network(t))
      bar.update(1)
  else:
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(int(workers), maxtasksperchild=1) as pool:
      for r in pool.imap_unordered(_export_network, tasks):
        results.append(r)
        bar.update(1)
  bar.close()
  results.sort(key=lambda r: r["net_index"])

  offsets = _layout({r["net_index"]: r["bounds"] for r in results})
  writer = nw.NuScenesWriter(out_dir, version, token_prefix="ilvm-sumo")
  builder = nw.MapBuilder("ilvm-sumo-map")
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
  from ilvm_jax import cli
  p = cli.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("sumo_dir")
  p.add_argument("out_dir")
  p.add_argument("--version", default="v1.0-sumo")
  p.add_argument("--location", default="boston-seaport", choices=nw.LOCATIONS)
  p.add_argument("--workers", type=int, default=1)
  p.add_argument("--val_fraction", type=float, default=0.1)
  p.add_argument("--test_fraction", type=float, default=0.1)
  return cli.argparse_main("ilvm_jax.data.export_nuscenes", p, argv, _main)


def _main(args) -> int:
  import time
  start = time.time()
  summary = export_dataset(args.sumo_dir, args.out_dir, version=args.version,
                           location=args.location, workers=args.workers,
                           val_fraction=args.val_fraction, test_fraction=args.test_fraction)
  summary["seconds"] = round(time.time() - start, 3)
  print(json.dumps(summary, sort_keys=True))
  return 0


if __name__ == "__main__":
  sys.exit(main())
