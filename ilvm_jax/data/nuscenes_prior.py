"""The `map` table's semantic-prior PNG (drivable area and walkways), written in bands of
rows with our own PNG encoder so that a city-sized canvas never sits in memory at once.
"""
from __future__ import annotations

import math
import os
import struct
import zlib

import numpy as np
from PIL import Image, ImageDraw

MAP_RESOLUTION_M = 0.1   # the semantic-prior PNG's scale (NuScenes(map_resolution=0.1))


def _png_chunk(kind: bytes, data: bytes) -> bytes:
  return (struct.pack(">I", len(data)) + kind + data
          + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))


def semantic_prior_png(map_json: dict, path: str, resolution_m: float = MAP_RESOLUTION_M,
                       band_rows: int = 2048):
  """The `map` table's PNG: drivable_area and walkway polygons (255) on 0, at
  `resolution_m` per pixel, row 0 at the top of the canvas (nuScenes' MapMask convention:
  pixel (px, py) = (x / res, height - y / res)). Written in bands of rows (a city-sized
  canvas at 10 px/m does not fit in memory at once)."""
  w_m, h_m = map_json["canvas_edge"]
  w, h = max(1, int(math.ceil(w_m / resolution_m))), max(1, int(math.ceil(h_m / resolution_m)))
  nodes = {n["token"]: (n["x"], n["y"]) for n in map_json["node"]}
  polys = {p["token"]: p for p in map_json["polygon"]}

  def px(tokens):
    a = np.asarray([nodes[t] for t in tokens], np.float64).reshape(-1, 2)
    return np.stack([a[:, 0] / resolution_m, h - a[:, 1] / resolution_m], -1)

  shapes = []  # (row min, row max, exterior px, [hole px])
  tokens = [t for rec in map_json["drivable_area"] for t in rec["polygon_tokens"]]
  tokens += [rec["polygon_token"] for rec in map_json["walkway"]]
  for t in tokens:
    p = polys[t]
    if len(p["exterior_node_tokens"]) < 3:
      continue
    ext = px(p["exterior_node_tokens"])
    holes = [px(hh["node_tokens"]) for hh in p["holes"] if len(hh["node_tokens"]) >= 3]
    shapes.append((ext[:, 1].min(), ext[:, 1].max(), ext, holes))
  os.makedirs(os.path.dirname(path), exist_ok=True)
  comp = zlib.compressobj(level=1)
  tmp = path + ".tmp"
  with open(tmp, "wb") as f:
    f.write(b"\x89PNG\r\n\x1a\n")
    f.write(_png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)))
    for r0 in range(0, h, band_rows):
      r1 = min(h, r0 + band_rows)
      band = Image.new("L", (w, r1 - r0), 0)
      draw = ImageDraw.Draw(band)
      extra = []
      for lo, hi, ext, holes in shapes:
        if hi < r0 - 1 or lo > r1 + 1:
          continue
        shift = np.array([0.0, r0])
        if not holes:
          draw.polygon([tuple(q) for q in ext - shift], fill=255)
          continue
        sub = Image.new("L", (w, r1 - r0), 0)
        sd = ImageDraw.Draw(sub)
        sd.polygon([tuple(q) for q in ext - shift], fill=255)
        for hole in holes:
          sd.polygon([tuple(q) for q in hole - shift], fill=0)
        extra.append(np.asarray(sub))
      a = np.asarray(band)
      for e in extra:
        a = np.maximum(a, e)
      rows = np.concatenate([np.zeros((len(a), 1), np.uint8), a], 1)  # filter byte 0
      data = comp.compress(rows.tobytes())
      if data:
        f.write(_png_chunk(b"IDAT", data))
    f.write(_png_chunk(b"IDAT", comp.flush()))
    f.write(_png_chunk(b"IEND", b""))
  os.replace(tmp, path)

