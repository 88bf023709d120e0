"""The assembled ILVM (Casas et al. 2020): perception -> actor features -> latent model.

    lidar, map --Backbone--> BEV features (B, nx/4, ny/4, F) --DetectionHead--> detections
    features, boxes --rotated RoI Align + ActorCNN--> x (B, N, actor_feature_dim)
    x, boxes --Prior--> p(Z|X);  x, Y_gt, boxes --Encoder--> q(Z|X,Y)   (training only)
    x, Z, boxes --Decoder (deterministic)--> Y (B, N, T, 2) waypoints in each actor's frame

Training (`ILVM.__call__`) pools actor features at the boxes of a `ForecastGraph`: the
GROUND-TRUTH boxes, which the train step may perturb like detections (`ilvm_jax.augment`),
and decodes one posterior latent per scene drawn with the 'latent' rng stream; inference
pools them at
detected boxes (`ILVM.actor_features` with detection poses) and draws S scene samples from
the prior with `ilvm_jax.model.sampling.sample_scenes`, which starts from the actor
features, so perception runs once however large S is (Alg. 2).

`model_config` / `data_config` are `config.model` / `config.data` (a ConfigDict is frozen to
a FrozenConfigDict on construction, so the module compares and hashes by value and can be a
static jit argument across re-creations).
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
from flax import struct

from ilvm_jax import kinematics
from ilvm_jax.geometry import BevGrid
from ilvm_jax.model import backbone as backbone_lib
from ilvm_jax.model.ahead import AheadFeatures, ahead_context
from ilvm_jax.model.detection import DetectionHead
from ilvm_jax.model.latent import (VELOCITY_BASE_SCALE_MPS, Decoder, Encoder, Prior,
                                   actor_to_ego, ego_to_actor, sample_diag_gaussian)
from ilvm_jax.model.motion import FINE_ROI, MotionFeatures, fine_sweeps
from ilvm_jax.model import refine as refine_lib
from ilvm_jax.model.specs import BackboneSpec, LatentSpec
from ilvm_jax.model.roi import ActorCNN, LocalFeatures, rotated_roi_align
from ilvm_jax.types import ForecastGraph


@struct.dataclass
class PerceptionFeatures:
  """What `ILVM.perceive` hands to `ILVM.pool`.

  Attributes:
    bev: (B, fx, fy, F) backbone features on `ILVM.feature_grid()`.
    lidar: (B, nx, ny, C_lidar) the input LiDAR, read by the motion stream
      (model.motion_roi_size > 0); None without it.
    map: (B, nx, ny, C_map) the input map, read by the look-ahead numbers
      (model.ahead_context); None without them.
  """
  bev: jax.Array
  lidar: jax.Array | None = None
  map: jax.Array | None = None  # noqa: A003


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
    self.backbone = backbone_lib.Backbone(BackboneSpec.from_config(m))
    self.det_head = DetectionHead(int(m.det_hidden), int(m.groups), int(m.det_head_kernel),
                                  bool(m.det_coord_features))
    self.actor_cnn = ActorCNN(tuple(m.actor_cnn_filters), int(m.actor_feature_dim),
                              int(m.groups))
    if int(m.local_roi_size) > 0:
      self.local_features = LocalFeatures(int(m.actor_feature_dim))
    if int(m.motion_roi_size) > 0:
      self.motion_features = MotionFeatures(int(m.actor_feature_dim),
                                            correlation=bool(m.motion_corr),
                                            sweep_dt_s=_past_dt_s(self.data_config))
    has_velocity = int(m.motion_roi_size) > 0 or int(m.local_roi_size) > 0
    for key, on in (("ahead_context", bool(m.ahead_context)),
                    ("decoder_velocity_base", self.velocity_base)):
      if on and not has_velocity:
        raise ValueError(f"config key 'model.{key}' needs a velocity estimate: "
                         "model.motion_roi_size or model.local_roi_size > 0")
    if bool(m.ahead_context):
      self.ahead_features = AheadFeatures(int(m.actor_feature_dim))
    if self.box_refine:
      self.box_refiner = refine_lib.BoxRefiner()
    lat = LatentSpec.from_config(m)
    self.prior_net = Prior(lat)
    self.encoder = Encoder(lat)
    self.decoder = Decoder(lat, int(self.data_config.num_future), self.velocity_base,
                           float(self.data_config.future_dt_s))

  @property
  def velocity_base(self) -> bool:
    """model.decoder_velocity_base: x ends with the velocity estimate, decoded as a base."""
    return bool(self.model_config.decoder_velocity_base)

  @property
  def box_refine(self) -> bool:
    """model.box_refine: the second-stage box refinement (model/refine.py) is on."""
    return bool(self.model_config.box_refine)

  def refine(self, lidar, xy_m, yaw_rad, valid):
    """`BoxRefiner` at given boxes: lidar (B, nx, ny, C_lidar) the input raster (no
    gradient), xy_m (B, N, 2), yaw_rad (B, N), valid (B, N) -> (B, N, 5) (refine.py)."""
    roi = rotated_roi_align(jax.lax.stop_gradient(jnp.asarray(lidar, jnp.float32)),
                            bev_grid(self.data_config), xy_m, yaw_rad, valid=valid,
                            **refine_lib.REFINE_ROI)
    return self.box_refiner(roi)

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

  def actor_features_and_velocity(self, lidar, map, xy_m, yaw_rad, valid):  # noqa: A002
    """`actor_features` plus the velocity estimate of `pool` (motion stream, else local
    features): (x, velocity_mps (B, N, 2) in each actor's frame or None without either, det)."""
    feats, det = self.perceive(lidar, map)
    x, v = self.pool(feats, xy_m, yaw_rad, valid, return_velocity=True)
    return x, v, det

  def perceive(self, lidar, map):  # noqa: A002
    """Backbone and detection head: (PerceptionFeatures, (det_logits, det_box_params) on
    `detection_grid()`)."""
    lidar = jnp.asarray(lidar, jnp.float32)
    map = jnp.asarray(map, jnp.float32)  # noqa: A001
    bev, det_bev = self.backbone(lidar, map)
    det = self.det_head(det_bev)
    motion = int(self.model_config.motion_roi_size) > 0
    ahead = bool(self.model_config.ahead_context)
    return PerceptionFeatures(bev=bev, lidar=lidar if motion else None,
                              map=map if ahead else None), det

  def pool(self, feats: PerceptionFeatures, xy_m, yaw_rad, valid,
           return_velocity: bool = False):
    """Actor features from backbone features at given boxes.

    x_n = ActorCNN(RRoI(feats, box_n))            (paper: 80 x 80 m context region; the
                                                   backbone gets model.roi_grad_scale of
                                                   its gradient)
        + LocalFeatures(RRoI_local(feats, box_n))  (only if model.local_roi_size > 0)
        + MotionFeatures(RRoI_motion(lidar, box_n)) (only if model.motion_roi_size > 0;
                                                   with model.motion_corr also the fine
                                                   RoI of the height-summed sweeps)
        + AheadFeatures(ahead_context(map, boxes, v)) (only if model.ahead_context: the
                                                   light, junction and leader ahead)

    The velocity estimate is the motion stream's when it is on, else the local features'.

    Args:
      feats: `perceive`'s PerceptionFeatures. xy_m (B, N, 2), yaw_rad (B, N): boxes
        (ego frame); valid (B, N) bool.
      return_velocity: also return the velocity estimate (motion stream, else local features).
    Returns:
      (B, N, actor_feature_dim), 0 for padded actors (+ 2 channels with
      model.decoder_velocity_base: the stop-gradient velocity estimate /
      VELOCITY_BASE_SCALE_MPS, the decoder's base); with return_velocity a pair
      (x, velocity_mps (B, N, 2) in each actor's frame, or None without local or motion
      features).
    """
    m = self.model_config
    grid = self.feature_grid()
    feats, lidar, feats_map = feats.bev, feats.lidar, feats.map
    roi = rotated_roi_align(scale_gradient(feats, float(m.roi_grad_scale)), grid, xy_m,
                            yaw_rad, valid=valid, behind_m=float(m.roi_behind_m),
                            ahead_m=float(m.roi_ahead_m), side_m=float(m.roi_side_m),
                            size=int(m.roi_size), taps_only=True)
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
      fine = None
      if bool(m.motion_corr):
        fine = rotated_roi_align(
            fine_sweeps(jax.lax.stop_gradient(lidar), int(self.data_config.lidar.num_sweeps)),
            bev_grid(self.data_config), xy_m, yaw_rad, valid=valid, **FINE_ROI)
      x_motion, v = self.motion_features(raw, fine)   # the supervised velocity is the motion one
      x = x + x_motion
    if v is not None:
      v = jnp.where(valid[..., None], v, 0.0)
    if bool(m.ahead_context):
      ctx = ahead_context(feats_map, bev_grid(self.data_config), xy_m, yaw_rad, valid, v)
      x = x + self.ahead_features(ctx)
    if self.velocity_base:
      x = jnp.concatenate([x, jax.lax.stop_gradient(v) / VELOCITY_BASE_SCALE_MPS], -1)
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

  def __call__(self, scene, graph: ForecastGraph | None = None, prior_samples: int = 0,
               prior_slots: int = 0, prior_decoder_grad: bool = False):
    """Training forward pass on a batched, padded `ilvm_jax.types.Scene`.

    Args:
      scene: the batch. graph: the boxes to pool at and the actors to forecast; default the
        clean labelled graph of the visible actors (`labelled_graph`), which is what
        inference, able to detect only what the sensor saw, forecasts. The train step passes
        a perturbed one (`augment.training_graph`).
      prior_samples: also decode this many (static) reparameterised prior samples, as
        inference draws them, for the losses on them (`ilvm_jax.sample_losses`: the
        collision term, train.collision_weight, on the first; the best-of-K term,
        train.prior_min_weight); their gradient reaches the prior (and what the prior
        reads), not the decoder, unless prior_decoder_grad.
      prior_decoder_grad: the decoder's variables take these losses' gradient too (the
        features it reads stay under stop_gradient); train.prior_sample_decoder_grad.
      prior_slots: > 0: decode the prior samples on this many actor slots only (static),
        the graph's valid actors first and a random subset where a scene has more
        (`refine.training_slots`); the decoder's SIM costs N^2, and training scenes hold
        far fewer actors than the padding N. 0: all N.
    Needs the 'latent' rng stream (`rngs={'latent': key}`) for the posterior sample.

    Returns:
      dict with det_logits (B, fx, fy), det_box_params (B, fx, fy, 6),
      traj (B, N, T, 2) decoded from a posterior sample, actor frame, metres;
      target (B, N, T, 2) ground-truth future in the actor frame (0 where invalid);
      target_valid (B, N, T) bool (future_valid and graph.loss_valid);
      prior_mu, prior_sigma, post_mu, post_sigma (B, N, latent_dim);
      actor_valid (B, N) bool (graph.loss_valid); with model.box_refine also refine_out
      (B, K, 5), the refiner at K = model.box_refine_train_slots of the visible labelled
      boxes (`refine.training_slots`), jittered (`refine.jitter_boxes`; 'latent' stream),
      and refine_boxes, the rest of `losses.box_refine_loss`'s arguments;
      with local features
      (model.local_roi_size > 0) also velocity_mps, velocity_target_mps (B, N, 2) in each
      actor's frame, and velocity_valid (B, N) bool (`past_velocity`); with prior_samples
      K > 0 also prior_traj (B, K, N, T, 2) the samples' waypoints in each actor's frame
      (0 outside the slots), prior_valid (B, N) the loss actors decoded in the slots,
      prior_traj_ego (B, N, T, 2) the first sample's in the ego frame and
      collision_boxes, the rest of `scene_collision_loss`'s arguments (graph boxes at t,
      labelled sizes, loss_valid, labelled future centres, headings and target_valid).
    """
    a = scene.actors
    if graph is None:
      graph = labelled_graph(a, int(self.data_config.min_points))
    xy, yaw, graph_valid, valid = graph.xy_m, graph.yaw_rad, graph.valid, graph.loss_valid
    x, vel, (logits, box) = self.actor_features_and_velocity(scene.lidar, scene.map, xy, yaw,
                                                             graph_valid)
    target_valid = jnp.asarray(a.future_valid, bool) & valid[..., None]
    fut = jnp.where(target_valid[..., None], jnp.asarray(a.future_xy_m, jnp.float32), 0.0)
    target = jnp.where(target_valid[..., None], ego_to_actor(fut, xy, yaw), 0.0)
    prior_mu, prior_sigma = self.prior(x, xy, yaw, graph_valid)
    post_mu, post_sigma = self.encode(x, target, target_valid, xy, yaw, graph_valid)
    z = sample_diag_gaussian(self.make_rng("latent"), post_mu, post_sigma)
    if vel is not None:
      v_target, v_valid = past_velocity(a, _past_dt_s(self.data_config), yaw_rad=yaw)
    x_dec = x
    p_teacher = float(self.model_config.decoder_base_teacher_prob)
    if self.velocity_base and p_teacher > 0.0:
      # teacher forcing: the decoder's base is the labelled velocity (else x's estimate),
      # for each actor with probability p_teacher
      teach = v_valid
      if p_teacher < 1.0:
        teach = teach & jax.random.bernoulli(self.make_rng("latent"), p_teacher, valid.shape)
      base = jnp.where(teach[..., None], v_target, jax.lax.stop_gradient(vel))
      x_dec = jnp.concatenate([x[..., :-2], base / VELOCITY_BASE_SCALE_MPS], -1)
    traj = self.decode(x_dec, z, xy, yaw, graph_valid)
    out = {"det_logits": logits, "det_box_params": box, "traj": traj, "target": target,
           "target_valid": target_valid, "prior_mu": prior_mu, "prior_sigma": prior_sigma,
           "post_mu": post_mu, "post_sigma": post_sigma, "actor_valid": valid}
    if vel is not None:
      out.update(velocity_mps=vel, velocity_target_mps=v_target,
                 velocity_valid=v_valid & valid)
    if prior_samples > 0:
      # The decoder is frozen for these samples (variables and feature input under
      # stop_gradient), so only the reconstruction shapes it and the losses move the prior;
      # with prior_decoder_grad its variables learn from them too (the SIM decoder is the
      # one part that sees every actor's latent, so it alone can make samples agree).
      k, n = int(prior_samples), valid.shape[-1]
      m = n if prior_slots <= 0 else min(int(prior_slots), n)
      key = self.make_rng("latent")
      idx, _ = refine_lib.training_slots(jax.random.fold_in(key, 1), graph_valid, m)
      take = lambda v: jnp.take_along_axis(v, idx.reshape(idx.shape + (1,) * (v.ndim - 2)), 1)
      # drawn for all N actors, then taken: the slots do not change any actor's draw
      z_all = sample_diag_gaussian(key, jnp.broadcast_to(prior_mu, (k,) + prior_mu.shape),
                                   jnp.broadcast_to(prior_sigma, (k,) + prior_sigma.shape))
      z_prior = jax.vmap(take)(z_all)
      frozen = (self.decoder.variables if prior_decoder_grad else
                jax.tree.map(jax.lax.stop_gradient, self.decoder.variables))
      decoder = self.decoder.clone(parent=None)
      x_s, xy_s, yaw_s, gv_s = take(jax.lax.stop_gradient(x)), take(xy), take(yaw), take(
          graph_valid)
      traj_s = jax.vmap(lambda z: decoder.apply(frozen, x_s, z, xy_s, yaw_s, gv_s))(z_prior)
      scatter = jax.vmap(lambda full, i, v: full.at[i].set(v), in_axes=(None, 0, 0))
      traj_p = jax.vmap(lambda t: scatter(jnp.zeros((n,) + t.shape[-2:], t.dtype), idx, t))(
          traj_s)                                                          # (K, B, N, T, 2)
      in_slot = scatter(jnp.zeros((n,), bool), idx, jnp.ones(idx.shape, bool))
      out["prior_traj"] = jnp.moveaxis(traj_p, 0, 1)
      out["prior_valid"] = valid & in_slot
      out["prior_traj_ego"] = actor_to_ego(traj_p[0], xy, yaw)
      out["collision_boxes"] = (xy, yaw, jnp.asarray(a.length_m, jnp.float32),
                                jnp.asarray(a.width_m, jnp.float32), out["prior_valid"], fut,
                                jnp.asarray(a.future_yaw_rad, jnp.float32), target_valid)
    if self.box_refine:   # last, so that it leaves the other draws of 'latent' as they were
      clean = labelled_graph(a, int(self.data_config.min_points))
      idx, vis = refine_lib.training_slots(self.make_rng("latent"), clean.valid,
                                           int(self.model_config.box_refine_train_slots))
      take = lambda x: jnp.take_along_axis(jnp.asarray(x, jnp.float32),
                                           idx.reshape(idx.shape + (1,) * (x.ndim - 2)), 1)
      txy, tyaw = take(clean.xy_m), take(clean.yaw_rad)
      jxy, jyaw = refine_lib.jitter_boxes(self.make_rng("latent"), txy, tyaw,
                                          **refine_lib.JITTER)
      out["refine_out"] = self.refine(scene.lidar, jxy, jyaw, vis)
      out["refine_boxes"] = (jxy, jyaw, txy, tyaw, take(a.length_m), take(a.width_m), vis)
    return out


def labelled_graph(actors, min_points: int) -> ForecastGraph:
  """The clean graph: the visible labelled actors (`Actors.visible`) at their boxes, padding
  sanitised to 0 (it may hold anything) before any arithmetic. actors: batched (..., N)."""
  valid = jnp.asarray(actors.visible(int(min_points)), bool)
  xy = jnp.where(valid[..., None], jnp.asarray(actors.xy_m, jnp.float32), 0.0)
  yaw = jnp.where(valid, jnp.asarray(actors.yaw_rad, jnp.float32), 0.0)
  return ForecastGraph(xy_m=xy, yaw_rad=yaw, valid=valid, loss_valid=valid)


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
  """Spacing of the labelled past samples: data.sim.step_s."""
  return float(data_config.sim.step_s)


def past_velocity(actors, past_dt_s: float, yaw_rad=None):
  """Velocity of the labelled past at t, in each actor's frame: (past[-1] - past[-2]) / dt.

  Args:
    actors: batched `Actors` (past_xy_m (B, N, P, 2) in the ego frame, past_valid, yaw_rad).
    past_dt_s: spacing of the past samples (data.sim.step_s, 0.1 s).
    yaw_rad: (B, N) headings of the frames to express it in (default actors.yaw_rad; the
      perturbed training poses, `ilvm_jax.augment`).
  Returns:
    (velocity (B, N, 2) m/s, 0 where invalid; valid (B, N): both samples labelled).
  """
  pv = jnp.asarray(actors.past_valid, bool)
  p = jnp.where(pv[..., None], jnp.asarray(actors.past_xy_m, jnp.float32), 0.0)
  v_ego, ok = kinematics.last_step_velocity(p, pv, past_dt_s, xp=jnp)
  yaw = jnp.asarray(actors.yaw_rad if yaw_rad is None else yaw_rad, jnp.float32)
  yaw = jnp.where(ok, yaw, 0.0)
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  v = jnp.stack([c * v_ego[..., 0] + s * v_ego[..., 1], -s * v_ego[..., 0] + c * v_ego[..., 1]], -1)
  return v, ok


def build_model(config) -> ILVM:
  """ILVM from a full config (`config.model`, `config.data`)."""
  return ILVM(config.model, config.data)
