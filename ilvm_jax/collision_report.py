"""Why do the forecasts collide? A diagnosis of a checkpoint on the visible ground-truth boxes.

    python -m ilvm_jax.collision_report --config configs/many_networks.py \
        --workdir runs/many --split val --scenes 60

For the first --scenes scenes of a split, forecasting from the visible ground-truth boxes
(the oracle mode of evaluate.py, so detection errors play no part), it prints and returns:

* SCR_5s of the S samples, of the prior-mean forecast (z = mu) and of constant velocity
  (the ground-truth past velocity), with the future headings (a) kinematically bounded
  (`metrics.collision.future_headings`, what the metrics use), (b) following every step's
  direction (plain finite differences) and (c) held at the current heading;
* the colliding pairs of the prior-mean forecast: how many, at which step they first
  overlap, both / one / neither actor standing (ground-truth 5 s displacement < 1 m), moving
  the same way (heading difference < 30 deg), their distance at t;
* motion: the 5 s displacement forecast for standing actors, and for moving ones the final
  error of the samples, of their mean, of the prior mean (z = mu_p), of the posterior mean's
  reconstruction (the decoder given the encoder's z = mu for the true future: what training
  fits), of constant velocity from the model's own velocity estimate and from the
  ground-truth velocity, and the same ends' signed error along the actor's heading at t
  (negative: the forecast falls short of the true end), overall and by the actor's true
  speed at t (`SPEED_BANDS_MPS`), with how well the prior mean's progress beyond constant
  velocity tracks the truth's (correlation). Samples short where the posterior mean is not
  point at the prior, not the decoder;
* the latents of the visible actors with a final waypoint: median KL(q || p) per actor
  (nats), the prior's and the posterior's median sigma, and the median gap
  |mu_q - mu_p| / sigma_p per dimension: how far the prior is from the codes the decoder
  was trained on.
"""
from __future__ import annotations

import json
import sys

import numpy as np

STANDING_M = 1.0   # ground-truth 5 s displacement below this: a standing actor
SPEED_BANDS_MPS = (0.0, 5.0, 10.0, 15.0, np.inf)   # movers' true speed at t, band edges


def _scr(traj, xy, yaw, length, width, valid, rule):
  """Colliding actor samples and the count: traj (S, N, T, 2)."""
  from ilvm_jax.metrics import collision
  if rule == "kinematic":
    heading = collision.future_headings(traj, xy, yaw)
  elif rule == "finite_differences":
    heading = collision.future_headings(traj, xy, yaw, min_turn_radius_m=0.0)
  else:
    heading = np.broadcast_to(yaw[None, :, None], traj.shape[:3])
  box_valid = np.broadcast_to(valid[None, :, None], traj.shape[:3])
  first = collision.first_collision_step(traj, heading, length, width, box_valid, 1e-3)
  return int(np.sum((first < traj.shape[2]) & valid[None])), int(traj.shape[0] * valid.sum())


def _pairs(traj, xy, yaw, length, width, valid, standing):
  """Colliding pairs of one forecast traj (N, T, 2), kinematic headings."""
  from ilvm_jax import geometry
  from ilvm_jax.metrics import collision
  heading = collision.future_headings(traj[None], xy, yaw)[0]
  idx = np.where(valid)[0]
  out = []
  for a in range(len(idx)):
    for b in range(a + 1, len(idx)):
      p, q = idx[a], idx[b]
      box = lambda i: geometry.pack_boxes(traj[i], heading[i], length[i], width[i])
      hit = np.where(geometry.box_iou(box(p), box(q)) > 1e-3)[0]
      if hit.size:
        dyaw = abs(float(geometry.wrap_angle(yaw[p] - yaw[q])))
        out.append(dict(step=int(hit[0]), standing=int(standing[p]) + int(standing[q]),
                        same_direction=bool(dyaw < np.radians(30)),
                        distance_m=float(np.linalg.norm(xy[p] - xy[q]))))
  return out


