"""The assembled ILVM (ilvm_jax.model.ilvm): training forward pass and the scene sampler.

configs/test.py sizes, with the BEV region shrunk to 32 m x 16 m (a 32 x 16 grid at its 1 m
cells) to keep compilation fast on a loaded CPU; the model code is the same at any size.
The random Scene is built here (no simulator).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import paper as paper_config
from configs import test as test_config
from ilvm_jax import losses
from ilvm_jax.data import hdmap
from ilvm_jax.data import lidar_voxels
from ilvm_jax.model import ilvm, latent, sampling
from ilvm_jax.types import Actors, Ego, Scene

B, N = 2, 5
VALID = np.array([[1, 1, 1, 0, 0], [1, 0, 1, 0, 0]], bool)


def _config():
  c = test_config.get_config()
  c.data.length_m, c.data.width_m = 32.0, 16.0
  return c


CFG = _config()
T = CFG.data.num_future


def make_scene(seed, valid=VALID, cfg=CFG):
  """A random batched Scene: lidar / map rasters of the config's grid, N padded actors."""
  r = np.random.default_rng(seed)
  d = cfg.data
  nx, ny = ilvm.bev_grid(d).shape
  cl = lidar_voxels.num_lidar_channels(d.lidar.num_sweeps, d.height_m, d.height_bin_m)
  b, n = valid.shape
  p, t = d.num_past, d.num_future
  f = lambda *s: r.normal(size=s).astype(np.float32)
  xy = np.stack([r.uniform(-14, 14, (b, n)), r.uniform(-7, 7, (b, n))], -1).astype(np.float32)
  yaw = r.uniform(-np.pi, np.pi, (b, n)).astype(np.float32)
  heading = np.stack([np.cos(yaw), np.sin(yaw)], -1)
  future = xy[:, :, None] + heading[:, :, None] * (np.arange(1, t + 1) * 4.0)[:, None] \
      + f(b, n, t, 2) * 0.3
  fv = np.ones((b, n, t), bool)
  fv[0, 1, 6:] = False
  actors = Actors(
      xy_m=xy, yaw_rad=yaw, length_m=np.full((b, n), 4.5, np.float32),
      width_m=np.full((b, n), 2.0, np.float32), speed_mps=np.full((b, n), 8.0, np.float32),
      class_id=np.zeros((b, n), np.int32),
      track_id=np.where(valid, np.arange(b * n).reshape(b, n), -1).astype(np.int32),
      valid=valid, past_xy_m=f(b, n, p, 2), past_yaw_rad=f(b, n, p),
      past_valid=np.ones((b, n, p), bool), future_xy_m=future.astype(np.float32),
      future_yaw_rad=np.repeat(yaw[..., None], t, -1), future_valid=fv,
      num_points_last=np.full((b, n), 10, np.int32), num_points_all=np.full((b, n), 100, np.int32))
  z2 = np.zeros((b, p, 2), np.float32)
  ego = Ego(length_m=np.full(b, 4.5, np.float32), width_m=np.full(b, 2.0, np.float32),
            speed_mps=np.zeros(b, np.float32), past_xy_m=z2, past_yaw_rad=z2[..., 0],
            future_xy_m=np.zeros((b, t, 2), np.float32),
            future_yaw_rad=np.zeros((b, t), np.float32), future_valid=np.ones((b, t), bool))
  lidar = (r.random((b, nx, ny, cl)) < 0.05).astype(np.float32)
  raster = (r.random((b, nx, ny, hdmap.NUM_MAP_CHANNELS)) < 0.3).astype(np.float32)
  return Scene(lidar=lidar, map=raster, actors=actors, ego=ego).validate()


def init_with(**model_keys):
  """The small test config with these `model` keys set, its model, a scene and its
  initialised variables: (config, model, scene, variables)."""
  c = _config()
  for key, value in model_keys.items():
    setattr(c.model, key, value)
  model = ilvm.build_model(c)
  scene = make_scene(0, cfg=c)
  variables = jax.jit(model.init)({"params": jax.random.PRNGKey(0),
                                   "latent": jax.random.PRNGKey(1)}, scene)
  return c, model, scene, variables


