"""HD-map rasterisation of a SUMO network: the channels of `hdmap`, in the BEV grid of a scene.

Design
------
The whole network is rasterised ONCE in world (SUMO net) coordinates at the BEV cell size by
:class:`MapRasterizer`: the 13 static channels are packed as bits of one `uint16` world
raster, and a second `int32` raster stores, per cell, the index of the traffic-light
controlled lane covering it (-1: none). Per scene, :meth:`MapRasterizer.crop` samples those
world rasters at the rotated BEV cell centres (nearest neighbour) and paints the traffic-light
state at time t on the controlled lanes, giving `(nx, ny, NUM_MAP_CHANNELS)` uint8 in
{0, 255} (the store's quantisation of {0, 1}; `on_value=1` gives {0, 1}) in the
`ilvm_jax.geometry` grid convention. Cells outside the network's raster are zeros.

Lines (centrelines, dividers) are drawn `line_width_m` wide (at least one cell). PIL's
polygon fill is conservative: a cell is set when the polygon touches it, so boundaries are
dilated by up to half a cell. Interior rings of polygons (rare self-overlapping lanes) are
filled.
"""
from __future__ import annotations

import math
import os

import numpy as np
import shapely
from PIL import Image, ImageDraw

from ilvm_jax import geometry
from ilvm_jax.data.hdmap import CH, NUM_MAP_CHANNELS, NUM_STATIC_CHANNELS, TL_OFF, tl_code
from ilvm_jax.data.hdmap_net import read_net
from ilvm_jax.data.hdmap_primitives import collect_primitives
from ilvm_jax.types import ValidationError

# Code -> bit of its channel in the packed uint16 (off: none).
_TL_BITS = np.array([0] + [1 << (NUM_STATIC_CHANNELS + k) for k in range(3)], np.uint16)
assert NUM_MAP_CHANNELS == 16  # crop() unpacks exactly the 16 bits of a uint16


