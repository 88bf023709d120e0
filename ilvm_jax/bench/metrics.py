"""Scene-collision-rate evaluation time: `python -m ilvm_jax.bench metrics [--repeats 20]`.

One plausible scene (40 actors: queues on four lanes, each lane flowing at 5-14 m/s, plus
stopped cars on side streets) and S = 50 noisy scene samples of T = 10 waypoints; times
`ilvm_jax.metrics.collision.scene_collision_rate` per scene (median of `repeats`), and
`scene_displacement_errors` for contrast.
The last line printed is one JSON object.
"""
from __future__ import annotations

import json
import numpy as np

from ilvm_jax.bench.common import call_times
from ilvm_jax.metrics import collision, displacement
from ilvm_jax import cli


def plausible_scene(num_samples: int = 50, num_actors: int = 40, num_steps: int = 10,
                    seed: int = 0):
  """(traj (S,N,T,2) ego frame, xy0, yaw0, length, width, valid) of a busy road scene."""
  r = np.random.default_rng(seed)
  n_moving = int(num_actors * 0.8)
  lane_y = np.array([-5.25, -1.75, 1.75, 5.25])
  lane = r.integers(0, 4, n_moving)
  x0 = np.zeros(n_moving)
  for k in range(4):  # queue cars along each lane with 6-12 m gaps
    idx = np.flatnonzero(lane == k)
    x0[idx] = -70 + np.cumsum(r.uniform(6.0, 12.0, idx.size))
  direction = np.where(lane < 2, -1.0, 1.0)
  speed = r.uniform(5.0, 14.0, 4)[lane] + r.normal(0, 0.3, n_moving)  # lanes flow together
  xy0 = np.stack([x0, lane_y[lane]], -1)
  yaw0 = np.where(direction > 0, 0.0, np.pi)
  n_side = num_actors - n_moving
  side = np.stack([r.uniform(-30, 30, n_side), r.choice([-12.0, 12.0], n_side)], -1)
  xy0 = np.concatenate([xy0, side])
  yaw0 = np.concatenate([yaw0, np.full(n_side, np.pi / 2)])
  speed = np.concatenate([speed, np.zeros(n_side)])
  t = 0.5 * np.arange(1, num_steps + 1)
  heading = np.stack([np.cos(yaw0), np.sin(yaw0)], -1)
  gt = xy0[:, None] + heading[:, None] * (speed[:, None, None] * t[None, :, None])
  noise = r.normal(0, 1.0, (num_samples, num_actors, 1, 2)) * t[None, None, :, None] / 5.0
  traj = gt[None] + noise
  length = r.uniform(4.0, 5.5, num_actors)
  width = r.uniform(1.7, 2.1, num_actors)
  valid = np.ones(num_actors, bool)
  return (traj.astype(np.float32), xy0.astype(np.float32), yaw0.astype(np.float32),
          length.astype(np.float32), width.astype(np.float32), valid, gt.astype(np.float32))


def _median_time(fn, repeats: int) -> float:
  return float(np.median(call_times(fn, repeats)))


def main(argv=None) -> None:
  p = cli.ArgumentParser()
  p.add_argument("--repeats", type=int, default=20)
  p.add_argument("--samples", type=int, default=50)
  p.add_argument("--actors", type=int, default=40)
  args = p.parse_args(argv)
  traj, xy0, yaw0, length, width, valid, gt = plausible_scene(args.samples, args.actors)
  res = {"bench": "metrics", "num_samples": args.samples, "num_actors": args.actors,
         "num_steps": traj.shape[2]}
  out = {}

  def run():
    out.update(collision.scene_collision_rate(traj, xy0, yaw0, length, width, valid))
  res["scr_numpy_ms"] = round(1e3 * _median_time(run, args.repeats), 2)
  res["scr_numpy"] = float(out["scr"])
  res["displacement_ms"] = round(1e3 * _median_time(
      lambda: displacement.scene_displacement_errors(traj, gt, valid), args.repeats), 2)
  res["scr_eval_ms_per_scene"] = res["scr_numpy_ms"]
  print(f"SCR per scene (S={args.samples}, N={args.actors}, T={traj.shape[2]}): "
        f"{res['scr_numpy_ms']} ms (SCR {res['scr_numpy']:.3f}); displacement errors "
        f"{res['displacement_ms']} ms")
  print(json.dumps(res))


if __name__ == "__main__":
  main()
