"""The second-stage box refinement (ilvm_jax.model.refine, losses.box_refine_loss,
inference.perceive with model.box_refine)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ilvm_jax import inference, losses
from ilvm_jax.geometry.frames import wrap_angle
from ilvm_jax.model import ilvm, refine


def _boxes(seed, shape=(2, 6)):
  r = np.random.default_rng(seed)
  xy = r.uniform(-20, 20, shape + (2,)).astype(np.float32)
  yaw = r.uniform(-np.pi, np.pi, shape).astype(np.float32)
  return jnp.asarray(xy), jnp.asarray(yaw)


def test_applying_the_box_error_gives_the_true_box():
  xy, yaw = _boxes(0)
  txy, tyaw = _boxes(1)
  txy = xy + 0.5 * (txy - xy) / 20.0                      # within +-0.5 m
  tyaw = wrap_angle(yaw + 0.2 * jnp.sin(tyaw))             # within the clip
  local, dyaw = refine.box_error(xy, yaw, txy, tyaw)
  length, width = jnp.full(yaw.shape, 4.6), jnp.full(yaw.shape, 1.9)
  out = jnp.concatenate([local, dyaw[..., None], jnp.log(length)[..., None],
                         jnp.log(width)[..., None]], -1)
  nxy, nyaw, nl, nw = refine.apply_refinement(xy, yaw, 1.0 + 0 * length, 1.0 + 0 * width, out,
                                              size=True)
  np.testing.assert_allclose(nxy, txy, atol=1e-5)
  np.testing.assert_allclose(np.cos(nyaw - tyaw), 1.0, atol=1e-6)
  np.testing.assert_allclose(nl, length, rtol=1e-6)
  np.testing.assert_allclose(nw, width, rtol=1e-6)
  # without size the given sizes stay; a heading step beyond the clip is clipped
  _, nyaw, nl, _ = refine.apply_refinement(xy, yaw, length, width,
                                           out.at[..., 2].set(2.0), size=False)
  np.testing.assert_allclose(nl, length)
  np.testing.assert_allclose(np.cos(nyaw - yaw), np.cos(refine.MAX_YAW_STEP_RAD), atol=1e-6)


def test_jitter_moves_along_the_heading_only_when_the_other_stds_are_zero():
  xy, yaw = _boxes(2)
  jxy, jyaw = refine.jitter_boxes(jax.random.PRNGKey(0), xy, yaw, along_std_m=0.5,
                                  across_std_m=0.0, yaw_std_rad=0.0)
  local, dyaw = refine.box_error(xy, yaw, jxy, jyaw)
  np.testing.assert_allclose(local[..., 1], 0.0, atol=1e-5)
  np.testing.assert_allclose(dyaw, 0.0, atol=1e-6)
  assert float(jnp.std(local[..., 0])) > 0.2
  again = refine.jitter_boxes(jax.random.PRNGKey(0), xy, yaw, along_std_m=0.5,
                              across_std_m=0.0, yaw_std_rad=0.0)
  np.testing.assert_array_equal(again[0], jxy)   # a pure function of the key


def test_training_slots_take_the_valid_actors_first_and_a_random_subset_of_many():
  valid = jnp.asarray(np.array([[1, 0, 1, 1, 0, 1, 1, 0], [0, 1, 0, 0, 0, 0, 0, 0]], bool))
  idx, vis = refine.training_slots(jax.random.PRNGKey(0), valid, 3)
  assert idx.shape == vis.shape == (2, 3)
  assert np.all(np.asarray(vis[0])) and np.all(np.asarray(valid)[0, np.asarray(idx[0])])
  assert len(set(np.asarray(idx[0]).tolist())) == 3
  assert np.asarray(vis[1]).tolist() == [True, False, False] and int(idx[1, 0]) == 1
  picks = {tuple(sorted(np.asarray(refine.training_slots(jax.random.PRNGKey(k), valid, 3)[0][0])
                        .tolist())) for k in range(20)}
  assert len(picks) > 1                       # which of the five: random, by the key
  idx, vis = refine.training_slots(jax.random.PRNGKey(0), valid, 99)   # K = N
  assert idx.shape == (2, 8) and int(jnp.sum(vis)) == int(jnp.sum(valid))


def _loss_args(seed, valid):
  xy, yaw = _boxes(seed)
  txy, tyaw = _boxes(seed + 1)
  length, width = jnp.full(yaw.shape, 4.5), jnp.full(yaw.shape, 2.0)
  return xy, yaw, txy, tyaw, length, width, jnp.asarray(valid)


def test_refine_loss_is_zero_at_the_truth_and_ignores_padding():
  valid = np.array([[1, 1, 0, 1, 0, 0], [0, 1, 1, 0, 0, 0]], bool)
  xy, yaw, txy, tyaw, length, width, v = _loss_args(3, valid)
  local, dyaw = refine.box_error(xy, yaw, txy, tyaw)
  truth = jnp.concatenate([local, dyaw[..., None], jnp.log(length)[..., None],
                           jnp.log(width)[..., None]], -1)
  loss, err = losses.box_refine_loss(truth, xy, yaw, txy, tyaw, length, width, v)
  assert float(loss) == 0.0 and np.all(np.asarray(err) == 0.0)
  off = truth + 1.0
  loss, err = losses.box_refine_loss(off, xy, yaw, txy, tyaw, length, width, v)
  np.testing.assert_allclose(loss, 5 * (1.0 - 0.05), rtol=1e-5)   # linear part, slope 1
  np.testing.assert_allclose(err, 1.0, rtol=1e-5)
  # garbage (NaN, zero sizes) in padded rows changes neither the loss nor its gradient
  bad = ~valid
  g_args = [jnp.where(bad[..., None], jnp.nan, a) if a.ndim == 3 else
            jnp.where(bad, jnp.nan if a is not length else 0.0, a)
            for a in (off, xy, yaw, txy, tyaw, length)]
  f = lambda o, *rest: losses.box_refine_loss(o, *rest, width, v)[0]
  l_bad, g_bad = jax.value_and_grad(f)(*g_args)
  np.testing.assert_allclose(l_bad, loss, rtol=1e-6)
  assert np.all(np.isfinite(np.asarray(g_bad))) and np.all(np.asarray(g_bad)[bad] == 0)
  none, _ = losses.box_refine_loss(off, xy, yaw, txy, tyaw, length, width, v & False)
  assert float(none) == 0.0


@pytest.fixture(scope="module")
def refined():
  from tests.test_ilvm import init_with
  return init_with(box_refine=True, box_refine_size=True)


def test_refiner_is_trained_on_jittered_visible_boxes_and_reads_no_backbone(refined):
  c, model, scene, variables = refined

  def loss(params):
    out = model.apply({"params": params}, scene, rngs={"latent": jax.random.PRNGKey(4)})
    return losses.box_refine_loss(out["refine_out"], *out["refine_boxes"])[0], out

  (value, out), grads = jax.value_and_grad(loss, has_aux=True)(variables["params"])
  assert out["refine_out"].shape == scene.actors.valid.shape + (5,)   # K = min(24, N = 5)
  jxy, jyaw, txy, tyaw, _, _, vis = out["refine_boxes"]
  visible = np.asarray(scene.actors.visible(int(c.data.min_points)))
  for b in range(visible.shape[0]):     # the visible actors' boxes, in some order
    got = sorted(map(tuple, np.round(np.asarray(txy[b])[np.asarray(vis[b])], 4)))
    want = sorted(map(tuple, np.round(np.asarray(scene.actors.xy_m[b])[visible[b]], 4)))
    assert got == want
  moved = np.linalg.norm(np.asarray(jxy - txy), axis=-1)[np.asarray(vis)]
  assert np.all(moved > 0) and np.all(moved < 5 * refine.JITTER["along_std_m"])
  assert np.isfinite(float(value))
  for name, g in grads.items():
    norm = sum(float(jnp.sum(x ** 2)) for x in jax.tree.leaves(g))
    assert (norm > 0) == (name == "box_refiner"), name


def test_refiner_is_translation_invariant_on_whole_cells(refined):
  c, model, scene, variables = refined
  cell = float(c.data.cell_m)
  xy = jnp.asarray([[[-3.0, 1.0], [2.0, 0.0]]] * 2)
  yaw = jnp.asarray([[0.3, np.pi]] * 2)
  valid = jnp.ones((2, 2), bool)
  lidar = jnp.asarray(scene.lidar)
  base = model.apply(variables, lidar, xy, yaw, valid, method=ilvm.ILVM.refine)
  shift = (3, -2)
  moved = model.apply(variables, jnp.roll(lidar, shift, axis=(1, 2)),
                      xy + cell * jnp.asarray(shift, jnp.float32), yaw, valid,
                      method=ilvm.ILVM.refine)
  # the RoIs (+-6.5 m) lie inside the 32 x 16 m grid before and after the shift, where the
  # roll wraps nothing they read
  np.testing.assert_allclose(moved, base, atol=1e-4)


def test_perceive_refines_the_kept_boxes_and_keeps_the_scores(refined):
  c, model, scene, variables = refined
  c.model.box_refine = False
  plain = ilvm.build_model(c)
  lidar, raster = scene.lidar, scene.map
  det, _ = inference.perceive(model, variables, lidar, raster)
  base, _ = inference.perceive(plain, variables, lidar, raster)   # extra params unused
  for key in ("score", "valid"):
    np.testing.assert_array_equal(det[key], base[key])
  out = model.apply(variables, lidar, base["xy_m"], base["yaw_rad"], base["valid"],
                    method=ilvm.ILVM.refine)
  want = refine.apply_refinement(base["xy_m"], base["yaw_rad"], base["length_m"],
                                 base["width_m"], out, size=True)
  v = np.asarray(base["valid"])
  assert v.any()
  for got, w, key in zip((det["xy_m"], det["yaw_rad"], det["length_m"], det["width_m"]), want,
                         ("xy_m", "yaw_rad", "length_m", "width_m")):
    np.testing.assert_allclose(np.asarray(got)[v], np.asarray(w)[v], atol=1e-5, err_msg=key)
    np.testing.assert_array_equal(np.asarray(got)[~v], np.asarray(base[key])[~v])
