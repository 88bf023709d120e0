"""The scene sampler at scale (ilvm_jax/model/sampling.py) and the sparse SIM graph
(`model.sim_neighbours`, `model.sim_radius_m`; ilvm_jax/model/graph.py)."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from configs import test as test_config
from ilvm_jax import eval_lib, geometry
from ilvm_jax.model import graph, ilvm, sampling, sim

CFG = test_config.get_config()
MODEL = ilvm.build_model(CFG)
N, NV, D = 21, 13, int(CFG.model.actor_feature_dim)
FAST = settings(max_examples=6, deadline=None, derandomize=True)


def _scene(seed=0, n=N, nv=NV):
  """One scene: nv valid actors at random slots of n; padded slots hold NaN / garbage."""
  r = np.random.default_rng(seed)
  valid = np.zeros(n, bool)
  valid[r.permutation(n)[:nv]] = True
  x = r.normal(size=(n, D)).astype(np.float32)
  xy = np.stack([r.uniform(-40, 40, n), r.uniform(-20, 20, n)], -1).astype(np.float32)
  yaw = r.uniform(-math.pi, math.pi, n).astype(np.float32)
  x[~valid], xy[~valid], yaw[~valid] = np.nan, 1e6, np.inf
  return tuple(jnp.asarray(a) for a in (x, xy, yaw, valid))


SCENE = _scene()
VALID = np.asarray(SCENE[3])
VARS = jax.jit(lambda: MODEL.init(jax.random.PRNGKey(0), *_scene(1), method=ilvm.ILVM.forecast)
               )()
RNG = jax.random.PRNGKey(5)


def _sample(s, chunk=0, bucket=8, scene=SCENE, model=MODEL):
  return np.asarray(sampling.sample_scenes(model, VARS, *scene, RNG, s, chunk, bucket))


# ---------------------------------------------------------------- sizes and chunks
def test_bucket_size_chunk_rule_and_balance():
  assert [sampling.bucket_size(v, 48) for v in (0, 1, 8, 9, 37, 40, 41, 48)] == [
      8, 8, 8, 16, 40, 40, 48, 48]
  assert sampling.bucket_size(5, 4) == 4 and sampling.bucket_size(37, 48, 0) == 48
  assert sampling.balanced_chunk(15, 14) == 8 and sampling.balanced_chunk(1000, 14) == 14
  assert sampling.balanced_chunk(3, 8) == 3 and sampling.balanced_chunk(16, 8) == 8
  budget = sampling.EDGE_BUDGET
  assert sampling.auto_chunk(40) == max(1, budget // 1600)
  assert sampling.auto_chunk(40, num_scenes=4) == max(1, budget // 6400)
  assert sampling.auto_chunk(256, neighbours=16) == max(1, budget // (256 * 16))
  assert sampling.auto_chunk(10, neighbours=16) == sampling.auto_chunk(10)  # k >= N: dense
  assert sampling.auto_chunk(100_000) == 1
  c = sampling.auto_chunk(40)
  assert sampling.auto_chunk(40, num_samples=c + 1) == -(-(c + 1) // 2)


# ---------------------------------------------------------------- the same samples
def test_bucketing_gives_the_same_samples_and_zero_padding():
  """Decoding only the bucketed slots (13 valid of 21 -> 16) gives the samples of decoding
  every slot (the noise is drawn for the caller's slots), to float rounding: XLA:CPU picks
  kernels by shape, so 16 and 21 rows may round differently in the last bit."""
  s = 7
  full = _sample(s, 0, bucket=0)
  bucketed = _sample(s, 0, bucket=8)
  assert bucketed.shape == full.shape == (s, N, CFG.data.num_future, 2)
  assert np.isfinite(bucketed).all() and np.all(bucketed[:, ~VALID] == 0)
  np.testing.assert_allclose(bucketed, full, rtol=1e-5, atol=1e-4)
  assert np.abs(bucketed[0] - bucketed[1])[VALID].max() > 1e-4     # the latent is used
  # Same bucket, other slot order of the valid actors within it: bitwise the same.
  np.testing.assert_array_equal(_sample(s, 0, bucket=N), full)


@pytest.mark.parametrize("chunk", [1, 2, 3])
def test_chunks_give_the_same_samples(chunk):
  """Any chunk (the last one padded or not) gives the samples of one chunk: bitwise where
  the shapes are the same (a rerun), to float rounding across chunk sizes (XLA:CPU picks
  its dot kernels by shape)."""
  one = _sample(7, 7)
  np.testing.assert_allclose(_sample(7, chunk), one, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(_sample(7, chunk), _sample(7, chunk))


def test_sampler_inside_jit_matches_and_is_deterministic():
  """Inside a trace `valid` is abstract: no bucketing, the same samples."""
  jitted = jax.jit(lambda x, xy, yaw, v: sampling.sample_scenes(MODEL, VARS, x, xy, yaw, v,
                                                                RNG, 5, 2))
  np.testing.assert_allclose(np.asarray(jitted(*SCENE)), _sample(5, 2), rtol=1e-5, atol=1e-4)
  np.testing.assert_array_equal(_sample(5, 2), _sample(5, 2))


def test_batched_scenes_bucket_to_the_largest():
  a, b = _scene(2), _scene(3, nv=5)
  batch = tuple(jnp.stack([u, v]) for u, v in zip(a, b))
  got = np.asarray(sampling.sample_scenes(MODEL, VARS, *batch, RNG, 4, 0))
  ref = np.asarray(sampling.sample_scenes(MODEL, VARS, *batch, RNG, 4, 0, 0))
  assert got.shape == (4, 2, N, CFG.data.num_future, 2)
  np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)
  assert np.all(got[:, 1][:, ~np.asarray(b[3])] == 0)


# ---------------------------------------------------------------- the kNN graph
H = 16
SIM_DENSE = sim.SIM(hidden=H, out_dim=5)
SIM_P = SIM_DENSE.init(jax.random.PRNGKey(1), jnp.zeros((N, H)), SCENE[1], SCENE[2], SCENE[3])
HS = jax.random.normal(jax.random.PRNGKey(2), (N, H))


def _sim(neighbours=0, radius_m=0.0, h=HS, scene=SCENE):
  mod = sim.SIM(hidden=H, out_dim=5, neighbours=neighbours, radius_m=radius_m)
  return np.asarray(jax.jit(mod.apply)(SIM_P, h, scene[1], scene[2], scene[3]))


def test_knn_graph_with_every_neighbour_is_the_full_graph():
  dense = _sim()
  for k in (NV - 1, N, 40):
    np.testing.assert_allclose(_sim(k), dense, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(_sim(0, radius_m=1e4), dense, rtol=1e-5, atol=1e-5)
  assert np.abs(_sim(2) - dense)[VALID].max() > 1e-4        # k = 2 is another graph
  assert np.all(_sim(2)[~VALID] == 0) and np.isfinite(_sim(2)).all()


def test_knn_receiver_hears_only_its_k_nearest_within_radius():
  k, xy = 3, np.asarray(SCENE[1])
  idx, slot = graph.knn(SCENE[1], SCENE[3], k)
  v = int(np.flatnonzero(VALID)[0])
  heard = set(np.asarray(idx[v])[np.asarray(slot[v])].tolist())
  far = [u for u in np.flatnonzero(VALID) if u != v and u not in heard]
  h2 = HS.at[np.asarray(far)].add(10.0)          # change every actor v does not hear
  np.testing.assert_array_equal(_sim(k, h=h2)[v], _sim(k)[v])
  assert np.abs(_sim(k, h=HS.at[sorted(heard)[0]].add(10.0))[v] - _sim(k)[v]).max() > 1e-4
  # A radius below the nearest neighbour's distance leaves v alone: its message is 0.
  d = np.linalg.norm(xy[VALID] - xy[v], axis=-1)
  r = float(np.sort(d)[1]) * 0.5
  alone = _sim(k, radius_m=r)[v]
  h_other = HS.at[np.flatnonzero(VALID)[1:]].add(10.0)
  np.testing.assert_array_equal(_sim(k, radius_m=r, h=h_other)[v], alone)
  _, slot_r = graph.knn(SCENE[1], SCENE[3], k, radius_m=r)
  assert not bool(slot_r[v].any())


@FAST
@given(st.permutations(list(range(N))), st.floats(-math.pi, math.pi), st.floats(-50, 50))
def test_knn_sim_permutation_and_se2_invariance(perm, theta, shift):
  """Relabelling the actors permutes the outputs; a rigid motion of the scene changes nothing
  (up to exact distance ties, absent in random scenes)."""
  perm = np.asarray(perm)
  base = _sim(4)
  x, xy, yaw, v = SCENE
  moved = geometry.from_frame(jnp.where(v[:, None], xy, 0.0), jnp.asarray([shift, -shift]),
                              jnp.asarray(theta))
  scene2 = (x[perm], moved[perm], (yaw + theta)[perm], v[perm])
  got = _sim(4, h=HS[perm], scene=scene2)
  np.testing.assert_allclose(got, base[perm], rtol=1e-4, atol=2e-4)


def test_knn_sim_broadcasts_extra_sample_axes():
  """h with extra leading sample axes against one scene's poses (the heads' decoders): each
  sample's output is that of the SIM run on it alone."""
  hs = jnp.stack([HS, HS * 0.5 + 1.0, -HS])
  mod = sim.SIM(hidden=H, out_dim=5, neighbours=3)
  got = np.asarray(jax.jit(mod.apply)(SIM_P, hs, SCENE[1], SCENE[2], SCENE[3]))
  assert got.shape == (3, N, 5)
  for i in range(3):
    np.testing.assert_allclose(got[i], _sim(3, h=hs[i]), rtol=1e-5, atol=1e-5)


