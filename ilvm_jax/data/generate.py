"""Generates the embedded SUMO dataset.

    python -m ilvm_jax.data.generate --out_dir DIR --num_scenes N --seed S \
        --network grid|spider|random|mixed --workers K [--shard_index I --num_shards K]
    python -m ilvm_jax.data.generate merge --out_dir DIR SHARD_DIR ...   # shards -> one dir
    python -m ilvm_jax.data.generate check --out_dir DIR [--num_shards K]

One *network* is generated and simulated per task; `data.scenes_per_network` scenes are
cut from its simulation (`ilvm_jax.data.scenes`), so splits by network
(`ilvm_jax.data.loader`) never share a map. Network j of a dataset has family
`FAMILIES[j % 3]` under `mixed` and seed `hash(seed, j)`; every random choice downstream is
seeded from (seed, j), so the same seed gives identical arrays whatever the worker count.

Resumable: a network whose scene files all exist is skipped (its `netNNNN.done` marker
records how many collision-free windows it offered, when fewer than asked); files are written atomically
(`store.write_scene`), so a killed run never leaves a half-written scene under its final
name. A `manifest.json` records the generating configuration; generating into a directory
whose manifest disagrees is refused with the differing key named.

Killed at any moment (SIGKILL included) and run again with the same command, generation
gives a directory byte-identical to an uninterrupted run (files and manifest): one
generator per directory holds OUT_DIR/LOCK (`ilvm_jax.workdir_lock`; a second one is
refused naming the owner's pid, a dead owner's lock is taken over), the partial `*.tmp`
files a killed run leaves are removed under that lock before anything is written, and
worker processes die with the generator (`PR_SET_PDEATHSIG`), so no orphan of a killed run
writes next to its successor. Sharded over machines (`--shard_index I --num_shards K`: the
networks j with j % K == I; `ilvm_jax.data.shards`), the union of the shards is
byte-identical to one run. Bad input ends the command line with one line
`ilvm_jax.data.generate: error: <what>, <where>` and exit status 2.
"""
from __future__ import annotations

import concurrent.futures
import concurrent.futures.process
import json
import multiprocessing
import os
import shutil
import sys
import tempfile

import numpy as np

FAMILIES = ("grid", "spider", "random")
MANIFEST = "manifest.json"
# Data config keys that change the arrays; a manifest mismatch on any of them is refused.
_MANIFEST_KEYS = ("network", "generate_seed", "scenes_per_network", "num_past", "num_future",
                  "future_dt_s", "length_m", "width_m", "cell_m", "height_m", "height_bin_m",
                  "lidar", "sim", "variation")


def network_family(network: str, index: int) -> str:
  if network == "mixed":
    return FAMILIES[index % len(FAMILIES)]
  if network not in FAMILIES:
    raise ValueError(f"config key 'data.network': unknown network family {network!r}; "
                     f"choose one of {FAMILIES + ('mixed',)}")
  return network


def network_seed(seed: int, index: int) -> int:
  return int(np.random.default_rng([seed, index]).integers(0, 2**31 - 1))


def scene_path(out_dir: str, net_index: int, scene_index: int) -> str:
  return os.path.join(out_dir, f"net{net_index:04d}_scene{scene_index:03d}.npz")


def _manifest(data_config, num_scenes: int) -> dict:
  d = data_config.to_dict() if hasattr(data_config, "to_dict") else dict(data_config)
  m = {k: d[k] for k in _MANIFEST_KEYS if k in d}
  if m.get("variation") == "none":  # the default: left out, as in manifests written before it
    del m["variation"]
  m["num_scenes"] = int(num_scenes)
  m["format"] = "ilvm_jax.data.store"
  from ilvm_jax.data.store_format import FORMAT_VERSION
  m["format_version"] = FORMAT_VERSION
  return m


