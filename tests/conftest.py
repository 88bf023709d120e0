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


NUSCENES_SKIP_REASON = (
    "nuscenes-devkit is not installed; these tests need it: pip install --no-deps "
    "nuscenes-devkit==1.2.0 (after pip install -e '.[nuscenes]'), see README")


@pytest.fixture(scope="session")  # session: skips before the session's tiny_dataset is made
def devkit():
  """The official nuscenes-devkit module; skips the test (with the reason) without it."""
  return pytest.importorskip("nuscenes", reason=NUSCENES_SKIP_REASON)


@pytest.fixture(scope="module")
def data_config():
  """`config.data` of configs/nuscenes.py:test (the nuScenes adapter's tests)."""
  from configs import nuscenes as nuscenes_config
  return nuscenes_config.get_config("test").data


@pytest.fixture(scope="session", autouse=True)
def jax_compile_cache():
  """The persistent test compilation cache (`tests.helpers.JAX_CACHE`), on for every test:
  the library never sets it, the entry points do (from `train.compilation_cache_dir`)."""
  from ilvm_jax import train_lib
  from tests.helpers import JAX_CACHE
  return train_lib.setup_compilation_cache(JAX_CACHE)


@pytest.fixture(scope="module", autouse=True)
def release_executables():
  """Frees every compiled executable after each test module. XLA:CPU maps each loaded
  executable's code into memory (tens to thousands of mappings apiece); jit caches keep them
  alive, so one process running the whole suite would pass Linux's vm.max_map_count (65 530)
  and segfault inside the next compile or cache read."""
  yield
  from tests.helpers import release_executables as release
  release()


# The production RNG: the threefry variant of the configs' train.threefry_partitionable,
# selected by the same function the entry points call (tests that build models in-process
# never pass through train.py).
from ilvm_jax import train_lib  # noqa: E402

train_lib.setup_prng(test_config.get_config().train)

# Property tests draw the same examples on every run (CI must not be flaky); a run with
# HYPOTHESIS_PROFILE=explore searches new examples.
from hypothesis import settings as _hyp_settings  # noqa: E402

_hyp_settings.register_profile("ci", derandomize=True, deadline=None)
_hyp_settings.register_profile("explore", derandomize=False, deadline=None)
_hyp_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
