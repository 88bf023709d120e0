"""Properties of the forecasting heads (ilvm_jax.heads): interface, masking, training signal,
samplers (deterministic decoder, constant noise, causal auto-regression), equivariance and
padding invariance. Tiny sizes from configs/test.py.
"""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs import test as test_config
from ilvm_jax.heads import AUTOREGRESSIVE_HEADS, HEADS, IMPLICIT_HEADS, gaussian, make_head
from ilvm_jax.heads.autoregressive import knn

CFG = test_config.get_config().model
B, N, T, S = 2, 5, 4, 3
D = CFG.actor_feature_dim
SIM_HEADS = ("ilvm", "m1_explicit", "m2_fixed_prior", "m3_mlp_latent", "m4_mlp_decoder",
             "spagnn")
KEY = jax.random.PRNGKey(7)


def _batch(seed=0, n_valid=(4, 3)):
  k = jax.random.split(jax.random.PRNGKey(seed), 5)
  x = jax.random.normal(k[0], (B, N, D))
  xy = jax.random.normal(k[1], (B, N, 2)) * 15.0
  yaw = jax.random.uniform(k[2], (B, N), minval=-math.pi, maxval=math.pi)
  valid = jnp.arange(N)[None] < jnp.asarray(n_valid)[:, None]
  tgt = jnp.cumsum(jax.random.normal(k[3], (B, N, T, 2)) + jnp.array([3.0, 0.0]), axis=-2)
  tv = jnp.ones((B, N, T), bool).at[0, 1, 2:].set(False)
  return dict(x=x, xy=xy, yaw=yaw, valid=valid, target=tgt, target_valid=tv)


BATCH = _batch()


def _args(b):
  return b["x"], b["xy"], b["yaw"], b["valid"]


@functools.lru_cache(maxsize=None)
def _setup(name):
  """(head, params, jitted loss-and-grad (params, batch, key, beta))."""
  head = make_head(name, CFG, T)
  params = head.init({"params": jax.random.PRNGKey(0), "sample": KEY}, *_args(BATCH),
                     BATCH["target"], BATCH["target_valid"], 0.0, method="loss")

  def loss_fn(p, b, key, beta):
    return head.apply(p, *_args(b), b["target"], b["target_valid"], beta, method="loss",
                      rngs={"sample": key})

  return head, params, jax.jit(jax.value_and_grad(loss_fn, has_aux=True))


def _noise(head, params, num_samples=S, seed=3):
  return head.apply(params, num_samples, (B, N), method="draw_noise",
                    rngs={"sample": jax.random.PRNGKey(seed)})


def _swn(head, params, b, noise):
  return head.apply(params, *_args(b), noise, method="sample_with_noise")


# ---------------------------------------------------------------- interface
def test_make_head_errors():
  with pytest.raises(ValueError, match="'head'"):
    make_head("nope", CFG, T)
  bare = CFG.copy_and_resolve_references()
  del bare["heads"]
  with pytest.raises(ValueError, match="model.heads"):
    make_head("ilvm", bare, T)


@pytest.mark.parametrize("name", sorted(HEADS))
def test_loss_finite_and_zero_valid(name):
  head, params, vg = _setup(name)
  (loss, metrics), grads = vg(params, BATCH, KEY, 0.05)
  assert np.isfinite(float(loss)) and float(loss) != 0.0
  assert {"loss", "recon", "kl", "num_actors"} <= set(metrics)
  assert float(metrics["num_actors"]) == 7.0
  assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))
  # No valid actor, and padding full of NaN / inf: loss 0, gradients finite and 0.
  bad = dict(BATCH, valid=jnp.zeros((B, N), bool), x=jnp.full((B, N, D), jnp.nan),
             xy=jnp.full((B, N, 2), jnp.inf), target=jnp.full((B, N, T, 2), jnp.nan))
  (loss0, m0), grads0 = vg(params, bad, KEY, 0.05)
  assert float(loss0) == 0.0 and float(m0["num_actors"]) == 0.0
  for g in jax.tree.leaves(grads0):
    assert np.isfinite(np.asarray(g)).all()
    np.testing.assert_array_equal(np.asarray(g), 0.0)