def check_manifest(out_dir: str, data_config, num_scenes: int, shard=(0, 1)) -> None:
  """Writes the manifest, or refuses if an existing one disagrees (naming the key); every
  shard writes the same one (through its own temporary file)."""
  from ilvm_jax.types import ValidationError
  want = _manifest(data_config, num_scenes)
  path = os.path.join(out_dir, MANIFEST)
  if os.path.exists(path):
    try:
      with open(path) as f:
        have = json.load(f)
    except (OSError, json.JSONDecodeError) as err:
      raise ValidationError(f"{path}: field 'manifest': unreadable ({err}); remove it, or "
                            "use another data_dir") from None
    for key in sorted(set(want) | set(have)):
      if key == "num_scenes":
        continue
      if json.dumps(have.get(key), sort_keys=True) != json.dumps(want.get(key), sort_keys=True):
        raise ValidationError(
            f"{path}: field 'data.{key}': existing dataset was generated with "
            f"data.{key}={have.get(key)!r}, the config asks for {want.get(key)!r}; use another "
            "data_dir")
  from ilvm_jax.data import shards
  tmp = os.path.join(out_dir, shards.manifest_tmp(*shard))
  with open(tmp, "w") as f:
    json.dump(want, f, indent=1, sort_keys=True)
  os.replace(tmp, path)


def generate_network_scenes(task) -> int:
  """Simulates network `net_index` and writes its missing scene files. Returns #written.

  Runs in a worker process (libsumo allows one simulation per process at a time).
  """
  out_dir, net_index, num_for_net, data_config = task
  # Imported here: workers are spawned, and the parent need not load SUMO.
  from ilvm_jax import geometry, types
  from ilvm_jax.data import buildings, hdmap, hdmap_raster, lidar, scenes, store
  from ilvm_jax.data.sumo import simulate, variation

  done_marker = os.path.join(out_dir, f"net{net_index:04d}.done")
  available = num_for_net
  if os.path.exists(done_marker):  # the network offered only this many windows
    with open(done_marker) as f:
      available = min(num_for_net, int(json.load(f)["num_windows"]))
  wanted = [i for i in range(available)
            if not os.path.exists(scene_path(out_dir, net_index, i))]
  if not wanted:
    return 0
  seed = network_seed(data_config.generate_seed, net_index)
  family = network_family(data_config.network, net_index)
  params = None
  if variation.scheme(data_config) != "none":  # family and parameters drawn per network
    families = variation.FAMILIES if data_config.network == "mixed" else (data_config.network,)
    params = variation.draw_network_params(seed, families)
    family = params["family"]
  grid = geometry.BevGrid(data_config.length_m, data_config.width_m, data_config.cell_m)
  grid_meta = dict(length_m=grid.length_m, width_m=grid.width_m, cell_m=grid.cell_m,
                   height_m=float(data_config.height_m),
                   height_bin_m=float(data_config.height_bin_m),
                   num_sweeps=int(data_config.lidar.num_sweeps))
  work = tempfile.mkdtemp(prefix=f"ilvm_net{net_index:04d}_")
  written = 0
  try:
    if params is None:
      net_file, tracks = simulate.simulate_network(family, seed, work, data_config.sim)
    else:
      net_file, tracks = variation.simulate_network(params, work, data_config.sim)
    rng = np.random.default_rng([seed, 1])
    building_boxes = buildings.buildings_from_net(
        net_file, np.random.default_rng([seed, 2]),
        **({} if params is None else variation.building_options(params)))
    rasterizer = hdmap_raster.MapRasterizer(net_file, data_config.cell_m)
    # Oversample windows so that dropping degenerate ones still leaves enough.
    windows = scenes.candidate_windows(
        tracks, data_config, rng, max_windows=num_for_net,
        **({} if params is None else dict(grid=grid, max_actors=int(data_config.max_actors))))
    traffic = (None if params is None else
               variation.traffic_summary(tracks, windows, data_config, grid))
    for scene_index, window in enumerate(windows):
      if scene_index not in wanted:
        continue
      k, e = window.t_index, window.ego
      past = range(k - data_config.lidar.num_sweeps + 1, k + 1)
      poses = np.stack([[tracks.xy_m[s, e, 0], tracks.xy_m[s, e, 1], tracks.yaw_rad[s, e]]
                        for s in past]).astype(np.float64)
      boxes = [np.concatenate([scenes.vehicle_boxes(tracks, s, exclude=e), building_boxes])
               for s in past]
      lidar_rng = np.random.default_rng([seed, 3, scene_index])
      indices, counts = lidar.lidar_bev_counts(poses, boxes, poses[-1], data_config, lidar_rng)
      points_last, points_all = scenes.lidar_counts_by_column(tracks, list(past), e, counts)
      actors, ego = scenes.extract_actors(tracks, window, data_config, grid, points_last,
                                          points_all)
      map_raster = rasterizer.crop(tracks.xy_m[k, e], tracks.yaw_rad[k, e], grid,
                                   scenes.tls_state_at(tracks, k))
      scene = types.Scene(lidar=None, map=map_raster, actors=actors, ego=ego)
      meta = dict(network_id=int(net_index), network_family=family, seed=int(seed),
                  scene_index=int(scene_index), time_s=float(tracks.time_s[k]),
                  ego_id=str(tracks.vehicle_ids[e]), grid=grid_meta,
                  generate_seed=int(data_config.generate_seed),
                  map_channels=list(hdmap.MAP_CHANNELS), num_past=int(data_config.num_past),
                  num_future=int(data_config.num_future))
      if params is not None:
        meta["network_params"], meta["network_traffic"] = params, traffic
      store.write_scene(scene_path(out_dir, net_index, scene_index), scene, meta,
                        lidar_indices=indices)
      written += 1
    # A network may offer fewer collision-free windows than asked; the marker records that
    # it is finished so a resumed run does not simulate it again.
    with open(done_marker + ".tmp", "w") as f:
      json.dump({"num_windows": len(windows), "num_asked": num_for_net}, f)
    os.replace(done_marker + ".tmp", done_marker)
  finally:
    shutil.rmtree(work, ignore_errors=True)
  return written