def test_masked_max_axes():
  m = jnp.arange(24.0).reshape(2, 3, 4)
  mask = jnp.asarray([[True, False, True], [False, False, False]])
  got = np.asarray(graph.masked_max(m, mask, axis=-2, offset=1.0))
  np.testing.assert_array_equal(got, [[9.0, 10.0, 11.0, 12.0], [0.0, 0.0, 0.0, 0.0]])
  with pytest.raises(ValueError, match="axis"):
    graph.masked_max(m, mask, axis=-1)


def test_sparse_model_samples():
  """A model with `sim_neighbours` = 4 samples finite, bucketed, chunk-invariant scenes."""
  cfg = test_config.get_config()
  cfg.model.sim_neighbours = 4
  model = ilvm.build_model(cfg)
  a = _sample(6, 2, model=model)
  b = _sample(6, 6, model=model)
  np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
  assert np.isfinite(a).all() and np.all(a[:, ~VALID] == 0)
  assert np.abs(a - _sample(6, 6))[:, VALID].max() > 1e-4    # another graph than dense


def test_sample_temperature_scales_the_prior_noise():
  """`model.sample_temperature` tau: Z = mu + tau sigma eps. Near 0 every sample decodes the
  prior mean (`ILVM.forecast`'s deterministic path); the samples' spread grows with tau."""
  def model_at(tau):
    cfg = test_config.get_config()
    cfg.model.sample_temperature = tau
    return ilvm.build_model(cfg)

  cold = _sample(4, model=model_at(1e-9))
  x, xy, yaw, v = SCENE
  mu, _ = MODEL.apply(VARS, x, xy, yaw, v, method=ilvm.ILVM.prior)
  mean = np.asarray(MODEL.apply(VARS, x, mu, xy, yaw, v, method=ilvm.ILVM.decode))
  np.testing.assert_allclose(cold[:, VALID], np.broadcast_to(mean[VALID], cold[:, VALID].shape),
                             atol=1e-4)
  spread = lambda a: float(np.std(a[:, VALID], axis=0).mean())
  np.testing.assert_array_equal(_sample(4, model=model_at(1.0)), _sample(4))
  assert spread(cold) < 1e-4 < spread(_sample(4)) < spread(_sample(4, model=model_at(2.0)))


