"""The HD-map channels of a scene (supplementary, "HD Maps Parameterization") and the
traffic-light state codes.

Modules: `hdmap_net` reads a SUMO network and classifies its lanes and junctions,
`hdmap_primitives` collects each static channel's polygons and lines, `hdmap_raster`
(`MapRasterizer`) rasterises them once per network and crops them per scene.

Channels (`MAP_CHANNELS`)
-------------------------
The paper lists 12 element types and says 13 channels; the 13th here is pedestrian
crossings. Three traffic-light channels are appended (the paper's raster "encodes traffic
lights" without saying how), 16 in all:

 0 drivable         vehicle lanes (normal and internal) + junction shapes of every node, minus
                    walking areas (sidewalk corners inside junction shapes).
 1 road             the full right-of-way: every lane of every kind (vehicle, bike, bus,
                    sidewalk, crossing, walking area) + junction shapes (lane polygons, not
                    edge outlines: lane-free medians SUMO leaves where turn lanes open are
                    not road).
 2 intersection     junction shapes of nodes with >= 3 road arms (edge directions more than
                    20 deg apart) or a traffic light; plain splits / bends are not intersections.
 3 lane_straight    vehicle lanes that are not dedicated turn lanes (shared / through lanes).
 4 lane_left        dedicated left lanes: every outgoing vehicle connection is 'l', 'L' or 't'
                    (right-hand traffic: a U-turn is a left manoeuvre).
 5 lane_right       dedicated right lanes: every outgoing vehicle connection is 'r' or 'R'.
                    Internal (junction) lanes go to 3 / 4 / 5 by the direction of the
                    connection they belong to ('s' / 'l','L','t' / 'r','R').
 6 lane_bike        lanes allowing bicycles and no motor-vehicle class (normal + internal).
 7 lane_bus         lanes allowing buses but neither passenger nor private cars.
 8 centerline       centre polylines of all vehicle, bike and bus lanes (normal + internal).
 9 divider_crossable       boundary between two adjacent same-direction lanes.
10 divider_not_crossable   outer boundaries of the carriageway of an edge (curb side and the
                    leftmost boundary, which faces the opposite direction or the road edge),
                    and boundaries where SUMO's lane attributes `changeLeft` / `changeRight`
                    forbid passenger cars both ways.
11 divider_might_cross     same-direction boundaries within the last `no_change_zone_m` before
                    an intersection, next to a dedicated turn lane (where it starts), between
                    a general lane and a bike / bus lane, or where SUMO forbids changing one
                    way only.
12 ped_crossing     pedestrian crossings (SUMO crossing edges, buffered by their width).
13 tl_red, 14 tl_yellow, 15 tl_green: the state at time t of the traffic light controlling a
                    lane, painted on that (incoming, normal) lane's polygon. Dividers and
                    centrelines are not drawn inside junctions (internal lanes have none).

Geometry: lane polygons are buffered SUMO lane shapes (`hdmap_net`); how polygons and
lines become cells is in `hdmap_raster`.

Traffic-light states take codes `TL_OFF = 0, TL_RED = 1, TL_YELLOW = 2, TL_GREEN = 3`
(:func:`tl_code` maps SUMO state letters). A lane controlled by several links (e.g. straight
'G' and left 'g') shows the most permissive one (green > yellow > red > off), see
:meth:`hdmap_raster.MapRasterizer.lane_states_from_tls`.
"""
from __future__ import annotations

import numpy as np

from ilvm_jax.types import ValidationError

STATIC_CHANNELS: tuple[str, ...] = (
    "drivable", "road", "intersection", "lane_straight", "lane_left", "lane_right",
    "lane_bike", "lane_bus", "centerline", "divider_crossable", "divider_not_crossable",
    "divider_might_cross", "ped_crossing")
TL_CHANNELS: tuple[str, ...] = ("tl_red", "tl_yellow", "tl_green")
MAP_CHANNELS: tuple[str, ...] = STATIC_CHANNELS + TL_CHANNELS
NUM_STATIC_CHANNELS = len(STATIC_CHANNELS)
NUM_MAP_CHANNELS = len(MAP_CHANNELS)
CH = {name: k for k, name in enumerate(MAP_CHANNELS)}

TL_OFF, TL_RED, TL_YELLOW, TL_GREEN = 0, 1, 2, 3
# SUMO signal letters (traci getRedYellowGreenState) -> code, as in data/sumo/simulate.py:
# 'u' is red+yellow (about to turn green): still red; 's' is SUMO's green right-turn arrow.
_SUMO_TL = {"r": TL_RED, "R": TL_RED, "u": TL_RED, "s": TL_GREEN, "y": TL_YELLOW,
            "Y": TL_YELLOW, "g": TL_GREEN, "G": TL_GREEN, "o": TL_OFF, "O": TL_OFF}


def tl_code(state) -> int:
  """A traffic-light state (SUMO letter or code 0..3) -> code 0..3 (TL_OFF..TL_GREEN)."""
  if isinstance(state, (int, np.integer)) and 0 <= int(state) <= 3:
    return int(state)
  if isinstance(state, str) and state in _SUMO_TL:
    return _SUMO_TL[state]
  raise ValidationError(
      f"field 'tls_state': state {state!r} is neither a SUMO signal letter "
      f"({''.join(sorted(_SUMO_TL))}) nor a code 0..3")

