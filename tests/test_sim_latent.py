"""Properties of the SIM and the prior / encoder / decoder (ilvm_jax.model.sim, .latent).

Tiny sizes from configs/test.py. Every property is checked against a perturbation that
WOULD change the outputs if the property were broken (see the `*_sensitive` tests).
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from configs import test as test_config
from ilvm_jax import geometry, losses
from ilvm_jax.model import graph, latent, sim
from ilvm_jax.model.specs import LatentSpec

CFG = test_config.get_config().model
N = 6           # actors (valid ones first in the base scene)
NV = 4          # of which valid
T = 10
FAST = settings(max_examples=8, deadline=None, derandomize=True)


def _scene(seed=0, n=N, nv=NV):
  k = jax.random.split(jax.random.PRNGKey(seed), 5)
  x = jax.random.normal(k[0], (n, CFG.actor_feature_dim))
  xy = jax.random.normal(k[1], (n, 2)) * 15.0
  yaw = jax.random.uniform(k[2], (n,), minval=-math.pi, maxval=math.pi)
  valid = jnp.arange(n) < nv
  z = jax.random.normal(k[3], (n, CFG.latent_dim))
  fut = jnp.cumsum(jax.random.normal(k[4], (n, T, 2)) + jnp.array([3.0, 0.0]), axis=-2)
  fv = jnp.ones((n, T), bool).at[1, 7:].set(False)
  return dict(x=x, xy=xy, yaw=yaw, valid=valid, z=z, fut=fut, fv=fv)


S0 = _scene()
_KEY = jax.random.PRNGKey(42)
SIM_MOD = sim.SIM(hidden=CFG.sim_hidden, out_dim=7)
H = jax.random.normal(jax.random.PRNGKey(3), (N, CFG.sim_hidden))
SIM_P = SIM_MOD.init(_KEY, H, S0["xy"], S0["yaw"], S0["valid"])
PRIOR = latent.Prior(LatentSpec.from_config(CFG))
PRIOR_P = PRIOR.init(_KEY, S0["x"], S0["xy"], S0["yaw"], S0["valid"])
ENC = latent.Encoder(LatentSpec.from_config(CFG))
ENC_P = ENC.init(_KEY, S0["x"], S0["fut"], S0["fv"], S0["xy"], S0["yaw"], S0["valid"])
DEC = latent.Decoder(LatentSpec.from_config(CFG), num_future=T)
DEC_P = DEC.init(_KEY, S0["x"], S0["z"], S0["xy"], S0["yaw"], S0["valid"])

sim_f = jax.jit(lambda h, xy, yaw, v: SIM_MOD.apply(SIM_P, h, xy, yaw, v))
prior_f = jax.jit(lambda x, xy, yaw, v: PRIOR.apply(PRIOR_P, x, xy, yaw, v))
enc_f = jax.jit(lambda x, f, fv, xy, yaw, v: ENC.apply(ENC_P, x, f, fv, xy, yaw, v))
dec_f = jax.jit(lambda x, z, xy, yaw, v: DEC.apply(DEC_P, x, z, xy, yaw, v))


def _all(s, h=H):
  """Outputs of all four networks on scene dict `s`, as a tuple."""
  return (sim_f(h, s["xy"], s["yaw"], s["valid"]),
          *prior_f(s["x"], s["xy"], s["yaw"], s["valid"]),
          *enc_f(s["x"], s["fut"], s["fv"], s["xy"], s["yaw"], s["valid"]),
          dec_f(s["x"], s["z"], s["xy"], s["yaw"], s["valid"]))


def _permute(s, perm, h=H):
  perm = np.asarray(perm)
  return {k: v[perm] for k, v in s.items()}, h[perm]


# ---------------------------------------------------------------- 1. determinism
def test_decoder_deterministic_and_jit_matches_eager():
  a = dec_f(S0["x"], S0["z"], S0["xy"], S0["yaw"], S0["valid"])
  b = dec_f(S0["x"], S0["z"], S0["xy"], S0["yaw"], S0["valid"])
  np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  eager = DEC.apply(DEC_P, S0["x"], S0["z"], S0["xy"], S0["yaw"], S0["valid"])
  np.testing.assert_allclose(np.asarray(a), np.asarray(eager), rtol=1e-5, atol=1e-4)
  assert a.shape == (N, T, 2)


def test_vmapped_decoding_equals_loop_over_samples():
  keys = jax.random.split(jax.random.PRNGKey(7), 5)
  mu, sigma = prior_f(S0["x"], S0["xy"], S0["yaw"], S0["valid"])
  zs = jax.vmap(lambda k: latent.sample_diag_gaussian(k, mu, sigma))(keys)
  batched = jax.jit(jax.vmap(lambda z: DEC.apply(DEC_P, S0["x"], z, S0["xy"], S0["yaw"],
                                                 S0["valid"])))(zs)
  for s, k in enumerate(keys):
    z = latent.sample_diag_gaussian(k, mu, sigma)
    np.testing.assert_allclose(np.asarray(zs[s]), np.asarray(z), rtol=0, atol=0)
    y = dec_f(S0["x"], z, S0["xy"], S0["yaw"], S0["valid"])
    np.testing.assert_allclose(np.asarray(batched[s]), np.asarray(y), rtol=1e-5, atol=1e-4)
  # Different latents give different trajectories (the latent is actually used).
  assert float(jnp.abs(batched[0] - batched[1])[:NV].max()) > 1e-4


# ---------------------------------------------------------------- 2. permutation equivariance
@FAST
@given(st.permutations(list(range(N))))
def test_permutation_equivariance(perm):
  base = _all(S0)
  s2, h2 = _permute(S0, perm)
  out = _all(s2, h2)
  for a, b in zip(base, out):
    np.testing.assert_allclose(np.asarray(a)[np.asarray(perm)], np.asarray(b),
                               rtol=1e-5, atol=2e-4)


# ---------------------------------------------------------------- 3. padding invariance
PAD = 3
_pad_floats = st.floats(-1e4, 1e4, allow_nan=False, width=32)


def _padded(s, h, vals):
  """Appends PAD padded actors whose every field is filled from `vals` (cycled)."""
  rng = np.random.default_rng(abs(hash(tuple(vals))) % 2**32)
  v = np.asarray(vals, np.float32)

  def fill(shape):
    flat = rng.choice(v, size=int(np.prod(shape)))
    return jnp.asarray(flat.reshape(shape), jnp.float32)

  out = {k: jnp.concatenate([a, fill((PAD,) + a.shape[1:]).astype(a.dtype)])
         for k, a in s.items() if k not in ("valid", "fv")}
  out["valid"] = jnp.concatenate([s["valid"], jnp.zeros(PAD, bool)])
  out["fv"] = jnp.concatenate([s["fv"], jnp.asarray(rng.random((PAD, T)) < 0.5)])
  return out, jnp.concatenate([h, fill((PAD, h.shape[-1]))])


# Jitted at the padded size once.
@FAST
@given(st.lists(_pad_floats, min_size=1, max_size=6))
def test_padding_invariance_any_values(vals):
  base = _all(S0)
  s2, h2 = _padded(S0, H, vals)
  out = _all(s2, h2)
  for a, b in zip(base, out):
    np.testing.assert_allclose(np.asarray(a)[:NV], np.asarray(b)[:NV], rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(a)[NV:N], np.asarray(b)[NV:N])  # padded in base
    assert np.all(np.isfinite(np.asarray(b)))
  # Padded actors' outputs are exactly 0 (sigmas exactly 1).
  o_sim, mu, sig, *_ , y = out
  assert np.all(np.asarray(o_sim)[N:] == 0) and np.all(np.asarray(y)[N:] == 0)
  assert np.all(np.asarray(mu)[N:] == 0) and np.all(np.asarray(sig)[N:] == 1)


def test_padding_with_nan_and_inf_is_ignored_in_values_and_gradients():
  s2, h2 = _padded(S0, H, [np.nan, np.inf, -np.inf, 3.0])
  base = _all(S0)
  out = _all(s2, h2)
  for a, b in zip(base, out):
    np.testing.assert_allclose(np.asarray(a)[:NV], np.asarray(b)[:NV], rtol=1e-5, atol=1e-4)

  def loss(p):
    y = DEC.apply(p, s2["x"], s2["z"], s2["xy"], s2["yaw"], s2["valid"])
    return jnp.sum(y ** 2)

  g = jax.grad(loss)(DEC_P)
  assert all(np.all(np.isfinite(np.asarray(l))) for l in jax.tree.leaves(g))


def test_padded_actor_never_sends_a_message():
  """Marking an actor invalid equals deleting it from the scene (SIM, every valid receiver)."""
  v = S0["valid"].at[1].set(False)
  out = sim_f(H, S0["xy"], S0["yaw"], v)
  keep = np.array([0, 2, 3])   # the remaining VALID actors, no padding at all
  ref = sim_f(H[keep], S0["xy"][keep], S0["yaw"][keep], v[keep])
  np.testing.assert_allclose(np.asarray(out)[keep], np.asarray(ref), rtol=1e-5, atol=1e-5)
  assert np.all(np.asarray(out)[1] == 0)


def test_valid_neighbours_do_send_messages():
  """Sensitivity: the invariance tests above could not pass by ignoring all neighbours."""
  base = sim_f(H, S0["xy"], S0["yaw"], S0["valid"])
  h2 = H.at[1].add(3.0)
  moved = sim_f(h2, S0["xy"].at[2].add(5.0), S0["yaw"], S0["valid"])
  assert float(jnp.abs(base[0] - moved[0]).max()) > 1e-4
  y0 = dec_f(S0["x"], S0["z"], S0["xy"], S0["yaw"], S0["valid"])
  y1 = dec_f(S0["x"], S0["z"].at[2].add(2.0), S0["xy"], S0["yaw"], S0["valid"])
  assert float(jnp.abs(y0[0] - y1[0]).max()) > 1e-5   # z_2 reaches actor 0 (scene latent)


# ---------------------------------------------------------------- 4. SE(2) invariance
@FAST
@given(st.floats(-200, 200), st.floats(-200, 200), st.floats(-math.pi, math.pi))
def test_se2_invariance(tx, ty, theta):
  s2 = dict(S0)
  rot = geometry.rotation_matrix(jnp.float32(theta))
  s2["xy"] = S0["xy"] @ rot.T + jnp.array([tx, ty], jnp.float32)
  s2["yaw"] = geometry.wrap_angle(S0["yaw"] + theta)
  base, out = _all(S0), _all(s2)
  for a, b in zip(base, out):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=2e-3)


def test_relative_pose_is_sensitive():
  """Sensitivity: moving ONE actor changes the others' outputs (poses do enter)."""
  s2 = dict(S0)
  s2["xy"] = S0["xy"].at[0].add(jnp.array([8.0, -3.0]))
  a, b = _all(S0)[0], _all(s2)[0]
  assert float(jnp.abs(a[1:NV] - b[1:NV]).max()) > 1e-4


