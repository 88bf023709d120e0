"""Training logs: one JSON line per record in WORKDIR/metrics.jsonl, and the same scalars as
TensorBoard event files in WORKDIR/tensorboard (tensorboardX), so that the curves open with
`tensorboard --logdir WORKDIR`.

A record is a flat dict with an int 'step'. Keys starting with 'val_' are validation values
and go to the TensorBoard tag 'val/<rest>'; the others to 'train/<key>'. Non-numeric values
(and None) stay in the JSON line only. `read_scalars` reads the event files back (used by
the tests and by whoever plots the curves without TensorBoard).
"""
from __future__ import annotations

import glob
import json
import math
import os
import struct


def tag(key: str) -> str:
  """The TensorBoard tag of a record key: 'val_min_sfde' -> 'val/min_sfde', 'loss' ->
  'train/loss'."""
  return "val/" + key[4:] if key.startswith("val_") else "train/" + key


class MetricWriter:
  """Appends records to metrics.jsonl and, with `tensorboard`, to TensorBoard events.

  Files are created by the first record, so a run that fails before logging anything (a
  bad checkpoint, say) leaves its workdir as it was. Only process 0 of a multi-process job
  should hold one (`train_loop` creates it there).
  """

  def __init__(self, workdir: str, tensorboard: bool = True):
    self.jsonl_path = os.path.join(workdir, "metrics.jsonl")
    self._tb_dir = os.path.join(workdir, "tensorboard") if tensorboard else None
    self._tb = None

  def write(self, record: dict) -> None:
    """One record: a JSON line, and every finite number as a scalar at record['step']."""
    with open(self.jsonl_path, "a") as f:
      f.write(json.dumps(record) + "\n")
    if self._tb_dir is None:
      return
    if self._tb is None:
      from tensorboardX import SummaryWriter
      self._tb = SummaryWriter(self._tb_dir, flush_secs=30)
    step = int(record["step"])
    for key, value in record.items():
      if key == "step" or isinstance(value, bool) or not isinstance(value, (int, float)):
        continue
      if math.isfinite(value):
        self._tb.add_scalar(tag(key), float(value), step)

  def flush(self) -> None:
    if self._tb is not None:
      self._tb.flush()

  def close(self) -> None:
    if self._tb is not None:
      self._tb.close()
      self._tb = None
    self._tb_dir = None


def read_records(workdir: str) -> list[dict]:
  """The records of WORKDIR/metrics.jsonl by step, the last one of each step kept (a resumed
  run logs some steps twice; a step's train and validation records are merged)."""
  by_step: dict[int, dict] = {}
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    for line in f:
      r = json.loads(line)
      by_step.setdefault(int(r["step"]), {}).update(r)
  return [by_step[k] for k in sorted(by_step)]


def read_scalars(logdir: str) -> dict[str, list[tuple[int, float]]]:
  """{tag: [(step, value), ...]} from every event file under `logdir` (in file order).

  Parses the TFRecord framing (length, masked CRC, payload, CRC) with tensorboardX's own
  Event protobuf; CRCs are not checked.
  """
  from tensorboardX.proto import event_pb2
  out: dict[str, list[tuple[int, float]]] = {}
  for path in sorted(glob.glob(os.path.join(logdir, "**", "events.out.tfevents.*"),
                               recursive=True)):
    with open(path, "rb") as f:
      data = f.read()
    pos = 0
    while pos + 12 <= len(data):
      (length,) = struct.unpack("<Q", data[pos:pos + 8])
      payload = data[pos + 12:pos + 12 + length]
      pos += 12 + length + 4
      event = event_pb2.Event.FromString(payload)
      for v in event.summary.value:
        out.setdefault(v.tag, []).append((int(event.step), float(v.simple_value)))
  return out
