"""The paper's sizes (Casas et al. 2020, supplementary "ILVM Details"): 0.2 m voxels, the full
two-stream backbone, 40 x 40 RoI, 512-d actor features, Adam at 1.25e-5, 40k-step cyclic
beta warm-up in 10k-step cycles. Far too large for CPU training; for accelerators.

    python train.py --config configs/paper.py --workdir runs/paper
"""
import ml_collections

from configs import default


def get_config() -> ml_collections.ConfigDict:
  c = default.get_config()
  d = c.data
  d.data_dir = "data_cache/sumo_paper_v2"
  d.cell_m = 0.2
  d.height_bin_m = 0.2
  d.lidar.num_beams = 64
  d.lidar.azimuth_steps = 2048

  m = c.model
  m.lidar_layers = (2, 2, 3, 6)
  m.lidar_filters = (32, 64, 128, 256)
  m.map_layers = (2, 2, 3, 3)
  m.map_filters = (16, 32, 64, 128)
  m.header_kernels = (3, 3, 3, 3)
  m.header_filters = 256
  m.groups = 32
  m.det_hidden = 256
  m.roi_size = 40
  m.nms_iou = 0.1              # the paper's NMS threshold
  m.det_coord_features = False # the paper's head reads the backbone features only
  m.box_refine = False         # the paper's detections are the head's boxes
  m.local_roi_size = 0         # 0: off (the paper's actor features)
  m.motion_roi_size = 0        # 0: off (the paper's actor features)
  m.motion_corr = False        # (part of the motion stream)
  m.ahead_context = False      # the paper's actor features (and it needs the motion stream)
  m.pose_noise_xy_m = 0.0      # the paper trains forecasting on clean ground-truth boxes
  m.pose_noise_yaw_deg = 0.0
  m.graph_drop_prob = 0.0
  m.graph_distractor_prob = 0.0
  m.local_roi_behind_m = 16.0
  m.local_roi_ahead_m = 8.0
  m.local_roi_side_m = 4.0
  m.actor_cnn_filters = (256, 256, 512, 512)
  m.actor_feature_dim = 512

  t = c.train
  t.learning_rate = 1.25e-5
  t.perception_lr_scale = 1.0  # the paper: one learning rate, no parameter average
  t.ema_decay = 0.0
  t.lr_warmup_steps = 0
  t.lr_decay_steps = 0         # constant, as the paper
  t.num_steps = 100_000
  t.beta_cycle_steps = 10_000
  t.beta_warmup_steps = 40_000
  t.prior_min_weight = 0.0     # the paper trains the prior by the KL alone
  c.model.heads.prior_min_weight = 0.0   # ... and so do its heads (M0-M5)
  c.model.sample_correlation = 0.0       # the paper draws every actor's latent independently
  return c
