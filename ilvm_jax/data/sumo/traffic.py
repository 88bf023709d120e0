"""Random traffic demand with a realistic fleet.

`generate_routes` draws trips with SUMO's `randomTrips.py` (one trip every
`insertion_period_s`, fringe edges weighted x5, trips >= 200 m, checked for connectivity by
duarouter via `--validate`, as a passenger car) and writes one self-contained route file: the fleet's vTypes, a
vTypeDistribution `fleet` and the trips, all of type `fleet`. SUMO draws each vehicle's
concrete vType from the distribution at insertion (seeded by the simulation's `--seed`) and
routes it then, with that vType's vehicle class, so buses may use bus lanes and cars avoid
them.

Fleet (dimensions of typical European vehicles; `class_name` indexes
`ilvm_jax.types.CLASS_NAMES`):

  id          class  vClass     L x W x H (m)       prob  accel  maxSpeed  speedFactor
  car_small   car    passenger  3.8 x 1.65 x 1.45   0.25  2.9    50        normc(1.05,0.1)
  car_medium  car    passenger  4.6 x 1.80 x 1.50   0.27  2.6    50        normc(1.0,0.1)
  car_large   car    passenger  5.0 x 1.95 x 1.75   0.15  2.4    50        normc(1.0,0.1)
  van         van    delivery   5.5 x 2.05 x 2.40   0.13  2.0    38        normc(0.95,0.08)
  truck       truck  truck      8.5 x 2.50 x 3.40   0.11  1.3    25        normc(0.9,0.05)
  bus         bus    bus        12.0 x 2.55 x 3.10  0.09  1.2    22        normc(0.9,0.05)

The simulated class of a vehicle is read from its vClass (`CLASS_OF_VCLASS`).
"""
from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys

import numpy as np

from ilvm_jax.data.sumo.network import sumo_home
from ilvm_jax.types import CLASS_NAMES


@dataclasses.dataclass(frozen=True)
class VehicleType:
  """One SUMO vType of the fleet (lengths in m, speeds in m/s, accelerations in m/s^2)."""
  type_id: str
  class_name: str
  vclass: str
  length_m: float
  width_m: float
  height_m: float
  probability: float
  accel_mps2: float
  decel_mps2: float
  max_speed_mps: float
  speed_factor: str  # SUMO distribution string
  min_gap_m: float
  gui_shape: str


FLEET = (
    VehicleType("car_small", "car", "passenger", 3.8, 1.65, 1.45, 0.25, 2.9, 4.5, 50.0,
                "normc(1.05,0.1,0.7,1.4)", 2.0, "passenger/hatchback"),
    VehicleType("car_medium", "car", "passenger", 4.6, 1.80, 1.50, 0.27, 2.6, 4.5, 50.0,
                "normc(1.0,0.1,0.7,1.4)", 2.5, "passenger/sedan"),
    VehicleType("car_large", "car", "passenger", 5.0, 1.95, 1.75, 0.15, 2.4, 4.5, 50.0,
                "normc(1.0,0.1,0.7,1.4)", 2.5, "passenger/van"),
    VehicleType("van", "van", "delivery", 5.5, 2.05, 2.40, 0.13, 2.0, 4.0, 38.0,
                "normc(0.95,0.08,0.7,1.2)", 2.5, "delivery"),
    VehicleType("truck", "truck", "truck", 8.5, 2.50, 3.40, 0.11, 1.3, 4.0, 25.0,
                "normc(0.9,0.05,0.7,1.1)", 3.0, "truck"),
    VehicleType("bus", "bus", "bus", 12.0, 2.55, 3.10, 0.09, 1.2, 4.0, 22.0,
                "normc(0.9,0.05,0.7,1.1)", 3.0, "bus"),
)

# SUMO vehicle class -> index into CLASS_NAMES.
CLASS_OF_VCLASS = {"passenger": CLASS_NAMES.index("car"), "delivery": CLASS_NAMES.index("van"),
                   "truck": CLASS_NAMES.index("truck"), "bus": CLASS_NAMES.index("bus")}

FLEET_DISTRIBUTION_ID = "fleet"
FRINGE_FACTOR = 5.0
MIN_TRIP_DISTANCE_M = 200.0


def fleet_xml(fleet: tuple[VehicleType, ...] = FLEET, vtype_attrs: dict | None = None) -> str:
  """The vTypeDistribution of the fleet as SUMO XML (indented for a <routes> file).

  vtype_attrs: extra attributes of every vType (e.g. {"sigma": "0.3", "tau": "1.2"}).
  """
  extra = "".join(f' {k}="{v}"' for k, v in (vtype_attrs or {}).items())
  lines = [f'    <vTypeDistribution id="{FLEET_DISTRIBUTION_ID}">']
  for t in fleet:
    lines.append(
        f'        <vType id="{t.type_id}" vClass="{t.vclass}" length="{t.length_m}" '
        f'width="{t.width_m}" height="{t.height_m}" probability="{t.probability}" '
        f'accel="{t.accel_mps2}" decel="{t.decel_mps2}" maxSpeed="{t.max_speed_mps}" '
        f'speedFactor="{t.speed_factor}" minGap="{t.min_gap_m}" guiShape="{t.gui_shape}"'
        f'{extra}><param key="ilvm_class" value="{t.class_name}"/></vType>')
  lines.append("    </vTypeDistribution>")
  return "\n".join(lines)


