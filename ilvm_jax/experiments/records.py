"""Stage records, the log line and atomic JSON files of the experiments runner."""
from __future__ import annotations

import datetime
import json
import os
import sys
import time

from ilvm_jax.eval_lib import json_default

STAGES = ("data", "e2e", "cache", "heads", "eval", "planning", "report")


def now_utc() -> str:
  return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def log(msg: str) -> None:
  print(f"[experiments {now_utc()}] {msg}", file=sys.stderr, flush=True)


def write_json(path: str, obj) -> None:
  """Writes `obj` to `path` atomically (a killed run leaves no half file)."""
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path + ".tmp", "w") as f:
    json.dump(obj, f, indent=1, default=json_default)
  os.replace(path + ".tmp", path)


def read_json(path: str):
  with open(path) as f:
    return json.load(f)


class Stage:
  """W/stages/NAME.json: a finished stage's wall time, UTC end time and info (its
  existence marks the stage done)."""

  def __init__(self, workdir: str, name: str):
    self.path = os.path.join(workdir, "stages", f"{name}.json")
    self.name = name

  @property
  def done(self) -> bool:
    return os.path.exists(self.path)

  def record(self) -> dict:
    return read_json(self.path)

  def finish(self, t0: float, **info) -> dict:
    rec = dict(stage=self.name, wall_s=time.perf_counter() - t0, finished_utc=now_utc(), **info)
    write_json(self.path, rec)
    return rec
