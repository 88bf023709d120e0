"""Pytree dataclasses for scenes and batches.

One `Scene` is a single example; a batch is the same class with leading batch dimensions
(written `...` in the shapes below), as in waymax. Every padded axis has a boolean `valid`
mask, and every physical quantity carries its unit in its name (`_m`, `_rad`, `_mps`).
All coordinates are in the ego frame at the current time t (see `ilvm_jax.geometry`).

`validate()` methods check shapes, dtypes and finiteness on the host; they are kept out of
`__post_init__` so that jit / vmap can build placeholder instances.

Time axes
---------
* past: `num_past` steps at 0.1 s ending at t inclusive (index -1 is t).
* future: `num_future` waypoints at 0.5 s, t + 0.5 s ... t + 5 s (index 0 is t + 0.5 s).
"""
from __future__ import annotations

import numpy as np
from flax import struct

from ilvm_jax.geometry.boxes import pack_boxes, unpack_boxes

# Vehicle classes of the simulated fleet (see ilvm_jax.data.sumo.traffic).
CLASS_NAMES = ("car", "van", "truck", "bus")


class ValidationError(ValueError):
  """Bad input: the message names the file (when known) and the field."""


def _check(cond, field, msg, source=None):
  if not cond:
    where = f"{source}: " if source else ""
    raise ValidationError(f"{where}field '{field}': {msg}")


@struct.dataclass
class Boxes:
  """Rotated boxes (ego frame), padded along the last axis; `ilvm_jax.geometry.boxes`
  computes on their packed form.

  Attributes:
    xy_m: (..., N, 2) box centres.
    yaw_rad: (..., N) headings, counter-clockwise from ego +x.
    length_m (along the heading), width_m: (..., N) box sizes.
    valid: (..., N) bool, a real box (False for padding).
  """
  xy_m: np.ndarray
  yaw_rad: np.ndarray
  length_m: np.ndarray
  width_m: np.ndarray
  valid: np.ndarray

  @classmethod
  def from_packed(cls, boxes, valid) -> "Boxes":
    """(..., N, 5) boxes in `geometry.BOX_COLUMNS` order and their (..., N) mask."""
    return cls(*unpack_boxes(boxes), valid)

  def packed(self):
    """(..., N, 5) array in `geometry.BOX_COLUMNS` order (numpy or jax, like the fields)."""
    return pack_boxes(self.xy_m, self.yaw_rad, self.length_m, self.width_m)

  def validate(self, source: str | None = None) -> "Boxes":
    """Checks shapes, dtypes, finiteness and sizes of valid boxes; raises ValidationError."""
    v = np.asarray(self.valid)
    _check(v.dtype == np.bool_, "boxes.valid", f"dtype {v.dtype}, want bool", source)
    for name in ("xy_m", "yaw_rad", "length_m", "width_m"):
      a = np.asarray(getattr(self, name))
      want = v.shape + (2,) if name == "xy_m" else v.shape
      _check(a.shape == want, f"boxes.{name}", f"shape {a.shape}, want {want}", source)
      bad = ~np.isfinite(a) & (v[..., None] if name == "xy_m" else v)
      _check(not bad.any(), f"boxes.{name}", "non-finite (NaN/inf) value for a valid box", source)
    for name in ("length_m", "width_m"):
      _check(not (np.asarray(getattr(self, name))[v] <= 0).any(), f"boxes.{name}",
             "non-positive size", source)
    return self


