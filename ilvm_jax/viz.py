"""Evaluation figures (matplotlib, Agg backend, PNG files).

* `scene_samples_K.png`: the two most distinct scene samples of a scene (paper supp.: the
  pair of samples with the largest mean pairwise Euclidean distance), side by side: the
  map's drivable area (grey), the latest LiDAR sweep (dots), ground-truth boxes (black
  outlines) and futures (dashed), forecast boxes (green: true positive, orange: false
  positive, grey: ignored, on an invisible actor) and their trajectories.
* `fan_K.png`: `eval.fan_samples` (50) samples per actor, waypoints coloured by time with a
  rainbow colour map from red (0 s) to pink (5 s) (paper Fig. 4: `gist_rainbow`).
* `pr_curves.png`: detection precision-recall at IoU 0.5 and 0.7, with the operating point,
  plus one IoU 0.5 curve per distance band (left panel) and per return-count band (right).
* `hit_rate.png`: cumulative hit rate over eps 0-5 m at 1 s, 3 s and 5 s for every row.
* `along_cross.png`: mean absolute along-track / cross-track error per horizon.
* `planning_figure` (the experiments' planning_RUN.png): the planned ego trajectory among
  the forecast samples, one panel per perception mode.

Axes: ego x (forward) to the right, ego y (left) up, metres; rasters (nx, ny) are shown
transposed with origin 'lower' (see `ilvm_jax.geometry`).
"""
from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from ilvm_jax import geometry  # noqa: E402
from ilvm_jax.data.hdmap import CH  # noqa: E402

ROW_STYLES = {"ilvm": ("tab:blue", "-"), "ground_truth": ("k", ":"),
              "constant_velocity": ("tab:red", "--")}


def _extent(data_config):
  hl, hw = float(data_config.length_m) / 2, float(data_config.width_m) / 2
  return (-hl, hl, -hw, hw)


