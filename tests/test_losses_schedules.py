"""Losses and schedules on hand-computed small cases."""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import default as default_config
from ilvm_jax import losses, sample_losses, schedules


# ----------------------------------------------------------------------------- Huber / BCE
def test_smooth_l1_values():
  x = jnp.array([0.0, 0.5, -0.5, 1.0, 2.0, -3.0])
  np.testing.assert_allclose(losses.smooth_l1(x, 1.0), [0, 0.125, 0.125, 0.5, 1.5, 2.5], rtol=1e-6)
  # delta = 2: quadratic up to 2, then 2 * (|x| - 1).
  np.testing.assert_allclose(losses.smooth_l1(jnp.array([1.0, 3.0]), 2.0), [0.5, 4.0], rtol=1e-6)


def test_sigmoid_bce_matches_formula():
  z = jnp.array([-30.0, -2.0, 0.0, 1.5, 40.0])
  y = jnp.array([0.0, 1.0, 1.0, 0.0, 1.0])
  p = 1 / (1 + np.exp(-np.asarray(z, np.float64)))
  ref = -(y * np.log(np.clip(p, 1e-300, 1)) + (1 - y) * np.log(np.clip(1 - p, 1e-300, 1)))
  np.testing.assert_allclose(losses.sigmoid_bce(z, y), ref, rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------- KL
def test_kl_equal_gaussians_is_zero():
  mu = jax.random.normal(jax.random.PRNGKey(0), (3, 5))
  sigma = jnp.exp(jax.random.normal(jax.random.PRNGKey(1), (3, 5)))
  np.testing.assert_allclose(losses.gaussian_kl(mu, sigma, mu, sigma), 0.0, atol=1e-5)


def test_kl_known_value():
  # 1-D: KL(N(1, 2^2) || N(0, 1)) = log(1/2) + (4 + 1) / 2 - 1/2 = 2 - log 2.
  kl = losses.gaussian_kl(jnp.array([1.0]), jnp.array([2.0]), jnp.array([0.0]), jnp.array([1.0]))
  np.testing.assert_allclose(kl, 2 - math.log(2), rtol=1e-6)
  # Summed over dims: two copies of the same dimension give twice the value.
  kl2 = losses.gaussian_kl(jnp.array([1.0, 1.0]), jnp.array([2.0, 2.0]), jnp.zeros(2), jnp.ones(2))
  np.testing.assert_allclose(kl2, 2 * (2 - math.log(2)), rtol=1e-6)


# ----------------------------------------------------------------------------- forecasting
def _fc_inputs(b=2, n=3, t=4, d=2):
  traj = jnp.zeros((b, n, t, 2))
  target = jnp.zeros((b, n, t, 2))
  target_valid = jnp.ones((b, n, t), bool)
  actor_valid = jnp.ones((b, n), bool)
  g = jnp.zeros((b, n, d)), jnp.ones((b, n, d))
  return traj, target, target_valid, actor_valid, g[0], g[1], g[0], g[1]


def test_forecast_huber_hand_computed():
  traj, target, tv, av, pm, ps, qm, qs = _fc_inputs(b=1, n=2, t=2)
  # Actor 0: errors (0.5, 0) and (2, 0) -> 0.125 + 1.5; actor 1 invalid with garbage.
  traj = traj.at[0, 0, 0, 0].set(0.5).at[0, 0, 1, 0].set(2.0)
  traj = traj.at[0, 1].set(1e6)
  av = av.at[0, 1].set(False)
  loss, terms = losses.forecast_loss(traj, target, tv, av, pm, ps, qm, qs, beta=0.1,
                                     huber_delta=1.0)
  np.testing.assert_allclose(terms["huber"], 1.625, rtol=1e-6)  # one valid actor
  np.testing.assert_allclose(terms["kl"], 0.0, atol=1e-7)
  assert float(terms["num_actors"]) == 1
  # Invalid waypoint excluded; mean over the (two) valid actors.
  av = av.at[0, 1].set(True)
  traj = traj.at[0, 1].set(0.0)
  tv = tv.at[0, 0, 1].set(False)
  _, terms = losses.forecast_loss(traj, target, tv, av, pm, ps, qm, qs, beta=0.1, huber_delta=1.0)
  np.testing.assert_allclose(terms["huber"], 0.125 / 2, rtol=1e-6)


def test_forecast_kl_weighted_by_beta_and_masked():
  traj, target, tv, av, pm, ps, qm, qs = _fc_inputs(b=1, n=2, t=2, d=1)
  qm = qm.at[0, 0, 0].set(1.0)
  qs = qs.at[0, 0, 0].set(2.0)
  # Padded actor with a zero sigma and NaN mean must not matter.
  qs = qs.at[0, 1, 0].set(0.0)
  qm = qm.at[0, 1, 0].set(jnp.nan)
  av = av.at[0, 1].set(False)
  loss, terms = losses.forecast_loss(traj, target, tv, av, pm, ps, qm, qs, beta=0.5,
                                     huber_delta=1.0)
  np.testing.assert_allclose(terms["kl"], 2 - math.log(2), rtol=1e-6)
  np.testing.assert_allclose(loss, 0.5 * (2 - math.log(2)), rtol=1e-6)


def test_balanced_kl_weights_each_side_on_its_own():
  """prior_kl_weight >= 0: same KL value; q's gradient scaled by beta, p's by the weight."""
  traj, target, tv, av, pm, ps, qm, qs = _fc_inputs(b=1, n=2, t=2, d=3)
  qm = qm.at[0, 0].set(jnp.array([1.0, -0.5, 0.2]))
  qs = qs.at[0, 0].set(jnp.array([0.5, 2.0, 1.5]))
  pm = pm.at[0, 1].set(jnp.array([0.3, 0.1, -1.0]))

  def f(qm, pm, beta, w):
    return losses.forecast_loss(traj, target, tv, av, pm, ps, qm, qs, beta=beta,
                                huber_delta=1.0, prior_kl_weight=w)

  (l_plain, t_plain), (gq1, gp1) = jax.value_and_grad(
      lambda qm, pm: f(qm, pm, 1.0, -1.0), argnums=(0, 1), has_aux=True)(qm, pm)
  (l_bal, t_bal), (gq, gp) = jax.value_and_grad(
      lambda qm, pm: f(qm, pm, 0.05, 2.0), argnums=(0, 1), has_aux=True)(qm, pm)
  np.testing.assert_allclose(t_bal["kl"], t_plain["kl"], rtol=1e-6)
  np.testing.assert_allclose(l_bal, (0.05 + 2.0) * t_plain["kl"], rtol=1e-6)
  np.testing.assert_allclose(gq, 0.05 * gq1, rtol=1e-5, atol=1e-8)
  np.testing.assert_allclose(gp, 2.0 * gp1, rtol=1e-5, atol=1e-8)
  assert np.abs(np.asarray(gp1)).max() > 0 and np.abs(np.asarray(gq1)).max() > 0
  # A negative weight is the plain KL, bit for bit.
  l_neg, _ = f(qm, pm, 0.05, -1.0)
  l_ref, _ = losses.forecast_loss(traj, target, tv, av, pm, ps, qm, qs, beta=0.05,
                                  huber_delta=1.0)
  assert float(l_neg) == float(l_ref)


def test_padding_never_reaches_gradients_and_zero_actors_is_finite():
  traj, target, tv, av, pm, ps, qm, qs = _fc_inputs(b=1, n=2, t=2)
  target = target.at[0, 1].set(jnp.nan)
  ps = ps.at[0, 1].set(0.0)

  def f(traj, qs, av):
    return losses.forecast_loss(traj, target, tv, av, pm, ps, qm, qs, beta=1.0, huber_delta=1.0)[0]

  av1 = av.at[0, 1].set(False)
  l, (g_traj, g_qs) = jax.value_and_grad(f, argnums=(0, 1))(traj, qs, av1)
  assert np.isfinite(l)
  assert np.all(np.isfinite(g_traj)) and np.all(np.isfinite(g_qs))
  assert np.all(np.asarray(g_traj[0, 1]) == 0)
  l0, (g0, _) = jax.value_and_grad(f, argnums=(0, 1))(traj, qs, jnp.zeros_like(av))
  assert float(l0) == 0.0 and np.all(np.asarray(g0) == 0)


# ----------------------------------------------------------------------------- detection
def _det_case(positives, m=40, seed=0):
  rng = np.random.default_rng(seed)
  logits = jnp.asarray(rng.normal(size=(1, m, 1)), jnp.float32)
  box = jnp.asarray(rng.normal(size=(1, m, 1, 6)), jnp.float32)
  pos = np.zeros((1, m, 1), bool)
  pos[0, positives, 0] = True
  return logits, box, jnp.asarray(pos, jnp.float32), jnp.zeros((1, m, 1, 6)), jnp.asarray(pos)


def test_hard_negative_count_and_hardest_selected():
  logits, box, cls_t, box_t, pos = _det_case([3, 7])
  score = jnp.asarray(np.random.default_rng(1).normal(size=(1, 40)))
  neg = ~pos.reshape(1, -1)
  sel = losses.hard_negative_mask(score, neg, jnp.array([6]))
  assert int(sel.sum()) == 6 and not bool((sel & ~neg).any())
  s = np.array(score[0])
  s[~np.asarray(neg[0])] = -np.inf
  np.testing.assert_array_equal(np.sort(np.argsort(-s)[:6]), np.flatnonzero(np.asarray(sel[0])))

  _, terms = losses.detection_loss(logits, box, cls_t, box_t, pos, alpha=0.1, neg_ratio=3,
                                   min_negatives=2)
  assert float(terms["num_positives"]) == 2 and float(terms["num_negatives"]) == 6
  # No positives -> the minimum count; more than available -> all negatives.
  logits, box, cls_t, box_t, pos = _det_case([])
  _, terms = losses.detection_loss(logits, box, cls_t, box_t, pos, alpha=0.1, min_negatives=5)
  assert float(terms["num_negatives"]) == 5
  _, terms = losses.detection_loss(logits, box, cls_t, box_t, pos, alpha=0.1, min_negatives=500)
  assert float(terms["num_negatives"]) == 40


def test_ignored_cells_never_enter_the_loss_or_the_mining():
  """Ignored cells with the largest losses: the loss equals the one of the same batch with
  those cells removed, and they are never mined as negatives."""
  rng = np.random.default_rng(3)
  m = 30
  logits = jnp.asarray(rng.normal(size=(1, m, 1)), jnp.float32)
  pos = np.zeros((1, m, 1), bool)
  pos[0, [2, 5]] = True
  ign = np.zeros((1, m, 1), bool)
  ign[0, [7, 8, 9]] = True
  logits = logits.at[0, [7, 8, 9], 0].set(8.0)   # the hardest "negatives" by far
  box = jnp.asarray(rng.normal(size=(1, m, 1, 6)), jnp.float32)
  box_t = jnp.zeros((1, m, 1, 6))
  args = dict(alpha=0.5, neg_ratio=2, min_negatives=4)
  loss, terms = losses.detection_loss(logits, box, jnp.asarray(pos, jnp.float32), box_t,
                                      jnp.asarray(pos), jnp.asarray(ign), **args)
  keep = np.flatnonzero(~ign[0, :, 0])
  loss_r, terms_r = losses.detection_loss(
      logits[:, keep], box[:, keep], jnp.asarray(pos[:, keep], jnp.float32), box_t[:, keep],
      jnp.asarray(pos[:, keep]), **args)
  np.testing.assert_allclose(loss, loss_r, rtol=1e-6)
  assert float(terms["num_negatives"]) == float(terms_r["num_negatives"]) == 4
  # Without the mask those cells are mined and the loss grows.
  loss_u, _ = losses.detection_loss(logits, box, jnp.asarray(pos, jnp.float32), box_t,
                                    jnp.asarray(pos), **args)
  assert float(loss_u) > float(loss) + 1.0
  # Gradient: exactly zero at ignored cells.
  g = jax.grad(lambda l: losses.detection_loss(l, box, jnp.asarray(pos, jnp.float32), box_t,
                                               jnp.asarray(pos), jnp.asarray(ign), **args)[0])(
                                                   logits)
  assert float(jnp.abs(g[0, [7, 8, 9]]).max()) == 0.0


def test_focal_heatmap_loss_hand_computed_and_ignore():
  logits = jnp.array([[0.0, 1.0, -1.0, 2.0]])
  heat = jnp.array([[1.0, 0.5, 0.0, 0.2]])
  ignore = jnp.array([[False, False, False, True]])
  p = 1 / (1 + np.exp(-np.array([0.0, 1.0, -1.0])))
  want = ((1 - p[0]) ** 2 * np.log(2) + 0.5 ** 4 * p[1] ** 2 * -np.log(1 - p[1])
          + p[2] ** 2 * -np.log(1 - p[2]))
  loss, peaks = losses.focal_heatmap_loss(logits, heat, ignore)
  np.testing.assert_allclose(loss, want, rtol=1e-5)
  assert int(peaks) == 1
  # The ignored cell (a large logit at heat 0.2) changes nothing; without the mask it does.
  loss_u, _ = losses.focal_heatmap_loss(logits, heat)
  assert float(loss_u) > float(loss) + 0.1
  # Through detection_loss: same classification term, ignored gradient exactly zero.
  box = jnp.zeros((1, 4, 6))
  pos = jnp.array([[True, False, False, False]])
  _, terms = losses.detection_loss(logits, box, heat, box, pos, ignore, alpha=1.0,
                                   cls_loss="focal")
  np.testing.assert_allclose(terms["det_cls"], want, rtol=1e-5)
  g = jax.grad(lambda l: losses.detection_loss(l, box, heat, box, pos, ignore, alpha=1.0,
                                               cls_loss="focal")[0])(logits)
  assert float(g[0, 3]) == 0.0 and float(jnp.abs(g[0, :3]).min()) > 0
  with pytest.raises(ValueError, match="train.det_cls_loss"):
    losses.detection_loss(logits, box, heat, box, pos, alpha=1.0, cls_loss="hinge")


def test_detection_loss_hand_computed():
  # 4 cells: one positive (logit 0), negatives with logits -2, 1, 3; 1:1 ratio -> picks logit 3.
  logits = jnp.array([0.0, -2.0, 1.0, 3.0]).reshape(1, 4, 1)
  pos = jnp.array([True, False, False, False]).reshape(1, 4, 1)
  box = jnp.zeros((1, 4, 1, 6)).at[0, 0, 0, 0].set(2.0).at[0, 1, 0, :].set(100.0)
  box_t = jnp.zeros((1, 4, 1, 6))
  loss, terms = losses.detection_loss(logits, box, pos.astype(jnp.float32), box_t, pos,
                                      alpha=0.1, neg_ratio=1, min_negatives=0)
  cls = (math.log(2) + math.log1p(math.exp(3.0))) / 2
  np.testing.assert_allclose(terms["det_cls"], cls, rtol=1e-6)
  np.testing.assert_allclose(terms["det_reg"], 1.5, rtol=1e-6)  # only the positive's params
  np.testing.assert_allclose(loss, cls + 0.1 * 1.5, rtol=1e-6)


def test_total_loss_combination_and_jit():
  b, fx, fy, n, t, d = 2, 6, 5, 3, 4, 2
  k = jax.random.split(jax.random.PRNGKey(0), 6)
  outputs = {
      "det_logits": jax.random.normal(k[0], (b, fx, fy)),
      "det_box_params": jax.random.normal(k[1], (b, fx, fy, 6)),
      "traj": jax.random.normal(k[2], (b, n, t, 2)),
      "target": jax.random.normal(k[3], (b, n, t, 2)),
      "target_valid": jnp.ones((b, n, t), bool),
      "actor_valid": jnp.array([[True, True, False], [False, False, False]]),
      "prior_mu": jnp.zeros((b, n, d)), "prior_sigma": jnp.ones((b, n, d)),
      "post_mu": jax.random.normal(k[4], (b, n, d)), "post_sigma": jnp.ones((b, n, d)) * 0.5,
      "prior_traj": jax.random.normal(k[2], (b, 2, n, t, 2)) * 3.0,
      "prior_valid": jnp.array([[True, True, False], [False, False, False]]),
  }
  pos = jax.random.uniform(k[5], (b, fx, fy)) > 0.8
  args = (outputs, pos.astype(jnp.float32), jnp.zeros((b, fx, fy, 6)), pos)
  cfg = default_config.get_config().train
  loss, terms = losses.ilvm_loss_from_config(*args, beta=0.05, train_config=cfg)
  np.testing.assert_allclose(terms["forecast"], terms["huber"] + 0.05 * terms["kl"], rtol=1e-6)
  reg = terms["det_reg"] + cfg.det_iou_weight * terms.get("det_iou", 0.0)
  np.testing.assert_allclose(terms["det"], terms["det_cls"] + cfg.alpha * reg, rtol=1e-6)
  assert cfg.prior_min_weight > 0 and float(terms["prior_min"]) > 0
  np.testing.assert_allclose(terms["prior_min"], sample_losses.prior_best_of_k_loss(
      outputs["prior_traj"], outputs["target"], outputs["target_valid"],
      outputs["prior_valid"], huber_delta=cfg.huber_delta), rtol=1e-6)
  fc = terms["forecast"] + cfg.prior_min_weight * terms["prior_min"]
  np.testing.assert_allclose(loss, terms["det"] + cfg.lam * fc, rtol=1e-6)
  jl, _ = jax.jit(lambda *a: losses.ilvm_loss_from_config(*a, beta=0.05, train_config=cfg))(*args)
  np.testing.assert_allclose(jl, loss, rtol=1e-5)


# ----------------------------------------------------------------------------- schedules
def test_cyclic_beta_boundaries():
  f = lambda s: float(schedules.cyclic_beta(s, beta_max=0.05, cycle_steps=10_000,
                                            warmup_steps=40_000))
  assert f(0) == 0.0
  np.testing.assert_allclose(f(2_500), 0.025, rtol=1e-6)
  np.testing.assert_allclose(f(5_000), 0.05, rtol=1e-6)
  np.testing.assert_allclose(f(9_999), 0.05, rtol=1e-6)
  assert f(10_000) == 0.0 and f(30_000) == 0.0  # start of cycles 2 and 4
  np.testing.assert_allclose(f(39_999), 0.05, rtol=1e-6)
  np.testing.assert_allclose(f(40_000), 0.05, rtol=1e-6)  # warm-up over: constant
  np.testing.assert_allclose(f(50_000), 0.05, rtol=1e-6)
  np.testing.assert_allclose(f(1_000_000), 0.05, rtol=1e-6)
  # Monotone within a cycle, vectorised over steps, jittable.
  steps = jnp.arange(0, 10_000, 100)
  b = jax.jit(lambda s: schedules.cyclic_beta(s, beta_max=1.0, cycle_steps=10_000,
                                              warmup_steps=40_000, ramp_fraction=0.25))(steps)
  assert b.shape == steps.shape and np.all(np.diff(np.asarray(b)) >= 0)
  np.testing.assert_allclose(b[25], 1.0)  # step 2500 = end of a 25% ramp
  np.testing.assert_allclose(b[10], 0.4, rtol=1e-6)


def test_beta_schedule_from_config():
  t = default_config.get_config().train
  t.beta, t.beta_cycle_steps, t.beta_warmup_steps = 0.2, 4, 8
  sched = schedules.make_beta_schedule(t)
  np.testing.assert_allclose([float(sched(s)) for s in range(10)],
                             [0, 0.1, 0.2, 0.2, 0, 0.1, 0.2, 0.2, 0.2, 0.2], rtol=1e-6)
  t.beta_warmup_steps = 0
  assert float(schedules.make_beta_schedule(t)(0)) == pytest.approx(0.2)
  t.beta_warmup_steps, t.beta_cycle_steps = 8, 0
  with pytest.raises(ValueError, match="train.beta_cycle_steps"):
    schedules.make_beta_schedule(t)


def test_warmup_cosine_lr_values():
  kw = dict(peak=1e-3, warmup_steps=10, decay_steps=110, final_fraction=0.1)
  lr = lambda s: float(schedules.warmup_cosine_lr(s, **kw))
  assert lr(0) == pytest.approx(1e-4)            # peak / warmup at step 0
  assert lr(9) == pytest.approx(1e-3)            # end of warmup
  assert lr(10) == pytest.approx(1e-3)           # start of the cosine
  assert lr(60) == pytest.approx(1e-3 * (0.1 + 0.9 * 0.5), rel=1e-5)   # halfway
  assert lr(110) == pytest.approx(1e-4) and lr(10_000) == pytest.approx(1e-4)
  steps = np.arange(10, 111)
  vals = np.asarray(schedules.warmup_cosine_lr(steps, **kw))
  assert np.all(np.diff(vals) <= 1e-12)           # monotone decay
  # Jitted == eager, and decay_steps = 0 is the constant rate.
  assert float(jax.jit(lambda s: schedules.warmup_cosine_lr(s, **kw))(60)) == pytest.approx(lr(60))
  assert float(schedules.warmup_cosine_lr(500, peak=2e-3, warmup_steps=0, decay_steps=0)) == (
      pytest.approx(2e-3, rel=1e-7))


def test_lr_schedule_from_config_and_bad_keys():
  t = default_config.get_config().train
  t.num_steps, t.lr_warmup_steps, t.lr_decay_steps = 200, 20, -1
  sched = schedules.make_lr_schedule(t)
  assert float(sched(200)) == pytest.approx(t.learning_rate * t.lr_final_fraction)
  t.lr_decay_steps = 10
  with pytest.raises(ValueError, match="train.lr_decay_steps"):
    schedules.make_lr_schedule(t)
  t.lr_decay_steps, t.lr_warmup_steps = 0, -1
  with pytest.raises(ValueError, match="train.lr_warmup_steps"):
    schedules.make_lr_schedule(t)
  t.lr_warmup_steps, t.lr_final_fraction = 0, 1.5
  with pytest.raises(ValueError, match="train.lr_final_fraction"):
    schedules.make_lr_schedule(t)


def test_velocity_loss_hand_computed_and_masked():
  v = jnp.array([[[1.0, 0.0], [3.0, 0.5], [np.nan, np.inf]]])
  t = jnp.array([[[1.5, 0.0], [0.0, 0.0], [0.0, 0.0]]])
  valid = jnp.array([[True, True, False]])
  # actor 0: 0.5 * 0.5^2 = 0.125; actor 1: (3 - 0.5) + 0.5 * 0.5^2 = 2.625; mean over 2.
  got = float(losses.velocity_loss(v, t, valid))
  assert got == pytest.approx((0.125 + 2.625) / 2)
  g = jax.grad(lambda x: losses.velocity_loss(x, t, valid))(v)
  assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.abs(g[0, 2]).sum()) == 0.0
  assert float(losses.velocity_loss(v, t, jnp.zeros_like(valid))) == 0.0


