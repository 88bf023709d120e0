"""The suite's per-module release of compiled executables (conftest `release_executables`):
without it the code mappings of every executable compiled in the session accumulate past
vm.max_map_count and the process segfaults in XLA."""
import sys

import jax
import jax.numpy as jnp
import pytest

from tests.helpers import memory_mappings, release_executables


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/maps")
def test_release_frees_the_mappings_of_live_jitted_functions():
  release_executables()
  before = memory_mappings()
  fns = [jax.jit(lambda x, k=k: jnp.cumsum(jnp.sin(x * k), 0) @ x.T) for k in range(1, 21)]
  for f in fns:
    f(jnp.ones((16, 16))).block_until_ready()
  loaded = memory_mappings()
  assert loaded - before >= 40, (before, loaded)   # each executable maps its code
  release_executables()                            # while fns are still referenced
  assert memory_mappings() - before < (loaded - before) / 2, (before, loaded,
                                                             memory_mappings())
  assert float(fns[0](jnp.ones((16, 16)))[0, 0]) == pytest.approx(
      float(jnp.cumsum(jnp.sin(jnp.ones((16, 16))), 0)[0] @ jnp.ones(16)))  # still callable