@struct.dataclass
class Actors:
  """Actors at time t, padded to N along the actor axis.

  Attributes:
    xy_m: (..., N, 2) box centre.
    yaw_rad: (..., N) heading, counter-clockwise from ego +x.
    length_m, width_m: (..., N) box size.
    speed_mps: (..., N) scalar speed at t.
    class_id: (..., N) int32 index into CLASS_NAMES.
    track_id: (..., N) int32 id of the simulated vehicle, -1 for padding.
    valid: (..., N) bool, a real actor (False for padding).
    past_xy_m: (..., N, P, 2) past box centres, P steps at 0.1 s ending at t.
    past_yaw_rad: (..., N, P).
    past_valid: (..., N, P) bool.
    future_xy_m: (..., N, T, 2) future box centres (ego frame at t), T at 0.5 s.
    future_yaw_rad: (..., N, T).
    future_valid: (..., N, T) bool (False once an actor left the simulation).
    num_points_last: (..., N) int32 LiDAR returns on the actor's box in the latest sweep
      (at t); 0 for padding.
    num_points_all: (..., N) int32 LiDAR returns on its box over all sweeps of the input.
  """
  xy_m: np.ndarray
  yaw_rad: np.ndarray
  length_m: np.ndarray
  width_m: np.ndarray
  speed_mps: np.ndarray
  class_id: np.ndarray
  track_id: np.ndarray
  valid: np.ndarray
  past_xy_m: np.ndarray
  past_yaw_rad: np.ndarray
  past_valid: np.ndarray
  future_xy_m: np.ndarray
  future_yaw_rad: np.ndarray
  future_valid: np.ndarray
  num_points_last: np.ndarray
  num_points_all: np.ndarray

  @property
  def num_actors(self) -> int:
    return self.valid.shape[-1]

  def visible(self, min_points: int):
    """(..., N) bool: real actors with at least `min_points` returns in the latest sweep.

    The one visibility rule (config key `data.min_points`, as nuScenes' `num_lidar_pts`):
    visible actors are detection positives and forecasting nodes; the other real actors are
    ignored by detection training and evaluation. Works on numpy and jax arrays.
    """
    return (self.valid if min_points <= 0 else
            self.valid & (self.num_points_last >= min_points))

  def boxes(self) -> Boxes:
    """The actors' boxes at t, masked by `valid`."""
    return Boxes(self.xy_m, self.yaw_rad, self.length_m, self.width_m, self.valid)

  def validate(self, source: str | None = None) -> "Actors":
    """Checks shapes, dtypes and finiteness; raises ValidationError naming the field."""
    n = self.valid.shape[-1]
    lead = self.valid.shape[:-1]
    _check(self.valid.dtype == np.bool_, "actors.valid", f"dtype {self.valid.dtype}, want bool", source)
    for name in ("yaw_rad", "length_m", "width_m", "speed_mps"):
      a = np.asarray(getattr(self, name))
      _check(a.shape == lead + (n,), f"actors.{name}", f"shape {a.shape}, want {lead + (n,)}", source)
      _check(np.issubdtype(a.dtype, np.floating), f"actors.{name}", f"dtype {a.dtype}, want float", source)
    for name in ("class_id", "track_id", "num_points_last", "num_points_all"):
      a = np.asarray(getattr(self, name))
      _check(a.shape == lead + (n,), f"actors.{name}", f"shape {a.shape}, want {lead + (n,)}", source)
      _check(np.issubdtype(a.dtype, np.integer), f"actors.{name}", f"dtype {a.dtype}, want int", source)
    xy = np.asarray(self.xy_m)
    _check(xy.shape == lead + (n, 2), "actors.xy_m", f"shape {xy.shape}, want {lead + (n, 2)}", source)
    p = self.past_valid.shape[-1]
    t = self.future_valid.shape[-1]
    for name, shape in (("past_xy_m", (n, p, 2)), ("past_yaw_rad", (n, p)), ("past_valid", (n, p)),
                        ("future_xy_m", (n, t, 2)), ("future_yaw_rad", (n, t)),
                        ("future_valid", (n, t))):
      a = np.asarray(getattr(self, name))
      _check(a.shape == lead + shape, f"actors.{name}", f"shape {a.shape}, want {lead + shape}", source)
    for name in ("past_valid", "future_valid"):
      _check(np.asarray(getattr(self, name)).dtype == np.bool_, f"actors.{name}", "dtype, want bool", source)
    # Finiteness where valid (padding may hold anything).
    v = np.asarray(self.valid)
    for name in ("xy_m", "yaw_rad", "length_m", "width_m", "speed_mps"):
      a = np.asarray(getattr(self, name))
      bad = ~np.isfinite(a) & (v[..., None] if a.ndim == v.ndim + 1 else v)
      _check(not bad.any(), f"actors.{name}", "non-finite (NaN/inf) value for a valid actor", source)
    for name, mask in (("past_xy_m", self.past_valid), ("future_xy_m", self.future_valid)):
      a = np.asarray(getattr(self, name))
      bad = ~np.isfinite(a) & np.asarray(mask)[..., None]
      _check(not bad.any(), f"actors.{name}", "non-finite (NaN/inf) value at a valid step", source)
    _check(not (np.asarray(self.length_m)[v] <= 0).any(), "actors.length_m", "non-positive length", source)
    last, every = np.asarray(self.num_points_last), np.asarray(self.num_points_all)
    _check(not (last[v] < 0).any(), "actors.num_points_last", "negative count", source)
    _check(not (every[v] < last[v]).any(), "actors.num_points_all",
           "fewer returns over all sweeps than in the latest one", source)
    _check(not (np.asarray(self.width_m)[v] <= 0).any(), "actors.width_m", "non-positive width", source)
    return self


