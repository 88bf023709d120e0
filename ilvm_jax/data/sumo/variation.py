"""Per-network variation: every network draws its family and all its parameters.

`data.variation = "none"` (the default) keeps the original datasets: network j has family
`FAMILIES[j % 3]` (or `data.network`) with the fixed parameter ranges of `network.py`, one
demand (`data.sim.insertion_period_s`) and one fleet (`traffic.FLEET`).

`data.variation = "v1"` draws, per network j and from `np.random.default_rng([seed_j,
PARAMS_STREAM])` only (`seed_j = generate.network_seed(data.generate_seed, j)`), a JSON
dict of parameters (`draw_network_params`; every scene's meta holds it as
`network_params`) from which the network, the demand and the fleet are built:

  key                  distribution (v1)
  family               grid 0.4 / spider 0.2 / random 0.4 (only `data.network` if not mixed)
  grid_x, grid_y       3-5 junctions each way; block_x_m, block_y_m U(80, 160) each;
                       perturb_m U(0, 10) (clipped normal node noise); attach_m 0 or U(60, 120)
  spider_arms          4-7; spider_circles 2-3; spider_radius_m U(70, 130); omit_center 30 %
  rand_iterations      10-24; rand_min_m U(50, 80); rand_max_m rand_min_m + U(40, 90);
                       rand_grid 30 % (nodes on a regular grid)
  max_lanes            1 / 2 / 3 (0.2 / 0.45 / 0.35); random_lanes 70 % (per edge from
                       [1, max_lanes], else every edge max_lanes)
  turn_lanes           0 / 1 (50 %), turn_lane_m U(20, 50)
  speed_kmh            network speed limit 30 / 40 / 50 / 60 / 70 (0.15 / 0.25 / 0.3 / 0.2 /
                       0.1); each edge then -10 / 0 / +10 km/h (multi-lane edges more
                       often +10; clipped to [20, 80]), written by the lane patch
  junctions            tls_all 0.15 (every junction a traffic light), tls_guess 0.45
                       (priority, lights where netgenerate guesses them, threshold
                       tls_guess_threshold U(20, 60)), priority 0.15, right_before_left
                       0.15, allway_stop 0.1
  tls_type             static 0.5 / actuated 0.35 / delay_based 0.15; tls_cycle_s 60-120;
                       tls_yellow_s 3-5; tls_left_green_s 4-10; tls_allred_s 0-2;
                       tls_layout opposites 0.7 / incoming 0.3
  bike_fraction        U(0, 0.7) of the edges get a bike lane; bus_fraction U(0, 0.4) of
                       the multi-lane edges a bus-only rightmost lane
  density_vph_km       randomTrips `--insertion-density` (vehicles / h / km of lane),
                       U(300, 900) x the junction scheme's factor (JUNCTION_DEMAND);
                       fringe_factor U(1, 10); min_trip_m U(100, 250); trips depart
                       at random positions of their first edge, the first 5 s insert 60 s
                       of demand (a pre-fill, `insertion_densities`), a departure blocked
                       for 10 s is dropped (`SIM_OPTIONS`)
  fleet_probs          the 6 vTypes of `traffic.FLEET`: truck U(0, 0.15), bus U(0, 0.12),
                       van U(0.04, 0.2), the rest cars split small / medium / large by a
                       Dirichlet(3, 3, 2)
  speed_factor         drivers' speedFactor mean x U(0.85, 1.15) (on each vType's own mean),
                       deviation U(0.05, 0.15); sigma U(0.2, 0.7) (Krauss imperfection);
                       tau_s U(0.8, 1.6)
  building_height_m    U(8, 35) (the tallest; heights U(4, that)); setback_m U(2, 6)

Derived strata, for splits that see the same traffic (`loader.split_networks` with
`data.split_strata`): `speed_class` (= speed_kmh), `demand_class` (0 / 1 / 2: low / mid /
high third of the density range), `junction_class` (signalised / unsignalised); and, in
`meta.network_traffic` (`traffic_summary`), the traffic the network's scenes really hold:
`mean_disp5_m`, `disp5_class`, `moving_fraction`, `mean_actors`. configs/many_networks.py
stratifies on (disp5_class, moving_fraction): the drawn parameters predict the realised
speeds only loosely (congestion), and 15 networks a split are too few for chance to match
them.

Same (generate_seed, j) -> the same dict -> byte-identical `.net.xml` and `.rou.xml`,
whatever the worker count (tests/test_variation.py).
"""
from __future__ import annotations

import dataclasses
import os
from xml.sax.saxutils import quoteattr

import numpy as np

from ilvm_jax.data.sumo import network, traffic