@pytest.mark.parametrize("key, value", [("graph_distractor_offset_m", -1.5),
                                        ("graph_drop_prob", -0.1),
                                        ("graph_distractor_prob", 2.0),
                                        ("pose_noise_xy_m", -1.0), ("pose_noise_yaw_deg", -2.0),
                                        ("motion_roi_size", -3), ("graph_drop_prob", 1.01),
                                        ("pose_noise_yaw_deg", float("nan"))])
def test_model_noise_keys_are_validated(key, value):
  from ilvm_jax import train_lib
  c = default_config.get_config()
  train_lib.validate_train_config(c)           # the defaults are valid
  c.model[key] = value
  with pytest.raises(ValueError, match=f"model.{key}"):
    train_lib.validate_train_config(c)


def test_motion_corr_needs_the_motion_stream():
  from ilvm_jax import train_lib
  c = default_config.get_config()
  c.model.motion_corr, c.model.motion_roi_size = True, 0
  with pytest.raises(ValueError, match="model.motion_corr"):
    train_lib.validate_train_config(c)


@pytest.mark.parametrize("p", [-0.1, 1.5])
def test_decoder_base_teacher_prob_is_a_probability(p):
  from ilvm_jax import train_lib
  c = default_config.get_config()
  c.model.decoder_base_teacher_prob = p
  with pytest.raises(ValueError, match="model.decoder_base_teacher_prob"):
    train_lib.validate_train_config(c)


