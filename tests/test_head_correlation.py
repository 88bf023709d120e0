"""The latent heads sample with the full model's correlated actor noise
(`model.sample_correlation`): with rho > 0 a head's samples are its rho = 0 samples of the
noise correlated by `sampling.correlate_noise`, and they differ from the independent ones."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import test as test_config
from ilvm_jax.heads import make_head
from ilvm_jax.model import sampling

B, N, T, S = 2, 5, 4, 3
VALID = np.arange(N)[None] < np.asarray([4, 3])[:, None]


def _heads(name, rho):
  model = test_config.get_config().model
  model.sample_correlation = rho
  return make_head(name, model, T), model


@pytest.mark.parametrize("name", ["ilvm", "m1_explicit"])
def test_latent_head_samples_correlated_noise(name):
  head_c, model = _heads(name, 0.9)
  head_0, _ = _heads(name, 0.0)
  r = np.random.default_rng(0)
  x = jnp.asarray(r.normal(size=(B, N, model.actor_feature_dim)), jnp.float32)
  xy = jnp.asarray(r.normal(size=(B, N, 2)) * 10.0, jnp.float32)
  yaw = jnp.asarray(r.uniform(-3, 3, (B, N)), jnp.float32)
  valid = jnp.asarray(VALID)
  tgt = jnp.asarray(np.cumsum(r.normal(size=(B, N, T, 2)) + [3.0, 0.0], -2), jnp.float32)
  tv = jnp.ones((B, N, T), bool)
  keys = {"params": jax.random.PRNGKey(0), "sample": jax.random.PRNGKey(1)}
  params = head_0.init(keys, x, xy, yaw, valid, tgt, tv, 0.05, method="loss")
  noise = head_0.apply(params, S, (B, N), method="draw_noise", rngs={"sample": keys["sample"]})
  swn = lambda head, nz: np.asarray(head.apply(params, x, xy, yaw, valid, nz,
                                               method="sample_with_noise"))
  root = sampling.noise_sqrt_covariance(xy, valid, 0.9, float(model.sample_correlation_m))
  correlated = dict(noise, z=sampling.correlate_noise(noise["z"], root))
  y_c = swn(head_c, noise)
  np.testing.assert_allclose(y_c, swn(head_0, correlated), atol=1e-5)
  assert np.abs(y_c - swn(head_0, noise))[:, VALID].max() > 1e-3   # rho does change them
  assert np.all(y_c[:, ~VALID] == 0)
