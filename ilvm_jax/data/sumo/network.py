"""Random road networks from SUMO's `netgenerate` (+ one `netconvert` pass).

Three families, all seeded (`--seed` and a numpy generator for the family parameters) so the
same `(family, seed)` gives a byte-identical `.net.xml` (the generator's header comment, which
holds a timestamp and the output path, is stripped):

* ``grid``: a 5-6 x 5-6 grid of 110-160 m blocks (about 450-800 m across), node positions
  perturbed by a clipped normal (sigma 6 m, |d| <= 12 m), 1-3 lanes per edge drawn at random
  (`--random-lanenumber -L 3`), traffic lights guessed (`--tls.guess`, threshold lowered so
  that most 4-arm crossings get one), one dedicated left-turn lane of 20-40 m before
  junctions (`--turn-lanes 1`).
* ``spider``: 5-7 arms, 3 circles 110-140 m apart (about 650-850 m across), 1-2 lanes.
* ``random``: `--rand` with 20-28 iterations, edges 70-140 m (about 500-750 m across),
  1-2 lanes.

Every family gets sidewalks (`--sidewalks.guess`) and pedestrian crossings
(`--crossings.guess`). A second `netconvert -s ... -e patch.edg.xml` pass then

* adds bike lanes (`--bikelanes.guess`) on about half of the edges (the others are listed in
  `--bikelanes.guess.exclude`), and
* makes the rightmost vehicle lane of about 25 % of the edges with >= 2 vehicle lanes
  bus-only (`allow="bus"`), and rebuilds the traffic-light programs (`--tls.rebuild`) for
  the links of the new lanes,

so that the map's bike-lane and bus-lane channels are non-empty. Cars that would need a turn
only reachable from a bus lane are routed around it by SUMO's (vClass-aware) router.
"""
from __future__ import annotations

import os
import re
import subprocess
from xml.sax.saxutils import quoteattr

import numpy as np

FAMILIES = ("grid", "spider", "random")

BIKE_LANE_FRACTION = 0.5    # fraction of edges that get a bike lane
BUS_LANE_FRACTION = 0.25    # fraction of multi-lane edges whose rightmost lane is bus-only


def sumo_home() -> str:
  """The SUMO installation with `bin/` and `tools/` (the `eclipse-sumo` wheel).

  `import libsumo` points the SUMO_HOME environment variable at a folder without tools, so
  the wheel's own `sumo.SUMO_HOME` is used instead.
  """
  import sumo
  return sumo.SUMO_HOME


def sumo_binary(name: str) -> str:
  """Path of a SUMO executable (`netgenerate`, `netconvert`, `duarouter`, ...)."""
  path = os.path.join(sumo_home(), "bin", name)
  if not os.path.exists(path):
    raise FileNotFoundError(f"SUMO binary '{name}' not found at {path}")
  return path


def run_sumo_tool(cmd: list[str], what: str) -> None:
  """Runs a SUMO command line; raises RuntimeError with its stderr when it fails."""
  env = dict(os.environ, SUMO_HOME=sumo_home())
  proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
  if proc.returncode != 0:
    raise RuntimeError(f"{what} failed (exit {proc.returncode}): {' '.join(cmd)}\n"
                       f"{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")


def strip_header_comment(path: str) -> None:
  """Removes SUMO's leading `<!-- generated on <time> by ... -->` comment, in place.

  The comment holds a timestamp and the full configuration (including the output path), so
  without it the file depends only on the inputs.
  """
  with open(path, "r", encoding="utf-8") as f:
    text = f.read()
  text = re.sub(r"<!-- generated on .*?-->\s*", "", text, count=1, flags=re.S)
  with open(path, "w", encoding="utf-8") as f:
    f.write(text)