def test_box_iou_loss_on_gathered_cells_equals_every_cell():
  """max_cells gathers the masked cells: the same loss and gradient as on every cell while
  they fit; beyond it only the first max_cells masked cells count."""
  rng = np.random.default_rng(5)
  tgt = jnp.asarray(np.c_[rng.normal(size=(2, 50, 2)).reshape(-1, 2) * 0.3,
                          np.full((100, 1), np.log(4.5)), np.full((100, 1), np.log(1.9)),
                          np.ones((100, 1)), np.zeros((100, 1))].reshape(2, 50, 6), jnp.float32)
  pred = tgt + jnp.asarray(rng.normal(size=(2, 50, 6)) * 0.1, jnp.float32)
  mask = jnp.asarray(rng.random((2, 50)) < 0.2)
  n = int(mask.sum())
  vg = jax.jit(jax.value_and_grad(
      lambda p, m, k: losses.box_iou_loss(p, tgt, m, 1.0, max_cells=k)), static_argnums=2)
  v0, g0 = vg(pred, mask, 0)
  v1, g1 = vg(pred, mask, n + 3)
  np.testing.assert_allclose(v1, v0, rtol=1e-6)
  np.testing.assert_allclose(g1, g0, atol=1e-6)
  first = np.flatnonzero(np.asarray(mask).reshape(-1))[:4]
  only = np.zeros(100, bool)
  only[first] = True
  np.testing.assert_allclose(vg(pred, mask, 4)[0], vg(pred, jnp.asarray(only.reshape(2, 50)), 0)[0],
                             rtol=1e-6)


