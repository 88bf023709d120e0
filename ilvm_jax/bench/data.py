"""Data generation throughput: `python -m ilvm_jax.bench data [--networks 2] [--workers 2]`.

Generates `networks` x `data.scenes_per_network` scenes of the default CPU configuration
(configs/default.py) into a temporary directory with `workers` processes, end to end (net
generation, routing, simulation, buildings, map raster, LiDAR, compression), and reports
scenes per second of wall time. The last line printed is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time


def main(argv=None) -> None:
  p = argparse.ArgumentParser()
  p.add_argument("--networks", type=int, default=2)
  p.add_argument("--workers", type=int, default=2)
  p.add_argument("--network", default="mixed")
  args = p.parse_args(argv)
  from configs import default
  from ilvm_jax.data import generate
  d = default.get_config().data
  d.network = args.network
  n = args.networks * d.scenes_per_network
  out = tempfile.mkdtemp(prefix="ilvm_bench_data_")
  try:
    t0 = time.perf_counter()
    generate.generate_dataset(out, n, d, workers=args.workers, progress=False)
    wall = time.perf_counter() - t0
    files = [f for f in os.listdir(out) if f.endswith(".npz")]
    size = sum(os.path.getsize(os.path.join(out, f)) for f in files)
  finally:
    shutil.rmtree(out, ignore_errors=True)
  res = {"bench": "data", "workers": args.workers, "networks": args.networks,
         "scenes": len(files), "wall_s": round(wall, 2),
         "scenes_per_s": round(len(files) / wall, 3),
         "mean_file_kib": round(size / max(len(files), 1) / 1024, 1),
         "cell_m": d.cell_m, "cpu_count": os.cpu_count()}
  print(f"{len(files)} scenes in {wall:.1f} s with {args.workers} workers: "
        f"{res['scenes_per_s']} scenes/s")
  print(json.dumps(res))


if __name__ == "__main__":
  main()
