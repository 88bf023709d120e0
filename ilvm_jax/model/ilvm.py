"""The assembled ILVM (Casas et al. 2020): perception -> actor features -> latent model.

    lidar, map --Backbone--> BEV features (B, nx/4, ny/4, F) --DetectionHead--> detections
    features, boxes --rotated RoI Align + ActorCNN--> x (B, N, actor_feature_dim)
    x, boxes --Prior--> p(Z|X);  x, Y_gt, boxes --Encoder--> q(Z|X,Y)   (training only)
    x, Z, boxes --Decoder (deterministic)--> Y (B, N, T, 2) waypoints in each actor's frame

Training (`ILVM.__call__`) pools actor features at the GROUND-TRUTH boxes (optionally
perturbed like detections: `_perturb_poses`, `_perturb_actor_set`) and decodes one
posterior latent per scene drawn with the 'latent' rng stream; inference pools them at
detected boxes (`ILVM.actor_features` with detection poses) and draws S scene samples from
the prior with `ilvm_jax.model.sampling.sample_scenes`, which starts from the actor
features, so perception runs once however large S is (Alg. 2).

`model_config` / `data_config` are `config.model` / `config.data` (a ConfigDict is frozen to
a FrozenConfigDict on construction, so the module compares and hashes by value and can be a
static jit argument across re-creations).
"""
from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from ilvm_jax.geometry import BevGrid
from ilvm_jax.model import backbone as backbone_lib
from ilvm_jax.model.detection import DetectionHead
from ilvm_jax.model.latent import Decoder, Encoder, Prior, ego_to_actor, sample_diag_gaussian
from ilvm_jax.model.motion import MotionFeatures
from ilvm_jax.model.roi import ActorCNN, LocalFeatures, rotated_roi_align


def bev_grid(data_config) -> BevGrid:
  """The input BEV grid of `config.data` (length_m, width_m, cell_m)."""
  return BevGrid(float(data_config.length_m), float(data_config.width_m),
                 float(data_config.cell_m))


