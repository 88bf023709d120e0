"""Detection head, box coding, targets, rotated NMS, box voting, recall threshold.

Paper ("Object Detection", supplementary): two conv layers output a confidence score and a
box per location of the 4x down-sampled feature map, with PIXOR's parameterisation; NMS at
IoU 0.1, then a score threshold chosen for a common recall. Ours (config `model.det_stride`,
`train.det_cls_loss`): the head may read a finer map (a neck, model/backbone.py), and the
score may be trained on a CenterPoint-style heat map with a focal loss (`detection_targets`);
NMS runs at `model.nms_iou` (0.5 by default: at 0.1 well-placed boxes were dropped for
overlapping higher-scoring ones that miss the car; docs/results.md).

Box parameterisation (per feature cell, 6 numbers, PIXOR-style):

    (dx, dy) = (box_xy - cell_centre_xy) / cell_m      offset in feature cells, ego frame
    log(length_m), log(width_m)                        natural log of the size in metres
    cos(yaw), sin(yaw)                                 heading, decoded with atan2

`cos(yaw), sin(yaw)` (not `cos 2yaw`): the heading matters for forecasting (the actor frame),
so the head must tell front from back. Decoding clips the log sizes to [-6, 6] (0.0025 m to
403 m) so that an untrained head cannot overflow `exp`; encode/decode invert each other
for every size inside that range.

`mirror_inputs` / `merge_mirrored`: the scene's mirror image across the ego's x axis, and the
head's outputs on it mapped back and averaged with the scene's (`model.det_flip_tta`, off;
the training augmentation `augment.mirror_batch` mirrors with the same function).

NMS and voting work on packed (..., 5) boxes in `geometry.BOX_COLUMNS` order
[x_m, y_m, yaw_rad, length_m, width_m], their IoU is `geometry.box_iou_matrix`.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ilvm_jax.data.hdmap import CH
from ilvm_jax.geometry import BevGrid, box_iou_matrix, pack_boxes, unpack_boxes
from ilvm_jax.model.backbone import conv, num_groups

LOG_SIZE_CLIP = 6.0
# Prior probability of the initial classification bias (RetinaNet-style; the paper is silent):
# the head starts predicting ~1% positives, which keeps the early BCE loss from exploding.
PRIOR_PROBABILITY = 0.01
# Initial box sizes of the regression output (a mid-sized car, metres): an untrained head
# starts from plausible boxes instead of 1 x 1 m ones (log size 0), so the regression does
# not spend its first steps learning the mean size.
PRIOR_LENGTH_M = 4.5
PRIOR_WIDTH_M = 1.9
# Std of the heat-map Gaussian around each actor centre, in detection cells: CenterPoint's
# minimum Gaussian radius r = 2 cells, sigma = (2 r + 1) / 6.
HEATMAP_SIGMA_CELLS = 5.0 / 6.0


class DetectionHead(nn.Module):
  """Two conv layers: 3x3 conv (`det_hidden`) + GroupNorm + ReLU, then a 1x1 conv to 7 outputs
  (the logit, then the 6 box parameters; biases start at the prior probability and the prior
  box size).

  With `coords` the first conv also reads where each cell lies relative to the ego (the
  sensor): `sensor_coordinates`. A convolution is blind to that, yet it decides which end of
  a car the LiDAR sees (the near one), hence where the unseen centre lies along the car.

  Attributes:
    hidden: hidden width (config.model.det_hidden).
    groups: GroupNorm groups (config.model.groups).
    kernel: the first conv's kernel size (config.model.det_head_kernel).
    coords: append `sensor_coordinates` to the input (config.model.det_coord_features).

  __call__(features (B, fx, fy, C)) -> (logits (B, fx, fy), box_params (B, fx, fy, 6)).
  """
  hidden: int
  groups: int = 8
  kernel: int = 3
  coords: bool = False

  @nn.compact
  def __call__(self, features):
    if self.coords:
      c = sensor_coordinates(features.shape[1], features.shape[2])
      features = jnp.concatenate(
          [features, jnp.broadcast_to(c, features.shape[:3] + c.shape[-1:]).astype(features.dtype)],
          -1)
    x = conv(self.hidden, self.kernel)(features)
    x = nn.relu(nn.GroupNorm(num_groups=num_groups(self.groups, self.hidden))(x))
    bias0 = float(-np.log((1 - PRIOR_PROBABILITY) / PRIOR_PROBABILITY))

    def bias_init(key, shape, dtype=jnp.float32):
      del key
      return (jnp.zeros(shape, dtype).at[0].set(bias0).at[3].set(np.log(PRIOR_LENGTH_M))
              .at[4].set(np.log(PRIOR_WIDTH_M)))

    out = nn.Conv(7, (1, 1), bias_init=bias_init, name="out")(x)
    return out[..., 0], out[..., 1:]


def sensor_coordinates(fx: int, fy: int):
  """(fx, fy, 4) per-cell position relative to the ego at the grid's centre: x / r, y / r
  (r half the longer side, so both axes share one scale) and the cos, sin of the bearing
  atan2(y, x)."""
  xy = BevGrid(float(fx), float(fy), 1.0).cell_centres() / (max(fx, fy) / 2.0)
  b = np.arctan2(xy[..., 1], xy[..., 0])
  return jnp.asarray(np.concatenate([xy, np.stack([np.cos(b), np.sin(b)], -1)], -1), jnp.float32)


# ------------------------------------------------------------------------------- box coding


def encode_boxes(xy_m, yaw_rad, length_m, width_m, cell_centres_xy, *, cell_m):
  """Boxes -> (..., 6) parameters relative to cells.

  Args:
    xy_m: (..., 2) box centres. yaw_rad, length_m, width_m: (...).
    cell_centres_xy: (..., 2) centres of the cells the boxes are coded at (broadcast).
    cell_m: the feature cell size (feature_grid.cell_m).
  Returns:
    (..., 6): dx, dy (in cells), log length, log width, cos yaw, sin yaw.
  """
  d = (xy_m - cell_centres_xy) / cell_m
  return jnp.concatenate([
      d, jnp.log(length_m)[..., None], jnp.log(width_m)[..., None],
      jnp.cos(yaw_rad)[..., None], jnp.sin(yaw_rad)[..., None]], axis=-1)


def decode_boxes(box_params, feature_grid: BevGrid):
  """(..., fx, fy, 6) parameters -> boxes in the ego frame.

  Returns:
    xy (..., fx, fy, 2) metres, yaw (..., fx, fy) rad in (-pi, pi], length, width (...) m.
  """
  centres = jnp.asarray(feature_grid.cell_centres())
  xy = centres + box_params[..., 0:2] * feature_grid.cell_m
  length = jnp.exp(jnp.clip(box_params[..., 2], -LOG_SIZE_CLIP, LOG_SIZE_CLIP))
  width = jnp.exp(jnp.clip(box_params[..., 3], -LOG_SIZE_CLIP, LOG_SIZE_CLIP))
  yaw = jnp.arctan2(box_params[..., 5], box_params[..., 4])
  return xy, yaw, length, width


# ---------------------------------------------------------------------------------- targets


def detection_targets(actors, feature_grid: BevGrid, min_points: int = 1,
                      heat_size_fraction: float = 0.0):
  """Classification and box targets on the feature grid (jittable).

  Only visible actors (`Actors.visible(min_points)`, config key `data.min_points`) are
  positives. A cell is positive when its centre lies inside a visible actor's box (the full
  box, no shrinking), or when it is the cell containing a visible actor's centre (so that
  even a car smaller than a feature cell gets one positive). A cell claimed by several actors
  takes the one whose centre is nearest (in metres) to the cell centre; its box target
  encodes that actor (`encode_boxes` relative to the cell centre). Cells claimed the same way
  by a real but invisible actor, and by no visible one, are *ignored*: neither positive nor
  negative (the sensor never saw that car, so the classifier must not be taught either way).

  The classification target is a heat map (CenterNet / CenterPoint, our choice where the
  paper uses PIXOR's inside-box labels): 1 at the cell holding a visible actor's centre, a
  Gaussian of the distance to the nearest visible centre elsewhere (std `HEATMAP_SIGMA_CELLS`
  cells, CenterPoint's minimum radius of 2 cells); `losses.detection_loss` reads either it
  (focal loss) or `positive` (BCE with hard negative mining). With `heat_size_fraction` f > 0
  the Gaussian is aligned with the actor and stretched with its size: std max(sigma, f x
  length) along it and max(sigma, f x width) across it, so a 12 m bus gets a peak (and
  regressed cells) as long as the bus, not as a car's (CenterPoint also grows its radius with
  the box).

  Args:
    actors: `ilvm_jax.types.Actors` with leading batch shape (B,), N padded actors
      (uses xy_m, yaw_rad, length_m, width_m, valid, num_points_last).
    feature_grid: the detection grid (fx, fy).
    min_points: the visibility rule (static).
    heat_size_fraction: f above (static; config key train.det_heat_size_fraction; 0: the
      fixed isotropic Gaussian).
  Returns:
    heat (B, fx, fy) f32 in [0, 1] (exactly 1 at visible actors' centre cells),
    box_target (B, fx, fy, 6) f32 (zeros at negatives), positive (B, fx, fy) bool (cells
    that regress a box), ignore (B, fx, fy) bool (never positive, never a heat peak).
  """
  fx, fy = feature_grid.shape
  valid = jnp.asarray(actors.valid)
  visible = jnp.asarray(actors.visible(min_points))
  # Sanitise padding (which may hold anything) before any arithmetic.
  xy = jnp.where(valid[..., None], actors.xy_m, 0.0).astype(jnp.float32)     # (B, N, 2)
  yaw = jnp.where(valid, actors.yaw_rad, 0.0).astype(jnp.float32)
  length = jnp.where(valid, actors.length_m, 1.0).astype(jnp.float32)
  width = jnp.where(valid, actors.width_m, 1.0).astype(jnp.float32)

  centres = jnp.asarray(feature_grid.cell_centres()).reshape(-1, 2)          # (F, 2)
  d = centres[None, :, None, :] - xy[:, None, :, :]                            # (B, F, N, 2)
  c, s = jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]                          # (B, 1, N)
  lx = c * d[..., 0] + s * d[..., 1]
  ly = -s * d[..., 0] + c * d[..., 1]
  inside = (jnp.abs(lx) <= length[:, None] / 2) & (jnp.abs(ly) <= width[:, None] / 2)
  # The cell that contains each actor's centre.
  ij = jnp.floor(feature_grid.xy_to_ij(xy)).astype(jnp.int32)                 # (B, N, 2)
  in_grid = (ij[..., 0] >= 0) & (ij[..., 0] < fx) & (ij[..., 1] >= 0) & (ij[..., 1] < fy)
  centre_cell = jnp.where(in_grid, ij[..., 0] * fy + ij[..., 1], -1)           # (B, N)
  is_centre = jnp.arange(fx * fy)[None, :, None] == centre_cell[:, None, :]    # (B, F, N)
  covers = inside | is_centre
  claim = covers & visible[:, None, :]
  dist2 = jnp.where(claim, jnp.sum(d * d, -1), jnp.inf)
  best = jnp.argmin(dist2, axis=-1)                                            # (B, F)
  positive = jnp.any(claim, axis=-1)
  ignore = jnp.any(covers & (valid & ~visible)[:, None, :], axis=-1) & ~positive
  sigma_m = HEATMAP_SIGMA_CELLS * feature_grid.cell_m
  if heat_size_fraction > 0:
    sig_l = jnp.maximum(sigma_m, heat_size_fraction * length)[:, None]        # (B, 1, N)
    sig_w = jnp.maximum(sigma_m, heat_size_fraction * width)[:, None]
    gauss = jnp.exp(-0.5 * ((lx / sig_l) ** 2 + (ly / sig_w) ** 2))           # (B, F, N)
  else:
    gauss = jnp.exp(-jnp.sum(d * d, -1) / (2.0 * sigma_m * sigma_m))           # (B, F, N)
  gauss = jnp.where(is_centre, 1.0, gauss)
  heat = jnp.max(jnp.where(visible[:, None, :], gauss, 0.0), axis=-1)         # (B, F)
  take = lambda a: jnp.take_along_axis(a, best, axis=1)                        # (B, N) -> (B, F)
  bxy = jnp.stack([take(xy[..., 0]), take(xy[..., 1])], -1)
  box = encode_boxes(bxy, take(yaw), take(length), take(width), centres[None],
                     cell_m=feature_grid.cell_m)
  box = jnp.where(positive[..., None], box, 0.0)
  b = xy.shape[0]
  return (heat.reshape(b, fx, fy), box.reshape(b, fx, fy, 6), positive.reshape(b, fx, fy),
          ignore.reshape(b, fx, fy))


# ---------------------------------------------------------------------- mirror images


def mirror_inputs(lidar, map):  # noqa: A002
  """The scene mirrored across the ego's x axis (y -> -y): (B, nx, ny, C) rasters flipped
  along ny, with the map's left- and right-turn lane channels swapped (a left-turn lane's
  mirror image turns right). The LiDAR channels (sweep x height occupancy) carry no
  direction."""
  m = map[:, :, ::-1]
  order = np.arange(m.shape[-1])
  order[[CH["lane_left"], CH["lane_right"]]] = order[[CH["lane_right"], CH["lane_left"]]]
  return lidar[:, :, ::-1], m[..., order]


def merge_mirrored(logits, box_params, logits_m, box_params_m):
  """Mean of the head's outputs on a scene and on its mirror image (`mirror_inputs`), the
  mirrored ones mapped back: flipped along fy, the y offset and sin(yaw) negated. The grid
  is symmetric about y = 0 (the ego at its centre), so cell j's mirror is cell fy - 1 - j.

  Args:
    logits, logits_m: (B, fx, fy); box_params, box_params_m: (B, fx, fy, 6).
  Returns:
    (logits (B, fx, fy), box_params (B, fx, fy, 6)): the mean logit and parameter vector
    (the mean (cos, sin) decodes to the circular mean heading, the mirrored one taken in
    the scene's own half-plane).
  """
  sign = jnp.asarray([1.0, -1.0, 1.0, 1.0, 1.0, -1.0], box_params.dtype)
  back = box_params_m[:, :, ::-1] * sign
  # Front and back from the scene itself: a reversed mirrored heading is turned round
  # first, or the two would cancel (a parked car's direction comes from traffic's handedness).
  agree = jnp.sum(box_params[..., 4:6] * back[..., 4:6], -1, keepdims=True) >= 0
  back = jnp.concatenate([back[..., :4], jnp.where(agree, back[..., 4:6], -back[..., 4:6])], -1)
  return 0.5 * (logits + logits_m[:, :, ::-1]), 0.5 * (box_params + back)


# ---------------------------------------------------------------------------------- NMS


def nms(boxes, scores, iou_threshold: float, max_out: int, *, valid=None, top_k: int = 256):
  """Greedy rotated non-maximum suppression with fixed shapes (jittable).

  The `top_k` highest-scoring valid boxes are preselected; a box is kept if no kept box of
  higher score overlaps it with IoU > `iou_threshold`.

  Args:
    boxes: (K, 5) packed (`geometry.BOX_COLUMNS`). scores: (K,). valid: optional (K,) bool
      (invalid never kept).
    iou_threshold, max_out: static. top_k: preselection size (min(top_k, K)).
  Returns:
    indices (max_out,) int32 into the K boxes, in decreasing score order (0 where invalid),
    valid (max_out,) bool.
  """
  k_total = scores.shape[0]
  k = min(int(top_k), k_total)
  scores = jnp.asarray(scores, jnp.float32)
  ok = jnp.ones((k_total,), bool) if valid is None else jnp.asarray(valid, bool)
  ranked = jnp.where(ok, scores, -jnp.inf)
  top_scores, top_idx = jax.lax.top_k(ranked, k)                             # sorted, desc
  alive0 = top_scores > -jnp.inf
  iou = box_iou_matrix(boxes[top_idx], boxes[top_idx])                        # (k, k)
  later = jnp.arange(k)[None, :] > jnp.arange(k)[:, None]
  suppresses = (iou > iou_threshold) & later

  def body(i, alive):
    return alive & ~(alive[i] & suppresses[i])

  keep = jax.lax.fori_loop(0, k, body, alive0)
  pos = jnp.nonzero(keep, size=max_out, fill_value=0)[0]
  out_valid = jnp.arange(max_out) < jnp.sum(keep)
  indices = jnp.where(out_valid, top_idx[pos], 0).astype(jnp.int32)
  return indices, out_valid


def vote_boxes(kept, candidates, weights, vote_iou: float):
  """Box voting: each kept box becomes the weighted mean of the candidates overlapping it by
  IoU > `vote_iou` (itself included), so the neighbouring cells' regressions of one car
  average out instead of the single top cell deciding the box.

  Means are taken over centres, log sizes and headings (each candidate's (cos, sin) flipped
  to the kept box's half-plane first, so a reversed regression does not cancel it).

  Args:
    kept: (D, 5), candidates: (K, 5) packed boxes (`geometry.BOX_COLUMNS`); weights: (K,)
      >= 0.
  Returns:
    (D, 5) voted boxes (a kept box overlapped by no weighted candidate stays as it is).
  """
  ov = box_iou_matrix(kept, candidates)                                      # (D, K)
  w = jnp.where(ov > vote_iou, weights[None, :], 0.0)
  total = jnp.sum(w, -1, keepdims=True)
  norm = w / jnp.maximum(total, 1e-12)
  xy = norm @ candidates[:, 0:2]
  log_size = norm @ jnp.log(candidates[:, 3:5])
  flip = jnp.where(jnp.cos(candidates[None, :, 2] - kept[:, None, 2]) >= 0, 1.0, -1.0)
  c = jnp.sum(norm * flip * jnp.cos(candidates[None, :, 2]), -1)
  s = jnp.sum(norm * flip * jnp.sin(candidates[None, :, 2]), -1)
  voted = jnp.concatenate([xy, jnp.arctan2(s, c)[:, None], jnp.exp(log_size)], -1)
  return jnp.where(total > 0, voted, kept)


def detect(logits, box_params, feature_grid: BevGrid, *, max_detections: int, nms_iou: float,
           score_threshold: float, top_k: int = 256, vote_iou: float = 0.0):
  """Head outputs -> detections after score thresholding, rotated NMS and optional box
  voting (jittable).

  Voting (`vote_iou` > 0, config key `model.det_vote_iou`) reads the `top_k` highest
  scores whatever the threshold, weighted by score: the boxes kept at a threshold are
  then the same at every lower one (the prefix property `inference` relies on).

  Args:
    logits: (B, fx, fy). box_params: (B, fx, fy, 6).
    feature_grid: the grid of the head's outputs.
    max_detections (D), nms_iou, score_threshold (on sigmoid scores, kept if >=), top_k,
    vote_iou (static; 0: no voting).
  Returns:
    dict of xy_m (B, D, 2), yaw_rad, length_m, width_m, score (B, D) and valid (B, D) bool,
    sorted by decreasing score; invalid rows are zeros (length/width 1 m, so that boxes of
    padding stay well defined).
  """
  b = logits.shape[0]
  xy, yaw, length, width = decode_boxes(box_params, feature_grid)
  xy, yaw = xy.reshape(b, -1, 2), yaw.reshape(b, -1)
  length, width = length.reshape(b, -1), width.reshape(b, -1)
  score = jax.nn.sigmoid(logits.reshape(b, -1))

  def one(xy, yaw, length, width, score):
    boxes = pack_boxes(xy, yaw, length, width)
    idx, ok = nms(boxes, score, nms_iou, max_detections, valid=score >= score_threshold,
                  top_k=top_k)
    kept = boxes[idx]
    if vote_iou > 0:
      top_score, top_idx = jax.lax.top_k(score, min(int(top_k), score.shape[0]))
      kept = vote_boxes(kept, boxes[top_idx], top_score, vote_iou)
    g = lambda a, fill: jnp.where(ok.reshape(ok.shape + (1,) * (a.ndim - 1)), a, fill)
    k_xy, k_yaw, k_length, k_width = unpack_boxes(kept)
    return dict(xy_m=g(k_xy, 0.0), yaw_rad=g(k_yaw, 0.0), length_m=g(k_length, 1.0),
                width_m=g(k_width, 1.0), score=g(score[idx], 0.0), valid=ok)

  return jax.vmap(one)(xy, yaw, length, width, score)


# ------------------------------------------------------------------------ recall threshold


def recall_threshold(scores, is_true_positive, num_gt: int, recall: float) -> float:
  """The highest score threshold whose detections (score >= threshold) reach `recall`.

  Args:
    scores: (K,) detection scores (numpy, any split pooled). is_true_positive: (K,) bool,
      each detection matched to a distinct ground-truth box. num_gt: ground-truth count.
    recall: target recall in (0, 1].
  Returns:
    The threshold (a score value). If the target recall is unreachable, the lowest score
    (keep every detection: the maximum reachable recall); with num_gt == 0, +inf.
  """
  scores = np.asarray(scores, np.float64).reshape(-1)
  tp = np.asarray(is_true_positive, bool).reshape(-1)
  if scores.shape != tp.shape:
    raise ValueError(f"recall_threshold: scores {scores.shape} and is_true_positive "
                     f"{tp.shape} differ")
  if num_gt <= 0:
    return float("inf")
  if scores.size == 0:
    return float("inf")
  order = np.argsort(-scores, kind="stable")
  s, t = scores[order], tp[order]
  rec = np.cumsum(t) / float(num_gt)
  # Thresholds must not split tied scores: evaluate recall only at the last of a tie group.
  last_of_tie = np.r_[s[1:] != s[:-1], True]
  reached = np.nonzero((rec >= recall - 1e-12) & last_of_tie)[0]
  if reached.size == 0:
    return float(s[-1])
  return float(s[reached[0]])