def report(config, workdir: str, split: str, max_scenes: int, num_samples: int = 15) -> dict:
  import jax
  import jax.numpy as jnp

  from ilvm_jax import checkpoints, eval_lib, inference, kinematics, losses, train_lib
  from ilvm_jax.data import loader
  from ilvm_jax.eval_detection import gt_record
  from ilvm_jax.model.ilvm import ILVM, build_model
  from ilvm_jax.model.latent import actor_to_ego, ego_to_actor
  train_lib.setup_prng(config.train)
  paths = loader.scenes_for_split(config.data.data_dir, split, config.data)
  paths = paths[:max_scenes] if max_scenes >= 0 else paths
  ds = loader.SceneDataset(paths, config.data, 1, int(config.seed), shuffle=False)
  model = build_model(config)
  params, step = checkpoints.restore_params(model, config, workdir, eval_lib.batch_of_one(ds.scene(0)))
  variables = {"params": params}
  rules = ("kinematic", "finite_differences", "held")
  counts = {f"{kind}_{rule}": [0, 0] for kind in ("samples", "mean", "cv") for rule in rules}
  ends_kinds = ("samples", "sample_mean", "prior_mean", "posterior_mean",
                "cv_estimated_velocity", "cv_true_velocity")
  pairs, standing_disp = [], []
  mover = {k: [] for k in ends_kinds + ("speed_error",)}
  along = {k: [] for k in ends_kinds}
  lat = {k: [] for k in ("kl_nats", "prior_sigma", "posterior_sigma", "mean_gap_prior_sigmas")}
  mover_speed = []   # true speed at t of each mover, in the order of along[k != "samples"]
  dt = float(config.data.future_dt_s)
  base_key = jax.random.PRNGKey(int(config.seed) + 2)   # evaluate.py's sample keys
  t = dt * np.arange(1, int(config.data.num_future) + 1)
  for i in range(len(ds)):
    a = ds.scene(i).actors
    _, gt_valid, gt_ignore = gt_record(a, int(config.data.min_points))
    vis = gt_valid & ~gt_ignore
    if not vis.any():
      continue
    sc = ds.scene(i)
    xy, yaw = np.asarray(a.xy_m, np.float64), np.asarray(a.yaw_rad, np.float64)
    xy32, yaw32 = jnp.asarray(xy[None], jnp.float32), jnp.asarray(yaw[None], jnp.float32)
    vis32 = jnp.asarray(vis[None])
    _, feats = inference.perceive(model, variables, sc.lidar[None], sc.map[None])
    x, v = model.apply(variables, feats, xy32, yaw32, vis32, True, method=ILVM.pool)
    samples = np.asarray(inference.sample_ego_trajectories(
        model, variables, x, xy32, yaw32, vis[None], jax.random.fold_in(base_key, i), num_samples,
        int(config.model.sample_chunk)))[:, 0].astype(np.float64)
    mean = np.asarray(actor_to_ego(model.apply(variables, x, xy32, yaw32, vis32,
                                               method=ILVM.forecast), xy32, yaw32))
    mean = mean.astype(np.float64)                                          # (1, N, T, 2)
    vel, _ = kinematics.last_step_velocity(a.past_xy_m, a.past_valid,
                                           float(config.data.sim.step_s))
    cv = kinematics.constant_velocity(xy, vel, dt, t.size)[None]
    length, width = np.asarray(a.length_m), np.asarray(a.width_m)
    for kind, traj in (("samples", samples), ("mean", mean), ("cv", cv)):
      for rule in rules:
        c, n = _scr(traj, xy, yaw, length, width, vis, rule)
        counts[f"{kind}_{rule}"][0] += c
        counts[f"{kind}_{rule}"][1] += n
    fut, fv = np.asarray(a.future_xy_m, np.float64), np.asarray(a.future_valid)
    fv_vis = jnp.asarray((fv.astype(bool) & vis[:, None])[None])
    fut_actor = jnp.where(fv_vis[..., None], ego_to_actor(
        jnp.asarray(np.where(fv[..., None], fut, 0.0)[None], jnp.float32), xy32, yaw32), 0.0)
    post_mu, post_sigma = model.apply(variables, x, fut_actor, fv_vis, xy32, yaw32, vis32,
                                      method=ILVM.encode)
    prior_mu, prior_sigma = model.apply(variables, x, xy32, yaw32, vis32, method=ILVM.prior)
    posterior = np.asarray(actor_to_ego(model.apply(variables, x, post_mu, xy32, yaw32, vis32,
                                                    method=ILVM.decode), xy32, yaw32))[0]
    ok = vis & fv[:, -1]
    kl = np.asarray(losses.gaussian_kl(post_mu, post_sigma, prior_mu, prior_sigma))[0]
    pm, ps = np.asarray(prior_mu)[0], np.asarray(prior_sigma)[0]
    qm, qs = np.asarray(post_mu)[0], np.asarray(post_sigma)[0]
    lat["kl_nats"] += list(kl[ok])
    lat["prior_sigma"] += list(ps[ok].ravel())
    lat["posterior_sigma"] += list(qs[ok].ravel())
    lat["mean_gap_prior_sigmas"] += list((np.abs(qm - pm) / ps)[ok].ravel())
    disp = np.linalg.norm(fut[:, -1] - xy, axis=-1)
    standing = ok & (disp < STANDING_M)
    pairs += _pairs(mean[0], xy, yaw, length, width, vis, standing)
    standing_disp += list(np.linalg.norm(samples[:, standing, -1] - xy[standing], axis=-1).ravel())
    mov = ok & ~standing
    if mov.any():
      va = np.asarray(v[0], np.float64)
      c_, s_ = np.cos(yaw), np.sin(yaw)
      v_ego = np.stack([c_ * va[:, 0] - s_ * va[:, 1], s_ * va[:, 0] + c_ * va[:, 1]], -1)
      err = lambda end: np.linalg.norm(end - fut[:, -1], axis=-1)
      heading = np.stack([c_, s_], -1)
      ahead = lambda end: np.sum((end - fut[:, -1]) * heading, -1)
      ends = {"samples": samples[:, :, -1], "sample_mean": samples[:, :, -1].mean(0),
              "prior_mean": mean[0, :, -1],
              "posterior_mean": posterior[:, -1].astype(np.float64),
              "cv_estimated_velocity": xy + v_ego * t[-1], "cv_true_velocity": cv[0, :, -1]}
      for k, end in ends.items():
        mover[k] += list(err(end)[..., mov].ravel())
        along[k] += list(ahead(end)[..., mov].ravel())
      mover["speed_error"] += list(np.linalg.norm(v_ego - vel, axis=-1)[mov])
      mover_speed += list(np.linalg.norm(vel, axis=-1)[mov])
  scr = {k: 100.0 * c / max(n, 1) for k, (c, n) in counts.items()}
  sd = np.asarray(standing_disp)
  out = dict(split=split, scenes=len(ds), checkpoint_step=step, num_samples=num_samples,
             scr_5s_percent=scr,
             mean_forecast_pairs=dict(
                 count=len(pairs),
                 first_step_histogram=np.bincount([p["step"] for p in pairs],
                                                  minlength=len(t)).tolist(),
                 both_standing=float(np.mean([p["standing"] == 2 for p in pairs])) if pairs else None,
                 one_standing=float(np.mean([p["standing"] == 1 for p in pairs])) if pairs else None,
                 same_direction=float(np.mean([p["same_direction"] for p in pairs])) if pairs else None,
                 distance_median_m=float(np.median([p["distance_m"] for p in pairs])) if pairs else None),
             standing=dict(count=int(sd.size // max(num_samples, 1)),
                           forecast_disp_median_m=float(np.median(sd)) if sd.size else None,
                           forecast_disp_p90_m=float(np.percentile(sd, 90)) if sd.size else None,
                           share_over_2m=float(np.mean(sd > 2.0)) if sd.size else None),
             moving_fde_median_m={k: float(np.median(v)) if v else None
                                  for k, v in mover.items() if k != "speed_error"},
             moving_along_error_median_m={k: float(np.median(v)) if v else None
                                          for k, v in along.items()},
             moving_velocity_error_median_mps=(float(np.median(mover["speed_error"]))
                                               if mover["speed_error"] else None),
             moving_along_error_median_by_speed_m=_by_speed(mover_speed, along),
             latent_median={k: float(np.median(v)) if v else None for k, v in lat.items()})
  return out


def _by_speed(speed_mps, along) -> dict:
  """Per band of SPEED_BANDS_MPS ('lo-hi' m/s): the movers' count, the median signed error
  along the heading of each per-actor end in `along` (the S samples excluded), the medians
  of the truth's and the prior mean's progress beyond constant velocity (true velocity;
  negative: slower), and `prior_mean_tracks_truth`: the correlation of the two over the
  band's movers (None below 3 movers or without spread). Near 0: the prior's speeding up /
  braking ignores the scene."""
  speed, out = np.asarray(speed_mps), {}
  prior_dev = np.asarray(along["prior_mean"]) - np.asarray(along["cv_true_velocity"])
  truth_dev = -np.asarray(along["cv_true_velocity"])
  for lo, hi in zip(SPEED_BANDS_MPS[:-1], SPEED_BANDS_MPS[1:]):
    sel = (speed >= lo) & (speed < hi)
    band = {"count": int(sel.sum())}
    median = lambda a: float(np.median(np.asarray(a)[sel])) if sel.any() else None
    for k, v in along.items():
      if k != "samples":
        band[k] = median(v)
    band["truth_beyond_cv_median_m"] = median(truth_dev)
    band["prior_mean_beyond_cv_median_m"] = median(prior_dev)
    band["prior_mean_tracks_truth"] = _corr(prior_dev[sel], truth_dev[sel])
    out[f"{lo:g}-{hi:g}"] = band
  return out


def _corr(a, b):
  """Pearson correlation of two (K,) arrays; None when K < 3 or either has no spread."""
  if a.size < 3 or np.std(a) == 0 or np.std(b) == 0:
    return None
  return float(np.corrcoef(a, b)[0, 1])


def main(argv=None) -> int:
  from ilvm_jax import cli
  p = cli.ArgumentParser(prog="ilvm_jax.collision_report",
                         description=__doc__.split("\n\n")[0])
  p.add_argument("--config", default="configs/default.py",
                 help="the training config; --config.KEY=VALUE overrides it, as in evaluate.py")
  p.add_argument("--workdir", required=True)
  p.add_argument("--split", default="val")
  p.add_argument("--scenes", type=int, default=60, help="first this many scenes (-1: all)")
  p.add_argument("--samples", type=int, default=15)

  def run(args) -> int:
    config = cli.load_config(args.config, overrides=args.config_overrides)
    from ilvm_jax import train_lib
    train_lib.setup_compilation_cache(config.train.compilation_cache_dir)
    print(json.dumps(report(config, args.workdir, args.split, args.scenes, args.samples),
                     indent=1), flush=True)
    return 0
  return cli.argparse_main("ilvm_jax.collision_report", p, argv, run, config_overrides=True)


if __name__ == "__main__":
  sys.exit(main())