class ILVM(nn.Module):
  """Joint perception and scene-consistent forecasting.

  Attributes:
    model_config: `config.model` (backbone, detection, RoI, actor CNN, SIM / latent sizes).
    data_config: `config.data` (BEV grid: length_m, width_m, cell_m; num_future).
  """
  model_config: Any
  data_config: Any

  def __post_init__(self):
    # Freeze the configs (ConfigDict -> FrozenConfigDict) so that the module hashes and
    # compares by value: it is a static argument of `sample_scenes`.
    for name in ("model_config", "data_config"):
      value = getattr(self, name)
      if isinstance(value, ml_collections.ConfigDict):
        object.__setattr__(self, name, ml_collections.FrozenConfigDict(value))
    super().__post_init__()

  def setup(self):
    m = self.model_config
    self.backbone = backbone_lib.Backbone(m)
    self.det_head = DetectionHead(int(m.det_hidden), int(m.groups), int(m.det_head_kernel))
    self.actor_cnn = ActorCNN(tuple(m.actor_cnn_filters), int(m.actor_feature_dim),
                              int(m.groups))
    if int(m.local_roi_size) > 0:
      self.local_features = LocalFeatures(int(m.actor_feature_dim))
    if int(m.motion_roi_size) > 0:
      self.motion_features = MotionFeatures(int(m.actor_feature_dim))
    self.prior_net = Prior(m)
    self.encoder = Encoder(m)
    self.decoder = Decoder(m, int(self.data_config.num_future))

  def feature_grid(self) -> BevGrid:
    """The grid of the backbone features (what the RoIs read)."""
    return backbone_lib.feature_grid(bev_grid(self.data_config))

  def detection_grid(self) -> BevGrid:
    """The grid of the detection outputs (`model.det_stride`)."""
    return backbone_lib.detection_grid(bev_grid(self.data_config),
                                       self.model_config.det_stride)

  def actor_features(self, lidar, map, xy_m, yaw_rad, valid):  # noqa: A002
    """Perception: backbone, detection head, and actor features pooled at given boxes.

    Args:
      lidar: (B, nx, ny, C_lidar), map: (B, nx, ny, C_map) BEV rasters.
      xy_m: (B, N, 2), yaw_rad: (B, N) boxes to pool at (ground truth in training,
        detections at inference), ego frame. valid: (B, N) bool.
    Returns:
      x (B, N, actor_feature_dim) (0 for padded actors), and
      (det_logits (B, fx, fy), det_box_params (B, fx, fy, 6)).
    """
    x, _, det = self.actor_features_and_velocity(lidar, map, xy_m, yaw_rad, valid)
    return x, det

  def actor_features_and_velocity(self, lidar, map, xy_m, yaw_rad, valid,  # noqa: A002
                                  augment: bool = False):
    """`actor_features` plus the velocity estimate of `pool` (motion stream, else local
    features): (x, velocity_mps (B, N, 2) in each actor's frame or None without either, det).
    augment: the training-time motion RoI augmentation of `pool`."""
    feats, det = self.perceive(lidar, map)
    x, v = self.pool(feats, xy_m, yaw_rad, valid, return_velocity=True, augment=augment)
    return x, v, det

  def perceive(self, lidar, map):  # noqa: A002
    """Backbone and detection head: (feats, (det_logits, det_box_params) on
    `detection_grid()`).

    feats is what `pool` reads: the backbone features (B, fx, fy, F), or with the motion
    stream (model.motion_roi_size > 0) the dict {'bev': those, 'lidar': the input LiDAR}.
    """
    lidar = jnp.asarray(lidar, jnp.float32)
    bev, det_bev = self.backbone(lidar, jnp.asarray(map, jnp.float32))
    det = self.det_head(det_bev)
    if int(self.model_config.motion_roi_size) > 0:
      return {"bev": bev, "lidar": lidar}, det
    return bev, det

  def pool(self, feats, xy_m, yaw_rad, valid, return_velocity: bool = False,
           augment: bool = False):
    """Actor features from backbone features at given boxes.

    x_n = ActorCNN(RRoI(feats, box_n))            (paper: 80 x 80 m context region; the
                                                   backbone gets model.roi_grad_scale of
                                                   its gradient)
        + LocalFeatures(RRoI_local(feats, box_n))  (only if model.local_roi_size > 0)
        + MotionFeatures(RRoI_motion(lidar, box_n)) (only if model.motion_roi_size > 0)

    The velocity estimate is the motion stream's when it is on, else the local features'.

    Args:
      feats: (B, fx, fy, F) on `feature_grid()` (or `perceive`'s dict with the input
        LiDAR for the motion stream). xy_m (B, N, 2), yaw_rad (B, N): boxes
        (ego frame); valid (B, N) bool.
      return_velocity: also return the velocity estimate (motion stream, else local features).
      augment: training only (`__call__`): the motion RoI augmentation of
        `_augment_motion_roi` (needs the 'latent' rng stream).
    Returns:
      (B, N, actor_feature_dim), 0 for padded actors; with return_velocity a pair
      (x, velocity_mps (B, N, 2) in each actor's frame, or None without local or motion
      features).
    """
    m = self.model_config
    grid = self.feature_grid()
    lidar = None
    if isinstance(feats, dict):
      feats, lidar = feats["bev"], feats["lidar"]
    roi = rotated_roi_align(scale_gradient(feats, float(m.roi_grad_scale)), grid, xy_m,
                            yaw_rad, valid=valid, behind_m=float(m.roi_behind_m),
                            ahead_m=float(m.roi_ahead_m), side_m=float(m.roi_side_m),
                            size=int(m.roi_size))
    x = self.actor_cnn(roi)
    v = None
    if int(m.local_roi_size) > 0:
      feats_local = scale_gradient(feats, float(m.local_grad_scale))
      local = rotated_roi_align(feats_local, grid, xy_m, yaw_rad, valid=valid,
                                behind_m=float(m.local_roi_behind_m),
                                ahead_m=float(m.local_roi_ahead_m),
                                side_m=float(m.local_roi_side_m), size=int(m.local_roi_size))
      x_local, v = self.local_features(local)
      x = x + x_local
    if lidar is not None:
      raw = rotated_roi_align(jax.lax.stop_gradient(lidar), bev_grid(self.data_config), xy_m,
                              yaw_rad, valid=valid, behind_m=float(m.motion_roi_behind_m),
                              ahead_m=float(m.motion_roi_ahead_m),
                              side_m=float(m.motion_roi_side_m), size=int(m.motion_roi_size))
      mirror = None
      if augment:
        raw, mirror = self._augment_motion_roi(raw)
      x_motion, v = self.motion_features(raw)   # the supervised velocity is the motion one
      if mirror is not None:   # a mirrored RoI's velocity, mirrored back to the actor's frame
        v = jnp.where(mirror[..., None], v * jnp.asarray([1.0, -1.0], v.dtype), v)
      x = x + x_motion
    if v is not None:
      v = jnp.where(valid[..., None], v, 0.0)
    x = jnp.where(valid[..., None], x, 0.0)
    return (x, v) if return_velocity else x

  def prior(self, x, xy_m, yaw_rad, valid):
    """p(Z|X): x (..., N, D), poses, valid -> (mu, sigma) (..., N, latent_dim)."""
    return self.prior_net(x, xy_m, yaw_rad, valid)

  def encode(self, x, future_m, future_valid, xy_m, yaw_rad, valid):
    """q(Z|X,Y): ground-truth future (..., N, T, 2) in the actor frame -> (mu, sigma)."""
    return self.encoder(x, future_m, future_valid, xy_m, yaw_rad, valid)

  def decode(self, x, z, xy_m, yaw_rad, valid):
    """Deterministic decoder: (x, z) -> (..., N, T, 2) waypoints in each actor's frame."""
    return self.decoder(x, z, xy_m, yaw_rad, valid)

  def forecast(self, x, xy_m, yaw_rad, valid):
    """The decoded prior mean (z = mu): (..., N, T, 2). Touches exactly the parameters
    `sample_scenes` needs, so `model.init(rng, x, xy, yaw, valid, method=ILVM.forecast)`
    initialises a forecasting-only parameter set (used by the sampling benchmark)."""
    mu, _ = self.prior(x, xy_m, yaw_rad, valid)
    return self.decode(x, mu, xy_m, yaw_rad, valid)

  def __call__(self, scene):
    """Training forward pass on a batched, padded `ilvm_jax.types.Scene`.

    Needs the 'latent' rng stream (`rngs={'latent': key}`) for the posterior sample.

    Returns:
      dict with det_logits (B, fx, fy), det_box_params (B, fx, fy, 6),
      traj (B, N, T, 2) decoded from a posterior sample, actor frame, metres;
      target (B, N, T, 2) ground-truth future in the actor frame (0 where invalid);
      target_valid (B, N, T) bool (future_valid and actor valid);
      prior_mu, prior_sigma, post_mu, post_sigma (B, N, latent_dim);
      actor_valid (B, N) bool; with local features (model.local_roi_size > 0) also
      velocity_mps, velocity_target_mps (B, N, 2) in each actor's frame, and
      velocity_valid (B, N) bool (`past_velocity`).
    """
    a = scene.actors
    # The forecasting graph holds the visible actors only, as inference (which can only
    # detect what the sensor saw) does.
    valid = jnp.asarray(a.visible(int(self.data_config.min_points)), bool)
    # Padding may hold anything: sanitise poses before any arithmetic.
    xy = jnp.where(valid[..., None], jnp.asarray(a.xy_m, jnp.float32), 0.0)
    yaw = jnp.where(valid, jnp.asarray(a.yaw_rad, jnp.float32), 0.0)
    xy, yaw = self._perturb_poses(xy, yaw, valid)
    xy, yaw, graph_valid, valid = self._perturb_actor_set(xy, yaw, valid)
    x, vel, (logits, box) = self.actor_features_and_velocity(scene.lidar, scene.map, xy, yaw,
                                                             graph_valid, augment=True)
    target_valid = jnp.asarray(a.future_valid, bool) & valid[..., None]
    fut = jnp.where(target_valid[..., None], jnp.asarray(a.future_xy_m, jnp.float32), 0.0)
    target = jnp.where(target_valid[..., None], ego_to_actor(fut, xy, yaw), 0.0)
    prior_mu, prior_sigma = self.prior(x, xy, yaw, graph_valid)
    post_mu, post_sigma = self.encode(x, target, target_valid, xy, yaw, graph_valid)
    z = sample_diag_gaussian(self.make_rng("latent"), post_mu, post_sigma)
    traj = self.decode(x, z, xy, yaw, graph_valid)
    out = {"det_logits": logits, "det_box_params": box, "traj": traj, "target": target,
           "target_valid": target_valid, "prior_mu": prior_mu, "prior_sigma": prior_sigma,
           "post_mu": post_mu, "post_sigma": post_sigma, "actor_valid": valid}
    if vel is not None:
      v_target, v_valid = past_velocity(a, _past_dt_s(self.data_config), yaw_rad=yaw)
      out.update(velocity_mps=vel, velocity_target_mps=v_target,
                 velocity_valid=v_valid & valid)
    return out

  def _perturb_poses(self, xy, yaw, valid):
    """Training-time pose noise: the boxes the forecasting path pools at (and whose frame
    the targets are expressed in) are the ground-truth boxes perturbed like detections.

    The paper trains forecasting on ground-truth boxes and evaluates on detections; a CPU-sized
    detector's boxes are off by a fraction of a metre and a few degrees, and sometimes point
    backwards (a parked car's heading is ambiguous in LiDAR). Without noise the decoder only
    ever sees perfectly centred, forward-facing frames. Config (model.*; 0 turns each off):
    pose_noise_xy_m (std of a Gaussian centre offset, metres), pose_noise_yaw_deg (std of a
    heading offset, degrees), pose_flip_prob (probability of a 180 degree heading flip).
    Uses the 'latent' rng stream. xy (B, N, 2), yaw (B, N) -> perturbed (xy, yaw), padded
    actors untouched.
    """
    m = self.model_config
    s_xy = float(m.pose_noise_xy_m)
    s_yaw = math.radians(float(m.pose_noise_yaw_deg))
    p_flip = float(m.get("pose_flip_prob", 0.0))
    if s_xy <= 0 and s_yaw <= 0 and p_flip <= 0:
      return xy, yaw
    k_xy, k_yaw, k_flip = jax.random.split(self.make_rng("latent"), 3)
    d_xy = s_xy * jax.random.normal(k_xy, xy.shape, xy.dtype)
    d_yaw = s_yaw * jax.random.normal(k_yaw, yaw.shape, yaw.dtype)
    d_yaw = d_yaw + jnp.where(jax.random.bernoulli(k_flip, p_flip, yaw.shape), jnp.pi, 0.0)
    new_yaw = jnp.arctan2(jnp.sin(yaw + d_yaw), jnp.cos(yaw + d_yaw))
    return (jnp.where(valid[..., None], xy + d_xy, xy), jnp.where(valid, new_yaw, yaw))

  def _augment_motion_roi(self, raw):
    """Training-time augmentation of the motion stream's raw-LiDAR RoI (ours), against the
    stream memorising the training actors (scenes cut every second from one simulation
    repeat them). Config (model.*; 0 turns each off, the default: neither helped the full
    model, docs/results.md "Motion RoI augmentation"):
    * motion_aug_drop: each RoI cell (all its channels) is zeroed with this probability
      (LiDAR sparsity; the velocity target is unchanged).
    * motion_aug_mirror: each actor's RoI is mirrored across its heading axis with this
      probability; the stream's velocity is mirrored back (v_y negated), so the supervised
      velocity is the mirrored world's. Its feature output is left as computed.
    Uses the 'latent' rng stream. raw (B, N, R_along, R_across, C) ->
    (augmented raw, mirrored (B, N) bool or None).
    """
    m = self.model_config
    p_drop = float(m.get("motion_aug_drop", 0.0))
    p_mirror = float(m.get("motion_aug_mirror", 0.0))
    mirror = None
    if p_drop <= 0 and p_mirror <= 0:
      return raw, mirror
    k_drop, k_mirror = jax.random.split(self.make_rng("latent"))
    if p_mirror > 0:
      mirror = jax.random.bernoulli(k_mirror, p_mirror, raw.shape[:2])
      raw = jnp.where(mirror[..., None, None, None], jnp.flip(raw, axis=-2), raw)
    if p_drop > 0:
      keep = jax.random.bernoulli(k_drop, 1.0 - p_drop, raw.shape[:-1] + (1,))
      raw = jnp.where(keep, raw, 0.0)
    return raw, mirror

  def _perturb_actor_set(self, xy, yaw, valid):
    """Training-time actor-set noise: the graph the forecasting path runs on drops some
    labelled actors (missed detections) and adds distractor boxes (false positives).

    Measured on the default model without it (docs/results.md): an actor's forecast moved by
    metres when far-away actors were removed from or added to the scene graph, and a weak
    detector at the 90%-recall threshold fills the graph with false positives. Trained on
    clean label sets only, the SIM never sees either. Config (model.*; 0 turns each off):
    * graph_drop_prob: each labelled actor leaves the graph (and the losses) with this
      probability.
    * graph_distractor_prob: the maximum probability that a free (padded) slot holds a
      distractor; per scene the probability is drawn uniformly in [0, max], so training sees
      clean and crowded graphs. Half the distractors are labelled boxes moved by a Gaussian
      offset (std graph_distractor_offset_m) with a random heading (duplicates and offset
      detections), half are uniform over the BEV region with a random heading.
    Distractors get features pooled at their boxes, send and receive messages, and are never
    in a loss (no target, no KL, no velocity). Uses the 'latent' rng stream.

    Args: xy (B, N, 2), yaw (B, N), valid (B, N) bool (labelled actors).
    Returns: (xy, yaw, graph_valid, loss_valid), all (B, N[, 2]).
    """
    m = self.model_config
    p_drop = float(m.graph_drop_prob)
    p_add = float(m.graph_distractor_prob)
    if p_drop <= 0 and p_add <= 0:
      return xy, yaw, valid, valid
    k = jax.random.split(self.make_rng("latent"), 7)
    loss_valid = valid & ~jax.random.bernoulli(k[0], p_drop, valid.shape)
    if p_add <= 0:
      return xy, yaw, loss_valid, loss_valid
    b, n = valid.shape
    rate = p_add * jax.random.uniform(k[1], (b, 1))
    add = ~valid & jax.random.bernoulli(k[2], jnp.broadcast_to(rate, (b, n)))
    d = self.data_config
    half = jnp.asarray([float(d.length_m) / 2, float(d.width_m) / 2], xy.dtype)
    uniform_xy = jax.random.uniform(k[3], xy.shape, xy.dtype, -1.0, 1.0) * half
    # Near-duplicates: offset copies of a random labelled actor of the same scene.
    logits = jnp.where(valid, 0.0, -jnp.inf)
    src = jax.random.categorical(k[4], logits[:, None, :], axis=-1, shape=(b, n))   # (B, N)
    src_xy = jnp.take_along_axis(xy, src[..., None], axis=1)
    near_xy = src_xy + float(m.get("graph_distractor_offset_m", 3.0)) * jax.random.normal(
        k[5], xy.shape, xy.dtype)
    has_any = jnp.any(valid, axis=-1, keepdims=True)
    use_near = has_any & (jnp.arange(n) % 2 == 0)[None]
    new_xy = jnp.clip(jnp.where(use_near[..., None], near_xy, uniform_xy), -half, half)
    new_yaw = jax.random.uniform(k[6], yaw.shape, yaw.dtype, -jnp.pi, jnp.pi)
    xy = jnp.where(add[..., None], new_xy, xy)
    yaw = jnp.where(add, new_yaw, yaw)
    return xy, yaw, loss_valid | add, loss_valid


