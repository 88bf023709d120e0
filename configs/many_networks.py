"""Many networks, few scenes each: every network draws its own family and parameters.

    python -m ilvm_jax.data.generate --config configs/many_networks.py \
        --out_dir data_cache/sumo_many_v2 --num_scenes 1200 --workers 2
    python train.py --config configs/many_networks.py --workdir runs/many_networks
    python -m ilvm_jax.data.stats data_cache/sumo_many_v2 --by_split \
        --config configs/many_networks.py

configs/default.py with `data.variation = "v1"` (ilvm_jax/data/sumo/variation.py: family,
geometry, lane counts, speed limits, junction types, traffic-light programmes, demand
density, vehicle mix and drivers drawn per network), 8 scenes per network from a short
simulation (the network is pre-filled at random positions, so 30 s of warm-up suffice), and
val / test stratified on the traffic each network's scenes hold (5 s displacement in 5 m
classes, then the share moving; `data.split_strata`, meta.network_traffic) so that the
splits' speed distributions match.
"""
import ml_collections

from configs import default


def get_config() -> ml_collections.ConfigDict:
  c = default.get_config()
  d = c.data
  d.data_dir = "data_cache/sumo_many_v2"   # the suffix is the scene format version
  d.variation = "v1"
  d.num_scenes = 1200
  d.scenes_per_network = 8                 # 150 networks
  d.val_fraction = 0.1                     # 15 networks
  d.test_fraction = 0.1                    # 15 networks
  d.split_strata = ("disp5_class", "moving_fraction")
  d.sim.warmup_s = 30.0
  d.sim.duration_s = 40.0
  d.sim.scene_stride_s = 1.0
  return c
