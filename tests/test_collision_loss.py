"""The scene-collision loss (sample_losses.scene_collision_loss, train.collision_weight)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import default as default_config
from ilvm_jax import losses, sample_losses, train_lib

T = 4


def _scene():
  """Actor 0 at the origin drives +x at 2 m per step into actor 1, standing 8 m ahead;
  actor 2 stands 30 m to the side. 4.5 x 1.8 m boxes heading +x; in the labelled future
  all three stand still (apart)."""
  xy = np.array([[0.0, 0.0], [8.0, 0.0], [0.0, 30.0]], np.float32)
  traj = np.repeat(xy[:, None], T, 1)
  traj[0, :, 0] = 2.0 * np.arange(1, T + 1)
  gt = np.repeat(xy[:, None], T, 1)
  n = len(xy)
  return dict(traj=traj[None], xy=xy[None], yaw=np.zeros((1, n), np.float32),
              length=np.full((1, n), 4.5, np.float32), width=np.full((1, n), 1.8, np.float32),
              valid=np.ones((1, n), bool), gt=gt[None], gt_yaw=np.zeros((1, n, T), np.float32),
              gt_valid=np.ones((1, n, T), bool))


def _loss(s, traj=None):
  return sample_losses.scene_collision_loss(s["traj"] if traj is None else traj, s["xy"], s["yaw"],
                                     s["length"], s["width"], s["valid"], s["gt"], s["gt_yaw"],
                                     s["gt_valid"])


def test_hand_computed_overlap_and_its_gradient():
  s = _scene()
  # Centre gaps to actor 1 at steps 0..3: 6, 4, 2, 0 m. Overlap depth (the separating
  # axis's): 0, 0.5 (along), 1.8 (across: min(2.5, 1.8)), 1.8; both actors of the pair count,
  # over 3 actors.
  assert float(_loss(s)) == pytest.approx(2 * (0.5 + 1.8 + 1.8) / 3, abs=1e-5)
  g = np.asarray(jax.grad(lambda tr: _loss(s, tr))(jnp.asarray(s["traj"])))
  assert g[0, 0, 1, 0] > 0 and g[0, 1, 1, 0] < 0     # push the follower back, the leader on
  assert np.all(g[0, :, 0] == 0) and np.all(g[0, 2] == 0)   # no overlap, no gradient


def test_pairs_the_ground_truth_overlaps_are_not_penalised():
  s = _scene()
  s["gt"] = s["traj"].copy()       # the labelled future collides the same way
  assert float(_loss(s)) == 0.0
  s = _scene()
  s["gt_valid"][0, 1, 1:] = False  # the leader's future unknown after step 0
  assert float(_loss(s)) == 0.0


def test_padding_with_garbage_changes_nothing_and_gradients_stay_finite():
  s = _scene()
  p = {k: np.concatenate([v, v[:, :1]], 1) for k, v in s.items()}
  p["valid"][0, -1] = False
  for k in ("traj", "xy", "gt"):
    p[k][0, -1] = np.nan
  p["length"][0, -1] = np.inf
  assert float(_loss(p)) == pytest.approx(float(_loss(s)), abs=1e-6)
  g = jax.grad(lambda tr: _loss(p, tr))(jnp.asarray(p["traj"]))
  assert np.all(np.isfinite(np.asarray(g)))
  none = dict(s, valid=np.zeros_like(s["valid"]))
  assert float(_loss(none)) == 0.0


def test_actor_permutation_and_se2_invariance_and_jit():
  s = _scene()
  ref = float(_loss(s))
  perm = np.array([2, 0, 1])
  assert float(_loss({k: v[:, perm] for k, v in s.items()})) == pytest.approx(ref, abs=1e-6)
  th, shift = 0.7, np.array([12.0, -5.0], np.float32)
  rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]], np.float32)
  moved = dict(s, traj=s["traj"] @ rot.T + shift, xy=s["xy"] @ rot.T + shift,
               gt=s["gt"] @ rot.T + shift, yaw=s["yaw"] + th, gt_yaw=s["gt_yaw"] + th)
  assert float(_loss(moved)) == pytest.approx(ref, abs=1e-4)
  jitted = jax.jit(sample_losses.scene_collision_loss)(s["traj"], s["xy"], s["yaw"], s["length"],
                                                 s["width"], s["valid"], s["gt"], s["gt_yaw"],
                                                 s["gt_valid"])
  assert float(jitted) == pytest.approx(ref, abs=1e-6)


def test_config_key_is_validated_and_needs_the_prior_sample():
  c = default_config.get_config()
  assert c.train.collision_weight == 0.0
  c.train.collision_weight = -1.0
  with pytest.raises(ValueError, match="train.collision_weight"):
    train_lib.validate_train_config(c)
  with pytest.raises(ValueError, match="train.collision_weight"):
    losses.ilvm_loss({}, None, None, None, beta=0.0, alpha=1.0, lam=1.0, huber_delta=1.0,
                     collision_weight=1.0)


def prior_only_gradient(loss_of_outputs, scene, prior_samples, key):
  """(value, outputs, grads) of a loss on the model's prior samples, after checking that its
  gradient moves the prior and never the decoder (frozen for the prior samples)."""
  from tests.test_ilvm import CFG, MODEL, VARS, _finite
  from ilvm_jax.model import ilvm
  graph = ilvm.labelled_graph(scene.actors, int(CFG.data.min_points))

  def loss(params):
    out = MODEL.apply({"params": params}, scene, graph, prior_samples=prior_samples,
                      rngs={"latent": key})
    return loss_of_outputs(out), out

  (value, out), grads = jax.value_and_grad(loss, has_aux=True)(VARS["params"])
  assert float(value) > 0 and _finite(grads)
  plain = MODEL.apply(VARS, scene, graph, rngs={"latent": key})
  assert "prior_traj" not in plain   # without prior_samples: no extra decode
  np.testing.assert_array_equal(np.asarray(plain["traj"]), np.asarray(out["traj"]))
  norm = lambda name: sum(float(jnp.sum(g ** 2)) for g in jax.tree.leaves(grads[name]))
  assert norm("prior_net") > 0          # the loss moves the prior ...
  assert norm("decoder") == 0.0         # ... and never the decoder, frozen for the samples
  return value, out, grads


def test_model_decodes_a_prior_sample_and_the_loss_trains_the_prior_not_the_decoder():
  from tests.test_ilvm import CFG, MODEL, SCENE, VARS
  cfg = CFG.copy_and_resolve_references()
  cfg.train.collision_weight = 1.0
  key = jax.random.PRNGKey(3)
  # actor 1 of scene 0 placed 1 m from actor 0 (their labelled futures stay apart), so the
  # untrained model's short forecasts overlap
  xy = np.array(SCENE.actors.xy_m)
  xy[0, 1] = xy[0, 0] + 1.0
  scene = dataclasses.replace(SCENE, actors=dataclasses.replace(SCENE.actors, xy_m=xy))
  col = lambda out: sample_losses.scene_collision_loss(out["prior_traj_ego"], *out["collision_boxes"])
  _, out, _ = prior_only_gradient(col, scene, 1, key)
  assert out["prior_traj_ego"].shape == out["traj"].shape
  loss, terms = train_lib.compute_loss(VARS["params"], scene, key, model=MODEL,
                                       config=train_lib.step_config(cfg), beta=0.1,
                                       noise=False)
  assert float(terms["collision"]) > 0 and np.isfinite(float(loss))