SCHEMES = ("none", "v1")
FAMILIES = network.FAMILIES
PARAMS_STREAM = 1000          # rng stream of the parameter draws ([seed_j, PARAMS_STREAM])

FAMILY_WEIGHTS = {"grid": 0.4, "spider": 0.2, "random": 0.4}
SPEEDS_KMH = (30, 40, 50, 60, 70)
SPEED_WEIGHTS = (0.15, 0.25, 0.3, 0.2, 0.1)
EDGE_SPEED_RANGE_KMH = (20, 80)
JUNCTION_SCHEMES = ("tls_all", "tls_guess", "priority", "right_before_left", "allway_stop")
JUNCTION_WEIGHTS = (0.15, 0.45, 0.15, 0.15, 0.1)
# Demand factor per junction scheme: unsignalised networks saturate at lower demand
# (right-before-left and all-way stops let one approach go at a time).
JUNCTION_DEMAND = {"tls_all": 1.0, "tls_guess": 1.0, "priority": 0.8,
                   "right_before_left": 0.6, "allway_stop": 0.5}
DENSITY_RANGE_VPH_KM = (300.0, 900.0)
PREFILL_S = 60.0             # the first interval inserts this many seconds of demand
PREFILL_INTERVAL_S = 5.0     # ... and lasts about this long
# sumo options of v1 simulations (`simulate.simulate(options=...)`): a departure blocked
# for 10 s is dropped (no insertion backlog on saturated networks).
SIM_OPTIONS = {"max-depart-delay": "10"}
TLS_TYPES = ("static", "actuated", "delay_based")
TLS_TYPE_WEIGHTS = (0.5, 0.35, 0.15)
# Geometry keys of each family (the others' draws are made, then left out of the dict).
FAMILY_KEYS = {
    "grid": ("grid_x", "grid_y", "block_x_m", "block_y_m", "perturb_m", "attach_m"),
    "spider": ("spider_arms", "spider_circles", "spider_radius_m", "omit_center"),
    "random": ("rand_iterations", "rand_min_m", "rand_max_m", "rand_grid"),
}


def scheme(data_config) -> str:
  """`data.variation` ("none" when the key is absent), validated."""
  s = data_config.get("variation", "none") if hasattr(data_config, "get") else "none"
  if s not in SCHEMES:
    raise ValueError(f"config key 'data.variation': unknown scheme {s!r}; choose one of "
                     f"{SCHEMES}")
  return s


def _choice(rng, options, weights):
  return options[int(rng.choice(len(options), p=np.asarray(weights) / np.sum(weights)))]


