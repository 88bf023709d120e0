"""The latent heads' best-of-K prior term (`model.heads.prior_min_weight`): its gradient
reaches the prior and nothing else, it is in the loss at its weight, and the fixed prior
(M2) has none. Tiny sizes from configs/test.py; parameters drawn with numpy (no init
compile)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import test as test_config
from ilvm_jax.heads import make_head

B, N, T = 2, 5, 4
KEY = jax.random.PRNGKey(3)


def _batch():
  r = np.random.default_rng(0)
  cfg = test_config.get_config().model
  valid = np.arange(N)[None] < np.asarray([4, 2])[:, None]
  tgt = np.cumsum(r.normal(size=(B, N, T, 2)) + [3.0, 0.0], axis=-2)
  return (jnp.asarray(r.normal(size=(B, N, cfg.actor_feature_dim)), jnp.float32),
          jnp.asarray(r.normal(size=(B, N, 2)) * 15.0, jnp.float32),
          jnp.asarray(r.uniform(-3, 3, (B, N)), jnp.float32), jnp.asarray(valid),
          jnp.asarray(tgt, jnp.float32), jnp.ones((B, N, T), bool))


def _head(name, weight):
  cfg = test_config.get_config().model
  cfg.heads.prior_min_weight = weight
  return make_head(name, cfg, T)


def _params(head, batch):
  shapes = jax.eval_shape(lambda: head.init({"params": jax.random.PRNGKey(0), "sample": KEY},
                                            *batch, 0.05, method="loss"))
  r = np.random.default_rng(1)
  return jax.tree.map(lambda a: jnp.asarray(r.normal(size=a.shape) * 0.3, a.dtype), shapes)


def _loss(head, params, batch):
  return head.apply(params, *batch, 0.05, method="loss", rngs={"sample": KEY})


@pytest.mark.parametrize("name", ["ilvm", "m1_explicit"])
def test_prior_min_trains_the_prior_only(name):
  batch = _batch()
  head = _head(name, 1.0)
  params = _params(head, batch)
  term = lambda p: _loss(head, p, batch)[1]["prior_min"]
  value, grads = jax.jit(jax.value_and_grad(term))(params)
  assert np.isfinite(value) and value > 0.0
  g = grads["params"]
  norm = lambda tree: max(float(jnp.max(jnp.abs(a))) for a in jax.tree.leaves(tree))
  assert norm(g["prior_net"]) > 1e-6
  assert norm(g["decoder"]) == 0.0 and norm(g["encoder"]) == 0.0
  # In the loss at its weight: the total with weight 1 is the total with weight 0 plus it.
  loss1, m1 = jax.jit(lambda p: _loss(head, p, batch))(params)
  loss0, m0 = jax.jit(lambda p: _loss(_head(name, 0.0), p, batch))(params)
  assert "prior_min" not in m0
  np.testing.assert_allclose(loss1, loss0 + m1["prior_min"], rtol=1e-5)
  np.testing.assert_allclose(m1["recon"], m0["recon"], rtol=1e-6)   # same posterior draw


def test_fixed_prior_has_no_term():
  batch = _batch()
  head = _head("m2_fixed_prior", 1.0)
  _, m = jax.jit(lambda p: _loss(head, p, batch))(_params(head, batch))
  assert "prior_min" not in m
