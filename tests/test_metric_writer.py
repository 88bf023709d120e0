"""metrics.jsonl and the TensorBoard event files hold the same scalars."""
import json
import math

from ilvm_jax import metric_writer


def test_jsonl_and_tensorboard_round_trip(tmp_path):
  w = metric_writer.MetricWriter(str(tmp_path))
  w.write({"step": 1, "loss": 3.5, "kl": 2.0, "note": "text", "flag": True})
  w.write({"step": 50, "loss": 1.25, "val_min_sfde": 6.5, "val_scr_5s": float("nan"),
           "val_det_ap_iou05": None})
  w.close()
  lines = [json.loads(x) for x in open(tmp_path / "metrics.jsonl")]
  assert [r["step"] for r in lines] == [1, 50] and lines[0]["note"] == "text"
  assert math.isnan(lines[1]["val_scr_5s"])
  got = metric_writer.read_scalars(str(tmp_path / "tensorboard"))
  assert got == {"train/loss": [(1, 3.5), (50, 1.25)], "train/kl": [(1, 2.0)],
                 "val/min_sfde": [(50, 6.5)]}


def test_without_tensorboard_only_the_jsonl(tmp_path):
  w = metric_writer.MetricWriter(str(tmp_path), tensorboard=False)
  w.write({"step": 3, "loss": 1.0})
  w.close()
  assert not (tmp_path / "tensorboard").exists()
  assert json.loads(open(tmp_path / "metrics.jsonl").read()) == {"step": 3, "loss": 1.0}


def test_tags():
  assert metric_writer.tag("val_min_sfde") == "val/min_sfde"
  assert metric_writer.tag("loss") == "train/loss"


def test_no_file_before_the_first_record_and_read_records_merges_steps(tmp_path):
  w = metric_writer.MetricWriter(str(tmp_path))
  assert list(tmp_path.iterdir()) == []                 # nothing until a record is written
  w.write({"step": 5, "loss": 2.0})
  w.write({"step": 5, "val_min_sfde": 7.0})            # the same step's validation
  w.write({"step": 3, "loss": 4.0})
  w.write({"step": 5, "loss": 1.5})                    # a resumed run re-logs step 5
  w.close()
  assert metric_writer.read_records(str(tmp_path)) == [
      {"step": 3, "loss": 4.0}, {"step": 5, "loss": 1.5, "val_min_sfde": 7.0}]