@struct.dataclass
class Ego:
  """The self-driving vehicle (not among `Actors`; its LiDAR sees the others).

  Attributes:
    length_m, width_m, speed_mps: (...).
    past_xy_m: (..., P, 2), past_yaw_rad: (..., P) in the ego frame at t (index -1 is 0).
    future_xy_m: (..., T, 2), future_yaw_rad: (..., T), future_valid: (..., T) bool.
  """
  length_m: np.ndarray
  width_m: np.ndarray
  speed_mps: np.ndarray
  past_xy_m: np.ndarray
  past_yaw_rad: np.ndarray
  future_xy_m: np.ndarray
  future_yaw_rad: np.ndarray
  future_valid: np.ndarray


@struct.dataclass
class Scene:
  """One example (or a batch of them): inputs X and labels.

  Attributes:
    lidar: (..., nx, ny, C_lidar) float32 BEV occupancy in {0, 1}; channel
      c = sweep * num_height_bins + height_bin, sweep 0 the oldest (t - 0.9 s).
    map: (..., nx, ny, C_map) float32 rasterised HD map in [0, 1]
      (channels: `ilvm_jax.data.hdmap.MAP_CHANNELS`).
    actors: Actors padded to the batch budget N.
    ego: Ego.
  """
  lidar: np.ndarray
  map: np.ndarray
  actors: Actors
  ego: Ego

  def validate(self, source: str | None = None) -> "Scene":
    for name in ("lidar", "map"):
      a = np.asarray(getattr(self, name))
      _check(a.ndim >= 3, name, f"shape {a.shape}, want (..., nx, ny, C)", source)
      _check(np.issubdtype(a.dtype, np.floating), name, f"dtype {a.dtype}, want float", source)
    _check(self.lidar.shape[-3:-1] == self.map.shape[-3:-1], "map",
           f"grid {self.map.shape[-3:-1]} differs from lidar grid {self.lidar.shape[-3:-1]}", source)
    self.actors.validate(source)
    return self


@struct.dataclass
class ForecastGraph:
  """The boxes the forecasting path pools at and the actors it forecasts (the SIM's nodes).

  In training the labelled visible actors, perturbed like detections (`ilvm_jax.augment`);
  at inference the detections.

  Attributes:
    xy_m: (..., N, 2) box centres; yaw_rad: (..., N) headings (the actor frames).
    valid: (..., N) bool, a node of the graph (pooled, sends and receives messages).
    loss_valid: (..., N) bool, a labelled actor in the losses (a subset of `valid`).
  """
  xy_m: np.ndarray
  yaw_rad: np.ndarray
  valid: np.ndarray
  loss_valid: np.ndarray