def draw_network_params(seed: int, families=FAMILIES) -> dict:
  """The v1 parameters of one network (see the module docstring). JSON-serialisable.

  Args:
    seed: the network's seed (`generate.network_seed(generate_seed, j)`); also seeds
      netgenerate, randomTrips and SUMO.
    families: the families to draw from (one: that family).
  """
  rng = np.random.default_rng([int(seed), PARAMS_STREAM])
  fams = tuple(families)
  family = _choice(rng, fams, [FAMILY_WEIGHTS[f] for f in fams])
  p: dict = {"scheme": "v1", "seed": int(seed), "family": family}
  # Geometry (every family's keys are drawn, so one family's draws never shift another's).
  p["grid_x"], p["grid_y"] = int(rng.integers(3, 6)), int(rng.integers(3, 6))
  p["block_x_m"], p["block_y_m"] = (round(float(v), 1) for v in rng.uniform(80, 160, 2))
  p["perturb_m"] = round(float(rng.uniform(0, 10)), 2)
  p["attach_m"] = round(float(rng.uniform(60, 120)), 1) if rng.random() < 0.5 else 0.0
  p["spider_arms"] = int(rng.integers(4, 8))
  p["spider_circles"] = int(rng.integers(2, 4))
  p["spider_radius_m"] = round(float(rng.uniform(70, 130)), 1)
  p["omit_center"] = bool(rng.random() < 0.3)
  p["rand_iterations"] = int(rng.integers(10, 25))
  p["rand_min_m"] = round(float(rng.uniform(50, 80)), 1)
  p["rand_max_m"] = round(p["rand_min_m"] + float(rng.uniform(40, 90)), 1)
  p["rand_grid"] = bool(rng.random() < 0.3)
  # Lanes and speeds.
  p["max_lanes"] = int(_choice(rng, (1, 2, 3), (0.2, 0.45, 0.35)))
  p["random_lanes"] = bool(rng.random() < 0.7)
  p["turn_lanes"] = int(rng.random() < 0.5)
  p["turn_lane_m"] = round(float(rng.uniform(20, 50)), 1)
  p["speed_kmh"] = int(_choice(rng, SPEEDS_KMH, SPEED_WEIGHTS))
  # Junctions and traffic lights.
  p["junctions"] = _choice(rng, JUNCTION_SCHEMES, JUNCTION_WEIGHTS)
  p["tls_guess_threshold"] = round(float(rng.uniform(20, 60)), 1)
  p["tls_type"] = _choice(rng, TLS_TYPES, TLS_TYPE_WEIGHTS)
  p["tls_cycle_s"] = int(rng.integers(60, 121))
  p["tls_yellow_s"] = int(rng.integers(3, 6))
  p["tls_left_green_s"] = int(rng.integers(4, 11))
  p["tls_allred_s"] = int(rng.integers(0, 3))
  p["tls_layout"] = _choice(rng, ("opposites", "incoming"), (0.7, 0.3))
  p["bike_fraction"] = round(float(rng.uniform(0, 0.7)), 3)
  p["bus_fraction"] = round(float(rng.uniform(0, 0.4)), 3)
  # Demand.
  u = float(rng.uniform())
  lo, hi = DENSITY_RANGE_VPH_KM
  p["density_vph_km"] = round((lo + u * (hi - lo)) * JUNCTION_DEMAND[p["junctions"]], 1)
  p["fringe_factor"] = round(float(rng.uniform(1, 10)), 2)
  p["min_trip_m"] = round(float(rng.uniform(100, 250)), 1)
  # Fleet and drivers.
  truck, bus = float(rng.uniform(0, 0.15)), float(rng.uniform(0, 0.12))
  van = float(rng.uniform(0.04, 0.2))
  cars = (1.0 - truck - bus - van) * rng.dirichlet([3.0, 3.0, 2.0])
  probs = dict(zip(("car_small", "car_medium", "car_large"), cars.tolist()))
  probs.update(van=van, truck=truck, bus=bus)
  p["fleet_probs"] = {t.type_id: round(probs[t.type_id], 4) for t in traffic.FLEET}
  p["speed_factor"] = round(float(rng.uniform(0.85, 1.15)), 3)
  p["speed_dev"] = round(float(rng.uniform(0.05, 0.15)), 3)
  p["sigma"] = round(float(rng.uniform(0.2, 0.7)), 3)
  p["tau_s"] = round(float(rng.uniform(0.8, 1.6)), 3)
  p["building_height_m"] = round(float(rng.uniform(8, 35)), 1)
  p["setback_m"] = round(float(rng.uniform(2, 6)), 2)
  # Strata.
  p["speed_class"] = p["speed_kmh"]
  p["demand_class"] = min(int(u * 3), 2)
  p["junction_class"] = ("signalised" if p["junctions"] in ("tls_all", "tls_guess")
                         else "unsignalised")
  for f, keys in FAMILY_KEYS.items():
    if f != family:
      for k in keys:
        del p[k]
  return p


# ----------------------------------------------------------------------------- network
def netgenerate_options(p: dict) -> list[str]:
  """netgenerate options of the family geometry, lanes, speeds and junctions of `p`."""
  f = p["family"]
  if f == "grid":
    s = p["perturb_m"]
    perturb = f"normc(0,{s:g},{-2 * s:g},{2 * s:g})"
    opts = ["--grid", "--grid.x-number", str(p["grid_x"]), "--grid.y-number", str(p["grid_y"]),
            "--grid.x-length", f"{p['block_x_m']:g}", "--grid.y-length", f"{p['block_y_m']:g}",
            "--grid.attach-length", f"{p['attach_m']:g}"]
    if s > 0:
      opts += ["--perturb-x", perturb, "--perturb-y", perturb]
  elif f == "spider":
    opts = ["--spider", "--spider.arm-number", str(p["spider_arms"]),
            "--spider.circle-number", str(p["spider_circles"]),
            "--spider.space-radius", f"{p['spider_radius_m']:g}"]
    if p["omit_center"]:
      opts.append("--spider.omit-center")
  elif f == "random":
    opts = ["--rand", "--rand.iterations", str(p["rand_iterations"]),
            "--rand.min-distance", f"{p['rand_min_m']:g}",
            "--rand.max-distance", f"{p['rand_max_m']:g}", "--rand.min-angle", "45"]
    if p["rand_grid"]:
      opts.append("--rand.grid")
  else:
    raise ValueError(f"unknown network family {f!r}; expected one of {FAMILIES}")
  opts += ["--default.lanenumber", str(p["max_lanes"]),
           "--default.speed", f"{p['speed_kmh'] / 3.6:.4f}"]
  if p["random_lanes"] and p["max_lanes"] > 1:
    opts.append("--random-lanenumber")
  if p["turn_lanes"]:
    opts += ["--turn-lanes", "1", "--turn-lanes.length", f"{p['turn_lane_m']:g}"]
  j = p["junctions"]
  if j == "tls_all":
    opts += ["--default.junctions.type", "traffic_light"]
  elif j == "tls_guess":
    opts += ["--default.junctions.type", "priority", "--tls.guess",
             "--tls.guess.threshold", f"{p['tls_guess_threshold']:g}"]
  else:
    opts += ["--default.junctions.type", j]
  return opts + tls_options(p)


