"""Draw one scene file: `python -m ilvm_jax.data.show SCENE.npz --out scene.png`.

Ego frame, metres, x (forward) to the right and y (left) up: LiDAR occupancy (max over
channels) in grey, a few map channels tinted, actor boxes (colour by class) and the ego box
(red), past tracks (thin lines) and future waypoints (dots, fading with time).
"""
from __future__ import annotations

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from ilvm_jax import cli  # noqa: E402
from ilvm_jax.data import store  # noqa: E402
from ilvm_jax.geometry import box_corners  # noqa: E402
from ilvm_jax.types import CLASS_NAMES, Scene  # noqa: E402

CLASS_COLOURS = ("tab:blue", "tab:green", "tab:orange", "tab:purple")
MAP_TINTS = ((0.2, 0.4, 1.0), (1.0, 0.85, 0.1), (0.1, 0.8, 0.4), (1.0, 0.3, 0.8))


def _map_names(num_channels: int, meta: dict) -> list[str]:
  names = meta.get("map_channels")
  if isinstance(names, (list, tuple)) and len(names) == num_channels:
    return [str(n) for n in names]
  try:
    from ilvm_jax.data import hdmap  # written by another module; optional here
    if len(hdmap.MAP_CHANNELS) == num_channels:
      return list(hdmap.MAP_CHANNELS)
  except (ImportError, AttributeError):
    pass
  return [f"map[{c}]" for c in range(num_channels)]


def draw_scene(ax, scene: Scene, meta: dict, map_channels=(0, 1, 2)) -> None:
  """Draws one unbatched scene on `ax` (see module docstring)."""
  g = meta["grid"]
  half_l, half_w = g["length_m"] / 2, g["width_m"] / 2
  extent = (-half_l, half_l, -half_w, half_w)
  occ = np.asarray(scene.lidar).max(-1)  # (nx, ny); i along x, j along y
  ax.imshow(occ.T, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.6,
            interpolation="nearest")
  m = np.asarray(scene.map)
  names = _map_names(m.shape[-1], meta)
  handles = []
  for k, c in enumerate(c for c in map_channels if c < m.shape[-1]):
    rgba = np.zeros(m.shape[:2][::-1] + (4,), np.float32)
    rgba[..., :3] = MAP_TINTS[k % len(MAP_TINTS)]
    rgba[..., 3] = 0.3 * m[..., c].T
    ax.imshow(rgba, origin="lower", extent=extent, interpolation="nearest")
    handles.append(plt.Rectangle((0, 0), 1, 1, color=MAP_TINTS[k % len(MAP_TINTS)],
                                 alpha=0.5, label=names[c]))

  a = scene.actors
  valid = np.asarray(a.valid, bool)
  corners = box_corners(np.asarray(a.xy_m, np.float64), np.asarray(a.yaw_rad, np.float64),
                        np.asarray(a.length_m, np.float64), np.asarray(a.width_m, np.float64))
  t = np.asarray(a.future_valid).shape[-1]
  for n in np.nonzero(valid)[0]:
    colour = CLASS_COLOURS[int(a.class_id[n]) % len(CLASS_COLOURS)]
    ax.add_patch(Polygon(corners[n], closed=True, fill=False, edgecolor=colour, lw=1.2))
    front = corners[n][[0, 3]].mean(0)
    ax.plot([a.xy_m[n, 0], front[0]], [a.xy_m[n, 1], front[1]], color=colour, lw=0.8)
    pv = np.asarray(a.past_valid[n], bool)
    ax.plot(a.past_xy_m[n, pv, 0], a.past_xy_m[n, pv, 1], color=colour, lw=0.8)
    fv = np.asarray(a.future_valid[n], bool)
    if not fv.any():
      continue
    alpha = np.linspace(1.0, 0.3, t)[fv]
    ax.scatter(a.future_xy_m[n, fv, 0], a.future_xy_m[n, fv, 1], s=6, color=colour,
               alpha=alpha, linewidths=0)
  for c, colour in enumerate(CLASS_COLOURS[:len(CLASS_NAMES)]):
    handles.append(plt.Line2D([], [], color=colour, label=CLASS_NAMES[c]))

  e = scene.ego
  ego_c = box_corners(np.zeros(2), np.zeros(()), np.asarray(e.length_m, np.float64),
                      np.asarray(e.width_m, np.float64))
  ax.add_patch(Polygon(ego_c, closed=True, fill=True, facecolor="red", alpha=0.6,
                       edgecolor="darkred"))
  ax.plot(e.past_xy_m[:, 0], e.past_xy_m[:, 1], color="red", lw=0.8)
  efv = np.asarray(e.future_valid, bool)
  ax.scatter(e.future_xy_m[efv, 0], e.future_xy_m[efv, 1], s=6, color="red", linewidths=0)
  handles.append(plt.Line2D([], [], color="red", label="ego"))

  ax.set_xlim(-half_l, half_l)
  ax.set_ylim(-half_w, half_w)
  ax.set_aspect("equal")
  ax.set_xlabel("x (m, forward)")
  ax.set_ylabel("y (m, left)")
  ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
  ax.set_title(f"{meta['network_family']} net {meta['network_id']}, scene "
               f"{meta['scene_index']}, t = {meta['time_s']:.1f} s, "
               f"{int(valid.sum())} actors", fontsize=9)


def show_scene(path: str, out: str, map_channels=(0, 1, 2), dpi: int = 150) -> str:
  """Reads a scene file and writes its figure to `out` (PNG); returns `out`."""
  scene, meta = store.read_scene(path)
  g = meta["grid"]
  aspect = g["width_m"] / g["length_m"]
  fig, ax = plt.subplots(figsize=(10, max(3.0, 10 * aspect + 0.8)))
  try:
    draw_scene(ax, scene, meta, map_channels)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
  finally:
    plt.close(fig)
  return out


def _channels(text: str) -> tuple[int, ...]:
  try:
    return tuple(int(c) for c in text.split(",") if c.strip())
  except ValueError:
    raise ValueError(f"--map_channels {text!r}: want comma-separated integers") from None


def main(argv=None) -> int:
  """A bad scene file ends with one line `ilvm_jax.data.show: error: <what>, <file>`."""
  parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("scene")
  parser.add_argument("--out", default="scene.png")
  parser.add_argument("--map_channels", default="0,1,2", type=_channels,
                      help="comma-separated map channels to tint (at most 4 tints)")
  parser.add_argument("--dpi", type=int, default=150)

  def body(args):
    print(show_scene(args.scene, args.out, args.map_channels, args.dpi))
    return 0
  return cli.argparse_main("ilvm_jax.data.show", parser, argv, body)


if __name__ == "__main__":
  sys.exit(main())
