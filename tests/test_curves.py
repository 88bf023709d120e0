"""Learning curves from metrics.jsonl, the figure and table, and cli.load_config."""
import json
import os
import subprocess
import sys

import pytest

from ilvm_jax import cli, curves

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _workdir(tmp_path, name, records):
  w = tmp_path / name
  w.mkdir()
  with open(w / "metrics.jsonl", "w") as f:
    for r in records:
      f.write(json.dumps(r) + "\n")
  return str(w)


def test_records_figure_and_table(tmp_path):
  w = _workdir(tmp_path, "run_a", [
      {"step": 1, "loss": 3.0},
      {"step": 500, "val_det_ap_iou05": 0.5, "val_min_sfde": 7.0, "val_cv_min_sfde": 6.5,
       "val_scr_5s": 20.0, "val_cv_scr_5s": 12.0},
      {"step": 550, "loss": 2.0},
      {"step": 1000, "val_det_ap_iou05": 0.6, "val_min_sfde": 6.0}])
  recs = curves.records_from_jsonl(w)
  assert [r["step"] for r in recs] == [500, 1000]
  assert recs[0]["min_sfde"] == 7.0 and "loss" not in recs[0]
  out = str(tmp_path / "c.png")
  assert curves.main([w, "--out", out]) == 0
  assert os.path.getsize(out) > 1000
  table = curves.format_table({"run_a": recs})
  assert "| run_a | 500 | 0.500 | - | 7.000 | 6.500 | 20.000 | 12.000 |" in table


def test_missing_workdir_is_one_line(tmp_path):
  res = subprocess.run([sys.executable, "-m", "ilvm_jax.curves", str(tmp_path / "nope"),
                        "--out", str(tmp_path / "c.png")], cwd=REPO, capture_output=True,
                       text=True)
  assert res.returncode == 2
  lines = res.stderr.strip().splitlines()
  assert len(lines) == 1 and "metrics.jsonl" in lines[0] and "Traceback" not in res.stderr


def test_load_config_by_name_path_and_argument(tmp_path, monkeypatch):
  monkeypatch.chdir(REPO)
  assert cli.load_config("test").train.num_steps == cli.load_config(
      "configs/test.py").train.num_steps
  f = tmp_path / "c.py"
  f.write_text("import ml_collections\n\n\ndef get_config(arg='x'):\n"
               "  return ml_collections.ConfigDict({'arg': arg})\n")
  assert cli.load_config(str(f)).arg == "x"
  assert cli.load_config(f"{f}:y").arg == "y"
  with pytest.raises(FileNotFoundError, match="no such config file"):
    cli.load_config("no_such_config")


def test_config_overrides_keep_the_key_types(monkeypatch):
  monkeypatch.chdir(REPO)
  c = cli.load_config("test", overrides=[
      "--config.seed=3", "--config.model.decoder_velocity_base=true",
      "--config.train.learning_rate=1", "--config.model.lidar_filters=(8, 8)",
      "--config.data.data_dir=/x/y"])
  assert c.seed == 3 and c.model.decoder_velocity_base is True
  assert c.train.learning_rate == 1.0 and isinstance(c.train.learning_rate, float)
  assert tuple(c.model.lidar_filters) == (8, 8) and c.data.data_dir == "/x/y"
  for flag, words in (("--config.model.nope=1", "unknown config key 'model.nope'"),
                      ("--config.seed=abc", "cannot parse 'abc'"),
                      ("--config.seed=1.5", "want type int")):
    with pytest.raises(ValueError, match=words):
      cli.load_config("test", overrides=[flag])


def test_collision_report_names_a_bad_override_in_one_line(tmp_path):
  """The checkpoint tools take evaluate.py's --config.KEY=VALUE flags; a bad one is one
  line naming the flag; a tool without them refuses the flag as before."""
  res = subprocess.run([sys.executable, "-m", "ilvm_jax.collision_report", "--config=test",
                        "--config.model.nope=1", "--workdir", str(tmp_path)], cwd=REPO,
                       capture_output=True, text=True)
  lines = res.stderr.strip().splitlines()
  assert res.returncode == 2 and len(lines) == 1, res.stderr[-2000:]
  assert "model.nope" in lines[0] and "--config.model.nope=1" in lines[0]
  assert not (tmp_path / "eval").exists()
  res = subprocess.run([sys.executable, "-m", "ilvm_jax.data.stats", str(tmp_path),
                        "--config.seed=1"], cwd=REPO, capture_output=True, text=True)
  assert res.returncode == 2 and "unrecognized arguments" in res.stderr