class MapRasterizer:
  """World rasters of one SUMO network, cropped per scene into the BEV grid.

  Args:
    net: .net.xml path (or a sumolib Net read with internal lanes; SUMO change
      restrictions are then not read).
    cell_m: raster cell size, metres (the BEV grid's cell_m).
    line_width_m: drawn width of centrelines and dividers (>= 1 cell).
    no_change_zone_m: length before an intersection where same-direction dividers become
      "might be allowed to cross".
    margin_m: free border around the network's geometry.

  Attributes:
    origin_xy: (2,) world coordinates of the raster's lower-left corner; world cell (u, v)
      covers [x0 + u cell, x0 + (u + 1) cell) x [y0 + v cell, ...).
    shape: (nu, nv) world raster size (u along world x, v along world y).
    packed_vu: (nv + 1, nu + 1) uint16, bit k = static channel k, stored TRANSPOSED (row v
      along world y, column u along world x, as PIL draws); the last row / column are a
      zero sentinel for out-of-bounds samples. Use :meth:`world_static` for (u, v) arrays.
    tl_index_vu: (nv + 1, nu + 1) int16 (int32 if needed) index into `tl_lane_ids`, same
      layout (-1: no controlled lane).
    tl_lane_ids: sorted ids of the traffic-light controlled lanes.
  """

  def __init__(self, net, cell_m: float, *, line_width_m: float = 0.3,
               no_change_zone_m: float = 20.0, margin_m: float = 2.0):
    if not cell_m > 0:
      raise ValidationError(f"config key 'data.cell_m': must be positive, got {cell_m}")
    path = net if isinstance(net, (str, os.PathLike)) else None
    net = read_net(net)
    self.cell_m = float(cell_m)
    polys, lines, (ids, tl_polys) = collect_primitives(net, path, no_change_zone_m)
    all_geoms = [p for v in polys.values() for p, _ in v] + [g for v in lines.values() for g in v]
    if not all_geoms:
      raise ValidationError(f"{path or 'net'}: network has no lanes or junctions to rasterise")
    b = shapely.bounds(np.array(all_geoms, dtype=object))
    x0, y0 = b[:, 0].min() - margin_m, b[:, 1].min() - margin_m
    x1, y1 = b[:, 2].max() + margin_m, b[:, 3].max() + margin_m
    self.origin_xy = np.array([x0, y0], np.float64)
    nu = int(math.ceil((x1 - x0) / cell_m))
    nv = int(math.ceil((y1 - y0) / cell_m))
    self.shape = (nu, nv)
    lw_px = max(1, int(round(line_width_m / cell_m)))

    # Stored as (v, u): PIL rows run along world y, so no transpose is needed.
    packed = np.zeros((nv + 1, nu + 1), np.uint16)
    body = packed[:nv, :nu]
    for k in range(NUM_STATIC_CHANNELS):
      img = Image.new("L", (nu, nv), 0)
      draw = ImageDraw.Draw(img)
      for p, fill in polys[k]:
        self._draw_polygon(draw, p, 1 << (k % 8) if fill else 0)
      for g in lines[k]:
        draw.line(self._px(np.asarray(g.coords)[:, :2]), fill=1 << (k % 8), width=lw_px,
                  joint="curve")
      a = np.asarray(img)
      if k >= 8:
        body |= a.astype(np.uint16) << np.uint16(8)
      else:
        body |= a
    self.packed_vu = packed

    self.tl_lane_ids = ids
    self._tl_pos = {lid: i for i, lid in enumerate(ids)}
    img = Image.new("I", (nu, nv), 0)
    draw = ImageDraw.Draw(img)
    for i, p in enumerate(tl_polys):
      if p is not None:
        self._draw_polygon(draw, p, i + 1)
    dtype = np.int16 if len(ids) < 2**15 - 1 else np.int32
    tl_index = np.full((nv + 1, nu + 1), -1, dtype)
    tl_index[:nv, :nu] = np.asarray(img, dtype=np.int32) - 1
    del img
    self.tl_index_vu = tl_index
    self._tl_links = {}
    # Controlled but not painted (pedestrian links from walking areas): states are ignored.
    self._tl_unpainted = {c[0].getID() for t in net.getTrafficLights()
                          for c in t.getConnections()} - set(ids)
    for t in net.getTrafficLights():
      for in_lane, _, link in t.getConnections():
        if in_lane.getID() in self._tl_pos:
          self._tl_links.setdefault(in_lane.getID(), []).append((t.getID(), int(link)))
    self._centres = {}

  # -------------------------------------------------------------------------- drawing
  def _px(self, xy):
    """(K, 2) world metres -> list of PIL pixel coordinates (PIL x = u, PIL y = v)."""
    p = (np.asarray(xy, np.float64) - self.origin_xy) / self.cell_m
    return [tuple(q) for q in p]

  def _draw_polygon(self, draw, poly, fill):
    for part in getattr(poly, "geoms", [poly]):
      coords = np.asarray(part.exterior.coords)[:, :2]
      if len(coords) >= 3:
        draw.polygon(self._px(coords), fill=fill)

  # -------------------------------------------------------------------------- queries
  def world_static(self) -> np.ndarray:
    """(nu, nv, 13) uint8 unpacked static world raster (for tests / plots; large)."""
    nu, nv = self.shape
    p = self.packed_vu[:nv, :nu].T[..., None]
    return ((p >> np.arange(NUM_STATIC_CHANNELS, dtype=np.uint16)) & 1).astype(np.uint8)

  def world_channel(self, name: str) -> np.ndarray:
    """(nu, nv) bool world raster of one static channel."""
    nu, nv = self.shape
    return ((self.packed_vu[:nv, :nu].T >> np.uint16(CH[name])) & 1).astype(bool)

  def world_uv(self, xy) -> np.ndarray:
    """(..., 2) world metres -> (..., 2) int64 world cell indices (may be out of range)."""
    return np.floor((np.asarray(xy, np.float64) - self.origin_xy) / self.cell_m).astype(np.int64)

  def lane_states_from_tls(self, tls_states: dict) -> np.ndarray:
    """Per-lane codes from whole-junction signal strings.

    Args:
      tls_states: {tls id: SUMO state string} (traci.trafficlight.getRedYellowGreenState),
        one letter per link index.
    Returns:
      (len(tl_lane_ids),) uint8 codes; a lane with several links shows the most permissive
      state (green > yellow > red > off); lanes of unlisted lights are off.
    """
    codes = np.zeros(len(self.tl_lane_ids), np.uint8)
    for lid, links in self._tl_links.items():
      best = TL_OFF
      for tls_id, link in links:
        s = tls_states.get(tls_id)
        if s is None:
          continue
        if link >= len(s):
          raise ValidationError(
              f"field 'tls_states[{tls_id!r}]': state {s!r} has no link index {link}")
        best = max(best, tl_code(s[link]))
      codes[self._tl_pos[lid]] = best
    return codes

  def _tl_codes(self, tls_state) -> np.ndarray:
    """tls_state (None | {lane id: letter or code} | (L,) codes) -> (L + 1,) uint8, the last
    entry 0 so that index -1 (no lane) reads as off."""
    out = np.zeros(len(self.tl_lane_ids) + 1, np.uint8)
    if tls_state is None:
      return out
    if isinstance(tls_state, dict):
      for lid, s in tls_state.items():
        pos = self._tl_pos.get(lid)
        if pos is None and lid in self._tl_unpainted:
          tl_code(s)
          continue
        if pos is None:
          raise ValidationError(
              f"field 'tls_state': lane {lid!r} is not controlled by a traffic light in "
              "this network")
        out[pos] = tl_code(s)
      return out
    a = np.asarray(tls_state)
    if a.shape != (len(self.tl_lane_ids),) or not np.issubdtype(a.dtype, np.integer):
      raise ValidationError(
          f"field 'tls_state': want a dict or ({len(self.tl_lane_ids)},) integer codes, got "
          f"{a.dtype} {a.shape}")
    if a.size and (a.min() < 0 or a.max() > 3):
      raise ValidationError("field 'tls_state': codes must be in 0..3")
    out[:-1] = a
    return out

  def crop(self, ego_xy, ego_yaw, grid: geometry.BevGrid, tls_state=None, *,
           on_value: int = 255) -> np.ndarray:
    """The map raster of one scene.

    Args:
      ego_xy: (2,) ego position in world (net) coordinates, metres.
      ego_yaw: ego heading in the world frame, rad.
      grid: the BEV grid (its cell_m should equal this rasteriser's).
      tls_state: None (all lights off), {lane id: 'r'|'y'|'g'|'o' or SUMO letter or code},
        or (len(tl_lane_ids),) integer codes aligned with `tl_lane_ids`. Dict keys may be
        any traffic-light controlled lane (traci getControlledLanes); pedestrian ones
        (walking areas) are not painted. A lane no light controls is an error.
      on_value: the uint8 value of a set cell. The default 255 is the quantised form
        round(255 * v) of v = 1 that `ilvm_jax.data.store` expects of a uint8 map (it stores
        uint8 maps as is and reads them back as value / 255); pass 1 for a {0, 1} raster.
    Returns:
      (nx, ny, NUM_MAP_CHANNELS) uint8 in {0, on_value}; nearest-neighbour samples of the
      world rasters at the grid's cell centres; zeros outside the network raster.
    """
    if not 1 <= int(on_value) <= 255:
      raise ValidationError(f"field 'on_value': want 1..255, got {on_value}")
    key = (grid.length_m, grid.width_m, grid.cell_m)
    axes = self._centres.get(key)
    if axes is None:
      c = grid.cell_centres().astype(np.float64)  # (nx, ny, 2)
      zx, zy = np.zeros_like(c[:, 0, 0]), np.zeros_like(c[0, :, 1])
      axes = self._centres[key] = (np.stack([c[:, 0, 0], zx], -1),   # (nx, 2): (x_i, 0)
                                   np.stack([zy, c[0, :, 1]], -1))   # (ny, 2): (0, y_j)
    # The map is affine in the cell centres: world(x_i, y_j) = from_frame((x_i, 0)) +
    # R (0, y_j), so two 1-D transforms replace one over all nx * ny centres.
    ego_xy = np.asarray(ego_xy, np.float64)
    if ego_xy.shape != (2,) or not np.all(np.isfinite(ego_xy)) or not np.isfinite(ego_yaw):
      raise ValidationError(
          f"field 'ego_xy' / 'ego_yaw': want finite (2,) and scalar, got {ego_xy} {ego_yaw}")
    a = geometry.from_frame(axes[0], ego_xy, float(ego_yaw))
    b = geometry.from_frame(axes[1], np.zeros(2), float(ego_yaw))
    inv = 1.0 / self.cell_m
    au, av = (a - self.origin_xy) * inv, b * inv
    u = np.floor(au[:, None, 0] + av[None, :, 0]).astype(np.int32)
    v = np.floor(au[:, None, 1] + av[None, :, 1]).astype(np.int32)
    nu, nv = self.shape
    out_of = (u < 0) | (u >= nu) | (v < 0) | (v >= nv)
    u[out_of] = nu  # the zero sentinel row / column
    v[out_of] = nv
    if (nu + 1) * (nv + 1) >= 2**31:
      u, v = u.astype(np.int64), v.astype(np.int64)
    flat = v * (nu + 1) + u
    bits = self.packed_vu.ravel()[flat]
    # Traffic-light state as bits 13..15, then all 16 bits unpacked in one pass.
    code = self._tl_codes(tls_state)[self.tl_index_vu.ravel()[flat]]
    bits |= _TL_BITS[code]
    out = np.unpackbits(bits.astype("<u2").view(np.uint8).reshape(bits.shape + (2,)),
                        axis=-1, bitorder="little")
    if on_value != 1:
      out *= np.uint8(on_value)
    return out
