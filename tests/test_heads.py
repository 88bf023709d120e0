"""Properties of the forecasting heads (ilvm_jax.heads): interface, masking, training signal,
samplers (deterministic decoder, constant noise, causal auto-regression), equivariance and
padding invariance. Tiny sizes from configs/test.py.

Compilation dominates on the shared CPU, so each head is compiled ONCE (at XLA optimisation
level 0): `_probe(name)`
jits one program that initialises the head, runs Adam steps on a stacked (real, empty)
batch pair, and evaluates every sampler variant the tests need (vmapped over variants);
the tests assert properties of its outputs. Every property is paired with a check that
would fail if the property were vacuous (outputs do depend on the perturbed input, etc.).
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
from ilvm_jax.model.graph import knn
from ilvm_jax.heads.latent_head import LatentHead

CFG = test_config.get_config().model
B, N, T, S = 2, 5, 4, 3
D = CFG.actor_feature_dim
SIM_HEADS = ("ilvm", "m1_explicit", "m2_fixed_prior", "m3_mlp_latent", "m4_mlp_decoder",
             "spagnn")
PADDED_HEADS = SIM_HEADS + AUTOREGRESSIVE_HEADS
CHUNKED_HEADS = ("ilvm", "m1_explicit")
ADAM_STEPS = 12
AR_STEP = 1                     # step whose noise the causality test perturbs (actor 0)
PERM = np.asarray([3, 0, 4, 2, 1])
PAD_POS = np.asarray([1, 2, 4, 5, 6])   # old actor j -> position PAD_POS[j] of 8
N_PAD = 8
KEY = jax.random.PRNGKey(7)
# Constant-noise test: (Dense path of the per-waypoint output, leading shape of its bias).
CONST_OUT = {"spagnn": (("sims_0", "out_1"), (T,)),
             "mtp": (("traj_out", "in_0"), (CFG.heads.num_modes, T)),
             "m1_explicit": (("decoder", "sim", "out_1"), (T,))}
CONST_ROW = [0.0, 0.0, 1.0, -0.5, 0.8]   # raw (mean 0, sigmas, rho), the same for every t


def _batch(seed=0, n_valid=(4, 3)):
  r = np.random.default_rng(seed)
  valid = np.arange(N)[None] < np.asarray(n_valid)[:, None]
  tgt = np.cumsum(r.normal(size=(B, N, T, 2)) + [3.0, 0.0], axis=-2)
  tv = np.ones((B, N, T), bool)
  tv[0, 1, 2:] = False
  b = dict(x=r.normal(size=(B, N, D)), xy=r.normal(size=(B, N, 2)) * 15.0,
           yaw=r.uniform(-math.pi, math.pi, (B, N)), valid=valid, target=tgt, target_valid=tv)
  return {k: jnp.asarray(v, bool if v.dtype == bool else jnp.float32) for k, v in b.items()}


BATCH = _batch()
BAD = dict(BATCH, valid=jnp.zeros((B, N), bool), x=jnp.full((B, N, D), jnp.nan),
           xy=jnp.full((B, N, 2), jnp.inf), target=jnp.full((B, N, T, 2), jnp.nan))
MOVED = dict(BATCH, x=BATCH["x"].at[:, 1:].add(1.0), xy=BATCH["xy"].at[:, 1:].add(5.0))


def _args(b):
  return b["x"], b["xy"], b["yaw"], b["valid"]


def _stack(*trees):
  return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def _spread(a, axis, fill):
  """Actors along `axis` -> N_PAD slots: old actor j at PAD_POS[j], `fill` elsewhere."""
  shape = list(a.shape)
  shape[axis] = N_PAD
  idx = [slice(None)] * a.ndim
  idx[axis] = PAD_POS
  return jnp.full(shape, fill, a.dtype).at[tuple(idx)].set(a)


PADDED = {k: _spread(v, 1, False if v.dtype == bool else 1e3) for k, v in BATCH.items()}
PADDED["x"] = PADDED["x"].at[:, 0].set(jnp.nan)
PERMUTED = {k: jnp.take(v, PERM, axis=1) for k, v in BATCH.items()}


def _set_output(params, path, lead_shape):
  """Zero the kernel of the Dense at `path`, its bias CONST_ROW for every waypoint."""
  params = jax.tree.map(lambda a: a, params)       # new containers, shared leaves
  d = params["params"]
  for k in path:
    d = d[k]
  d["kernel"] = jnp.zeros_like(d["kernel"])
  d["bias"] = jnp.broadcast_to(jnp.asarray(CONST_ROW, jnp.float32), lead_shape + (5,)).reshape(-1)
  return params


def _compile(fn, *args):
  """jit + compile at XLA backend optimisation level 0: ~40% less compile time on the CPU
  (measured), same results; run time is negligible at these sizes."""
  return jax.jit(fn).lower(*args).compile(compiler_options={"xla_backend_optimization_level": 0})


def _init_params(head, key):
  """Parameters with the shapes of `head.init` (traced by `jax.eval_shape`, never compiled:
  compiling flax's initialisers costs ~15 s per head on the shared CPU), drawn with numpy:
  kernels N(0, 1 / fan_in), biases 0. The properties tested hold for any parameters."""
  shapes = jax.eval_shape(lambda: head.init(
      {"params": jax.random.PRNGKey(0), "sample": key}, *_args(BATCH), BATCH["target"],
      BATCH["target_valid"], 0.0, method="loss"))
  r = np.random.default_rng(0)

  def draw(path, leaf):
    if jax.tree_util.keystr(path[-1:]).find("bias") >= 0 or len(leaf.shape) < 2:
      return jnp.zeros(leaf.shape, leaf.dtype)
    fan_in = int(np.prod(leaf.shape[:-1]))
    return jnp.asarray(r.normal(size=leaf.shape) / np.sqrt(fan_in), leaf.dtype)

  return jax.tree_util.tree_map_with_path(draw, shapes)


@functools.lru_cache(maxsize=None)
def _probe(name):
  """Everything the tests read about head `name`, from one compiled program (numpy dict)."""
  head = make_head(name, CFG, T)
  key = KEY

  def loss_fn(p, b, k, beta=0.05):
    return head.apply(p, *_args(b), b["target"], b["target_valid"], beta, method="loss",
                      rngs={"sample": k})

  vg_pair = jax.vmap(jax.value_and_grad(loss_fn, has_aux=True), in_axes=(None, 0, None))
  swn = lambda p, b, nz: head.apply(p, *_args(b), nz, method="sample_with_noise")

  def run(params):
    out = {}
    opt = optax.adam(1e-2)
    pair = _stack(BATCH, BAD)

    def step(carry, _):
      p, s = carry
      (loss, metrics), g = vg_pair(p, pair, key)
      finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(g)]))
      bad_max = jnp.max(jnp.stack([jnp.max(jnp.abs(a[1])) for a in jax.tree.leaves(g)]))
      u, s = opt.update(jax.tree.map(lambda a: a[0], g), s, p)
      return (optax.apply_updates(p, u), s), (loss, metrics, finite, bad_max)

    (trained, _), (out["loss"], out["metrics"], out["grads_finite"], out["bad_grad_max"]) = (
        jax.lax.scan(step, (params, opt.init(params)), None, length=ADAM_STEPS))
    del trained

    noise = head.apply(params, S, (B, N), method="draw_noise", rngs={"sample": key})
    pert = dict(noise)
    if "steps" in noise:
      pert["steps"] = noise["steps"].at[:, :, 0, AR_STEP, :].add(3.0)
    perm = {k: jnp.take(v, PERM, axis=2) for k, v in noise.items()}
    p_const = (_set_output(params, *CONST_OUT[name]) if name in CONST_OUT else params)
    variants = (_stack(params, params, params, p_const), _stack(BATCH, BATCH, PERMUTED, BATCH),
                _stack(noise, pert, perm, noise))
    out["y"] = jax.vmap(swn)(*variants)          # (4, S, B, N, T, 2): base, pert, perm, const

    if name in PADDED_HEADS:
      out["y_pad"] = swn(params, PADDED, {k: _spread(v, 2, 7.0) for k, v in noise.items()})
    if name in CHUNKED_HEADS:                    # S = 3 decoded in chunks of 2 (one padded)
      chunked = CFG.copy_and_resolve_references()
      chunked.sample_chunk = 2
      out["y_chunked"] = make_head(name, chunked, T).apply(
          params, *_args(BATCH), noise, method="sample_with_noise")
    if name == "spagnn":                         # deterministic loss: padding-invariant too
      out["loss_pad"] = loss_fn(params, PADDED, key)[0]
    if name in AUTOREGRESSIVE_HEADS:
      keys = jnp.stack([jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
      out["loss_keys"] = jax.vmap(lambda k: loss_fn(params, BATCH, k)[0])(keys)
    if isinstance(head, LatentHead):
      z = jax.random.normal(jax.random.PRNGKey(5), (B, N, CFG.latent_dim))
      keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1), jax.random.PRNGKey(0)])
      out["y_given_z"] = jax.vmap(lambda zz, k: head.apply(
          params, BATCH["x"], zz, BATCH["xy"], BATCH["yaw"], BATCH["valid"],
          method="sample_given_z", rngs={"sample": k}))(jnp.stack([z, z, z + 1.0]), keys)
      out["prior_mu"], out["prior_sigma"] = jax.vmap(
          lambda b: head.apply(params, *_args(b), method="prior"))(_stack(BATCH, MOVED))
    return out

  params = _init_params(head, key)
  return jax.tree.map(np.asarray, _compile(run, params)(params))


VALID = np.asarray(BATCH["valid"])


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
  r = _probe(name)
  loss, m = r["loss"][0], {k: v[0] for k, v in r["metrics"].items()}
  assert np.isfinite(loss[0]) and loss[0] != 0.0
  assert {"loss", "recon", "kl", "num_actors"} <= set(m)
  assert m["num_actors"][0] == 7.0 and m["loss"][0] == loss[0]
  assert r["grads_finite"].all()
  # No valid actor and NaN / inf everywhere in the padding: loss 0, gradients exactly 0.
  assert loss[1] == 0.0 and m["num_actors"][1] == 0.0
  assert (r["bad_grad_max"] == 0.0).all()


@pytest.mark.parametrize("name", sorted(HEADS))
def test_adam_reduces_loss(name):
  losses = _probe(name)["loss"][:, 0]
  assert losses[-1] < 0.8 * losses[0], losses


@pytest.mark.parametrize("name", sorted(HEADS))
def test_sample_shape_and_padding_zero(name):
  r = _probe(name)
  y = r["y"][0]
  assert y.shape == (S, B, N, T, 2)
  assert np.isfinite(y).all()
  np.testing.assert_array_equal(y[:, ~VALID], 0.0)
  assert np.abs(y[0][VALID] - y[1][VALID]).max() > 1e-4          # stochastic across samples


@pytest.mark.parametrize("name", ["mtp", "esp"])
def test_sample_method(name):
  """'sample' (jitted, num_samples static) = 'sample_with_noise'('draw_noise'), same key.
  (HeadBase.sample is shared by every head; two heads with different noise leaves.)"""
  head = make_head(name, CFG, T)
  params = _init_params(head, KEY)
  f = lambda p, k: head.apply(p, *_args(BATCH), S, method="sample", rngs={"sample": k})
  y = np.asarray(_compile(f, params, KEY)(params, KEY))
  assert y.shape == (S, B, N, T, 2)
  np.testing.assert_allclose(y, _probe(name)["y"][0], atol=1e-5)


@pytest.mark.parametrize("name", sorted(HEADS))
def test_permutation_equivariance(name):
  r = _probe(name)
  np.testing.assert_allclose(r["y"][2], r["y"][0][:, :, PERM], atol=1e-4)


@pytest.mark.parametrize("name", PADDED_HEADS)
def test_padding_invariance(name):
  """Padded actors holding garbage, inserted before, between and after the real ones,
  change nothing for the real actors."""
  r = _probe(name)
  assert np.isfinite(r["y_pad"]).all()
  np.testing.assert_allclose(r["y_pad"][:, :, PAD_POS][:, VALID], r["y"][0][:, VALID], atol=1e-4)
  if "loss_pad" in r:
    np.testing.assert_allclose(r["loss_pad"], r["loss"][0, 0], rtol=1e-5)


# ---------------------------------------------------------------- latent heads
@pytest.mark.parametrize("name", sorted(IMPLICIT_HEADS) + ["m1_explicit"])
def test_decoder_deterministic_given_z(name):
  a, b, c = _probe(name)["y_given_z"]     # (z, key 0), (z, key 1), (z + 1, key 0)
  assert np.abs(c[VALID] - a[VALID]).max() > 1e-4           # the output does depend on z
  if name == "m1_explicit":                                  # sampling continues after z
    assert np.abs(b[VALID] - a[VALID]).max() > 1e-3
  else:
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", CHUNKED_HEADS)
def test_chunked_sampling_matches(name):
  assert CFG.sample_chunk >= S                     # the base samples are one chunk
  r = _probe(name)
  np.testing.assert_allclose(r["y_chunked"], r["y"][0], atol=1e-5)


def test_priors():
  """M2: N(0, I). M3 (per-actor MLP): actor 0's prior ignores the other actors, which
  ILVM's SIM prior does not."""
  r = _probe("m2_fixed_prior")
  np.testing.assert_array_equal(r["prior_mu"], 0.0)
  np.testing.assert_array_equal(r["prior_sigma"], 1.0)
  for name, independent in (("m3_mlp_latent", True), ("ilvm", False)):
    mu = _probe(name)["prior_mu"]
    diff = np.abs(mu[0][:, 0] - mu[1][:, 0]).max()
    assert (diff < 1e-6) if independent else (diff > 1e-4), (name, diff)
    assert np.abs(mu[0][VALID]).max() > 1e-4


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
    emp = np.cov(smp.T)                               # 20000 draws: ~1% standard error
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), [sx, sy], rtol=0.03)
    np.testing.assert_allclose(emp[0, 1] / np.sqrt(emp[0, 0] * emp[1, 1]), rho[i], atol=0.03)