MODEL = ilvm.build_model(CFG)
SCENE = make_scene(0)
VARS = jax.jit(MODEL.init)({"params": jax.random.PRNGKey(0),
                            "latent": jax.random.PRNGKey(1)}, SCENE)


def _loss(variables, scene, rng):
  out = MODEL.apply(variables, scene, rngs={"latent": rng})
  tv = out["target_valid"][..., None]
  rec = jnp.sum(jnp.where(tv, (out["traj"] - out["target"]) ** 2, 0.0))
  kl = jnp.sum(losses.gaussian_kl(out["post_mu"], out["post_sigma"],
                                 out["prior_mu"], out["prior_sigma"]))
  det = jnp.mean(out["det_logits"] ** 2) + jnp.mean(out["det_box_params"] ** 2)
  return rec + kl + det, out


LOSS_GRAD = jax.jit(jax.value_and_grad(_loss, has_aux=True))


def _finite(tree):
  return all(np.all(np.isfinite(np.asarray(l))) for l in jax.tree.leaves(tree))


@pytest.fixture(scope="module")
def step0():
  return LOSS_GRAD(VARS, SCENE, jax.random.PRNGKey(5))


def test_training_outputs_shapes_and_finite_grads(step0):
  (loss, out), grads = step0
  fx, fy = MODEL.detection_grid().shape
  assert (fx, fy) == tuple(4 // CFG.model.det_stride * n for n in MODEL.feature_grid().shape)
  d = CFG.model.latent_dim
  want = {"det_logits": (B, fx, fy), "det_box_params": (B, fx, fy, 6), "traj": (B, N, T, 2),
          "target": (B, N, T, 2), "target_valid": (B, N, T), "prior_mu": (B, N, d),
          "prior_sigma": (B, N, d), "post_mu": (B, N, d), "post_sigma": (B, N, d),
          "actor_valid": (B, N), "velocity_mps": (B, N, 2), "velocity_target_mps": (B, N, 2),
          "velocity_valid": (B, N), "refine_out": (B, N, 5)}
  assert len(out.pop("refine_boxes")) == 7      # losses.box_refine_loss's other arguments
  assert {k: tuple(v.shape) for k, v in out.items()} == want
  assert np.isfinite(float(loss)) and _finite(out) and _finite(grads)
  # Every sub-network receives gradient (end to end).
  for name in ("backbone", "det_head", "actor_cnn", "local_features", "motion_features",
               "prior_net", "encoder",
               "decoder"):
    norm = sum(float(jnp.sum(g ** 2)) for g in jax.tree.leaves(grads["params"][name]))
    assert norm > 0, name


def test_target_is_future_in_actor_frame_and_padding_is_zero(step0):
  (_, out), _ = step0
  a = SCENE.actors
  ref = latent.ego_to_actor(jnp.asarray(a.future_xy_m), jnp.asarray(a.xy_m),
                            jnp.asarray(a.yaw_rad))
  tv = np.asarray(out["target_valid"])
  np.testing.assert_array_equal(tv, a.future_valid & a.valid[..., None])
  np.testing.assert_allclose(np.asarray(out["target"])[tv], np.asarray(ref)[tv], atol=1e-4)
  assert np.all(np.asarray(out["target"])[~tv] == 0)
  # Straight-line futures along the heading: the target's x grows, |y| stays small.
  tgt = np.asarray(out["target"])
  ahead_m = np.broadcast_to(np.arange(1, T + 1) * 4.0, tv.shape)
  assert np.all(np.abs(tgt[..., 0] - ahead_m)[tv] < 1.5) and np.all(np.abs(tgt[..., 1])[tv] < 1.5)
  assert np.all(np.asarray(out["traj"])[~a.valid] == 0)
  np.testing.assert_array_equal(np.asarray(out["actor_valid"]), a.valid)


def test_padded_actors_with_garbage_change_nothing(step0):
  (loss, out), _ = step0
  bad = make_scene(0)
  pad = ~bad.actors.valid
  for name in ("xy_m", "yaw_rad", "future_xy_m", "past_xy_m"):
    arr = np.array(getattr(bad.actors, name))
    arr[pad] = np.nan
    bad = bad.replace(actors=bad.actors.replace(**{name: arr}))
  (loss2, out2), grads2 = LOSS_GRAD(VARS, bad, jax.random.PRNGKey(5))
  assert _finite(grads2)
  np.testing.assert_allclose(float(loss2), float(loss), rtol=1e-5)
  for k in ("traj", "prior_mu", "post_sigma", "target"):
    np.testing.assert_allclose(np.asarray(out2[k]), np.asarray(out[k]), rtol=1e-5, atol=1e-5)


def test_latent_rng_stream_drives_the_posterior_sample(step0):
  (_, out), _ = step0
  (_, same), _ = LOSS_GRAD(VARS, SCENE, jax.random.PRNGKey(5))
  (_, other), _ = LOSS_GRAD(VARS, SCENE, jax.random.PRNGKey(6))
  np.testing.assert_array_equal(np.asarray(same["traj"]), np.asarray(out["traj"]))
  np.testing.assert_array_equal(np.asarray(other["post_mu"]), np.asarray(out["post_mu"]))
  assert float(jnp.abs(other["traj"] - out["traj"]).max()) > 1e-5


def test_zero_valid_actors_finite_outputs_and_grads():
  scene = make_scene(1, valid=np.zeros((B, N), bool))
  (loss, out), grads = LOSS_GRAD(VARS, scene, jax.random.PRNGKey(5))
  assert np.isfinite(float(loss)) and _finite(out) and _finite(grads)
  assert np.all(np.asarray(out["traj"]) == 0)


# ---------------------------------------------------------------- the sampler
_r = np.random.default_rng(3)
X = jnp.asarray(_r.normal(size=(B, N, CFG.model.actor_feature_dim)), jnp.float32)
XY = jnp.asarray(SCENE.actors.xy_m)
YAW = jnp.asarray(SCENE.actors.yaw_rad)
V = jnp.asarray(VALID)
RNG = jax.random.PRNGKey(11)


def test_sampler_chunked_vmapped_and_looped_agree():
  s = 5
  whole = sampling.sample_scenes(MODEL, VARS, X, XY, YAW, V, RNG, s, s)
  chunked = sampling.sample_scenes(MODEL, VARS, X, XY, YAW, V, RNG, s, 2)   # 3 chunks, 1 padded
  assert whole.shape == (s, B, N, T, 2)
  np.testing.assert_allclose(np.asarray(chunked), np.asarray(whole), rtol=1e-5, atol=1e-4)
  mu, sigma = jax.jit(lambda: MODEL.apply(VARS, X, XY, YAW, V, method=ilvm.ILVM.prior))()
  decode = jax.jit(lambda z: MODEL.apply(VARS, X, z, XY, YAW, V, method=ilvm.ILVM.decode))
  m = MODEL.model_config      # the actors' noise correlated as `sampling` defines it
  rho, ell = float(m.sample_correlation), float(m.sample_correlation_m)
  root = sampling.noise_sqrt_covariance(XY, V, rho, ell)
  for k, key in enumerate(sampling.sample_keys(RNG, s)):       # one sample at a time
    eps = jax.random.normal(key, mu.shape, mu.dtype)
    z = mu + sigma * (sampling.correlate_noise(eps, root) if rho > 0 else eps)
    y = decode(z)
    np.testing.assert_allclose(np.asarray(whole[k]), np.asarray(y), rtol=1e-5, atol=1e-4)
  # Deterministic: same inputs and key -> bitwise the same samples.
  again = sampling.sample_scenes(MODEL, VARS, X, XY, YAW, V, RNG, s, s)
  np.testing.assert_array_equal(np.asarray(again), np.asarray(whole))
  # Samples differ from each other (the latent carries the stochasticity) ...
  assert float(jnp.abs(whole[0] - whole[1])[V].max()) > 1e-5
  # ... and padded actors are 0 in every sample.
  assert np.all(np.asarray(whole)[:, ~VALID] == 0)


def test_sampler_rejects_bad_sizes_and_auto_chunks():
  with pytest.raises(ValueError, match="sample_chunk"):
    sampling.sample_scenes(MODEL, VARS, X, XY, YAW, V, RNG, 4, -1)
  with pytest.raises(ValueError, match="num_samples"):
    sampling.sample_scenes(MODEL, VARS, X, XY, YAW, V, RNG, 0, 2)
  assert sampling.auto_chunk(48) == 14 and sampling.auto_chunk(64) == 8 and sampling.auto_chunk(500) == 1
  assert sampling.auto_chunk(64, num_scenes=4) == 2
  auto = sampling.sample_scenes(MODEL, VARS, X, XY, YAW, V, RNG, 3, 0)
  np.testing.assert_allclose(np.asarray(auto), np.asarray(
      sampling.sample_scenes(MODEL, VARS, X, XY, YAW, V, RNG, 3, 1)), rtol=1e-5, atol=1e-4)


def test_forecasting_only_init_matches_sampler_params():
  """`method=ILVM.forecast` creates exactly the prior and decoder parameters."""
  v = jax.eval_shape(lambda: MODEL.init(jax.random.PRNGKey(0), X, XY, YAW, V,
                                        method=ilvm.ILVM.forecast))
  assert set(v["params"]) == {"prior_net", "decoder"}
  shapes = jax.tree.map(jnp.shape, v["params"])
  assert shapes == jax.tree.map(jnp.shape, {k: VARS["params"][k] for k in shapes})


def test_paper_config_builds_paper_sized_model():
  """configs/paper.py: 512-d actor features, 576-d decoder input, 64-d SIMs and latents.
  Shapes only (jax.eval_shape): nothing of the full-size model is computed."""
  c = paper_config.get_config()
  model = ilvm.build_model(c)
  d = c.data
  nx, ny = ilvm.bev_grid(d).shape
  cl = lidar_voxels.num_lidar_channels(d.lidar.num_sweeps, d.height_m, d.height_bin_m)
  n, t, p = 4, d.num_future, d.num_past
  sd = jax.ShapeDtypeStruct
  f32 = lambda *s: sd(s, jnp.float32)
  actors = Actors(xy_m=f32(1, n, 2), yaw_rad=f32(1, n), length_m=f32(1, n), width_m=f32(1, n),
                  speed_mps=f32(1, n), class_id=sd((1, n), jnp.int32),
                  track_id=sd((1, n), jnp.int32), valid=sd((1, n), jnp.bool_),
                  past_xy_m=f32(1, n, p, 2), past_yaw_rad=f32(1, n, p),
                  past_valid=sd((1, n, p), jnp.bool_), future_xy_m=f32(1, n, t, 2),
                  future_yaw_rad=f32(1, n, t), future_valid=sd((1, n, t), jnp.bool_),
                  num_points_last=sd((1, n), jnp.int32), num_points_all=sd((1, n), jnp.int32))
  ego = Ego(f32(1), f32(1), f32(1), f32(1, p, 2), f32(1, p), f32(1, t, 2), f32(1, t),
            sd((1, t), jnp.bool_))
  scene = Scene(lidar=f32(1, nx, ny, cl), map=f32(1, nx, ny, hdmap.NUM_MAP_CHANNELS),
                actors=actors, ego=ego)
  shapes = jax.eval_shape(model.init, {"params": jax.random.PRNGKey(0),
                                       "latent": jax.random.PRNGKey(1)}, scene)["params"]
  assert (nx, ny) == (720, 400)
  dec = shapes["decoder"]
  assert dec["h0"]["in_0"]["kernel"].shape == (512, 64)    # x_n part of the 576-d input
  assert dec["h0"]["in_1"]["kernel"].shape == (64, 64)     # z_n part
  assert dec["sim"]["out_1"]["kernel"].shape == (64, 2 * t)
  assert shapes["prior_net"]["h0"]["in_0"]["kernel"].shape == (512, 64)
  assert shapes["prior_net"]["latent"]["sim_mu"]["out_1"]["kernel"].shape == (64, 64)
  assert shapes["encoder"]["h0"]["in_1"]["kernel"].shape == (64, 64)   # 64-d future embedding
  count = sum(int(np.prod(s.shape)) for s in jax.tree.leaves(shapes))
  forecast = sum(int(np.prod(s.shape)) for k in ("prior_net", "encoder", "decoder")
                 for s in jax.tree.leaves(shapes[k]))
  print(f"paper-sized ILVM: {count:,} parameters ({forecast:,} in prior/encoder/decoder)")
  assert 1e6 < count < 1e8


def _actors_moving(xy, yaw, heading_v, past_dt=0.1, p=10):
  """Actors (batch 1) moving with velocity `heading_v` (N, 2) in their own frames."""
  n = len(xy)
  c, s = np.cos(yaw), np.sin(yaw)
  v_ego = np.stack([c * heading_v[:, 0] - s * heading_v[:, 1],
                    s * heading_v[:, 0] + c * heading_v[:, 1]], -1)
  t = (np.arange(p) - (p - 1)) * past_dt
  past = xy[:, None] + v_ego[:, None] * t[None, :, None]
  z = np.zeros((1, n), np.float32)
  return Actors(xy_m=xy[None], yaw_rad=yaw[None], length_m=z + 4, width_m=z + 2,
                speed_mps=z, class_id=z.astype(np.int32), track_id=z.astype(np.int32),
                valid=np.ones((1, n), bool), past_xy_m=past[None].astype(np.float32),
                past_yaw_rad=np.repeat(yaw[None, :, None], p, -1),
                past_valid=np.ones((1, n, p), bool),
                future_xy_m=np.zeros((1, n, 1, 2), np.float32),
                future_yaw_rad=np.zeros((1, n, 1), np.float32),
                future_valid=np.ones((1, n, 1), bool),
                num_points_last=np.full((1, n), 10, np.int32),
                num_points_all=np.full((1, n), 100, np.int32))


def test_past_velocity_in_actor_frame_is_se2_invariant():
  r = np.random.default_rng(3)
  n = 6
  xy = r.uniform(-20, 20, (n, 2))
  yaw = r.uniform(-np.pi, np.pi, n)
  v_actor = r.uniform(-3, 12, (n, 2))
  v, ok = ilvm.past_velocity(_actors_moving(xy, yaw, v_actor), 0.1)
  assert bool(np.all(ok))
  np.testing.assert_allclose(np.asarray(v)[0], v_actor, atol=2e-3)
  # The same motion seen from a rotated and shifted ego frame: same actor-frame velocity.
  th, shift = 0.7, np.array([5.0, -3.0])
  rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
  v2, _ = ilvm.past_velocity(_actors_moving(xy @ rot.T + shift, yaw + th, v_actor), 0.1)
  np.testing.assert_allclose(np.asarray(v2), np.asarray(v), atol=2e-3)
  # An unlabelled last step gives no target.
  a = _actors_moving(xy, yaw, v_actor)
  a.past_valid[0, 2, -2] = False
  _, ok = ilvm.past_velocity(a, 0.1)
  assert not bool(ok[0, 2]) and int(np.sum(ok)) == n - 1


def test_paper_config_has_no_local_features():
  c = paper_config.get_config()
  assert c.model.local_roi_size == 0


def test_motion_stream_reads_the_raw_lidar_at_the_box():
  """With model.motion_roi_size > 0 `perceive` hands the input LiDAR to `pool`: changing
  LiDAR cells inside an actor's motion RoI changes its features and velocity, changing cells
  outside every motion RoI (backbone features held fixed) changes nothing."""
  assert CFG.model.motion_roi_size > 0
  lidar, map_ = jnp.asarray(SCENE.lidar), jnp.asarray(SCENE.map)
  feats, _ = MODEL.apply(VARS, lidar, map_, method=ilvm.ILVM.perceive)
  assert feats.lidar is not None
  xy = np.zeros((B, 1, 2), np.float32)
  yaw = np.zeros((B, 1), np.float32)
  valid = np.ones((B, 1), bool)
  pool = lambda f: MODEL.apply(VARS, f, xy, yaw, valid, True, method=ilvm.ILVM.pool)
  x0, v0 = pool(feats)
  grid = ilvm.bev_grid(CFG.data)
  far = np.asarray(lidar).copy()
  far[:, -2:] = 1.0 - far[:, -2:]         # the last two x-columns: 14-16 m ahead, outside
  near = np.asarray(lidar).copy()
  i, j = grid.shape[0] // 2, grid.shape[1] // 2
  near[:, i - 3:i + 3, j - 1:j + 1] = 1.0 - near[:, i - 3:i + 3, j - 1:j + 1]
  x1, v1 = pool(feats.replace(lidar=jnp.asarray(far)))
  x2, v2 = pool(feats.replace(lidar=jnp.asarray(near)))
  np.testing.assert_array_equal(np.asarray(x1), np.asarray(x0))
  np.testing.assert_array_equal(np.asarray(v1), np.asarray(v0))
  assert not np.allclose(np.asarray(x2), np.asarray(x0))
  assert not np.allclose(np.asarray(v2), np.asarray(v0))


def test_motion_stream_with_correlation_reads_the_older_sweeps():
  """model.motion_corr: the velocity depends on the sweeps inside the fine RoI; the forward
  pass trains (finite loss inputs), jit and no-jit agree, padded actors stay zero."""
  c, model, scene, variables = init_with(motion_corr=True)
  assert "correlation" in variables["params"]["motion_features"]
  lidar, map_ = jnp.asarray(scene.lidar), jnp.asarray(scene.map)
  feats, _ = model.apply(variables, lidar, map_, method=ilvm.ILVM.perceive)
  b = lidar.shape[0]
  xy = np.zeros((b, 2, 2), np.float32)
  yaw = np.zeros((b, 2), np.float32)
  valid = np.array([[True, False]] * b)
  pool = lambda f: model.apply(variables, f, xy, yaw, valid, True, method=ilvm.ILVM.pool)
  x0, v0 = pool(feats)
  x0j, v0j = jax.jit(pool)(feats)
  np.testing.assert_allclose(np.asarray(v0j), np.asarray(v0), rtol=1e-4, atol=1e-5)
  assert np.all(np.asarray(x0)[:, 1] == 0) and np.all(np.asarray(v0)[:, 1] == 0)
  # Sweep 0 (the oldest) of a strip 1-3 m behind the actor: only the fine RoI and the motion
  # RoI see it; the velocity changes.
  grid = ilvm.bev_grid(c.data)
  i, j = grid.shape[0] // 2, grid.shape[1] // 2
  hb = lidar.shape[-1] // c.data.lidar.num_sweeps
  changed = np.asarray(lidar).copy()
  changed[:, i - 3:i - 1, j - 1:j + 1, :hb] = 1.0 - changed[:, i - 3:i - 1, j - 1:j + 1, :hb]
  _, v1 = pool(feats.replace(lidar=jnp.asarray(changed)))
  assert not np.allclose(np.asarray(v1)[:, 0], np.asarray(v0)[:, 0])
  out = model.apply(variables, scene, rngs={"latent": jax.random.PRNGKey(5)})
  assert np.all(np.isfinite(np.asarray(out["velocity_mps"])))


def test_invisible_actors_are_not_forecasting_nodes():
  """An actor without LiDAR returns (data.min_points = 1) leaves the forecasting graph and
  the losses: the outputs of the other actors equal those of the scene without it."""
  seen = np.asarray(SCENE.actors.num_points_last).copy()
  seen[0, 1] = 0                                     # actor 1 of scene 0: real, unseen
  hidden = SCENE.replace(actors=SCENE.actors.replace(num_points_last=seen))
  out = MODEL.apply(VARS, hidden, rngs={"latent": jax.random.PRNGKey(5)})
  want = np.asarray(SCENE.actors.valid).copy()
  want[0, 1] = False
  np.testing.assert_array_equal(np.asarray(out["actor_valid"]), want)
  assert not np.asarray(out["target_valid"])[0, 1].any()
  dropped = SCENE.replace(actors=SCENE.actors.replace(valid=jnp.asarray(want)))
  ref = MODEL.apply(VARS, dropped, rngs={"latent": jax.random.PRNGKey(5)})
  m = want[..., None, None]
  np.testing.assert_allclose(np.where(m, out["traj"], 0), np.where(m, ref["traj"], 0),
                             atol=1e-5)


@pytest.mark.parametrize("teacher", [1.0, 0.5, 0.0])
def test_decoder_velocity_base_decodes_the_estimate_and_trains_on_the_label(teacher):
  """model.decoder_velocity_base: with the SIM's residual zeroed, inference decodes exactly
  v (k + 1) dt from the estimate x carries, and training decodes each actor from the
  labelled velocity (teacher forcing) with probability model.decoder_base_teacher_prob,
  else from the estimate."""
  c = _config()
  c.model.decoder_velocity_base = True
  c.model.decoder_base_teacher_prob = teacher
  model = ilvm.build_model(c)
  variables = jax.jit(model.init)({"params": jax.random.PRNGKey(0),
                                   "latent": jax.random.PRNGKey(1)}, SCENE)
  is_out = lambda path: all(w in jax.tree_util.keystr(path) for w in ("decoder", "sim", "out"))
  assert any(is_out(p) for p, _ in jax.tree_util.tree_flatten_with_path(variables)[0])
  zeroed = jax.tree_util.tree_map_with_path(   # the SIM's output layers: residual 0
      lambda path, l: jnp.zeros_like(l) if is_out(path) else l, variables)
  a = SCENE.actors

  @jax.jit
  def run(variables, key):
    feats, _ = model.apply(variables, SCENE.lidar, SCENE.map, method=ilvm.ILVM.perceive)
    x, v = model.apply(variables, feats, a.xy_m, a.yaw_rad, VALID, True, method=ilvm.ILVM.pool)
    traj = model.apply(variables, x, a.xy_m, a.yaw_rad, VALID, method=ilvm.ILVM.forecast)
    return x, v, traj, model.apply(variables, SCENE, rngs={"latent": key})

  x, v, traj, out = jax.tree.map(np.asarray, run(zeroed, jax.random.PRNGKey(5)))
  t = float(c.data.future_dt_s) * np.arange(1, T + 1)
  assert x.shape[-1] == c.model.actor_feature_dim + 2
  np.testing.assert_allclose(x[..., -2:] * latent.VELOCITY_BASE_SCALE_MPS,
                             np.where(VALID[..., None], v, 0.0), rtol=1e-6)
  np.testing.assert_allclose(traj[VALID], (v[:, :, None, :] * t[:, None])[VALID],
                             rtol=1e-5, atol=1e-5)
  ok = out["velocity_valid"]
  assert ok.any()
  assert not np.allclose(v[ok], out["velocity_target_mps"][ok])  # so the two bases differ

  def bases(out):
    """Per actor: decoded from the label's path, from the estimate's path."""
    close = lambda k: np.all(np.abs(out["traj"] - out[k][:, :, None, :] * t[:, None])
                             <= 1e-4 + 1e-5 * np.abs(out["traj"]), axis=(-2, -1))
    label, estimate = close("velocity_target_mps"), close("velocity_mps")
    assert np.all((label ^ estimate)[ok])      # each actor's base is exactly one of the two
    return label[ok]

  if teacher in (0.0, 1.0):
    assert np.all(bases(out) == bool(teacher))
  else:                                        # a draw per actor and step: both occur
    taught = np.concatenate([bases(jax.tree.map(np.asarray, run(zeroed, k)[3]))
                             for k in jax.random.split(jax.random.PRNGKey(6), 6)])
    assert taught.any() and not taught.all()


def test_decoder_velocity_base_needs_a_velocity_estimate():
  c = _config()
  c.model.decoder_velocity_base = True
  c.model.ahead_context = False                # it needs the estimate too (tests/test_ahead.py)
  c.model.motion_roi_size, c.model.local_roi_size = 0, 0
  with pytest.raises(ValueError, match="model.decoder_velocity_base"):
    ilvm.build_model(c).init({"params": jax.random.PRNGKey(0),
                              "latent": jax.random.PRNGKey(1)}, SCENE)
