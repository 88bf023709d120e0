"""Shared fixtures: a tiny SUMO dataset generated once per test session."""
import os

import pytest

from configs import test as test_config


@pytest.fixture(scope="session")
def tiny_config():
  """configs/test.py (fresh copy per session; tests must not mutate it)."""
  return test_config.get_config()


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, tiny_config):
  """Directory of a tiny generated SUMO dataset (configs/test.py data section).

  Generated once for the whole suite with the real pipeline (SUMO, LiDAR, map); 3
  networks so that train / val / test splits are each non-empty.
  """
  from ilvm_jax.data import generate
  out = str(tmp_path_factory.mktemp("tiny_sumo"))
  d = tiny_config.data.copy_and_resolve_references()
  d.data_dir = out
  generate.generate_dataset(out, d.num_scenes, d, workers=1, progress=False)
  assert any(f.endswith(".npz") for f in os.listdir(out))
  return out


# Compiling random-number generation under jax's default partitionable threefry takes ~5 s
# per new shape on this CPU (measured), which dominates parameter init in tests. The
# non-partitionable variant is equally deterministic; tests only compare runs made under
# the same setting.
import jax  # noqa: E402

jax.config.update("jax_threefry_partitionable", False)

# Property tests draw the same examples on every run (CI must not be flaky); a run with
# HYPOTHESIS_PROFILE=explore searches new examples.
from hypothesis import settings as _hyp_settings  # noqa: E402

_hyp_settings.register_profile("ci", derandomize=True, deadline=None)
_hyp_settings.register_profile("explore", derandomize=False, deadline=None)
_hyp_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