def _die_with_parent(parent_pid: int) -> None:
  """Pool initializer: the worker gets SIGKILL when the generator dies (Linux prctl), so a
  killed generator leaves no orphan writing into its directory."""
  import ctypes
  import signal
  try:
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
  except (OSError, AttributeError):  # not Linux: workers end at their next task instead
    pass
  if os.getppid() != parent_pid:   # the parent died before prctl took effect
    os._exit(1)


def _remove_partial_files(out_dir: str, shard=(0, 1)) -> None:
  """Removes the `*.tmp` files a killed generator left (called under the directory's lock;
  a shard removes only its own networks' and manifest's)."""
  from ilvm_jax.data import shards
  for name in os.listdir(out_dir):
    if shards.is_own_partial(name, *shard):
      os.unlink(os.path.join(out_dir, name))


def generate_dataset(out_dir: str, num_scenes: int, data_config, *, workers: int = 1,
                     progress: bool = True, shard: tuple[int, int] = (0, 1)) -> str:
  """Generates (or completes) `num_scenes` scenes under `out_dir`; with `shard` (I, K) only
  the networks j with j % K == I (`ilvm_jax.data.shards`). Returns out_dir."""
  if num_scenes <= 0:
    raise ValueError(f"config key 'data.num_scenes' must be positive, got {num_scenes}")
  network_family(data_config.network, 0)  # validates the family early
  from ilvm_jax.data.sumo import variation
  variation.scheme(data_config)            # ... and the variation scheme
  from ilvm_jax import workdir_lock
  from ilvm_jax.data import shards
  shards.check_shard(*shard)
  purpose = "generating a dataset" + (f" (shard {shard[0]} of {shard[1]})" if shard[1] > 1
                                      else "")
  with workdir_lock.WorkdirLock(out_dir, purpose, name=shards.lock_name(*shard)):
    _remove_partial_files(out_dir, shard)
    _generate_locked(out_dir, num_scenes, data_config, workers, progress, shard)
  return out_dir