def tls_options(p: dict) -> list[str]:
  """Traffic-light programme options (netgenerate and the rebuilding netconvert pass)."""
  return ["--tls.default-type", p["tls_type"], "--tls.cycle.time", str(p["tls_cycle_s"]),
          "--tls.yellow.time", str(p["tls_yellow_s"]),
          "--tls.left-green.time", str(p["tls_left_green_s"]),
          "--tls.allred.time", str(p["tls_allred_s"]), "--tls.layout", p["tls_layout"]]


def edge_patch(net_file: str, p: dict, rng: np.random.Generator, patch_file: str) -> list[str]:
  """Writes the per-edge patch (speed limits, bus-only lanes); returns the edges without a
  bike lane. Edges in sorted id order; draws from `rng` in that order."""
  import sumolib
  net = sumolib.net.readNet(net_file, withInternal=False, withPedestrianConnections=False)
  edges = sorted(net.getEdges(), key=lambda e: e.getID())
  lo, hi = EDGE_SPEED_RANGE_KMH
  no_bike, lines = [], ["<edges>"]
  for e in edges:
    car_lanes = [l.getIndex() for l in e.getLanes() if l.allows("passenger")]
    if rng.random() >= p["bike_fraction"]:
      no_bike.append(e.getID())
    n = len(car_lanes)
    up = 0.15 + 0.15 * max(n - 1, 0)
    delta = _choice(rng, (-10, 0, 10), (0.15, 1.0 - 0.15 - up, up))
    speed = float(np.clip(p["speed_kmh"] + delta, lo, hi)) / 3.6
    bus = n >= 2 and rng.random() < p["bus_fraction"]
    lane = f"<lane index=\"{min(car_lanes)}\" allow=\"bus\"/>" if bus else ""
    lines.append(f"  <edge id={quoteattr(e.getID())} speed=\"{speed:.4f}\">{lane}</edge>")
  lines.append("</edges>")
  with open(patch_file, "w", encoding="utf-8") as f:
    f.write("\n".join(lines) + "\n")
  return no_bike


def generate_network(p: dict, out_dir: str) -> str:
  """Builds the network of `p` (netgenerate, then the patching netconvert pass).

  Returns `<out_dir>/v1_<seed>.net.xml`; same `p` -> byte-identical file.
  Raises RuntimeError (a SUMO tool failed; holds its output) or ValueError (bad family).
  """
  os.makedirs(out_dir, exist_ok=True)
  seed = int(p["seed"])
  base = os.path.join(out_dir, f"v1_{seed}")
  raw_file, net_file, patch_file = base + ".raw.net.xml", base + ".net.xml", base + ".edg.xml"
  cmd = [network.sumo_binary("netgenerate"), *netgenerate_options(p),
         "--sidewalks.guess", "--crossings.guess", "--no-turnarounds.except-deadend",
         "--seed", str(seed), "--no-warnings", "--output-file", raw_file]
  network.run_sumo_tool(cmd, "netgenerate")
  no_bike = edge_patch(raw_file, p, np.random.default_rng([seed, PARAMS_STREAM, 1]),
                       patch_file)
  cmd = [network.sumo_binary("netconvert"), "--sumo-net-file", raw_file,
         "--edge-files", patch_file, "--bikelanes.guess", "--tls.rebuild", *tls_options(p),
         "--no-warnings", "--output-file", net_file]
  if no_bike:
    cmd += ["--bikelanes.guess.exclude", ",".join(no_bike)]
  network.run_sumo_tool(cmd, "netconvert")
  network.strip_header_comment(net_file)
  os.remove(raw_file)
  os.remove(patch_file)
  return net_file


# ----------------------------------------------------------------------------- demand
def fleet(p: dict) -> tuple[traffic.VehicleType, ...]:
  """`traffic.FLEET` with the network's shares and speed factors."""
  out = []
  for t in traffic.FLEET:
    mean = float(t.speed_factor.split("(")[1].split(",")[0]) * p["speed_factor"]
    sf = f"normc({mean:.3f},{p['speed_dev']:.3f},0.5,1.6)"
    out.append(dataclasses.replace(t, probability=p["fleet_probs"][t.type_id], speed_factor=sf))
  return tuple(out)