@pytest.mark.parametrize("name", sorted(HEADS))
def test_sample_shape_and_padding_zero(name):
  head, params, _ = _setup(name)
  y = head.apply(params, *_args(BATCH), S, method="sample", rngs={"sample": KEY})
  assert y.shape == (S, B, N, T, 2)
  assert np.isfinite(np.asarray(y)).all()
  np.testing.assert_array_equal(np.asarray(y)[:, ~np.asarray(BATCH["valid"])], 0.0)
  # Samples differ (the head is stochastic) and 'sample' = 'sample_with_noise'('draw_noise').
  yv = np.asarray(y)[:, np.asarray(BATCH["valid"])]
  assert np.abs(yv[0] - yv[1]).max() > 1e-4
  noise = head.apply(params, S, (B, N), method="draw_noise", rngs={"sample": KEY})
  np.testing.assert_allclose(_swn(head, params, BATCH, noise), y, atol=1e-5)


@pytest.mark.parametrize("name", sorted(HEADS))
def test_adam_reduces_loss(name):
  _, params, vg = _setup(name)
  opt = optax.adam(1e-2)
  state = opt.init(params)
  losses = []
  for _ in range(12):
    (loss, _), grads = vg(params, BATCH, KEY, 0.05)
    losses.append(float(loss))
    updates, state = opt.update(grads, state, params)
    params = optax.apply_updates(params, updates)
  assert losses[-1] < 0.8 * losses[0], losses


# ---------------------------------------------------------------- latent heads
@pytest.mark.parametrize("name", sorted(IMPLICIT_HEADS) + ["m1_explicit"])
def test_decoder_deterministic_given_z(name):
  head, params, _ = _setup(name)
  z = jax.random.normal(jax.random.PRNGKey(5), (B, N, CFG.latent_dim))
  run = lambda z, seed: np.asarray(head.apply(params, BATCH["x"], z, BATCH["xy"], BATCH["yaw"],
                                              BATCH["valid"], method="sample_given_z",
                                              rngs={"sample": jax.random.PRNGKey(seed)}))
  a, b, c = run(z, 0), run(z, 1), run(z + 1.0, 0)
  v = np.asarray(BATCH["valid"])
  assert np.abs(c[v] - a[v]).max() > 1e-4           # the output does depend on z
  if name == "m1_explicit":                         # explicit: sampling continues after z
    assert np.abs(b[v] - a[v]).max() > 1e-3
  else:
    np.testing.assert_array_equal(a, b)


def test_fixed_prior_is_standard_normal():
  head, params, _ = _setup("m2_fixed_prior")
  mu, sigma = head.apply(params, *_args(BATCH), method="prior")
  np.testing.assert_array_equal(mu, 0.0)
  np.testing.assert_array_equal(sigma, 1.0)
  head, params, _ = _setup("ilvm")
  mu, _ = head.apply(params, *_args(BATCH), method="prior")
  assert np.abs(np.asarray(mu)[np.asarray(BATCH["valid"])]).max() > 1e-4


def test_mlp_latent_has_no_interactions():
  """M3's prior of actor 0 ignores the other actors; ILVM's SIM prior does not."""
  moved = dict(BATCH, x=BATCH["x"].at[:, 1:].add(1.0), xy=BATCH["xy"].at[:, 1:].add(5.0))
  for name, independent in (("m3_mlp_latent", True), ("ilvm", False)):
    head, params, _ = _setup(name)
    mu0, _ = head.apply(params, *_args(BATCH), method="prior")
    mu1, _ = head.apply(params, *_args(moved), method="prior")
    diff = float(jnp.abs(mu0[:, 0] - mu1[:, 0]).max())
    assert (diff < 1e-6) if independent else (diff > 1e-4), (name, diff)


