"""ILVM training objective (paper, "Learning"; supplementary, "Optimization Details").

    L = L_det + lambda * (L_forecast + w_m * L_prior_min) (+ w_v * L_velocity)
        (+ w_r * L_refine)
    L_det = L_cls + alpha * L_reg     (L_cls: BCE with hard negatives, or a heat-map focal loss)
    L_forecast = Huber(Y - Y_gt) + beta * KL(q(Z | X, Y_gt) || p(Z | X))
    L_prior_min = min over K decoded prior samples of the scene's Huber error (ours; trains
      the prior only, the decoder frozen for them)
    L_velocity = smooth-L1(v - v_gt): the auxiliary velocity of the local actor features
      (model/roi.py `LocalFeatures`, our addition; only when the model outputs it)
    L_refine = Huber(box error): the second-stage box refinement (model/refine.py, ours;
      only when the model outputs it)

Every function here is pure, jittable and shape-static, and reduces with masks: padding
(invalid actors, invalid waypoints, non-positive cells for box regression) is replaced by
neutral values with `jnp.where` *before* any arithmetic that could produce inf / NaN, so it can
never reach a gradient, whatever the padded entries hold. A batch with no valid actor (or no
positive cell) gives a finite loss of 0 for that term and finite (zero) gradients.

Normalisations (the paper writes sums; we divide by counts so that the loss scale does not
depend on the batch size or traffic density, and document the choice):
  * L_cls ("bce"): binary cross-entropy summed over the selected cells (all positives + hard
    negatives) divided by the number of selected cells in the batch; ("focal"): CenterNet's
    focal loss summed over all non-ignored cells divided by the number of heat-map peaks.
  * L_reg: smooth-L1 summed over the 6 box parameters and over positive cells, divided by the
    number of positive cells in the batch (max 1); with `train.det_iou_weight` > 0 plus that
    weight x the mean of 1 - rotated IoU of the decoded boxes over the same cells.
  * Huber: summed over waypoints and (x, y) (as in the paper), averaged over the valid actors
    of the batch (max 1).
  * KL: summed over latent dimensions, averaged over the valid actors of the batch (max 1).
  * L_prior_min: each scene's Huber error (as above) at its best sample, summed over the
    batch's scenes, divided by the number of decoded valid actors (max 1).
  * L_velocity: smooth-L1 (delta 1 m/s) summed over (vx, vy), averaged over the actors with
    a labelled velocity (max 1).
  * L_refine: Huber (delta 0.1) / 0.1 summed over the 5 box terms, averaged over the
    refined (jittered visible labelled) boxes (max 1).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ilvm_jax.geometry import box_iou
from ilvm_jax.model.refine import box_error


def smooth_l1(x, delta: float = 1.0):
  """Huber / smooth-L1, elementwise: 0.5 x^2 for |x| <= delta, delta (|x| - delta / 2) beyond.

  With delta = 1 this is the smooth-L1 of Fast R-CNN. Same shape as `x`.
  """
  ax = jnp.abs(x)
  quad = jnp.minimum(ax, delta)
  return 0.5 * quad * quad + delta * (ax - quad)


def sigmoid_bce(logits, labels):
  """Numerically stable binary cross-entropy with logits, elementwise (nats)."""
  return jnp.maximum(logits, 0) - logits * labels + jnp.log1p(jnp.exp(-jnp.abs(logits)))


def hard_negative_mask(neg_loss, negative, num_negatives):
  """Selects, per example, the `num_negatives` negatives with the largest loss.

  Fixed shapes: the cells are ranked with a double argsort (rank 0 = largest loss) instead of
  a data-dependent top-k; ties are broken by cell index (stable sort).

  Args:
    neg_loss: (B, M) per-cell loss (gradients are not propagated through the selection).
    negative: (B, M) bool, cells eligible as negatives.
    num_negatives: (B,) int, how many to select per example (clipped to the available count).
  Returns:
    (B, M) bool, the selected hard negatives.
  """
  score = jnp.where(negative, jax.lax.stop_gradient(neg_loss), -jnp.inf)
  order = jnp.argsort(-score, axis=-1, stable=True)
  rank = jnp.argsort(order, axis=-1, stable=True)
  return negative & (rank < num_negatives[:, None])


def focal_heatmap_loss(logits, heat, ignore=None, *, gamma: float = 2.0, beta: float = 4.0):
  """CenterNet's penalty-reduced focal loss on a heat map, normalised by the peak count.

      peak (heat == 1):  -(1 - p)^gamma log p
      other cells:       -(1 - heat)^beta p^gamma log(1 - p)

  summed over the non-ignored cells of the batch and divided by the number of peaks (max 1).
  Args: logits, heat (B, M) f32; ignore (B, M) bool or None. Returns: () loss, () #peaks.
  """
  p = jax.nn.sigmoid(logits)
  log_p = -jax.nn.softplus(-logits)
  log_1mp = -jax.nn.softplus(logits)
  peak = heat >= 1.0
  keep = jnp.ones_like(peak) if ignore is None else ~ignore
  pos = jnp.where(peak, -((1.0 - p) ** gamma) * log_p, 0.0)
  neg = jnp.where(peak | ~keep, 0.0, -((1.0 - heat) ** beta) * (p ** gamma) * log_1mp)
  num_peaks = jnp.sum(peak & keep)
  return jnp.sum(pos + neg) / jnp.maximum(num_peaks, 1), num_peaks


def _cell_boxes(params, cell_m: float):
  """(..., 6) box parameters (`model.detection.encode_boxes`) -> (..., 5) packed boxes
  (`geometry.BOX_COLUMNS`) relative to their cell centre, metres. A (cos, sin) of (0, 0)
  reads as heading 0 with no gradient (arctan2's is 0 / 0 there)."""
  from ilvm_jax.model.detection import LOG_SIZE_CLIP
  c, s = params[..., 4], params[..., 5]
  ok = c * c + s * s > 1e-12
  size = jnp.exp(jnp.clip(params[..., 2:4], -LOG_SIZE_CLIP, LOG_SIZE_CLIP))
  yaw = jnp.arctan2(jnp.where(ok, s, 0.0), jnp.where(ok, c, 1.0))
  return jnp.concatenate([params[..., 0:2] * cell_m, yaw[..., None], size], -1)


def box_iou_loss(pred, target, mask, cell_m: float, max_cells: int = 0):
  """Mean of 1 - rotated IoU between predicted and target boxes over the `mask` cells.

  Args:
    pred, target: (..., 6) box parameters; mask: (...) bool; cell_m: feature cell size.
    max_cells: > 0: the IoU is computed on only the first `max_cells` masked cells (in
      flattened order) gathered out of the grid, not on every cell: the rotated IoU of a
      whole 1 m grid costs ~0.1 s per step on a 2-core host, most of it on cells that are
      masked out. 0: every cell. Exact as long as no more cells are masked.
  Returns:
    scalar; 0 with no masked cell. Masked-out cells are replaced by the unit box first, so
    whatever they hold cannot reach the loss or its gradient.
  """
  if 0 < max_cells < mask.size:
    idx = jnp.nonzero(mask.reshape(-1), size=max_cells, fill_value=0)[0]
    taken = jnp.arange(max_cells) < jnp.sum(mask)
    pred = pred.reshape(-1, pred.shape[-1])[idx]
    target = target.reshape(-1, target.shape[-1])[idx]
    mask = taken
  unit = jnp.asarray([0.0, 0.0, 0.0, 0.0, 1.0, 0.0], pred.dtype)
  pred = jnp.where(mask[..., None], pred, unit)
  target = jnp.where(mask[..., None], target, unit)
  iou = box_iou(_cell_boxes(target, cell_m), _cell_boxes(pred, cell_m))
  return jnp.sum(jnp.where(mask, 1.0 - iou, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


# Regressed cells per example the IoU term is computed on (`box_iou_loss` max_cells): a
# visible actor has ~5 cells with heat >= 0.5 on the 1 m grid, so 512 holds ~100 actors.
IOU_CELLS_PER_EXAMPLE = 512


def detection_loss(logits, box_params, cls_target, box_target, positive, ignore=None, *,
                   alpha: float, neg_ratio: int = 3, min_negatives: int = 32,
                   cls_loss: str = "bce", reg_min_heat: float = 0.0, iou_weight: float = 0.0,
                   cell_m: float = 1.0):
  """Detection loss: classification (focal on the heat map, or BCE with hard negative
  mining) + alpha x box regression at the positive cells.

  cls_loss "bce" (the paper's): per example, all positive cells, and the `neg_ratio` x
  #positives hardest negatives (largest BCE), at least `min_negatives` of them (so an example
  with no actor still trains the classifier against false positives), at most all negatives.
  cls_loss "focal": `focal_heatmap_loss` on `cls_target` (the heat map), every cell; the box
  is then regressed at the positive cells whose heat is >= `reg_min_heat` (near the centre,
  where the score peaks: those are the boxes NMS keeps).
  Either way ignored cells (invisible actors) never enter the classification loss nor the
  mining.

  Args:
    logits: (B, fx, fy) classification logits.
    box_params: (B, fx, fy, 6) predicted box parameters (PIXOR coding, see model.detection).
    cls_target: (B, fx, fy) heat map in [0, 1] (`detection_targets`; read by "focal").
    box_target: (B, fx, fy, 6) box targets (read only at positive cells).
    positive: (B, fx, fy) bool.
    ignore: optional (B, fx, fy) bool, cells excluded from the classification loss.
    alpha: box regression weight (paper: 0.1).
    neg_ratio: negatives per positive (paper: 3).
    min_negatives: minimum number of negatives per example.
    cls_loss: "bce" | "focal" (static; config key train.det_cls_loss).
    reg_min_heat: with "focal", the heat a positive cell needs to be regressed (static;
      config key train.det_reg_min_heat).
    iou_weight: weight of `box_iou_loss` (1 - rotated IoU of the decoded boxes) at the
      regressed cells, added to the smooth-L1 regression (config key train.det_iou_weight;
      0: off). cell_m: the feature cell size the offsets are coded in.
  Returns:
    (loss, terms): loss = cls + alpha * (reg + iou_weight * iou); terms has 'det_cls',
    'det_reg', ('det_iou'), 'num_positives', 'num_negatives' (batch totals).
  """
  b = logits.shape[0]
  positive = positive.reshape(b, -1)
  negative = ~positive
  if ignore is not None:
    negative = negative & ~ignore.reshape(b, -1)
  logits = logits.reshape(b, -1).astype(jnp.float32)
  num_pos = jnp.sum(positive, -1)  # (B,)
  if cls_loss == "focal":
    heat = jnp.clip(cls_target.reshape(b, -1).astype(jnp.float32), 0.0, 1.0)
    cls, _ = focal_heatmap_loss(logits, heat, None if ignore is None
                                else ignore.reshape(b, -1))
    hard_neg = jnp.zeros_like(negative)
    near_centre = reg_min_heat > 0
    if near_centre:
      positive = positive & (heat >= reg_min_heat)
      num_pos = jnp.sum(positive, -1)
  elif cls_loss == "bce":
    near_centre = False
    bce = sigmoid_bce(logits, positive.astype(jnp.float32))  # (B, M)
    num_neg = jnp.minimum(jnp.maximum(neg_ratio * num_pos, min_negatives),
                          jnp.sum(negative, -1))
    hard_neg = hard_negative_mask(bce, negative, num_neg)
    selected = positive | hard_neg
    num_selected = jnp.sum(selected)
    cls = jnp.sum(jnp.where(selected, bce, 0.0)) / jnp.maximum(num_selected, 1)
  else:
    raise ValueError(f"config key 'train.det_cls_loss': {cls_loss!r}, want 'bce' or 'focal'")

  pos6 = positive[..., None]
  pred = jnp.where(pos6, box_params.reshape(b, -1, box_params.shape[-1]), 0.0)
  tgt = jnp.where(pos6, box_target.reshape(b, -1, box_target.shape[-1]), 0.0)
  total_pos = jnp.sum(num_pos)
  reg = jnp.sum(jnp.where(pos6, smooth_l1(pred - tgt), 0.0)) / jnp.maximum(total_pos, 1)
  terms = {"det_cls": cls, "det_reg": reg,
           "num_positives": total_pos.astype(jnp.float32),
           "num_negatives": jnp.sum(hard_neg).astype(jnp.float32)}
  if iou_weight > 0:
    iou = box_iou_loss(pred, tgt, positive, cell_m,
                       max_cells=IOU_CELLS_PER_EXAMPLE * b if near_centre else 0)
    terms["det_iou"] = iou
    reg = reg + iou_weight * iou
  return cls + alpha * reg, terms


def gaussian_kl(mu_q, sigma_q, mu_p, sigma_p):
  """KL(N(mu_q, diag sigma_q^2) || N(mu_p, diag sigma_p^2)), summed over the last axis.

  Args: (..., D) means and standard deviations (sigmas > 0). Returns: (...) nats.
  """
  var_q, var_p = sigma_q * sigma_q, sigma_p * sigma_p
  kl = jnp.log(sigma_p) - jnp.log(sigma_q) + (var_q + (mu_q - mu_p) ** 2) / (2.0 * var_p) - 0.5
  return jnp.sum(kl, -1)


def forecast_loss(traj, target, target_valid, actor_valid, prior_mu, prior_sigma, post_mu,
                  post_sigma, *, beta, huber_delta: float, prior_kl_weight: float = -1.0):
  """Forecasting loss: Huber reconstruction + beta KL(q || p).

  With `prior_kl_weight` >= 0 the KL is balanced (Hafner et al. 2021, DreamerV2): the
  posterior's side, KL(q || sg(p)), keeps the annealed weight beta (cyclic annealing exists to
  keep q informative), and the prior's side, KL(sg(q) || p), has this constant weight, so the
  prior and the actor features it reads learn to match q at every step of the schedule.

  Args:
    traj: (B, N, T, 2) predicted waypoints (actor frame, metres), decoded from a posterior
      sample.
    target: (B, N, T, 2) ground-truth waypoints (actor frame, metres).
    target_valid: (B, N, T) bool.
    actor_valid: (B, N) bool.
    prior_mu, prior_sigma, post_mu, post_sigma: (B, N, D) diagonal Gaussians.
    beta: () KL weight (from the cyclic schedule).
    huber_delta: Huber threshold, metres.
    prior_kl_weight: < 0: plain KL (weight beta on both sides); >= 0: the prior's side weight.
  Returns:
    (loss, terms): loss = huber + beta * kl (or the balanced KL); terms 'huber', 'kl' (the
    value is the same either way), 'num_actors'.
  """
  actor_valid = actor_valid.astype(bool)
  mask = target_valid.astype(bool) & actor_valid[..., None]  # (B, N, T)
  m2 = mask[..., None]
  pred = jnp.where(m2, traj.astype(jnp.float32), 0.0)
  gt = jnp.where(m2, target.astype(jnp.float32), 0.0)
  per_actor = jnp.sum(jnp.where(m2, smooth_l1(pred - gt, huber_delta), 0.0), (-1, -2))  # (B, N)
  num_actors = jnp.sum(actor_valid)
  denom = jnp.maximum(num_actors, 1)
  huber = jnp.sum(jnp.where(actor_valid, per_actor, 0.0)) / denom

  v = actor_valid[..., None]
  q = (jnp.where(v, post_mu, 0.0), jnp.where(v, post_sigma, 1.0))
  p = (jnp.where(v, prior_mu, 0.0), jnp.where(v, prior_sigma, 1.0))

  def mean_kl(q, p):
    return jnp.sum(jnp.where(actor_valid, gaussian_kl(*q, *p), 0.0)) / denom

  kl = mean_kl(q, p)
  terms = {"huber": huber, "kl": kl, "num_actors": num_actors.astype(jnp.float32)}
  if prior_kl_weight < 0:
    return huber + beta * kl, terms
  sg = jax.lax.stop_gradient
  kl_term = (beta * mean_kl(q, jax.tree.map(sg, p))
             + prior_kl_weight * mean_kl(jax.tree.map(sg, q), p))
  return huber + kl_term, terms


def velocity_loss(velocity_mps, target_mps, valid):
  """Smooth-L1 (delta 1 m/s) of (..., N, 2) velocities, summed over the 2 components and
  averaged over `valid` (..., N) actors (0 when none). Padding never reaches arithmetic."""
  m = jnp.asarray(valid, bool)
  d = jnp.where(m[..., None], velocity_mps - target_mps, 0.0)
  per = jnp.sum(smooth_l1(d, 1.0), -1)
  return jnp.sum(jnp.where(m, per, 0.0)) / jnp.maximum(jnp.sum(m), 1)


REFINE_TERMS = ("along_m", "across_m", "yaw_rad", "log_length", "log_width")


def box_refine_loss(out, xy_m, yaw_rad, true_xy_m, true_yaw_rad, true_length_m,
                    true_width_m, valid, delta: float = 0.1):
  """Huber loss of `model.refine.BoxRefiner`'s output against the true boxes.

  Args:
    out: (B, N, 5) (d_along_m, d_across_m, d_yaw_rad, log length_m, log width_m) at the
      boxes xy_m (B, N, 2), yaw_rad (B, N) it read (jittered labelled boxes).
    true_*: the labelled boxes (B, N, ...); valid (B, N) bool.
    delta: the threshold (metres, radians, log units alike) between the quadratic and the
      linear part; the loss is `smooth_l1 / delta`, so its slope beyond is 1.
  Returns:
    (loss: the five terms summed, averaged over valid boxes (0 when none); the mean |error|
    of each of the five (5,), for the logs).
  """
  valid = jnp.asarray(valid, bool)
  local, dyaw = box_error(xy_m, yaw_rad, true_xy_m, true_yaw_rad)
  size = [jnp.log(jnp.where(valid, a, 1.0))[..., None] for a in (true_length_m, true_width_m)]
  target = jnp.concatenate([local, dyaw[..., None]] + size, -1)
  err = jnp.where(valid[..., None], out - target, 0.0)
  count = jnp.maximum(jnp.sum(valid), 1)
  return (jnp.sum(smooth_l1(err, delta)) / (delta * count),
          jnp.sum(jnp.abs(err), (0, 1)) / count)


def ilvm_loss(outputs, cls_target, box_target, positive, ignore=None, *, beta, alpha: float,
              lam: float,
              huber_delta: float, neg_ratio: int = 3, min_negatives: int = 32,
              velocity_weight: float = 1.0, det_cls_loss: str = "bce",
              det_reg_min_heat: float = 0.0, det_iou_weight: float = 0.0,
              det_cell_m: float = 1.0, prior_kl_weight: float = -1.0,
              collision_weight: float = 0.0, prior_min_weight: float = 0.0,
              refine_weight: float = 1.0):
  """The full objective L = L_det + lambda * (L_forecast + collision_weight * L_collision
  + prior_min_weight * L_prior_min) (+ velocity_weight * L_velocity + refine_weight *
  L_refine, when the model outputs them).

  L_collision (`sample_losses.scene_collision_loss`) is the overlap of a decoded prior
  sample's boxes, L_prior_min (`sample_losses.prior_best_of_k_loss`) the error of the best
  of K decoded prior samples; they need the outputs of
  `ILVM.__call__(..., prior_samples=K)` and are off at weight 0.

  Args:
    outputs: the dict returned by `ILVM.apply` ('det_logits', 'det_box_params', 'traj',
      'target', 'target_valid', 'actor_valid', 'prior_mu', 'prior_sigma', 'post_mu',
      'post_sigma'; shapes in `detection_loss` / `forecast_loss`).
    cls_target, box_target, positive, ignore: detection targets on the feature grid
      (`model.detection.detection_targets`; ignore may be None).
    beta, alpha, lam, huber_delta, neg_ratio, min_negatives, velocity_weight, prior_kl_weight,
      collision_weight, prior_min_weight, refine_weight: weights (see above); the velocity
      term is used when
      `outputs` has 'velocity_mps', the refinement term when it has 'refine_out'.
  Returns:
    (loss, terms): terms holds 'loss', 'det', 'det_cls', 'det_reg', 'forecast', 'huber',
    'kl', 'beta', ('velocity'), ('collision' with collision_weight > 0), ('prior_min'
    with prior_min_weight > 0), ('refine' and
    'refine_err_along_m' / '_across_m' / '_yaw_rad' / '_log_length' / '_log_width') and the counts
    'num_positives', 'num_negatives', 'num_actors'.
  """
  # imported here, not at the top: sample_losses imports smooth_l1 from this module
  from ilvm_jax.sample_losses import prior_best_of_k_loss, scene_collision_loss
  for key, weight in (("collision_weight", collision_weight),
                      ("prior_min_weight", prior_min_weight)):
    if weight > 0 and "prior_traj" not in outputs:
      raise ValueError(f"config key 'train.{key}' > 0 needs the model's prior samples "
                       "(ILVM.__call__ with prior_samples > 0)")
  det, det_terms = detection_loss(outputs["det_logits"], outputs["det_box_params"], cls_target,
                                  box_target, positive, ignore, alpha=alpha,
                                  neg_ratio=neg_ratio, min_negatives=min_negatives,
                                  cls_loss=det_cls_loss, reg_min_heat=det_reg_min_heat,
                                  iou_weight=det_iou_weight, cell_m=det_cell_m)
  fc, fc_terms = forecast_loss(outputs["traj"], outputs["target"], outputs["target_valid"],
                               outputs["actor_valid"], outputs["prior_mu"],
                               outputs["prior_sigma"], outputs["post_mu"], outputs["post_sigma"],
                               beta=beta, huber_delta=huber_delta,
                               prior_kl_weight=prior_kl_weight)
  terms = {"det": det, "forecast": fc, "beta": jnp.asarray(beta, jnp.float32),
           **det_terms, **fc_terms}
  if collision_weight > 0:
    col = scene_collision_loss(outputs["prior_traj_ego"], *outputs["collision_boxes"])
    fc = fc + collision_weight * col
    terms["collision"] = col
  if prior_min_weight > 0:
    pmin = prior_best_of_k_loss(outputs["prior_traj"], outputs["target"],
                                outputs["target_valid"], outputs["prior_valid"],
                                huber_delta=huber_delta)
    fc = fc + prior_min_weight * pmin
    terms["prior_min"] = pmin
  loss = det + lam * fc
  if "velocity_mps" in outputs:
    vel = velocity_loss(outputs["velocity_mps"], outputs["velocity_target_mps"],
                        outputs["velocity_valid"])
    loss = loss + velocity_weight * vel
    terms["velocity"] = vel
  if "refine_out" in outputs:
    ref, err = box_refine_loss(outputs["refine_out"], *outputs["refine_boxes"])
    loss = loss + refine_weight * ref
    terms["refine"] = ref
    for i, name in enumerate(REFINE_TERMS):
      terms[f"refine_err_{name}"] = err[i]
  terms["loss"] = loss
  return loss, terms


# `ilvm_loss` argument <- (config.train key, type): the only place the weights are read.
LOSS_ARGS = {"alpha": ("alpha", float), "lam": ("lam", float),
             "huber_delta": ("huber_delta", float),
             "neg_ratio": ("hard_negative_ratio", int),
             "min_negatives": ("min_hard_negatives", int),
             "velocity_weight": ("velocity_weight", float),
             "det_cls_loss": ("det_cls_loss", str),
             "det_reg_min_heat": ("det_reg_min_heat", float),
             "det_iou_weight": ("det_iou_weight", float),
             "prior_kl_weight": ("kl_prior_weight", float),
             "collision_weight": ("collision_weight", float),
             "prior_min_weight": ("prior_min_weight", float),
             "refine_weight": ("refine_weight", float)}
TRAIN_KEYS = tuple(key for key, _ in LOSS_ARGS.values())


def ilvm_loss_from_config(outputs, cls_target, box_target, positive, ignore=None, *, beta,
                          train_config, det_cell_m: float = 1.0):
  """`ilvm_loss` with the weights of a `config.train` ConfigDict (`LOSS_ARGS`; `det_cell_m`:
  the detection grid's cell size)."""
  weights = {arg: cast(train_config[key]) for arg, (key, cast) in LOSS_ARGS.items()}
  return ilvm_loss(outputs, cls_target, box_target, positive, ignore, beta=beta,
                   det_cell_m=det_cell_m, **weights)