def _family_options(family: str, rng: np.random.Generator) -> list[str]:
  """netgenerate options of one family, parameters drawn from `rng`."""
  if family == "grid":
    n = int(rng.integers(5, 7))
    length = float(rng.uniform(110.0, 160.0))
    sigma = 6.0
    perturb = f"normc(0,{sigma},{-2 * sigma},{2 * sigma})"
    return ["--grid", "--grid.number", str(n), "--grid.length", f"{length:.1f}",
            "--perturb-x", perturb, "--perturb-y", perturb,
            "--random-lanenumber", "--default.lanenumber", "3",
            "--turn-lanes", "1", "--turn-lanes.length", f"{rng.uniform(20.0, 40.0):.1f}"]
  if family == "spider":
    return ["--spider", "--spider.arm-number", str(int(rng.integers(5, 8))),
            "--spider.circle-number", "3",
            "--spider.space-radius", f"{rng.uniform(110.0, 140.0):.1f}",
            "--random-lanenumber", "--default.lanenumber", "2"]
  if family == "random":
    return ["--rand", "--rand.iterations", str(int(rng.integers(20, 29))),
            "--rand.min-distance", "70", "--rand.max-distance", "140",
            "--rand.min-angle", "45",
            "--random-lanenumber", "--default.lanenumber", "2"]
  raise ValueError(f"unknown network family {family!r}; expected one of {FAMILIES}")


def _patch_lanes(net_file: str, rng: np.random.Generator, patch_file: str) -> list[str]:
  """Writes the bus-lane patch; returns the ids of the edges that get *no* bike lane."""
  import sumolib
  net = sumolib.net.readNet(net_file, withInternal=False, withPedestrianConnections=False)
  edges = sorted(net.getEdges(), key=lambda e: e.getID())
  no_bike = [e.getID() for e in edges if rng.random() >= BIKE_LANE_FRACTION]
  lines = ["<edges>"]
  for e in edges:
    car_lanes = [l.getIndex() for l in e.getLanes() if l.allows("passenger")]
    if len(car_lanes) >= 2 and rng.random() < BUS_LANE_FRACTION:
      lines.append(f"  <edge id={quoteattr(e.getID())}>"
                   f"<lane index=\"{min(car_lanes)}\" allow=\"bus\"/></edge>")
  lines.append("</edges>")
  with open(patch_file, "w", encoding="utf-8") as f:
    f.write("\n".join(lines) + "\n")
  return no_bike


def generate_network(family: str, seed: int, out_dir: str) -> str:
  """Generates a random road network.

  Args:
    family: "grid", "spider" or "random" (see the module docstring).
    seed: seeds netgenerate and the family parameters; same seed -> identical file.
    out_dir: folder for the files (created if missing).
  Returns:
    Path of `<out_dir>/<family>_<seed>.net.xml`.
  Raises:
    ValueError: unknown family.
    RuntimeError: a SUMO tool failed (message holds its output).
  """
  if family not in FAMILIES:
    raise ValueError(f"unknown network family {family!r}; expected one of {FAMILIES}")
  rng = np.random.default_rng([int(seed), FAMILIES.index(family)])
  os.makedirs(out_dir, exist_ok=True)
  base = os.path.join(out_dir, f"{family}_{seed}")
  raw_file, net_file = base + ".raw.net.xml", base + ".net.xml"
  patch_file = base + ".patch.edg.xml"
  cmd = [sumo_binary("netgenerate"), *_family_options(family, rng),
         "--tls.guess", "--tls.guess.threshold", "30",
         "--sidewalks.guess", "--crossings.guess",
         "--no-turnarounds.except-deadend",
         "--seed", str(int(seed)), "--no-warnings", "--output-file", raw_file]
  run_sumo_tool(cmd, "netgenerate")
  no_bike = _patch_lanes(raw_file, rng, patch_file)
  cmd = [sumo_binary("netconvert"), "--sumo-net-file", raw_file, "--edge-files", patch_file,
         "--bikelanes.guess", "--tls.rebuild", "--no-warnings", "--output-file", net_file]
  if no_bike:
    cmd += ["--bikelanes.guess.exclude", ",".join(no_bike)]
  run_sumo_tool(cmd, "netconvert")
  strip_header_comment(net_file)
  os.remove(raw_file)
  os.remove(patch_file)
  return net_file
