"""Helpers of the fault tests (tests/test_faults*.py): file hashes, running a command line
as a user does, the one-line error check, synthetic scene sets and config files."""
import hashlib
import os
import subprocess
import sys

import numpy as np

from ilvm_jax.data import store, synthetic
from tests.helpers import JAX_CACHE

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = JAX_CACHE
TRAIN = dict(num_steps=4, checkpoint_every=2, log_every=2, keep_checkpoints=3,
             val_eval_every=0)


def hashes(root) -> dict:
  """{relative path: sha256} of every file under `root` (a file: just that one)."""
  root = str(root)
  if os.path.isfile(root):
    return {"": hashlib.sha256(open(root, "rb").read()).hexdigest()}
  out = {}
  for d, _, files in os.walk(root):
    for f in files:
      p = os.path.join(d, f)
      with open(p, "rb") as fh:
        out[os.path.relpath(p, root)] = hashlib.sha256(fh.read()).hexdigest()
  return out


def assert_unchanged(before: dict, after: dict) -> None:
  """Every file of `before` is in `after` with the same bytes (new files allowed)."""
  changed = sorted(k for k in before if after.get(k) != before[k])
  assert not changed, f"files changed or removed: {changed[:5]}"


def env(**extra):
  e = dict(os.environ, JAX_PLATFORMS="cpu", JAX_THREEFRY_PARTITIONABLE="0")
  e["PYTHONPATH"] = REPO + os.pathsep + e.get("PYTHONPATH", "")
  e.update(extra)
  return e


def run(args, timeout=180):
  """Runs `python ARGS...` in the repository root; the CompletedProcess (text)."""
  return subprocess.run([sys.executable, *args], cwd=REPO, env=env(), capture_output=True,
                        text=True, timeout=timeout)


def lines_of(text, kind):
  return [line for line in text.splitlines() if f": {kind}: " in line]


def assert_one_line(res, prog, kind, *culprits, status=None):
  """Exit status, exactly one `PROG: kind: ...` line on stderr naming every culprit, no
  traceback anywhere; for an error, nothing else on stderr either."""
  status = (2 if kind == "error" else 0) if status is None else status
  out = res.stdout + res.stderr
  assert res.returncode == status, out[-3000:]
  assert "Traceback" not in out, out[-3000:]
  lines = lines_of(res.stderr, kind)
  assert len(lines) == 1, res.stderr[-3000:]
  line = lines[0]
  assert line.startswith(f"{prog}: {kind}: "), line
  for c in culprits:
    assert str(c) in line, (c, line)
  if kind == "error":
    assert res.stderr.strip() == line, res.stderr[-3000:]
  return line


def write_config(path, data_dir, **train):
  """A configs/-style file: configs/test.py on the synthetic grid of tests/test_train.py."""
  body = [f"c.data.data_dir = {data_dir!r}",
          "c.data.length_m, c.data.width_m, c.data.cell_m = 32.0, 16.0, 1.0",
          "c.data.height_m, c.data.height_bin_m, c.data.lidar.num_sweeps = 2.0, 1.0, 2",
          "c.data.max_actors = 8",
          f"c.train.compilation_cache_dir = {CACHE!r}"]
  body += [f"c.train.{k} = {v!r}" for k, v in train.items()]
  with open(path, "w") as f:
    f.write("from configs import test\n\n\ndef get_config():\n  c = test.get_config()\n"
            + "".join(f"  {line}\n" for line in body) + "  return c\n")
  return str(path)


def write_synthetic(d, networks, per_network=2, seed=0):
  os.makedirs(d, exist_ok=True)
  rng = np.random.default_rng(seed)
  for net in range(networks):
    for k in range(per_network):
      scene = synthetic.make_synthetic_scene(rng, int(rng.integers(1, 6)), (32, 16),
                                             num_map_channels=13)
      meta = synthetic.make_synthetic_meta(scene, network_id=net, scene_index=k)
      store.write_scene(os.path.join(d, f"net{net}_scene{k}.npz"), scene, meta)
  return str(d)


def rewrite(src, dst, change):
  """Copies scene file `src` to `dst` with `change(arrays)` applied (no validation)."""
  with np.load(src, allow_pickle=False) as z:
    arrays = {k: z[k] for k in z.files}
  change(arrays)
  np.savez_compressed(dst, **arrays)
  os.replace(dst if dst.endswith(".npz") else dst + ".npz", dst)


def truncate_files(root, fraction=0.5):
  for d, _, files in os.walk(root):
    for f in files:
      p = os.path.join(d, f)
      os.truncate(p, int(os.path.getsize(p) * fraction))

def make_one_net(tmp_path_factory):
  """Synthetic scenes of one network (train split only) and a training config file."""
  root = tmp_path_factory.mktemp("faults_one_net")
  data = write_synthetic(str(root / "data"), networks=1)
  return data, write_config(root / "cfg.py", data, **TRAIN)
