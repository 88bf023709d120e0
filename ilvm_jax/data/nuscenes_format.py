"""Conventions of nuScenes v1.0 files that the reader (`nuscenes`) and the writers
(`nuscenes_writer`, `nuscenes_map_writer`) share: the table names, the LiDAR channel, the
map names NuScenesMap accepts, the schema's categories / attributes / visibility levels, and
the deterministic tokens our writers give records.

Tokens are 32 hex digits derived from a prefix and a counter, so the same calls give the
same files. This module imports neither the devkit nor any heavy dependency.
"""
from __future__ import annotations

import collections
import hashlib

LIDAR_CHANNEL = "LIDAR_TOP"
# NuScenesMap accepts only these map names (nuscenes.map_expansion.map_api.locations).
LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown",
             "boston-seaport")
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
          "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")

# The 23 object categories of nuScenes v1.0 (descriptions are ours, abridged).
CATEGORIES = (
    ("animal", "All animals."),
    ("human.pedestrian.adult", "Adult pedestrian."),
    ("human.pedestrian.child", "Child pedestrian."),
    ("human.pedestrian.construction_worker", "Construction worker."),
    ("human.pedestrian.personal_mobility", "Person on a personal mobility device."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.stroller", "Stroller."),
    ("human.pedestrian.wheelchair", "Wheelchair."),
    ("movable_object.barrier", "Temporary road barrier."),
    ("movable_object.debris", "Debris or movable object on the road."),
    ("movable_object.pushable_pullable", "Object pushed or pulled by a pedestrian."),
    ("movable_object.trafficcone", "Traffic cone."),
    ("static_object.bicycle_rack", "Bicycle rack."),
    ("vehicle.bicycle", "Bicycle."),
    ("vehicle.bus.bendy", "Articulated bus."),
    ("vehicle.bus.rigid", "Rigid bus."),
    ("vehicle.car", "Vehicle for personal use: sedans, hatchbacks, wagons, vans, SUVs."),
    ("vehicle.construction", "Construction vehicle."),
    ("vehicle.emergency.ambulance", "Ambulance."),
    ("vehicle.emergency.police", "Police vehicle."),
    ("vehicle.motorcycle", "Motorcycle or scooter."),
    ("vehicle.trailer", "Trailer pulled by a vehicle."),
    ("vehicle.truck", "Vehicle for moving cargo: pickups, lorries, vans for goods."),
)
ATTRIBUTES = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle with a driver, not moving (e.g. waiting at a light)."),
    ("vehicle.parked", "Vehicle without a driver, not moving."),
    ("cycle.with_rider", "Bicycle or motorcycle with a rider."),
    ("cycle.without_rider", "Bicycle or motorcycle without a rider."),
    ("pedestrian.sitting_lying_down", "Pedestrian sitting or lying down."),
    ("pedestrian.standing", "Pedestrian standing."),
    ("pedestrian.moving", "Pedestrian moving."),
)
VISIBILITY = (("1", "v0-40", "0-40% of the object visible in the camera images."),
              ("2", "v40-60", "40-60% visible."), ("3", "v60-80", "60-80% visible."),
              ("4", "v80-100", "80-100% visible."))


def _token(prefix: str, kind: str, n: int) -> str:
  return hashlib.md5(f"{prefix}/{kind}/{n}".encode()).hexdigest()


class Tokens:
  """Token factory: `tokens(kind)` is the md5 of "prefix/kind/n" for the n-th call with
  `kind`."""

  def __init__(self, prefix: str):
    self.prefix = prefix
    self.count = collections.Counter()

  def __call__(self, kind: str) -> str:
    self.count[kind] += 1
    return _token(self.prefix, kind, self.count[kind])