def test_box_iou_loss_values_and_finite_gradients():
  """1 - rotated IoU of the decoded boxes: 0 for a perfect box, 0.4 for a 4 x 2 m box 1 m
  too far forward (IoU 6 / 10); padding (NaN) and a (cos, sin) of (0, 0) leave it finite."""
  iou_loss = jax.jit(losses.box_iou_loss, static_argnames="cell_m")
  tgt = jnp.asarray([[0.0, 0.0, np.log(4.0), np.log(2.0), 1.0, 0.0]] * 3, jnp.float32)
  pred = tgt.at[1, 0].set(0.5)                      # 0.5 cells of 2 m: 1 m along the box
  pred = pred.at[2].set(jnp.nan)
  mask = jnp.asarray([True, True, False])
  val = iou_loss(pred, tgt, mask, cell_m=2.0)
  np.testing.assert_allclose(float(val), 0.4 / 2, atol=1e-5)    # mean of 0 and 0.4
  np.testing.assert_allclose(float(iou_loss(pred[:1], tgt[:1], mask[:1], cell_m=2.0)), 0.0,
                             atol=1e-5)
  g = jax.jit(jax.grad(lambda p: losses.box_iou_loss(p, tgt, mask, 2.0)))(pred.at[0, 4:].set(0.0))
  assert np.isfinite(np.asarray(g)).all() and np.all(np.asarray(g)[2] == 0)
  assert float(iou_loss(pred, tgt, jnp.zeros(3, bool), cell_m=2.0)) == 0.0
  # In the detection loss: the term appears, weighted, only when asked for.
  logits = jnp.zeros((1, 3, 1))
  box, box_t = pred[None, :, None, :], tgt[None, :, None, :]
  pos = mask[None, :, None]
  loss = jax.jit(functools.partial(losses.detection_loss, alpha=1.0, cls_loss="focal"),
                 static_argnames=("iou_weight", "cell_m"))
  base, t0 = loss(logits, jnp.nan_to_num(box), pos.astype(jnp.float32), box_t, pos)
  with_iou, t1 = loss(logits, jnp.nan_to_num(box), pos.astype(jnp.float32), box_t, pos,
                      iou_weight=2.0, cell_m=2.0)
  assert "det_iou" not in t0
  np.testing.assert_allclose(float(with_iou - base), 2.0 * float(t1["det_iou"]), rtol=1e-5)
  np.testing.assert_allclose(float(t1["det_iou"]), 0.2, atol=1e-5)