def _generate_locked(out_dir: str, num_scenes: int, data_config, workers: int,
                     progress: bool, shard=(0, 1)) -> None:
  from ilvm_jax.data import shards
  check_manifest(out_dir, data_config, num_scenes, shard)
  per = int(data_config.scenes_per_network)
  num_nets = -(-num_scenes // per)
  tasks = [(out_dir, j, min(per, num_scenes - j * per), data_config) for j in range(num_nets)
           if shards.in_shard(j, *shard)]
  num_nets = len(tasks)
  from tqdm import tqdm
  bar = tqdm(total=num_nets, desc="networks", unit="net", disable=not progress, file=sys.stderr)
  if workers <= 1:
    for task in tasks:
      generate_network_scenes(task)
      bar.update(1)
  else:
    for attempt in range(POOL_ATTEMPTS):
      try:
        _run_pool(tasks, workers, data_config, bar)
        break
      except concurrent.futures.process.BrokenProcessPool as err:
        if attempt + 1 == POOL_ATTEMPTS:
          raise RuntimeError(f"generation workers died {POOL_ATTEMPTS} times; the networks "
                             f"written so far are kept in {out_dir}") from err
        from ilvm_jax import cli
        cli.warn("a generation worker died; restarting the pool (finished networks are "
                 "kept)", out_dir)
        bar.reset(total=num_nets)
  bar.close()


# A pool whose worker died is restarted this many times in all (networks already written
# are skipped, so a restart changes no file).
POOL_ATTEMPTS = 3


def _run_pool(tasks, workers: int, data_config, bar) -> None:
  """Runs the tasks on a spawn process pool. concurrent.futures reports a worker that died
  (BrokenProcessPool) where multiprocessing.Pool waits for its lost task forever (seen here
  as an intermittent hang with 2 workers)."""
  ctx = multiprocessing.get_context("spawn")
  per_worker = int(data_config.networks_per_worker) or None
  with concurrent.futures.ProcessPoolExecutor(
      workers, mp_context=ctx, initializer=_die_with_parent, initargs=(os.getpid(),),
      max_tasks_per_child=per_worker) as pool:
    futures = [pool.submit(generate_network_scenes, t) for t in tasks]
    for f in concurrent.futures.as_completed(futures):
      f.result()
      bar.update(1)


def ensure_dataset(data_config) -> str:
  """The dataset at `data_config.data_dir`, generated once (and completed if interrupted)."""
  out_dir = data_config.data_dir
  generate_dataset(out_dir, data_config.num_scenes, data_config, workers=data_config.workers)
  return out_dir


def _add_dataset_flags(p) -> None:
  p.add_argument("--num_scenes", type=int, default=100)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--network", default="mixed", choices=FAMILIES + ("mixed",))
  p.add_argument("--scenes_per_network", type=int, default=None)
  p.add_argument("--config", default=None,
                 help="a configs/*.py file whose data section is used (default: configs/default.py)")


def main(argv=None) -> int:
  from ilvm_jax import cli
  argv = sys.argv[1:] if argv is None else list(argv)
  if argv and argv[0] in ("check", "merge"):
    return _main_shards(argv[0], argv[1:])
  p = cli.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--out_dir", required=True)
  _add_dataset_flags(p)
  p.add_argument("--workers", type=int, default=2)
  p.add_argument("--shard_index", type=int, default=0,
                 help="this shard: writes the networks j with j %% num_shards == shard_index")
  p.add_argument("--num_shards", type=int, default=1,
                 help="shards of the dataset (machines, array tasks); then `merge` / `check`")
  return cli.argparse_main("ilvm_jax.data.generate", p, argv, _main)


def _main_shards(command: str, argv) -> int:
  from ilvm_jax import cli
  prog = f"ilvm_jax.data.generate {command}"
  p = cli.ArgumentParser(description=(
      "Copies shard directories into --out_dir, then checks it." if command == "merge" else
      "Checks a generated (merged) dataset: its manifest and its file set; writes nothing."))
  p.add_argument("--out_dir", required=True)
  p.add_argument("--num_shards", type=int, default=None,
                 help="the shard count used: an unfinished network names its shard")
  if command == "merge":
    p.add_argument("shard_dirs", nargs="+")
  else:
    p.add_argument("--compare", action="store_true",
                   help="compare the manifest with the generation flags below")
    _add_dataset_flags(p)

  def body(args):
    from ilvm_jax.data import shards
    if command == "merge":
      out = shards.merge_shards(args.out_dir, args.shard_dirs)
    else:
      want = None
      if args.compare:
        want = _manifest(_data_config(args), args.num_scenes)
      out = shards.check_dataset(args.out_dir, want, args.num_shards)
    print(json.dumps(out))
    return 0
  return cli.argparse_main(prog, p, argv, body)


def _data_config(args):
  if args.config:
    from ilvm_jax import cli
    config = cli.load_config(args.config)
  else:
    from configs import default
    config = default.get_config()
  d = config.data
  d.network = args.network
  d.generate_seed = args.seed
  if args.scenes_per_network:
    d.scenes_per_network = args.scenes_per_network
  return d


def _main(args) -> int:
  from ilvm_jax.data import shards
  shards.check_shard(args.shard_index, args.num_shards)
  d = _data_config(args)
  generate_dataset(args.out_dir, args.num_scenes, d, workers=args.workers,
                   shard=(args.shard_index, args.num_shards))
  n = len([f for f in os.listdir(args.out_dir) if f.endswith(".npz")])
  out = {"out_dir": args.out_dir, "num_scene_files": n}
  if args.num_shards > 1:
    out.update(shard_index=args.shard_index, num_shards=args.num_shards)
  print(json.dumps(out))
  return 0


if __name__ == "__main__":
  sys.exit(main())
