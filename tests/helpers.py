"""Constants, jitted module init and the shapely box oracle shared by the test modules."""
import os

# A persistent compilation cache kept across test sessions (entries are keyed by the
# program, jax version and flags, so stale ones are never used): repeated runs skip nearly
# all XLA compilation. Override with ILVM_TEST_JAX_CACHE.
JAX_CACHE = os.path.expanduser(os.environ.get("ILVM_TEST_JAX_CACHE",
                                              "~/.cache/ilvm_jax/jax_cache_tests"))


def release_executables() -> None:
  """Drops every jit cache (and so the compiled executables only they hold) and collects."""
  import gc

  import jax
  jax.clear_caches()
  gc.collect()


def memory_mappings() -> int:
  """This process's number of memory mappings (Linux /proc/self/maps lines)."""
  with open("/proc/self/maps") as f:
    return sum(1 for _ in f)


def shapely_polygons(boxes):
  """The test oracle of `ilvm_jax.geometry.boxes`: (..., 5) packed boxes -> (...) shapely
  Polygons of their float64 corners."""
  import numpy as np
  import shapely

  from ilvm_jax.geometry import box_corners, unpack_boxes
  return shapely.polygons(box_corners(*unpack_boxes(np.asarray(boxes, np.float64))))


def shapely_iou(boxes_a, boxes_b):
  """(...) exact IoU of (..., 5) packed boxes broadcast together (0 for an empty union)."""
  import numpy as np
  import shapely
  pa, pb = np.broadcast_arrays(shapely_polygons(boxes_a), shapely_polygons(boxes_b))
  inter = shapely.area(shapely.intersection(pa, pb))
  union = shapely.area(pa) + shapely.area(pb) - inter
  return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def init_module(module, *args):
  """Jitted flax init with key 0 under the classic threefry (the partitionable one, jax's
  default, compiles very slowly on this XLA CPU build: seconds per random-array shape)."""
  import jax
  with jax.threefry_partitionable(False):
    return jax.jit(module.init)(jax.random.key(0), *args)
