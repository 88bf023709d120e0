"""Opening nuScenes with the official `nuscenes-devkit`: the devkit modules the adapter uses
(`devkit`, one clear error when it is missing), the tables (`open_nuscenes`), a location's
map expansion (`open_map`) and the scenes of a split, each bad input one ValidationError
naming the path.

Splits and ids
--------------
`--split` is `all`, a predefined split of `create_splits_scenes` (train, val, test,
mini_train, mini_val, train_detect, train_track) or a custom one of the version's
`splits.json` (`get_scenes_of_split`). `meta.network_id` is the scene's log index among
the version's logs sorted by `logfile` (`nuscenes_keyframe.Converter.log_index`), so our
loader's splits by network hold out whole logs; the official split membership is in
`meta.nuscenes_split` (`official_splits_of`).
"""
from __future__ import annotations

import os

from ilvm_jax.data.nuscenes_format import TABLES
from ilvm_jax.types import ValidationError

DEVKIT_INSTALL = ('pip install -e ".[nuscenes]" && pip install --no-deps '
                  '"nuscenes-devkit==1.2.0"')


class DevkitMissingError(ImportError):
  """The official devkit is not importable (`what` / `where`: the command lines' one line)."""

  def __init__(self, err):
    self.where = "nuscenes-devkit"
    self.what = (f"not importable ({err}); install it with {DEVKIT_INSTALL} (--no-deps: the "
                 "devkit pins numpy<2, which jax does not allow; the parts used here run on "
                 "numpy 2)")
    super().__init__(f"{self.where}: {self.what}")


def devkit():
  """The devkit modules used here; ImportError saying how to install it when missing."""
  try:
    from nuscenes.eval.common.utils import quaternion_yaw
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils import splits
    from nuscenes.utils.data_classes import Box, LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box, transform_matrix
    from pyquaternion import Quaternion
  except ImportError as err:
    raise DevkitMissingError(err) from err
  return dict(NuScenes=NuScenes, NuScenesMap=NuScenesMap, LidarPointCloud=LidarPointCloud,
              Box=Box, points_in_box=points_in_box, transform_matrix=transform_matrix,
              Quaternion=Quaternion, quaternion_yaw=quaternion_yaw, splits=splits)


def open_nuscenes(dataroot: str, version: str):
  """`NuScenes(version, dataroot)`, with one ValidationError naming the missing path."""
  dk = devkit()
  dataroot = os.fspath(dataroot)
  if not os.path.isdir(dataroot):
    raise ValidationError(f"{dataroot}: field 'dataroot': no such directory")
  table_dir = os.path.join(dataroot, version)
  if not os.path.isdir(table_dir):
    found = sorted(f for f in os.listdir(dataroot)
                   if os.path.isfile(os.path.join(dataroot, f, "scene.json")))
    raise ValidationError(f"{table_dir}: field 'version': no table directory {version!r} "
                          f"in the dataroot (versions there: {found or 'none'})")
  for name in TABLES:
    path = os.path.join(table_dir, name + ".json")
    if not os.path.isfile(path):
      raise ValidationError(f"{path}: field 'table': missing nuScenes table {name!r}")
  try:
    return dk["NuScenes"](version=version, dataroot=dataroot, verbose=False)
  except (AssertionError, KeyError, ValueError, IndexError, OSError) as err:
    raise ValidationError(f"{table_dir}: field 'table': the devkit cannot load this version "
                          f"({type(err).__name__}: {err})") from None


def open_map(dataroot: str, location: str):
  """`NuScenesMap(dataroot, location)`; ValidationError naming a missing expansion file."""
  dk = devkit()
  path = os.path.join(os.fspath(dataroot), "maps", "expansion", location + ".json")
  if not os.path.isfile(path):
    raise ValidationError(f"{path}: field 'map': missing map expansion of location "
                          f"{location!r} (nuScenes-map-expansion v1.3)")
  try:
    return dk["NuScenesMap"](dataroot=os.fspath(dataroot), map_name=location)
  except (AssertionError, KeyError, ValueError) as err:
    raise ValidationError(f"{path}: field 'map': the devkit cannot load it "
                          f"({type(err).__name__}: {err})") from None


def scenes_of_split(nusc, split: str) -> list[dict]:
  """Scene records of `split` ('all', predefined or custom), in table order."""
  if split == "all":
    return list(nusc.scene)
  dk = devkit()
  try:
    names = set(dk["splits"].get_scenes_of_split(split, nusc))
  except ValueError as err:
    raise ValidationError(f"{nusc.dataroot}: field 'split': {err}") from None
  out = [s for s in nusc.scene if s["name"] in names]
  if not out:
    raise ValidationError(
        f"{os.path.join(nusc.dataroot, nusc.version)}: field 'split': none of the "
        f"{len(nusc.scene)} scenes belongs to split {split!r} (use --split all, or a split of "
        "the version's splits.json)")
  return out


def official_splits_of(name: str) -> list[str]:
  """The predefined nuScenes splits a scene name belongs to."""
  return sorted(k for k, v in _official_splits().items() if name in v)


_SPLITS_CACHE: dict = {}


def _official_splits() -> dict:
  if not _SPLITS_CACHE:
    _SPLITS_CACHE.update({k: set(v) for k, v in
                          devkit()["splits"].create_splits_scenes().items()})
  return _SPLITS_CACHE