@pytest.mark.parametrize("tau", [0.0, -1.0, float("inf"), True])
def test_bad_sample_temperature_names_the_key(tau):
  cfg = test_config.get_config().to_dict()   # rebuilt untyped: a ConfigDict refuses a bool
  cfg["model"]["sample_temperature"] = 1.5
  as_config = lambda d: ml_collections.ConfigDict(d, type_safe=False)
  eval_lib.validate_eval_config(as_config(cfg))
  cfg["model"]["sample_temperature"] = tau
  with pytest.raises(ValueError, match="config key 'model.sample_temperature'"):
    eval_lib.validate_eval_config(as_config(cfg))


# ---------------------------------------------------------------- correlated actor noise
def _corr_model(rho, length_m=20.0):
  cfg = test_config.get_config()
  cfg.model.sample_correlation = rho
  cfg.model.sample_correlation_m = length_m
  return ilvm.build_model(cfg)


def test_noise_root_squares_to_the_kernel_with_unit_marginals_and_identity_padding():
  _, xy, _, v = SCENE
  root = np.asarray(sampling.noise_sqrt_covariance(xy, v, 0.8, 10.0), np.float64)
  k = root @ root.T
  np.testing.assert_allclose(np.diag(k), 1.0, atol=1e-5)          # each actor's prior marginal
  np.testing.assert_allclose(root, root.T, atol=1e-6)             # the symmetric root
  xyv = np.asarray(xy, np.float64)[VALID]
  d2 = np.sum((xyv[:, None] - xyv[None]) ** 2, -1)
  want = 0.8 * np.exp(-d2 / 200.0) + 0.2 * np.eye(len(xyv))
  np.testing.assert_allclose(k[np.ix_(VALID, VALID)], want, atol=1e-5)
  np.testing.assert_allclose(root[np.ix_(~VALID, ~VALID)], np.eye(int((~VALID).sum())),
                             atol=1e-6)
  assert np.all(root[np.ix_(VALID, ~VALID)] == 0)
  assert want[~np.eye(len(xyv), dtype=bool)].max() > 0.3         # some pairs are close