# ---------------------------------------------------------------- Gaussians and samplers
def test_gaussian_helpers():
  r = np.random.default_rng(0)
  mu = jnp.asarray(r.normal(size=(3, 2)), jnp.float32)
  sigma = jnp.asarray(r.uniform(0.5, 2.0, size=(3, 2)), jnp.float32)
  rho = jnp.asarray([-0.7, 0.0, 0.9], jnp.float32)
  chol = np.asarray(gaussian.cholesky(sigma, rho))
  for i in range(3):
    sx, sy = float(sigma[i, 0]), float(sigma[i, 1])
    cov = np.array([[sx * sx, rho[i] * sx * sy], [rho[i] * sx * sy, sy * sy]])
    np.testing.assert_allclose(chol[i] @ chol[i].T, cov, rtol=1e-5, atol=1e-6)
    y = np.array([0.3, -1.2])
    d = y - np.asarray(mu[i])
    ref = 0.5 * d @ np.linalg.solve(cov, d) + 0.5 * np.log(np.linalg.det(cov)) + np.log(2 * np.pi)
    np.testing.assert_allclose(gaussian.nll(jnp.asarray(y, jnp.float32), mu[i], sigma[i], rho[i]),
                               ref, rtol=1e-5)
    eps = jax.random.normal(jax.random.PRNGKey(i), (20000, 2))
    smp = np.asarray(gaussian.transform_noise(mu[i], sigma[i], rho[i], eps))
    np.testing.assert_allclose(np.cov(smp.T), cov, rtol=0.05, atol=0.03)


def _set_output(params, path, t_axis_shape, row):
  """Zero the kernel of the Dense at `path` and set its bias to `row` for every waypoint."""
  p = jax.tree.map(lambda a: a, params)
  d = p["params"]
  for k in path:
    d = d[k]
  d["kernel"] = jnp.zeros_like(d["kernel"])
  d["bias"] = jnp.broadcast_to(jnp.asarray(row, jnp.float32), t_axis_shape + (5,)).reshape(-1)
  return p


@pytest.mark.parametrize("name,path,shape", [
    ("spagnn", ("sims_0", "out_1"), (T,)),
    ("mtp", ("traj_out", "in_0"), (CFG.heads.num_modes, T)),
    ("m1_explicit", ("decoder", "sim", "out_1"), (T,)),
])
def test_constant_noise_sampler(name, path, shape):
  """Mean 0 and a constant covariance over t: the constant-noise sampler draws the SAME
  waypoint at every t; M1's ancestral sampler draws every waypoint independently."""
  head, params, _ = _setup(name)
  p = _set_output(params, path, shape, [0.0, 0.0, 1.0, -0.5, 0.8])
  y = np.asarray(head.apply(p, *_args(BATCH), S, method="sample", rngs={"sample": KEY}))
  yv = y[:, np.asarray(BATCH["valid"])]                               # (S, actors, T, 2)
  spread_t = np.abs(yv - yv[:, :, :1]).max()
  assert np.abs(yv).max() > 0.1                                       # noise was applied
  if name == "m1_explicit":
    assert spread_t > 0.1
  else:
    assert spread_t < 1e-5
    assert np.abs(yv[0] - yv[1]).max() > 0.1                          # differs across samples


# ---------------------------------------------------------------- auto-regressive heads
def test_knn():
  xy = jnp.asarray([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0], [2.5, 0.0], [0.5, 0.0]])
  valid = jnp.asarray([True, True, True, True, False])
  idx, slot = knn(xy, valid, 4)
  np.testing.assert_array_equal(idx[0, :3], [1, 3, 2])               # nearest first, no self
  np.testing.assert_array_equal(slot[0], [True, True, True, False])  # 3 valid others only
  assert not bool(slot[4].any())                                     # padded receiver