# ---------------------------------------------------------------- 5. empty scenes
@pytest.mark.parametrize("nv", [0, 1])
def test_no_or_single_valid_actor_is_finite_with_finite_gradients(nv):
  s = _scene(seed=1, nv=nv)

  def loss(pp, pe, pd):
    mu, sig = PRIOR.apply(pp, s["x"], s["xy"], s["yaw"], s["valid"])
    qm, qs = ENC.apply(pe, s["x"], s["fut"], s["fv"], s["xy"], s["yaw"], s["valid"])
    y = DEC.apply(pd, s["x"], qm + qs, s["xy"], s["yaw"], s["valid"])
    kl = losses.gaussian_kl(qm, qs, mu, sig)
    return jnp.sum(y ** 2) + jnp.sum(kl) + jnp.sum(jnp.log(sig))

  val, grads = jax.value_and_grad(loss, argnums=(0, 1, 2))(PRIOR_P, ENC_P, DEC_P)
  assert np.isfinite(float(val))
  assert all(np.all(np.isfinite(np.asarray(l))) for l in jax.tree.leaves(grads))
  if nv == 0:
    assert float(val) == 0.0   # everything masked: y = 0, mu = 0, sigma = 1 -> KL = 0


# ---------------------------------------------------------------- helpers and variants
def test_masked_max_matches_reference_and_empty_is_zero():
  rng = np.random.default_rng(0)
  m = rng.normal(size=(2, 5, 5, 3)).astype(np.float32)
  mask = rng.random((2, 5, 5)) < 0.5
  mask[1, :, 2] = False
  got = np.asarray(graph.masked_max(jnp.asarray(m), jnp.asarray(mask)))
  for b in range(2):
    for v in range(5):
      rows = m[b, mask[b, :, v], v]
      ref = rows.max(0) if len(rows) else np.zeros(3, np.float32)
      np.testing.assert_allclose(got[b, v], ref)
  assert np.all(got[1, 2] == 0)


