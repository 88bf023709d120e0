"""Data generation throughput: `python -m ilvm_jax.bench data [--networks 2] [--workers 2]
[--config configs/many_networks.py]`.

Generates `networks` x `data.scenes_per_network` scenes of a configuration (default
configs/default.py) into a temporary directory with `workers` processes, end to end (net
generation, routing, simulation, buildings, map raster, LiDAR, compression), and reports
scenes per second of wall time. On a shared host the wall time depends on the others'
load, so it also reports the CPU seconds the generation used (its own and its worker
processes', SUMO's tools included: `resource.RUSAGE_CHILDREN`), the implied rate on
`workers` cores of its own (`cpu_scenes_per_s` = scenes x workers / CPU seconds, an upper
bound: it ignores idle workers at the end of a run) and the 1-minute load average before
and after. The last line printed is one JSON object.
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import tempfile
import time

from ilvm_jax import cli


def _cpu_s() -> float:
  own = resource.getrusage(resource.RUSAGE_SELF)
  kids = resource.getrusage(resource.RUSAGE_CHILDREN)
  return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main(argv=None) -> None:
  p = cli.ArgumentParser()
  p.add_argument("--networks", type=int, default=2)
  p.add_argument("--workers", type=int, default=2)
  p.add_argument("--network", default="mixed")
  p.add_argument("--config", default=None,
                 help="a configs/*.py file whose data section is generated "
                      "(default: configs/default.py)")
  p.add_argument("--seed", type=int, default=0, help="data.generate_seed")
  args = p.parse_args(argv)
  from ilvm_jax.data import generate
  from ilvm_jax.data.split_stats import load_data_config
  d = load_data_config(args.config)
  d.network = args.network
  d.generate_seed = args.seed
  n = args.networks * d.scenes_per_network
  out = tempfile.mkdtemp(prefix="ilvm_bench_data_")
  load_before = os.getloadavg()[0]
  try:
    cpu0, t0 = _cpu_s(), time.perf_counter()
    generate.generate_dataset(out, n, d, workers=args.workers, progress=False)
    wall, cpu = time.perf_counter() - t0, _cpu_s() - cpu0
    files = [f for f in os.listdir(out) if f.endswith(".npz")]
    size = sum(os.path.getsize(os.path.join(out, f)) for f in files)
  finally:
    shutil.rmtree(out, ignore_errors=True)
  res = {"bench": "data", "config": args.config or "configs/default.py",
         "workers": args.workers, "networks": args.networks, "scenes": len(files),
         "wall_s": round(wall, 2), "scenes_per_s": round(len(files) / wall, 3),
         "cpu_s": round(cpu, 2), "cpu_s_per_scene": round(cpu / max(len(files), 1), 3),
         "cpu_scenes_per_s": round(len(files) * args.workers / max(cpu, 1e-9), 3),
         "mean_file_kib": round(size / max(len(files), 1) / 1024, 1),
         "cell_m": d.cell_m, "cpu_count": os.cpu_count(),
         "loadavg_1min_before": round(load_before, 2),
         "loadavg_1min_after": round(os.getloadavg()[0], 2)}
  print(f"{len(files)} scenes in {wall:.1f} s with {args.workers} workers: "
        f"{res['scenes_per_s']} scenes/s ({res['cpu_s_per_scene']} CPU s a scene: "
        f"{res['cpu_scenes_per_s']} scenes/s on {args.workers} free cores; load "
        f"{res['loadavg_1min_before']} -> {res['loadavg_1min_after']})")
  print(json.dumps(res))


if __name__ == "__main__":
  main()