def draw_background(ax, scene: dict, data_config):
  """The map's drivable area (grey) and the latest LiDAR sweep (dots) of scene['map'] /
  scene['lidar'] on ego-frame axes, metres."""
  ext = _extent(data_config)
  m = scene["map"]
  drivable = m[..., CH["drivable"]] if m.shape[-1] > CH["drivable"] else m.max(-1)
  ax.imshow(drivable.T, origin="lower", extent=ext, cmap="Greys", vmin=0, vmax=3,
            interpolation="nearest")
  lidar = scene["lidar"]
  sweeps = int(data_config.lidar.num_sweeps)
  bins = max(1, lidar.shape[-1] // max(1, sweeps))
  occ = lidar[..., -bins:].max(-1) > 0
  i, j = np.nonzero(occ)
  cell = float(data_config.cell_m)
  ax.scatter(ext[0] + (i + 0.5) * cell, ext[2] + (j + 0.5) * cell, s=0.3, c="tab:gray",
             alpha=0.6, linewidths=0)
  ax.set_xlim(ext[0], ext[1])
  ax.set_ylim(ext[2], ext[3])
  ax.set_aspect("equal")
  ax.set_xlabel("ego x (m)")
  ax.set_ylabel("ego y (m)")


def draw_boxes(ax, boxes, valid, colour, lw=1.0, fill=False, colours=None):
  """Outlines (or filled boxes) of boxes (N, 5) [x, y, yaw, length, width] where `valid`;
  one `colour`, or `colours` (N,) per box."""
  for n in np.nonzero(valid)[0]:
    b = boxes[n]
    c = geometry.box_corners(b[:2], b[2], b[3], b[4])
    col = colour if colours is None else colours[n]
    ax.add_patch(Polygon(c, closed=True, fill=fill, edgecolor=col, facecolor=col, lw=lw,
                         alpha=0.9))


def _gt(ax, scene):
  draw_boxes(ax, scene["gt_boxes"], scene["gt_valid"], "k", lw=0.6)
  for n in np.nonzero(scene["gt_valid"])[0]:
    fv = scene["gt_future_valid"][n]
    if fv.any():
      f = scene["gt_future"][n][fv]
      ax.plot(f[:, 0], f[:, 1], "k--", lw=0.6)


def scene_samples_figure(path: str, scene: dict, data_config) -> str:
  """Two most distinct samples (scene['pair'] into scene['fan']) side by side."""
  fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
  colours = np.where(scene["tp"], "tab:green", "tab:orange")
  if "ignored" in scene:
    colours = np.where(scene["ignored"], "tab:gray", colours)
  for ax, s in zip(axes, scene["pair"]):
    draw_background(ax, scene, data_config)
    _gt(ax, scene)
    draw_boxes(ax, scene["boxes"], scene["valid"], None, lw=1.0, colours=colours)
    traj = scene["fan"][s]
    for n in np.nonzero(scene["valid"])[0]:
      t = np.concatenate([scene["boxes"][n, None, :2], traj[n]], 0)
      ax.plot(t[:, 0], t[:, 1], "-", color=colours[n], lw=1.2)
    ax.set_title(f"scene sample {s}")
  fig.suptitle(os.path.basename(scene["path"]) + ": the two most distinct samples of "
               f"{scene['fan'].shape[0]}", fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def fan_figure(path: str, scene: dict, data_config) -> str:
  """All fan samples, waypoints coloured by time (red 0 s -> pink 5 s)."""
  fig, ax = plt.subplots(figsize=(7.5, 4.5))
  draw_background(ax, scene, data_config)
  _gt(ax, scene)
  fan = scene["fan"][:, scene["valid"]]              # (S, n, T, 2)
  num_t = fan.shape[2]
  horizon = num_t * float(data_config.future_dt_s)
  times = np.broadcast_to(float(data_config.future_dt_s) * np.arange(1, num_t + 1),
                          fan.shape[:3])
  sc = ax.scatter(fan[..., 0].ravel(), fan[..., 1].ravel(), c=times.ravel(), s=2,
                  cmap="gist_rainbow", vmin=0.0, vmax=horizon, alpha=0.35, linewidths=0)
  draw_boxes(ax, scene["boxes"], scene["valid"], "tab:blue", lw=1.0)
  fig.colorbar(sc, ax=ax, label="time (s)", fraction=0.03)
  ax.set_title(f"{fan.shape[0]} samples per actor: {os.path.basename(scene['path'])}",
               fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def planning_figure(path: str, scene, title: str, panels: list[dict], data_config) -> str:
  """One panel per perception mode: the map, the other actors' boxes at t, their S forecast
  samples (waypoints coloured by time, red 0 s -> pink 5 s, as paper Fig. 4), the planned
  ego trajectory (fine steps, same colours, black edge), the ego box at t and at 5 s, and
  the logged ego future (black dashed). Zoomed to the plan's neighbourhood.

  scene: a `types.Scene` (map, lidar, ego). panels: dicts title, samples (S, N, T, 2),
  valid (N,), boxes (N, 5) metric order, colours (N,) of the boxes, plan_xy (Tf, 2),
  plan_yaw (Tf,), dt_s (fine step).
  """
  horizon_s = int(data_config.num_future) * float(data_config.future_dt_s)
  ego_future = np.asarray(scene.ego.future_xy_m)[np.asarray(scene.ego.future_valid, bool)]
  pts = np.concatenate([np.zeros((1, 2))] + [p["plan_xy"] for p in panels] + [ego_future], 0)
  x0, x1 = min(-15.0, pts[:, 0].min() - 15.0), max(45.0, pts[:, 0].max() + 15.0)
  y0, y1 = min(-18.0, pts[:, 1].min() - 12.0), max(18.0, pts[:, 1].max() + 12.0)
  background = dict(map=np.asarray(scene.map), lidar=np.asarray(scene.lidar))
  ego_len, ego_wid = float(scene.ego.length_m), float(scene.ego.width_m)
  fig, axes = plt.subplots(1, len(panels), figsize=(7.2 * len(panels), 5.0), squeeze=False)
  sc = None
  for ax, p in zip(axes[0], panels):
    draw_background(ax, background, data_config)
    valid = np.asarray(p["valid"], bool)
    fan = np.asarray(p["samples"])[:, valid]  # (S, n, T, 2)
    num_t = fan.shape[2]
    times = np.broadcast_to(float(data_config.future_dt_s) * np.arange(1, num_t + 1),
                            fan.shape[:3])
    sc = ax.scatter(fan[..., 0].ravel(), fan[..., 1].ravel(), c=times.ravel(), s=3,
                    cmap="gist_rainbow", vmin=0.0, vmax=horizon_s, alpha=0.3, linewidths=0)
    draw_boxes(ax, p["boxes"], valid, None, lw=1.0, colours=p["colours"])
    draw_boxes(ax, np.asarray([[0.0, 0.0, 0.0, ego_len, ego_wid]]), [True], "tab:blue",
               lw=1.5, fill=True)
    xy, yaw = np.asarray(p["plan_xy"]), np.asarray(p["plan_yaw"])
    draw_boxes(ax, np.asarray([[xy[-1, 0], xy[-1, 1], yaw[-1], ego_len, ego_wid]]), [True],
               "tab:blue", lw=1.5)
    if ego_future.size:
      f = np.concatenate([np.zeros((1, 2)), ego_future], 0)
      ax.plot(f[:, 0], f[:, 1], "k--", lw=1.2, label="logged ego (human)")
    t_plan = float(p["dt_s"]) * np.arange(1, xy.shape[0] + 1)
    ax.plot(np.r_[0.0, xy[:, 0]], np.r_[0.0, xy[:, 1]], "-", color="tab:blue", lw=1.0,
            label="planned ego")
    ax.scatter(xy[:, 0], xy[:, 1], c=t_plan, cmap="gist_rainbow", vmin=0.0, vmax=horizon_s,
               s=16, edgecolors="k", linewidths=0.4, zorder=5)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_title(p["title"], fontsize=9)
    ax.legend(loc="lower left", fontsize=7)
  fig.colorbar(sc, ax=list(axes[0]), label="time (s)", fraction=0.02, pad=0.01)
  fig.suptitle(title, fontsize=10)
  os.makedirs(os.path.dirname(path), exist_ok=True)
  fig.savefig(path, dpi=120, bbox_inches="tight")
  plt.close(fig)
  return path


def _pr_curve(ax, res: dict, label: str, threshold, **style):
  if not len(res["recall"]):
    return
  ax.plot(res["recall"], res["precision"], label=f"{label}: AP {res['ap']:.3f}", **style)
  if threshold is not None:
    k = np.nonzero(res["thresholds"] >= threshold)[0]
    if k.size:
      ax.plot(res["recall"][k[-1]], res["precision"][k[-1]], "o", color=style.get("color"))


def pr_figure(path: str, ap05: dict, ap07: dict, threshold, band_curves=None) -> str:
  """PR curves at IoU 0.5 and 0.7; with `band_curves` ({"distance" | "return_count":
  {band: detection_ap dict at IoU 0.5}}) one panel per breakdown, a dashed curve per band."""
  panels = list(band_curves.items()) if band_curves else [("", {})]
  fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 4), squeeze=False)
  colours = ("tab:green", "tab:orange", "tab:purple", "tab:brown")
  for ax, (kind, per_band) in zip(axes[0], panels):
    _pr_curve(ax, ap05, "all, IoU 0.5", threshold, color="tab:blue")
    _pr_curve(ax, ap07, "all, IoU 0.7", threshold, color="tab:red")
    for (band, res), col in zip(per_band.items(), colours):
      _pr_curve(ax, res, f"{band}, IoU 0.5 (n={res['num_gt']})", None, color=col, ls="--")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    by = f", by {kind.replace('_', ' ')}" if kind else ""
    ax.set_title(f"detection PR{by} (dot: operating point)", fontsize=9)
    if ax.get_legend_handles_labels()[0]:
      ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def hit_rate_figure(path: str, rows: dict, horizons_s=(1.0, 3.0, 5.0)) -> str:
  hr = rows["ilvm"]["hit_rate"]
  hs = np.asarray(hr["horizons_s"])
  picks = [int(np.argmin(np.abs(hs - h))) for h in horizons_s if h <= hs[-1] + 1e-9]
  picks = sorted(set(picks)) or [len(hs) - 1]
  fig, axes = plt.subplots(1, len(picks), figsize=(4 * len(picks), 3.6), squeeze=False)
  for ax, k in zip(axes[0], picks):
    for name, row in rows.items():
      col, ls = ROW_STYLES.get(name, ("tab:gray", "-"))
      rate = np.asarray(row["hit_rate"]["rate"])[:, k]
      ax.plot(row["hit_rate"]["thresholds_m"], rate, ls, color=col, label=name)
    ax.set_title(f"t = {hs[k]:g} s", fontsize=9)
    ax.set_xlabel("L2 threshold (m)")
    ax.set_ylim(0, 1.02)
  axes[0][0].set_ylabel("cumulative hit rate")
  axes[0][0].legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def along_cross_figure(path: str, rows: dict) -> str:
  fig, ax = plt.subplots(figsize=(5, 3.6))
  hs = np.asarray(rows["ilvm"]["hit_rate"]["horizons_s"])
  for name in ("ilvm", "constant_velocity"):
    col, _ = ROW_STYLES[name]
    if rows[name]["along_per_step"] is None:  # no true positive: undefined
      ax.text(0.5, 0.5, "no true-positive actors", transform=ax.transAxes, ha="center")
      continue
    ax.plot(hs, rows[name]["along_per_step"], "-", color=col, label=f"{name} along")
    ax.plot(hs, rows[name]["cross_per_step"], "--", color=col, label=f"{name} cross")
  ax.set_xlabel("horizon (s)")
  ax.set_ylabel("mean |error| (m)")
  if ax.get_legend_handles_labels()[0]:
    ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def write_figures(out_dir: str, fig_scenes: list, ap05: dict, ap07: dict, result: dict,
                  config, band_curves=None) -> list[str]:
  """Every figure of the module docstring into `out_dir`; returns the file names.
  band_curves: the per-band IoU 0.5 results of `pr_figure` (None: overall curves only)."""
  d = config.data
  files = []
  for k, scene in enumerate(fig_scenes):
    files.append(scene_samples_figure(os.path.join(out_dir, f"scene_samples_{k}.png"), scene, d))
    files.append(fan_figure(os.path.join(out_dir, f"fan_{k}.png"), scene, d))
  files.append(pr_figure(os.path.join(out_dir, "pr_curves.png"), ap05, ap07,
                         result.get("score_threshold"), band_curves))
  files.append(hit_rate_figure(os.path.join(out_dir, "hit_rate.png"), result["rows"]))
  files.append(along_cross_figure(os.path.join(out_dir, "along_cross.png"), result["rows"]))
  return [os.path.basename(f) for f in files]