def test_edge_mask_has_no_self_loops_and_ignores_padding():
  m = np.asarray(graph.edge_mask(jnp.array([True, False, True])))
  np.testing.assert_array_equal(m, [[False, False, True], [False, False, False],
                                    [True, False, False]])


def test_batch_shapes():
  for lead in [(), (2, 1)]:
    s = {k: jnp.broadcast_to(v, lead + v.shape) for k, v in S0.items()}
    y = DEC.apply(DEC_P, s["x"], s["z"], s["xy"], s["yaw"], s["valid"])
    assert y.shape == lead + (N, T, 2)
    np.testing.assert_allclose(np.asarray(y.reshape((-1, N, T, 2))[0]),
                               np.asarray(dec_f(S0["x"], S0["z"], S0["xy"], S0["yaw"],
                                                S0["valid"])), rtol=1e-5, atol=1e-4)


def test_frame_round_trip():
  traj = jax.random.normal(jax.random.PRNGKey(5), (N, T, 2)) * 10
  ego = latent.actor_to_ego(traj, S0["xy"], S0["yaw"])
  np.testing.assert_allclose(np.asarray(latent.ego_to_actor(ego, S0["xy"], S0["yaw"])),
                             np.asarray(traj), atol=1e-4)
  # A point 1 m straight ahead of an actor lies along its heading in the ego frame.
  ahead = latent.actor_to_ego(jnp.zeros((N, 1, 2)).at[..., 0].set(1.0), S0["xy"], S0["yaw"])
  np.testing.assert_allclose(np.asarray(ahead[:, 0] - S0["xy"]),
                             np.stack([np.cos(S0["yaw"]), np.sin(S0["yaw"])], -1), atol=1e-5)


