"""Runs a SUMO simulation with libsumo and records vehicle tracks.

SUMO settings (beyond the net, routes and `--seed`):

* `--lanechange.duration 3`: lane changes take 3 s of continuous lateral motion (SUMO's
  default is an instantaneous jump of a lane width).
* `--collision.action warn --collision.check-junctions --collision.mingap-factor 0`:
  physical overlaps, also inside junctions, are detected and counted, but the vehicles keep
  driving (no teleport / removal), so tracks stay continuous.
* `--time-to-teleport -1`: jammed vehicles are never teleported (a teleport is a jump of
  hundreds of metres in a track).

Recording: the simulation runs `warmup_s` unrecorded, then records `S = round(duration_s /
step_s)` states at t = warmup_s + step_s, warmup_s + 2 step_s, ... Front-bumper positions and
speeds come from libsumo variable subscriptions (one per vehicle, made at insertion).

Pose: SUMO gives the front bumper and an angle that jumps when a vehicle leaves a junction;
the heading is smoothed over the vehicle's own length of travel (`body_pose`) and the box
centre is L/2 behind the front along it (`ilvm_jax.geometry.sumo_to_centre`). On straight
lanes this is exactly SUMO's pose.

Traffic-light codes (`tls_state`), per controlled incoming (non-internal) lane: a lane
controls several links (one per turn); its code is the most permissive of its links':

  TLS_OFF = 0     'o', 'O' (off / blinking) or unknown
  TLS_RED = 1     'r', 'u' (red, red-yellow)
  TLS_YELLOW = 2  'y', 'Y'
  TLS_GREEN = 3   'G', 'g', 's' (green with or without priority, right-turn arrow)

libsumo holds one simulation per process; `simulate` starts and closes it, so sequential
calls in one process work (tested), but calls must not overlap (no threads).
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np

from ilvm_jax.data.sumo.traffic import CLASS_OF_VCLASS
from ilvm_jax.geometry import sumo_to_centre
from ilvm_jax.types import ValidationError

TLS_OFF, TLS_RED, TLS_YELLOW, TLS_GREEN = 0, 1, 2, 3
_TLS_CODE = {"o": TLS_OFF, "O": TLS_OFF, "r": TLS_RED, "u": TLS_RED, "y": TLS_YELLOW,
             "Y": TLS_YELLOW, "G": TLS_GREEN, "g": TLS_GREEN, "s": TLS_GREEN}

LANE_CHANGE_DURATION_S = 3.0


@dataclasses.dataclass(frozen=True)
class Tracks:
  """Recorded simulation, network coordinates (metres, x east, y north).

  S recorded steps, V vehicles (every vehicle present at >= 1 recorded step, ordered by first
  recorded step, then id), L traffic-light-controlled lanes (sorted ids).

  Attributes:
    time_s: (S,) float64 simulation time of each step.
    vehicle_ids: (V,) str SUMO vehicle ids.
    class_id: (V,) int32 index into `ilvm_jax.types.CLASS_NAMES`.
    length_m, width_m, height_m: (V,) float32 box size.
    xy_m: (S, V, 2) float64 box centre (0 where not present).
    yaw_rad: (S, V) float32 heading, counter-clockwise from +x, in [-pi, pi) (0 if absent).
    speed_mps: (S, V) float32 (0 where not present).
    present: (S, V) bool, the vehicle is in the network at that step.
    tls_lane_ids: (L,) str ids of lanes controlled by a traffic light.
    tls_state: (S, L) uint8 TLS_OFF / TLS_RED / TLS_YELLOW / TLS_GREEN.
    collision: (S,) bool, SUMO detected >= 1 collision in the step leading to this state.
  """
  time_s: np.ndarray
  vehicle_ids: np.ndarray
  class_id: np.ndarray
  length_m: np.ndarray
  width_m: np.ndarray
  height_m: np.ndarray
  xy_m: np.ndarray
  yaw_rad: np.ndarray
  speed_mps: np.ndarray
  present: np.ndarray
  tls_lane_ids: np.ndarray
  tls_state: np.ndarray
  collision: np.ndarray

  @property
  def num_steps(self) -> int:
    return int(self.time_s.shape[0])

  @property
  def num_vehicles(self) -> int:
    return int(self.vehicle_ids.shape[0])


def sumo_args(net_file: str, route_file: str, *, step_s: float, end_s: float,
              seed: int, options: dict | None = None) -> list[str]:
  """The sumo command line used by `simulate` (first element the binary name).

  options: {option without "--": value}; an option already on the line gets the new value,
  others are appended (in sorted order).
  """
  args = ["sumo", "--net-file", net_file, "--route-files", route_file,
          "--step-length", f"{step_s:g}", "--begin", "0", "--end", f"{end_s:g}",
          "--seed", str(int(seed)),
          "--lanechange.duration", f"{LANE_CHANGE_DURATION_S:g}",
          "--collision.action", "warn", "--collision.check-junctions", "true",
          "--collision.mingap-factor", "0",
          "--time-to-teleport", "-1",
          "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
          "--xml-validation", "never"]
  for key in sorted(options or {}):
    flag, value = f"--{key}", str(options[key])
    if flag in args:
      args[args.index(flag) + 1] = value
    else:
      args += [flag, value]
  return args


def _tls_layout(tls_mod):
  """Controlled lanes and, per lane, the global indices of its links.

  Returns:
    tls_ids: list of traffic-light ids (sorted).
    lane_ids: (L,) sorted lane ids.
    link_index: (L, K) int index into the concatenation of all tls state strings
      (in `tls_ids` order), -1 for padding.
  """
  tls_ids = sorted(tls_mod.getIDList())
  lane_links: dict[str, list[int]] = {}
  offset = 0
  for tls in tls_ids:
    links = tls_mod.getControlledLinks(tls)
    state_len = len(tls_mod.getRedYellowGreenState(tls))
    for k, link_list in enumerate(links):
      for link in link_list:
        in_lane = link[0]
        if in_lane and not in_lane.startswith(":"):
          lane_links.setdefault(in_lane, []).append(offset + k)
    offset += state_len
  lane_ids = sorted(lane_links)
  kmax = max((len(v) for v in lane_links.values()), default=1)
  link_index = np.full((len(lane_ids), kmax), -1, np.int64)
  for i, lane in enumerate(lane_ids):
    idx = sorted(set(lane_links[lane]))
    link_index[i, :len(idx)] = idx
  return tls_ids, lane_ids, link_index


def _code_table() -> np.ndarray:
  table = np.zeros(256, np.uint8)
  for ch, code in _TLS_CODE.items():
    table[ord(ch)] = code
  return table


def simulate(net_file: str, route_file: str, *, step_s: float = 0.1, warmup_s: float,
             duration_s: float, seed: int, options: dict | None = None) -> Tracks:
  """Simulates a network and records tracks after a warm-up.

  Args:
    net_file, route_file: SUMO inputs (e.g. from `generate_network`, `generate_routes`).
    step_s: simulation step, seconds (also the recording period).
    warmup_s: unrecorded time first, seconds (multiple of step_s).
    duration_s: recorded time, seconds; S = round(duration_s / step_s) states.
    seed: SUMO's `--seed` (vType draws, driver imperfection); same seed -> same Tracks.
    options: {sumo option without "--": value} replacing or extending `sumo_args`'s.
  Returns:
    Tracks (see the class docstring).
  Raises:
    FileNotFoundError: missing input. ValueError: bad timing arguments.
    ValidationError: a vehicle of a vClass outside `CLASS_OF_VCLASS` (names the route file).
  """
  import libsumo
  for p in (net_file, route_file):
    if not os.path.exists(p):
      raise FileNotFoundError(f"SUMO input not found: {p}")
  if not step_s > 0:
    raise ValueError(f"step_s must be > 0, got {step_s}")
  if not (warmup_s >= 0 and duration_s > 0):
    raise ValueError(f"need warmup_s >= 0 and duration_s > 0, got {warmup_s}, {duration_s}")
  num_warmup = int(round(warmup_s / step_s))
  num_steps = int(round(duration_s / step_s))
  end_s = (num_warmup + num_steps + 1) * step_s
  var_ids = (libsumo.VAR_POSITION, libsumo.VAR_ANGLE, libsumo.VAR_SPEED, libsumo.VAR_DISTANCE)
  table = _code_table()

  libsumo.start(sumo_args(net_file, route_file, step_s=step_s, end_s=end_s, seed=seed,
                          options=options))
  try:
    veh = libsumo.vehicle
    tls_ids, lane_ids, link_index = _tls_layout(libsumo.trafficlight)
    static: dict[str, tuple] = {}   # id -> (class, length, width, height)
    fronts: dict[str, list] = {}    # id -> (x, y, angle, odometer) per step since insertion
    speeds: list[dict] = []         # recorded steps: id -> speed

    def step():
      libsumo.simulationStep()
      for vid in libsumo.simulation.getDepartedIDList():
        veh.subscribe(vid, var_ids)
        vclass = veh.getVehicleClass(vid)
        if vclass not in CLASS_OF_VCLASS:
          raise ValidationError(
              f"{route_file}: field 'vType' of vehicle '{vid}': vClass '{vclass}' has no "
              f"class in CLASS_OF_VCLASS {sorted(CLASS_OF_VCLASS)}")
        static[vid] = (CLASS_OF_VCLASS[vclass], veh.getLength(vid), veh.getWidth(vid),
                       veh.getHeight(vid))
      results = veh.getAllSubscriptionResults()
      for vid, res in results.items():
        fronts.setdefault(vid, []).append(
            (*res[libsumo.VAR_POSITION], res[libsumo.VAR_ANGLE], res[libsumo.VAR_DISTANCE]))
      return results

    for _ in range(num_warmup):
      step()
    time_s = np.zeros(num_steps, np.float64)
    collision = np.zeros(num_steps, bool)
    tls_state = np.zeros((num_steps, len(lane_ids)), np.uint8)
    for k in range(num_steps):
      results = step()
      time_s[k] = libsumo.simulation.getTime()
      collision[k] = libsumo.simulation.getCollidingVehiclesNumber() > 0
      speeds.append({vid: res[libsumo.VAR_SPEED] for vid, res in results.items()})
      if lane_ids:
        chars = "".join(libsumo.trafficlight.getRedYellowGreenState(t) for t in tls_ids)
        codes = np.append(table[np.frombuffer(chars.encode("ascii"), np.uint8)], np.uint8(0))
        tls_state[k] = codes[link_index].max(axis=1)  # index -1 -> the appended 0 (OFF)
  finally:
    libsumo.close()

  # Vehicle order: first recorded step, then id.
  first: dict[str, int] = {}
  for k, frame in enumerate(speeds):
    for vid in sorted(frame):
      first.setdefault(vid, k)
  vehicle_ids = sorted(first, key=lambda v: (first[v], v))
  nv = len(vehicle_ids)
  xy = np.zeros((num_steps, nv, 2), np.float64)
  yaw = np.zeros((num_steps, nv), np.float64)
  speed = np.zeros((num_steps, nv), np.float32)
  present = np.zeros((num_steps, nv), bool)
  for i, vid in enumerate(vehicle_ids):
    length = static[vid][1]
    path = np.asarray(fronts[vid], np.float64)          # (n, 4), last = last recorded step
    c, y = body_pose(path[:, :2], path[:, 2], path[:, 3], length)
    # A vehicle is in the network from insertion to arrival without gaps (no teleports), so
    # its recorded steps are first[vid] ... and they are the last rows of its path.
    n_rec = sum(1 for frame in speeds[first[vid]:] if vid in frame)
    kk = first[vid] + np.arange(n_rec)
    xy[kk, i] = c[-n_rec:]
    yaw[kk, i] = y[-n_rec:]
    speed[kk, i] = [speeds[k][vid] for k in kk]
    present[kk, i] = True
  stat = np.array([static[v][:4] for v in vehicle_ids], np.float64).reshape(nv, 4)
  return Tracks(
      time_s=time_s,
      vehicle_ids=np.array(vehicle_ids, dtype=str),
      class_id=stat[:, 0].astype(np.int32),
      length_m=stat[:, 1].astype(np.float32),
      width_m=stat[:, 2].astype(np.float32),
      height_m=stat[:, 3].astype(np.float32),
      xy_m=xy,
      yaw_rad=yaw.astype(np.float32),
      speed_mps=speed,
      present=present,
      tls_lane_ids=np.array(lane_ids, dtype=str),
      tls_state=tls_state,
      collision=collision)


def body_pose(front_xy_m: np.ndarray, sumo_angle_deg: np.ndarray, odometer_m: np.ndarray,
              length_m: float):
  """Box centres and headings of a vehicle, smoothed over its own length.

  SUMO's angle (deg clockwise from north) is the lane direction at the front bumper (tilted
  during lane changes); it jumps by up to ~40 deg when the front leaves a junction's internal
  lane, which would move the centre (L/2 behind the front) by metres for a bus. The body
  heading is instead the chord of the front's travel direction over the last `length_m`
  metres driven: the integral of SUMO's unit heading over odometer distance s in
  [s_now - L, s_now] (trapezoidal, before insertion: the insertion angle). This is where the
  rear would be if it followed the front's lane path; standing still (SUMO may finish a lane
  change at zero speed) leaves the heading unchanged. The centre is L/2 behind the front along
  this heading (`ilvm_jax.geometry.sumo_to_centre`). On a straight lane it equals SUMO's pose.

  Args:
    front_xy_m: (n, 2) front bumper at consecutive steps since insertion.
    sumo_angle_deg: (n,) SUMO angle at those steps.
    odometer_m: (n,) distance driven (SUMO's VAR_DISTANCE).
    length_m: vehicle length.
  Returns:
    centre (n, 2), yaw (n,) rad counter-clockwise from +x, in [-pi, pi).
  """
  yaw_lane = np.pi / 2 - np.deg2rad(sumo_angle_deg)
  u = np.stack([np.cos(yaw_lane), np.sin(yaw_lane)], -1)                # (n, 2)
  odo = np.maximum.accumulate(odometer_m)
  s = np.concatenate([[odo[0] - 2.0 * length_m], odo])                 # (n + 1,)
  seg_u = np.concatenate([u[:1], 0.5 * (u[1:] + u[:-1])], 0)           # (n, 2)
  seg_u /= np.maximum(np.linalg.norm(seg_u, axis=-1, keepdims=True), 1e-9)
  cum = np.concatenate([np.zeros((1, 2)), np.cumsum(seg_u * np.diff(s)[:, None], 0)], 0)
  s_rear = odo - length_m
  rear = np.stack([np.interp(s_rear, s, cum[:, 0]), np.interp(s_rear, s, cum[:, 1])], -1)
  chord = cum[1:] - rear
  yaw = np.arctan2(chord[:, 1], chord[:, 0])
  return sumo_to_centre(front_xy_m, 90.0 - np.rad2deg(yaw), np.full(yaw.shape, length_m))


def simulate_network(family: str, seed: int, work_dir: str, sim_config) -> tuple[str, Tracks]:
  """Network + routes + simulation in one call.

  Args:
    family: network family ("grid" | "spider" | "random").
    seed: seeds the network, the trips and SUMO.
    work_dir: folder for the .net.xml and .rou.xml.
    sim_config: `config.data.sim` (keys step_s, warmup_s, duration_s, insertion_period_s).
  Returns:
    (net_file, tracks).
  """
  from ilvm_jax.data.sumo.network import generate_network
  from ilvm_jax.data.sumo.traffic import generate_routes
  for key in ("step_s", "warmup_s", "duration_s", "insertion_period_s"):
    if key not in sim_config:
      raise KeyError(f"config key data.sim.{key} is missing")
  net_file = generate_network(family, seed, work_dir)
  route_file = generate_routes(
      net_file, seed, work_dir, duration_s=float(sim_config.warmup_s + sim_config.duration_s),
      insertion_period_s=float(sim_config.insertion_period_s))
  tracks = simulate(net_file, route_file, step_s=float(sim_config.step_s),
                    warmup_s=float(sim_config.warmup_s),
                    duration_s=float(sim_config.duration_s), seed=seed)
  return net_file, tracks