@pytest.mark.parametrize("name", sorted(CONST_OUT))
def test_constant_noise_sampler(name):
  """Mean 0 and one covariance for every t: the constant-noise sampler draws the SAME
  waypoint at every t; M1's ancestral sampler draws every waypoint independently."""
  y = _probe(name)["y"][3][:, VALID]                        # (S, actors, T, 2)
  assert np.abs(y).max() > 0.1                               # noise was applied
  spread_t = np.abs(y - y[:, :, :1]).max()
  if name == "m1_explicit":
    assert spread_t > 0.1
  else:
    assert spread_t < 1e-5
    assert np.abs(y[0] - y[1]).max() > 0.1                   # differs across samples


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
  nobody else at t (a step is parallel over actors), and its neighbours after t."""
  r = _probe(name)
  y0, y1, t = r["y"][0], r["y"][1], AR_STEP
  np.testing.assert_array_equal(y1[..., :t, :], y0[..., :t, :])
  assert np.abs(y1[:, :, 0, t] - y0[:, :, 0, t]).min() > 1e-3
  np.testing.assert_array_equal(y1[:, :, 1:, t], y0[:, :, 1:, t])
  assert np.abs(y1[:, :, 1:4, t + 1] - y0[:, :, 1:4, t + 1]).max() > 1e-4


@pytest.mark.parametrize("name", AUTOREGRESSIVE_HEADS)
def test_autoregressive_noisy_teacher_forcing(name):
  """The teacher-forced conditioning states are perturbed: the loss depends on the key."""
  l1, l2 = _probe(name)["loss_keys"]
  assert abs(float(l1) - float(l2)) > 1e-4
