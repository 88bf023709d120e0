"""nuScenes settings (paper supplementary, "Datasets" / "Motion Forecasting"): the previous
10 LiDAR sweeps, the detector operated at the 80% recall point; the CPU model of
configs/default.py. `configs/nuscenes.py:test` is the tiny model of configs/test.py.

    python -m ilvm_jax.data.nuscenes --dataroot /data/sets/nuscenes --version v1.0-trainval \
        --split train --out_dir data_cache/nuscenes_v2/train
    python -m ilvm_jax.data.nuscenes --dataroot /data/sets/nuscenes --version v1.0-trainval \
        --split val --out_dir data_cache/nuscenes_v2/val [--label_radius_m 50]
    python train.py --config configs/nuscenes.py --workdir runs/nuscenes
    python evaluate.py --config configs/nuscenes.py --workdir runs/nuscenes \
        --config.eval.data_dir=data_cache/nuscenes_v2/val --config.eval.split=all

`data.data_dir` holds converted scene files (ilvm_jax.data.nuscenes); train.py generates
SUMO data only for a SUMO config, so a missing directory stops with an error on
`data.network` ("nuscenes" is not a SUMO network family) instead of simulating. Training
holds out whole logs of the converted directory for val / test (`data.val_fraction`,
`data.test_fraction`, splits by `meta.network_id` = log); the official val split is
evaluated with `eval.data_dir` as above.
"""
import ml_collections

from configs import default
from configs import test as tiny


def get_config(variant: str = "") -> ml_collections.ConfigDict:
  if variant not in ("", "test"):
    raise ValueError(f"configs/nuscenes.py: variant {variant!r}, want '' or 'test'")
  c = (tiny if variant == "test" else default).get_config()
  d = c.data
  d.data_dir = "data_cache/nuscenes_v2/train"
  d.network = "nuscenes"       # not a SUMO family: train.py never simulates into data_dir
  d.lidar.num_sweeps = 10      # nuScenes: the previous 10 sweeps (0.5 s at 20 Hz)
  c.model.motion_corr = False  # its velocity axis assumes sweeps data.sim.step_s (0.1 s)
                               # apart; nuScenes' are 0.05 s apart (not adapted yet)
  d.num_past = 10              # labelled past: 1 s at data.sim.step_s, interpolated
  d.num_future = 10            # the 10 following 2 Hz keyframes (5 s)
  d.future_dt_s = 0.5
  d.min_points = 1             # num_lidar_pts >= 1, as nuScenes' detection benchmark
  d.max_actors = 128           # parked rows in Boston / Singapore exceed 64 vehicles
  c.eval.recall_point = 0.8    # paper: 80% recall point on nuScenes (90% on ATG4D)
  return c