def test_correlated_samples_keep_the_sampler_properties():
  """rho = 0 is the independent sampler, z_s = mu + sigma eps_s with eps_s drawn from
  sample_keys(rng)[s] (the default, rho > 0, differs); rho > 0: bucketing and chunks leave
  the samples as they are, padded actors stay 0 (permutation: the next test)."""
  independent = _sample(3, model=_corr_model(0.0))
  x, xy, yaw, v = SCENE
  mu, sigma = MODEL.apply(VARS, x, xy, yaw, v, method=ilvm.ILVM.prior)
  for s, key in enumerate(sampling.sample_keys(RNG, 3)):
    z = mu + sigma * jax.random.normal(key, mu.shape, mu.dtype)
    want = np.asarray(MODEL.apply(VARS, x, z, xy, yaw, v, method=ilvm.ILVM.decode))
    np.testing.assert_allclose(independent[s][VALID], want[VALID], rtol=1e-5, atol=1e-4)
  assert np.abs(independent - _sample(3))[:, VALID].max() > 1e-3   # the default correlates
  m = _corr_model(0.7)
  full, bucketed = _sample(5, 0, bucket=0, model=m), _sample(5, 0, bucket=8, model=m)
  np.testing.assert_allclose(bucketed, full, rtol=1e-5, atol=1e-4)
  np.testing.assert_allclose(_sample(5, 2, model=m), bucketed, rtol=1e-5, atol=1e-4)
  assert np.isfinite(full).all() and np.all(full[:, ~VALID] == 0)
  assert np.abs(full - _sample(5, model=_corr_model(0.0)))[:, VALID].max() > 1e-3


def test_correlated_noise_is_permutation_equivariant():
  _, xy, _, v = SCENE
  perm = np.random.default_rng(3).permutation(N)
  eps = jax.random.normal(jax.random.PRNGKey(1), (N, 4))
  root = sampling.noise_sqrt_covariance(xy, v, 0.6, 15.0)
  root_p = sampling.noise_sqrt_covariance(xy[perm], v[perm], 0.6, 15.0)
  np.testing.assert_allclose(sampling.correlate_noise(eps[perm], root_p),
                             np.asarray(sampling.correlate_noise(eps, root))[perm], atol=1e-5)


@pytest.mark.parametrize("key,value", [("sample_correlation", 1.0),
                                       ("sample_correlation", -0.1),
                                       ("sample_correlation", True),
                                       ("sample_correlation_m", 0.0)])
def test_bad_sample_correlation_names_the_key(key, value):
  cfg = test_config.get_config().to_dict()
  as_config = lambda d: ml_collections.ConfigDict(d, type_safe=False)
  eval_lib.validate_eval_config(as_config(cfg))
  cfg["model"][key] = value
  with pytest.raises(ValueError, match=f"config key 'model.{key}'"):
    eval_lib.validate_eval_config(as_config(cfg))