def insertion_densities(p: dict, duration_s: float) -> list[float]:
  """randomTrips densities per PREFILL_INTERVAL_S interval of [0, duration_s): the first
  inserts PREFILL_S seconds' worth of trips at once (at random positions), so the network
  holds about its steady-state population after one trip time instead of filling up
  from empty over the warm-up; then `density_vph_km`."""
  n = max(1, int(round(duration_s / PREFILL_INTERVAL_S)))
  d = float(p["density_vph_km"])
  return [d * PREFILL_S / (duration_s / n)] + [d] * (n - 1)


def generate_routes(net_file: str, p: dict, out_dir: str, duration_s: float) -> str:
  """randomTrips demand of `p` (density, fringe factor, trip length, fleet, drivers); trips
  depart at random positions of their first edge."""
  return traffic.generate_routes(
      net_file, int(p["seed"]), out_dir, duration_s=duration_s, insertion_period_s=1.0,
      insertion_density_vph_km=insertion_densities(p, duration_s), random_departpos=True,
      fringe_factor=p["fringe_factor"],
      min_distance_m=p["min_trip_m"], fleet=fleet(p),
      vtype_attrs={"sigma": f"{p['sigma']:g}", "tau": f"{p['tau_s']:g}"})


def simulate_network(p: dict, work_dir: str, sim_config):
  """Network + routes + simulation of one v1 network. Returns (net_file, tracks)."""
  from ilvm_jax.data.sumo import simulate
  for key in ("step_s", "warmup_s", "duration_s"):
    if key not in sim_config:
      raise KeyError(f"config key data.sim.{key} is missing")
  net_file = generate_network(p, work_dir)
  route_file = generate_routes(net_file, p, work_dir,
                               float(sim_config.warmup_s + sim_config.duration_s))
  tracks = simulate.simulate(net_file, route_file, step_s=float(sim_config.step_s),
                             warmup_s=float(sim_config.warmup_s),
                             duration_s=float(sim_config.duration_s), seed=int(p["seed"]),
                             options=SIM_OPTIONS)
  return net_file, tracks


def building_options(p: dict) -> dict:
  """Keyword arguments of `buildings.buildings_from_net` for the network."""
  return {"height_m": (4.0, float(p["building_height_m"])), "setback_m": float(p["setback_m"])}


def traffic_summary(tracks, windows, data_config, grid) -> dict:
  """Realised traffic of a network's scenes, from the tracks (no LiDAR needed).

  Over the vehicles other than the ego inside each window's region at t (the scenes'
  labelled actors): `mean_disp5_m`, the mean distance to their position at the last
  waypoint (those present then) and `disp5_class` = floor(mean_disp5_m / 5 m),
  `moving_fraction` (speed > 0.5 m/s at t) and `mean_actors` per scene. Every scene of the network stores it as `meta.network_traffic`,
  so that `data.split_strata` can balance the splits on the traffic they really hold.
  """
  from ilvm_jax import geometry
  from ilvm_jax.data import scenes
  horizon = scenes.steps_per_waypoint(data_config) * int(data_config.num_future)
  disp, speed, counts = [], [], []
  for w in windows:
    k, e = w.t_index, w.ego
    xy = np.asarray(tracks.xy_m[k], np.float64)
    rel = geometry.to_frame(xy, xy[e], float(tracks.yaw_rad[k, e])).astype(np.float32)
    inside = np.asarray(tracks.present[k]) & grid.contains(rel)
    inside[e] = False
    cols = np.flatnonzero(inside)
    counts.append(cols.size)
    speed.append(np.asarray(tracks.speed_mps[k, cols], np.float64))
    later = cols[np.asarray(tracks.present[k + horizon, cols])]
    disp.append(np.linalg.norm(tracks.xy_m[k + horizon, later] - tracks.xy_m[k, later], axis=-1))
  disp = np.concatenate(disp) if disp else np.zeros(0)
  speed = np.concatenate(speed) if speed else np.zeros(0)
  mean_disp = float(disp.mean()) if disp.size else 0.0
  return {"mean_disp5_m": round(mean_disp, 3), "disp5_class": int(mean_disp // 5.0),
          "moving_fraction": round(float((speed > 0.5).mean()), 4) if speed.size else 0.0,
          "mean_actors": round(float(np.mean(counts)), 3) if counts else 0.0}