def generate_routes(net_file: str, seed: int, out_dir: str, *, duration_s: float,
                    insertion_period_s: float, insertion_density_vph_km=None,
                    random_departpos: bool = False,
                    fringe_factor: float = FRINGE_FACTOR,
                    min_distance_m: float = MIN_TRIP_DISTANCE_M,
                    fleet: tuple[VehicleType, ...] = FLEET,
                    vtype_attrs: dict | None = None) -> str:
  """Random trips for a network.

  Args:
    net_file: the .net.xml.
    seed: randomTrips seed (same seed -> identical route file).
    out_dir: folder for the outputs (created if missing).
    duration_s: trips depart in [0, duration_s) (cover warm-up + recording).
    insertion_period_s: one trip every this many seconds (smaller = denser).
    insertion_density_vph_km: instead of the period, randomTrips `--insertion-density`:
      trips per hour per km of lane (the same density on any network size); a sequence
      splits [0, duration_s) into that many equal intervals, one density each.
    random_departpos: trips depart at a random position of their first edge.
    fringe_factor, min_distance_m: randomTrips `--fringe-factor`, `--min-distance`.
    fleet, vtype_attrs: the vTypes and extra attributes of each (`fleet_xml`).
  Returns:
    Path of `<out_dir>/<net name>_<seed>.rou.xml` holding the fleet and the trips.
  Raises:
    FileNotFoundError: missing net file. ValueError: non-positive duration / period.
    RuntimeError: randomTrips failed or produced no trip.
  """
  if not os.path.exists(net_file):
    raise FileNotFoundError(f"network file not found: {net_file}")
  if not duration_s > 0:
    raise ValueError(f"duration_s must be > 0, got {duration_s}")
  if not insertion_period_s > 0:
    raise ValueError(f"insertion_period_s must be > 0, got {insertion_period_s}")
  densities = ([] if insertion_density_vph_km is None else
               [float(v) for v in np.atleast_1d(insertion_density_vph_km)])
  if insertion_density_vph_km is not None and not (densities and min(densities) > 0):
    raise ValueError(f"insertion_density_vph_km must be > 0, got {insertion_density_vph_km}")
  os.makedirs(out_dir, exist_ok=True)
  out_dir = os.path.abspath(out_dir)
  name = os.path.basename(net_file).split(".")[0]
  base = os.path.join(out_dir, f"{name}_{seed}")
  fleet_file, trips_file = base + ".fleet.add.xml", base + ".trips.xml"
  tmp_routes = base + ".validate.rou.xml"
  route_file = base + ".rou.xml"
  # Validation routes every trip as a passenger car: cars are the most restricted members of
  # the fleet (bus lanes admit buses only; vans / trucks may use every car lane), so a trip
  # valid for a car is valid for whichever vType SUMO draws at insertion.
  with open(fleet_file, "w", encoding="utf-8") as f:
    f.write(f'<additional>\n    <vType id="{FLEET_DISTRIBUTION_ID}" vClass="passenger"/>\n'
            '</additional>\n')
  cmd = [sys.executable, os.path.join(sumo_home(), "tools", "randomTrips.py"),
         "--net-file", os.path.abspath(net_file), "--additional-files", fleet_file,
         "--output-trip-file", trips_file, "--route-file", tmp_routes,
         "--seed", str(int(seed)), "--begin", "0", "--end", f"{duration_s:g}",
         *(["--period", f"{insertion_period_s:g}"] if insertion_density_vph_km is None else
           ["--insertion-density", *(f"{v:g}" for v in densities)]),
         *(["--random-departpos"] if random_departpos else []),
         "--fringe-factor", f"{fringe_factor:g}", "--min-distance", f"{min_distance_m:g}",
         "--validate", "--prefix", "v",
         "--trip-attributes",
         f'type="{FLEET_DISTRIBUTION_ID}" departLane="best" departSpeed="max"']
  env = dict(os.environ, SUMO_HOME=sumo_home())
  proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=out_dir)
  if proc.returncode != 0 or not os.path.exists(trips_file):
    raise RuntimeError(f"randomTrips failed (exit {proc.returncode}) for {net_file}:\n"
                       f"{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
  with open(trips_file, "r", encoding="utf-8") as f:
    trips = re.findall(r"^\s*<trip .*?/>\s*$", f.read(), flags=re.M)
  if not trips:
    raise RuntimeError(f"randomTrips produced no valid trip for {net_file}")
  with open(route_file, "w", encoding="utf-8") as f:
    f.write('<?xml version="1.0" encoding="UTF-8"?>\n<routes>\n')
    f.write(fleet_xml(fleet, vtype_attrs) + "\n")
    f.write("\n".join("    " + t.strip() for t in trips) + "\n</routes>\n")
  for p in (fleet_file, trips_file, tmp_routes, tmp_routes.replace(".rou.xml", ".rou.alt.xml")):
    if os.path.exists(p):
      os.remove(p)
  return route_file
