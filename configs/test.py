"""Tiny CPU configuration used by the test suite (train.py end to end in well under a minute).

    python train.py --config configs/test.py --workdir /tmp/ilvm_test
"""
import ml_collections

from configs import default


def get_config() -> ml_collections.ConfigDict:
  c = default.get_config()
  d = c.data
  d.data_dir = "data_cache/sumo_test_v2"
  d.network = "grid"
  d.num_scenes = 12
  d.scenes_per_network = 4
  d.max_actors = 64
  d.cell_m = 1.0
  d.lidar.num_beams = 16
  d.lidar.azimuth_steps = 360
  d.lidar.num_sweeps = 10
  d.sim.warmup_s = 40.0
  d.sim.duration_s = 60.0

  m = c.model
  m.lidar_layers = (1, 1, 1, 1)
  m.lidar_filters = (8, 8, 16, 16)
  m.map_layers = (1, 1, 1, 1)
  m.map_filters = (4, 4, 8, 8)
  m.header_kernels = (3,)
  m.header_filters = 16
  m.groups = 4
  m.det_hidden = 16
  m.roi_size = 8
  m.local_roi_size = 4
  m.local_roi_behind_m = 16.0
  m.local_roi_ahead_m = 8.0
  m.local_roi_side_m = 4.0
  m.motion_roi_size = 6
  # Training-time perturbations off, so tests see the plain forward pass (tests/test_augment.py
  # turns each on where it tests it).
  m.pose_noise_xy_m = 0.0
  m.pose_noise_yaw_deg = 0.0
  m.graph_drop_prob = 0.0
  m.graph_distractor_prob = 0.0
  m.actor_cnn_filters = (8, 8, 16, 16)
  m.actor_feature_dim = 16
  m.sim_hidden = 16
  m.latent_dim = 8
  m.sample_chunk = 8
  m.heads.mlp_hidden = 16
  m.heads.num_modes = 3
  m.heads.ar_hidden = 16

  t = c.train
  t.batch_size = 2
  t.num_steps = 6
  t.lr_warmup_steps = 0
  t.lr_decay_steps = -1        # cosine over the run
  t.log_every = 2
  t.checkpoint_every = 3
  t.beta_cycle_steps = 4
  t.beta_warmup_steps = 8

  c.eval.num_samples = 4

  x = c.experiments
  x.head_steps = 3
  x.head_batch_size = 2
  x.head_beta_cycle_steps = 2
  x.head_beta_warmup_steps = 2
  x.num_samples = 3
  x.eval_batch_size = 4
  x.log_every = 2
  x.betas = (0.05, 1.0)

  c.planning.num_samples = 8   # tests use tiny S (the paper's 50 is the default)
  c.planning.actor_budget = 8
  return c
