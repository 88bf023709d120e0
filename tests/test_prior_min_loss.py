"""The best-of-K prior-sample loss (sample_losses.prior_best_of_k_loss, train.prior_min_weight)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import default as default_config
from ilvm_jax import losses, sample_losses, train_lib


def _case(seed=0, b=2, k=3, n=4, t=5):
  rng = np.random.default_rng(seed)
  traj = rng.normal(0, 3, (b, k, n, t, 2)).astype(np.float32)
  target = rng.normal(0, 3, (b, n, t, 2)).astype(np.float32)
  target_valid = rng.random((b, n, t)) > 0.2
  actor_valid = np.ones((b, n), bool)
  actor_valid[1, -1] = False
  return traj, target, target_valid, actor_valid


def _reference(traj, target, target_valid, actor_valid, delta=1.0):
  d = np.abs(traj - target[:, None])
  hub = np.where(d < delta, 0.5 * d * d / delta, d - 0.5 * delta).sum(-1)   # (B, K, N, T)
  mask = (target_valid & actor_valid[..., None])[:, None]
  per_scene = np.where(mask, hub, 0.0).sum((-1, -2))
  return per_scene.min(-1).sum() / actor_valid.sum()


def test_matches_a_numpy_reference_and_jit():
  case = _case()
  ref = _reference(*case)
  got = sample_losses.prior_best_of_k_loss(*case, huber_delta=1.0)
  jitted = jax.jit(lambda *a: sample_losses.prior_best_of_k_loss(*a, huber_delta=1.0))(*case)
  assert float(got) == pytest.approx(ref, rel=1e-5)
  assert float(jitted) == pytest.approx(ref, rel=1e-5)


def test_zero_when_one_sample_is_the_truth_and_invariant_to_the_sample_order():
  traj, target, tv, av = _case(1)
  traj[:, 2] = target
  assert float(sample_losses.prior_best_of_k_loss(traj, target, tv, av, huber_delta=1.0)) == 0.0
  traj, target, tv, av = _case(2)
  perm = traj[:, ::-1]
  a = sample_losses.prior_best_of_k_loss(traj, target, tv, av, huber_delta=1.0)
  b = sample_losses.prior_best_of_k_loss(perm, target, tv, av, huber_delta=1.0)
  assert float(a) == pytest.approx(float(b), rel=1e-6)


def test_scene_level_min_not_actor_level():
  """Two actors, two samples, each sample right for one actor: the scene's best sample
  still misses one actor (an actor-level min would be 0)."""
  target = np.zeros((1, 2, 1, 2), np.float32)
  traj = np.zeros((1, 2, 2, 1, 2), np.float32)
  traj[0, 0, 1] = 3.0   # sample 0: actor 1 off by (3, 3)
  traj[0, 1, 0] = 3.0   # sample 1: actor 0 off by (3, 3)
  val = sample_losses.prior_best_of_k_loss(traj, target, np.ones((1, 2, 1), bool),
                                    np.ones((1, 2), bool), huber_delta=1.0)
  assert float(val) == pytest.approx(2 * 2.5 / 2)


def test_padding_cannot_reach_the_value_or_the_gradient():
  traj, target, tv, av = _case(3)
  f = lambda tr: sample_losses.prior_best_of_k_loss(tr, target_p, tv, av, huber_delta=1.0)
  target_p = target.copy()
  clean_v, clean_g = jax.value_and_grad(f)(jnp.asarray(traj))
  bad = traj.copy()
  bad[1, :, -1] = np.nan            # the padded actor
  target_p[1, -1] = np.nan
  v, g = jax.value_and_grad(f)(jnp.asarray(bad))
  assert float(v) == pytest.approx(float(clean_v), rel=1e-6)
  assert np.all(np.isfinite(np.asarray(g)))
  np.testing.assert_allclose(np.asarray(g)[:1], np.asarray(clean_g)[:1], rtol=1e-6)


def test_config_keys_are_validated_and_need_the_prior_samples():
  c = default_config.get_config()
  assert c.train.prior_min_weight == 1.0
  assert train_lib.prior_samples(c.train) == c.train.prior_min_samples == 6
  c.train.prior_min_weight = 0.0
  assert train_lib.prior_samples(c.train) == 0      # off: no extra decode
  c.train.collision_weight = 0.1
  assert train_lib.prior_samples(c.train) == 1      # the collision term's one sample
  for key, bad in (("prior_min_weight", -1.0), ("prior_min_samples", 0)):
    d = default_config.get_config()
    d.train[key] = bad
    with pytest.raises(ValueError, match=f"train.{key}"):
      train_lib.validate_train_config(d)
  with pytest.raises(ValueError, match="train.prior_min_weight"):
    losses.ilvm_loss({}, None, None, None, beta=0.0, alpha=1.0, lam=1.0, huber_delta=1.0,
                     prior_min_weight=1.0)


def test_model_decodes_k_prior_samples_and_the_loss_trains_the_prior_not_the_decoder():
  from tests.test_collision_loss import prior_only_gradient
  from tests.test_ilvm import CFG, MODEL, SCENE, VARS
  cfg = CFG.copy_and_resolve_references()
  cfg.train.prior_min_weight = 1.0
  cfg.train.prior_min_samples = 3
  key = jax.random.PRNGKey(4)
  pmin = lambda out: sample_losses.prior_best_of_k_loss(out["prior_traj"], out["target"],
                                                 out["target_valid"], out["prior_valid"],
                                                 huber_delta=1.0)
  _, out, _ = prior_only_gradient(pmin, SCENE, 3, key)
  b, n, t, _ = out["traj"].shape
  assert out["prior_traj"].shape == (b, 3, n, t, 2)
  samples = np.asarray(out["prior_traj"])
  assert not np.allclose(samples[:, 0], samples[:, 1])   # distinct draws
  loss, terms = train_lib.compute_loss(VARS["params"], SCENE, key, model=MODEL,
                                       config=train_lib.step_config(cfg), beta=0.1,
                                       noise=False)
  assert float(terms["prior_min"]) > 0 and np.isfinite(float(loss))


def test_decoder_grad_option_trains_the_decoder_and_leaves_every_other_gradient():
  """train.prior_sample_decoder_grad: the decoder's variables take the term's gradient; the
  prior's and every other module's gradient is the frozen decoder's (the decoder's feature
  input stays under stop_gradient)."""
  from tests.test_ilvm import CFG, MODEL, SCENE, VARS
  from ilvm_jax.model import ilvm
  graph = ilvm.labelled_graph(SCENE.actors, int(CFG.data.min_points))
  key = jax.random.PRNGKey(4)

  def grads(decoder_grad):
    def loss(params):
      out = MODEL.apply({"params": params}, SCENE, graph, prior_samples=3,
                        prior_decoder_grad=decoder_grad, rngs={"latent": key})
      return sample_losses.prior_best_of_k_loss(out["prior_traj"], out["target"],
                                                out["target_valid"], out["prior_valid"],
                                                huber_delta=1.0)
    return jax.grad(loss)(VARS["params"])

  frozen, trained = grads(False), grads(True)
  norm = lambda tree: sum(float(jnp.sum(g ** 2)) for g in jax.tree.leaves(tree))
  assert norm(frozen["decoder"]) == 0.0 and norm(trained["decoder"]) > 0.0
  assert norm(trained["prior_net"]) > 0.0
  for name in frozen:
    if name != "decoder":
      jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-8),
                   frozen[name], trained[name])


def test_slots_holding_every_actor_decode_what_the_full_padding_decodes():
  """The prior samples on fewer slots than the padding N: the same draws and, when every
  valid actor fits, the same waypoints (the SIM is padding invariant); with fewer slots than
  actors only the decoded ones are in prior_valid."""
  from tests.test_ilvm import CFG, MODEL, SCENE, VARS
  from ilvm_jax.model import ilvm
  graph = ilvm.labelled_graph(SCENE.actors, int(CFG.data.min_points))
  key = jax.random.PRNGKey(5)
  run = lambda slots: MODEL.apply(VARS, SCENE, graph, prior_samples=2, prior_slots=slots,
                                  rngs={"latent": key})
  full = run(0)
  count = int(np.max(np.sum(np.asarray(graph.valid), -1)))
  n = graph.valid.shape[-1]
  assert 1 < count < n
  fit = run(count)
  np.testing.assert_array_equal(np.asarray(fit["prior_valid"]), np.asarray(full["prior_valid"]))
  np.testing.assert_allclose(np.asarray(fit["prior_traj"]), np.asarray(full["prior_traj"]),
                             rtol=1e-5, atol=1e-5)
  few = run(1)
  kept = np.asarray(few["prior_valid"])
  assert np.all(kept.sum(-1) <= 1) and np.all(kept <= np.asarray(graph.loss_valid))
  traj = np.asarray(few["prior_traj"])                       # (B, K, N, T, 2)
  assert np.all(traj.transpose(0, 2, 1, 3, 4)[~kept] == 0)    # actors outside the slots