@pytest.mark.parametrize("name", AUTOREGRESSIVE_HEADS)
def test_autoregressive_causal_and_social(name):
  """Changing actor 0's noise at step t changes nothing before t, changes actor 0 at t,
  nobody else at t (steps are parallel over actors), and its neighbours after t."""
  head, params, _ = _setup(name)
  noise = _noise(head, params)
  t = 1
  y0 = np.asarray(_swn(head, params, BATCH, noise))
  pert = {"steps": noise["steps"].at[:, :, 0, t, :].add(3.0)}
  y1 = np.asarray(_swn(head, params, BATCH, pert))
  np.testing.assert_array_equal(y1[..., :t, :], y0[..., :t, :])
  assert np.abs(y1[:, :, 0, t] - y0[:, :, 0, t]).min() > 1e-3
  np.testing.assert_array_equal(y1[:, :, 1:, t], y0[:, :, 1:, t])
  assert np.abs(y1[:, :, 1:4, t + 1] - y0[:, :, 1:4, t + 1]).max() > 1e-4


@pytest.mark.parametrize("name", AUTOREGRESSIVE_HEADS)
def test_autoregressive_noisy_teacher_forcing(name):
  _, params, vg = _setup(name)
  (l1, _), _ = vg(params, BATCH, jax.random.PRNGKey(1), 0.0)
  (l2, _), _ = vg(params, BATCH, jax.random.PRNGKey(2), 0.0)
  assert abs(float(l1) - float(l2)) > 1e-4         # the conditioning states are perturbed
  quiet = CFG.copy_and_resolve_references()
  quiet.heads.ar_noise_m = 0.0
  head = make_head(name, quiet, T)
  f = lambda k: float(head.apply(params, *_args(BATCH), BATCH["target"], BATCH["target_valid"],
                                 0.0, method="loss", rngs={"sample": k})[0])
  assert f(jax.random.PRNGKey(1)) == f(jax.random.PRNGKey(2))


@pytest.mark.parametrize("name", AUTOREGRESSIVE_HEADS + ("ilvm", "spagnn"))
def test_permutation_equivariance(name):
  head, params, _ = _setup(name)
  noise = _noise(head, params)
  perm = jnp.asarray([3, 0, 4, 2, 1])
  pb = {k: jnp.take(v, perm, axis=1) for k, v in BATCH.items()}
  pn = {k: jnp.take(v, perm, axis=2) for k, v in noise.items()}
  y = _swn(head, params, BATCH, noise)
  yp = _swn(head, params, pb, pn)
  np.testing.assert_allclose(yp, jnp.take(y, perm, axis=2), atol=1e-4)


@pytest.mark.parametrize("name", SIM_HEADS + AUTOREGRESSIVE_HEADS)
def test_padding_invariance(name):
  """Padded actors holding garbage (inserted before, between and after the real ones)
  change nothing for the real actors."""
  head, params, _ = _setup(name)
  noise = _noise(head, params)
  # New actor order: [pad, a0, a1, pad, a2, a3, a4, pad]; old actor j -> position pos[j].
  pos = np.asarray([1, 2, 4, 5, 6])
  n2 = 8

  def spread(a, axis, fill):
    shape = list(a.shape)
    shape[axis] = n2
    out = jnp.full(shape, fill, a.dtype)
    idx = [slice(None)] * a.ndim
    idx[axis] = pos
    return out.at[tuple(idx)].set(a)

  pb = {k: spread(v, 1, (False if v.dtype == bool else 1e3)) for k, v in BATCH.items()}
  pb["x"] = pb["x"].at[:, 0].set(jnp.nan)
  pn = {k: spread(v, 2, 7.0) for k, v in noise.items()}
  y = np.asarray(_swn(head, params, BATCH, noise))
  yp = np.asarray(_swn(head, params, pb, pn))
  v = np.asarray(BATCH["valid"])
  np.testing.assert_allclose(yp[:, :, pos][:, v], y[:, v], atol=1e-4)
  assert np.isfinite(yp).all()
  if name == "spagnn":  # deterministic loss: padding-invariant too
    (l0, _), _ = _setup(name)[2](params, BATCH, KEY, 0.05)
    (l1, _), _ = _setup(name)[2](params, pb, KEY, 0.05)
    np.testing.assert_allclose(float(l1), float(l0), rtol=1e-5)
