"""Training-time noise on the forecasting graph (ilvm_jax.augment) and how the train step
applies it: pure in its key, outside the model's rng streams, off in validation.

Reuses the small model and random scene of tests/test_ilvm.py (a 32 m x 16 m grid).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_ilvm import CFG, MODEL, SCENE, VALID, VARS, _config

from ilvm_jax import augment, train_lib
from ilvm_jax.model import detection, ilvm

CLEAN = ilvm.labelled_graph(SCENE.actors, int(CFG.data.min_points))


def _noisy_config(**overrides):
  c = _config()
  for k, v in overrides.items():
    c.model[k] = v
  return c


def _graph(key, config):
  return augment.training_graph(key, CLEAN, config.model, config.data)


def test_labelled_graph_is_the_visible_actors_with_sanitised_padding():
  np.testing.assert_array_equal(np.asarray(CLEAN.valid), VALID)
  np.testing.assert_array_equal(np.asarray(CLEAN.loss_valid), VALID)
  assert float(jnp.abs(CLEAN.xy_m[~VALID]).sum()) == 0.0
  assert float(jnp.abs(CLEAN.yaw_rad[~VALID]).sum()) == 0.0


def test_training_graph_is_a_pure_function_of_its_key():
  """Same key: the same graph, jitted or not; another key: another graph; noise off: the
  clean graph itself."""
  c = _noisy_config(pose_noise_xy_m=0.5, pose_noise_yaw_deg=10.0, graph_drop_prob=0.3,
                    graph_distractor_prob=1.0)
  k = jax.random.PRNGKey(3)
  eager = _graph(k, c)
  jitted = jax.jit(lambda key: _graph(key, c))(k)
  for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
  other = _graph(jax.random.PRNGKey(4), c)
  assert not np.allclose(np.asarray(other.xy_m), np.asarray(eager.xy_m))
  same = _graph(k, CFG)
  for a, b in zip(jax.tree.leaves(same), jax.tree.leaves(CLEAN)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_pose_noise_wraps_headings_and_leaves_padding():
  xy, yaw = augment.perturb_poses(jax.random.PRNGKey(0), CLEAN.xy_m, CLEAN.yaw_rad + 3.0,
                                  CLEAN.valid, xy_std_m=1.0, yaw_std_deg=90.0)
  y = np.asarray(yaw)[VALID]
  assert np.all(y > -np.pi - 1e-6) and np.all(y <= np.pi + 1e-6)
  np.testing.assert_array_equal(np.asarray(xy)[~VALID], 0.0)
  np.testing.assert_allclose(np.asarray(yaw)[~VALID], 3.0)


def test_pose_noise_targets_are_the_same_future_in_the_noisy_frame():
  """With centre and heading noise the target is the unchanged ground-truth future expressed
  in the perturbed frame: it differs from the clean target, distances along it do not."""
  c = _noisy_config(pose_noise_xy_m=0.5, pose_noise_yaw_deg=10.0)
  rng = {"latent": jax.random.PRNGKey(4)}
  out = MODEL.apply(VARS, SCENE, _graph(jax.random.PRNGKey(4), c), rngs=rng)
  base = MODEL.apply(VARS, SCENE, rngs=rng)
  tv = np.asarray(out["target_valid"])
  assert not np.allclose(np.asarray(out["target"])[tv], np.asarray(base["target"])[tv], atol=1e-2)
  # Distances between waypoints of one actor are frame-invariant.
  d = lambda t: np.linalg.norm(np.diff(np.asarray(t), axis=-2), axis=-1)
  both = tv[..., 1:] & tv[..., :-1]
  np.testing.assert_allclose(d(out["target"])[both], d(base["target"])[both], atol=1e-3)


def test_actor_set_noise_adds_distractors_outside_every_loss():
  """graph_distractor_prob / graph_drop_prob: distractors fill padded slots of the graph but
  carry no target, KL or velocity mask; dropped actors leave the losses; labelled actors
  that stay keep exactly their targets (the poses are not perturbed here)."""
  c = _noisy_config(graph_distractor_prob=1.0, graph_drop_prob=0.3)
  base = MODEL.apply(VARS, SCENE, rngs={"latent": jax.random.PRNGKey(5)})
  seen_distractor = seen_drop = False
  for seed in range(6):
    graph = _graph(jax.random.PRNGKey(seed), c)
    out = MODEL.apply(VARS, SCENE, graph, rngs={"latent": jax.random.PRNGKey(seed)})
    av = np.asarray(out["actor_valid"])
    assert not (av & ~VALID).any()                       # losses only on labelled actors
    assert not np.asarray(out["target_valid"])[~av].any()
    assert not np.asarray(out["velocity_valid"])[~av].any()
    seen_drop |= bool((VALID & ~av).any())
    # Distractors are pooled: a padded slot with non-zero prior statistics is in the graph.
    mu = np.asarray(out["prior_mu"])
    seen_distractor |= bool(np.abs(mu[~VALID]).sum() > 0)
    tv = np.asarray(out["target_valid"])
    np.testing.assert_allclose(np.asarray(out["target"])[tv], np.asarray(base["target"])[tv],
                               atol=1e-5)
  assert seen_distractor and seen_drop
  np.testing.assert_array_equal(np.asarray(base["prior_mu"])[~VALID], 0.0)


def test_noise_does_not_move_the_posterior_sample_key(monkeypatch):
  """The train step draws the noise from its own folded key: the posterior sample gets the
  same key with the noise on and off (so switching an augmentation does not change z)."""
  seen = []
  real = ilvm.sample_diag_gaussian
  monkeypatch.setattr(ilvm, "sample_diag_gaussian",
                      lambda key, mu, sigma: seen.append(jax.random.key_data(key)) or
                      real(key, mu, sigma))
  noisy = _noisy_config(pose_noise_xy_m=0.5, pose_noise_yaw_deg=10.0, graph_drop_prob=0.3,
                        graph_distractor_prob=1.0)
  key = jax.random.PRNGKey(11)
  per_run = []
  for c in (CFG, noisy):
    seen.clear()
    train_lib.compute_loss(VARS["params"], SCENE, key, model=MODEL, config=c, beta=1.0)
    per_run.append([np.asarray(k) for k in seen])
  # the posterior sample, then the prior samples of the best-of-K term (on by default)
  assert len(per_run[0]) == len(per_run[1]) == 2
  for a, b in zip(*per_run):
    np.testing.assert_array_equal(a, b)


def test_validation_scores_the_clean_graph():
  """noise=False (the eval step): a noisy config gives exactly the clean config's terms;
  noise=True gives others."""
  noisy = _noisy_config(pose_noise_xy_m=0.5, pose_noise_yaw_deg=10.0, graph_drop_prob=0.5,
                        graph_distractor_prob=1.0)
  key = jax.random.PRNGKey(7)
  terms = lambda c, noise: train_lib.compute_loss(VARS["params"], SCENE, key, model=MODEL,
                                                  config=c, beta=1.0, noise=noise)[1]
  clean, off, on = terms(CFG, True), terms(noisy, False), terms(noisy, True)
  for k in clean:
    np.testing.assert_allclose(np.asarray(off[k]), np.asarray(clean[k]), rtol=1e-6, err_msg=k)
  assert not np.isclose(float(on["forecast"]), float(clean["forecast"]))


@pytest.mark.parametrize("key,value", [("graph_drop_prob", 1.5), ("graph_distractor_prob", True),
                                       ("scene_mirror_prob", -0.1),
                                       ("pose_noise_xy_m", -1.0),
                                       ("graph_distractor_offset_m", -2.0),
                                       ("pose_noise_yaw_deg", float("inf"))])
def test_bad_training_noise_config_names_the_key(key, value):
  m = CFG.model.to_dict()  # a plain dict: a ConfigDict would refuse another type itself
  augment.validate_config(m)
  m[key] = value
  with pytest.raises(ValueError, match=f"config key 'model.{key}'"):
    augment.validate_config(m)


def _leaves(scene):
  return [np.asarray(a) for a in jax.tree_util.tree_leaves(scene)]


def test_mirror_scene_is_an_involution_and_mirrors_the_detection_targets():
  """Mirroring twice is the identity; the mirrored scene's detection targets are the
  original's mirrored (cells reversed along y, the y offset and sin(yaw) negated), so the
  rasters and the poses are mirrored about the same axis."""
  m = augment.mirror_scene(SCENE)
  for a, b in zip(_leaves(augment.mirror_scene(m)), _leaves(SCENE)):
    np.testing.assert_array_equal(a, b)
  np.testing.assert_array_equal(np.asarray(m.actors.xy_m[..., 1]),
                                -np.asarray(SCENE.actors.xy_m[..., 1]))
  grid = train_lib.detection_grid(CFG)
  heat, box, pos, ign = detection.detection_targets(SCENE.actors, grid)
  heat_m, box_m, pos_m, ign_m = detection.detection_targets(m.actors, grid)
  np.testing.assert_array_equal(np.asarray(pos_m)[:, :, ::-1], np.asarray(pos))
  np.testing.assert_array_equal(np.asarray(ign_m)[:, :, ::-1], np.asarray(ign))
  np.testing.assert_allclose(np.asarray(heat_m)[:, :, ::-1], np.asarray(heat), atol=1e-6)
  sign = np.array([1, -1, 1, 1, 1, -1], np.float32)
  np.testing.assert_allclose(np.asarray(box_m)[:, :, ::-1] * sign, np.asarray(box), atol=1e-5)
  assert np.asarray(pos).any()


def test_mirror_batch_flips_whole_scenes_by_its_key():
  """prob 0: the scene itself; prob 1: every scene mirrored; in between each scene of the
  batch either as it is or mirrored, the same for the same key."""
  key = jax.random.PRNGKey(3)
  full = augment.mirror_scene(SCENE)
  for a, b in zip(_leaves(augment.mirror_batch(key, SCENE, 0.0)), _leaves(SCENE)):
    np.testing.assert_array_equal(a, b)
  for a, b in zip(_leaves(augment.mirror_batch(key, SCENE, 1.0)), _leaves(full)):
    np.testing.assert_array_equal(a, b)
  seen = set()
  for k in range(8):
    half = augment.mirror_batch(jax.random.PRNGKey(k), SCENE, 0.5)
    flips = []
    for i in range(SCENE.lidar.shape[0]):
      same = all(np.array_equal(a[i], b[i]) for a, b in zip(_leaves(half), _leaves(SCENE)))
      mirrored = all(np.array_equal(a[i], b[i]) for a, b in zip(_leaves(half), _leaves(full)))
      assert same != mirrored
      flips.append(mirrored)
    seen.add(tuple(flips))
  assert len(seen) > 1
  again = augment.mirror_batch(jax.random.PRNGKey(0), SCENE, 0.5)
  for a, b in zip(_leaves(again), _leaves(augment.mirror_batch(jax.random.PRNGKey(0), SCENE, 0.5))):
    np.testing.assert_array_equal(a, b)


def test_the_train_step_mirrors_only_with_noise():
  """compute_loss with scene_mirror_prob 1 is the loss of the mirrored scene, and validation
  (noise=False) the clean one."""
  c = _noisy_config(scene_mirror_prob=1.0)
  key = jax.random.PRNGKey(5)
  terms = lambda cfg, scene, noise: train_lib.compute_loss(
      VARS["params"], scene, key, model=MODEL, config=cfg, beta=1.0, noise=noise)[1]
  on, want = terms(c, SCENE, True), terms(CFG, augment.mirror_scene(SCENE), True)
  off, clean = terms(c, SCENE, False), terms(CFG, SCENE, False)
  for k in want:
    np.testing.assert_allclose(np.asarray(on[k]), np.asarray(want[k]), rtol=1e-5, err_msg=k)
    np.testing.assert_allclose(np.asarray(off[k]), np.asarray(clean[k]), rtol=1e-6, err_msg=k)
  assert not np.isclose(float(on["det"]), float(clean["det"]))