def test_gaussian_helpers():
  mu = jnp.array([1.0, -2.0]); sig = jnp.array([0.5, 2.0])
  zs = jax.vmap(lambda k: latent.sample_diag_gaussian(k, mu, sig))(
      jax.random.split(jax.random.PRNGKey(0), 20000))
  np.testing.assert_allclose(np.asarray(zs.mean(0)), mu, atol=0.05)
  np.testing.assert_allclose(np.asarray(zs.std(0)), sig, rtol=0.03)
  assert float(losses.gaussian_kl(mu, sig, mu, sig)) == pytest.approx(0.0, abs=1e-6)
  kl = float(losses.gaussian_kl(jnp.zeros(1), jnp.ones(1), jnp.ones(1), 2 * jnp.ones(1)))
  assert kl == pytest.approx(math.log(2) + 2 / 8 - 0.5, rel=1e-5)
  assert float(latent.positive_sigma(jnp.float32(-100.0))) > 0


def test_sigmas_positive_and_encoder_sees_only_valid_future():
  mu, sig = enc_f(S0["x"], S0["fut"], S0["fv"], S0["xy"], S0["yaw"], S0["valid"])
  assert np.all(np.asarray(sig) > 0)
  fut2 = S0["fut"].at[1, 7:].set(1e6)          # invalid waypoints of actor 1
  mu2, _ = enc_f(S0["x"], fut2, S0["fv"], S0["xy"], S0["yaw"], S0["valid"])
  np.testing.assert_array_equal(np.asarray(mu), np.asarray(mu2))
  fut3 = S0["fut"].at[1, 3].add(5.0)           # a valid waypoint does matter
  mu3, _ = enc_f(S0["x"], fut3, S0["fv"], S0["xy"], S0["yaw"], S0["valid"])
  assert float(jnp.abs(mu3 - mu).max()) > 1e-5


def test_gru_future_embedding_variant():
  cfg = CFG.copy_and_resolve_references()
  cfg.future_embed = "gru"
  enc = latent.Encoder(LatentSpec.from_config(cfg))
  args = (S0["x"], S0["fut"], S0["fv"], S0["xy"], S0["yaw"], S0["valid"])
  p = enc.init(_KEY, *args)
  assert "gru" in p["params"]["future"]
  mu, sig = enc.apply(p, *args)
  fut2 = S0["fut"].at[1, 7:].set(-1e6)
  mu2, _ = enc.apply(p, S0["x"], fut2, *args[2:])
  np.testing.assert_allclose(np.asarray(mu), np.asarray(mu2), atol=1e-6)
  assert mu.shape == (N, CFG.latent_dim) and np.all(np.asarray(sig) > 0)
  cfg.future_embed = "lstm"
  with pytest.raises(ValueError, match="future_embed"):
    latent.Encoder(LatentSpec.from_config(cfg)).init(_KEY, *args)