def scale_gradient(x, scale: float):
  """x in the forward pass; its gradient multiplied by `scale` (static) in the backward pass.

  The forecasting path reads the shared backbone through it (`model.roi_grad_scale`,
  `model.local_grad_scale`): with the full share the forecasting gradient, orders of
  magnitude larger than the detection loss's early in training, dominates the backbone and
  the detector stalls (docs/results.md).
  """
  if scale == 1.0:
    return x
  return scale * x + (1.0 - scale) * jax.lax.stop_gradient(x)


def _past_dt_s(data_config) -> float:
  """Spacing of the labelled past samples: data.sim.step_s (0.1 s when absent)."""
  sim = data_config.get("sim", None)
  return float(sim.get("step_s", 0.1)) if sim is not None else 0.1


def past_velocity(actors, past_dt_s: float, yaw_rad=None):
  """Velocity of the labelled past at t, in each actor's frame: (past[-1] - past[-2]) / dt.

  Args:
    actors: batched `Actors` (past_xy_m (B, N, P, 2) in the ego frame, past_valid, yaw_rad).
    past_dt_s: spacing of the past samples (data.sim.step_s, 0.1 s).
    yaw_rad: (B, N) headings of the frames to express it in (default actors.yaw_rad; the
      perturbed training poses, see `ILVM._perturb_poses`).
  Returns:
    (velocity (B, N, 2) m/s, 0 where invalid; valid (B, N): both samples labelled).
  """
  from ilvm_jax import kinematics
  pv = jnp.asarray(actors.past_valid, bool)
  p = jnp.where(pv[..., None], jnp.asarray(actors.past_xy_m, jnp.float32), 0.0)
  v_ego, ok = kinematics.last_step_velocity(p, pv, past_dt_s, xp=jnp)
  yaw = jnp.asarray(actors.yaw_rad if yaw_rad is None else yaw_rad, jnp.float32)
  yaw = jnp.where(ok, yaw, 0.0)
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  v = jnp.stack([c * v_ego[..., 0] + s * v_ego[..., 1], -s * v_ego[..., 0] + c * v_ego[..., 1]], -1)
  return v, ok


# The training-time noise keys of config.model: probabilities, and scales (>= 0).
NOISE_PROBABILITY_KEYS = ("pose_flip_prob", "graph_drop_prob", "graph_distractor_prob",
                          "motion_aug_drop", "motion_aug_mirror")
NOISE_SCALE_KEYS = ("pose_noise_xy_m", "pose_noise_yaw_deg")
# What `without_training_noise` zeroes (the distractor offset is moot once its probability is 0).
TRAINING_NOISE_KEYS = NOISE_SCALE_KEYS + NOISE_PROBABILITY_KEYS


def without_training_noise(model: ILVM) -> ILVM:
  """The same model (same parameters) with the training-time pose and actor-set noise off:
  validation losses are measured on the clean labelled scene (`train_lib.evaluate_split`)."""
  m = ml_collections.ConfigDict(model.model_config.to_dict())  # a copy: never edit in place
  for key in TRAINING_NOISE_KEYS:
    if key in m:
      m[key] = 0.0
  return ILVM(m, model.data_config)


def build_model(config) -> ILVM:
  """ILVM from a full config (`config.model`, `config.data`)."""
  return ILVM(config.model, config.data)
