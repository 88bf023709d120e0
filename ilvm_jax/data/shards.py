"""Dataset generation sharded over machines: shard I of K, then `merge` / `check`.

    python -m ilvm_jax.data.generate --out_dir DIR --num_scenes N ... --shard_index I --num_shards K
    python -m ilvm_jax.data.generate merge --out_dir DIR SHARD_DIR [SHARD_DIR ...]
    python -m ilvm_jax.data.generate check --out_dir DIR [--num_shards K]

Network j belongs to shard j % K (round robin, so every shard gets its share of the `mixed`
families and of the late, short networks). A network's files are a pure function of (seed, j)
(`generate.network_seed`), so shard I writes exactly the files an unsharded run writes for
its networks, and the manifest every shard writes is the unsharded one (it names the whole
dataset: `num_scenes` is N, not the shard's part). The union of the K shards is therefore
byte-identical to one unsharded run, manifest included.

Shards may write into one directory on a shared file system (each holds its own lock,
`LOCK.shard-I-of-K`, removes only its own networks' partial files, and writes the manifest
through its own temporary name), or into one directory each (node-local disks), then `merge`
copies them into one (the manifests must be identical; a file present in two shards must be
the same bytes). A killed shard, run again with the same command, completes its networks
(the usual resume). `check` verifies the result without writing: the manifest, and the file
set it implies (every network finished, `netNNNN.done`, with exactly its scene files; no
partial or stray file, no lock of a live or killed generator); with `--num_shards` an
incomplete network names the shard to run again.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil

MANIFEST = "manifest.json"
_NET_FILE = re.compile(r"^net(\d{4})(?:_scene(\d{3})\.npz|\.done)$")


class ShardError(Exception):
  """A bad shard flag or an incomplete / inconsistent dataset; `what` and `where`."""

  def __init__(self, what: str, where: str):
    super().__init__(f"{what}, {where}")
    self.what, self.where = what, where


def check_shard(index: int, count: int) -> None:
  """Raises ShardError naming the flag unless 0 <= index < count."""
  if count < 1:
    raise ShardError(f"the number of shards must be >= 1, got {count}", "flag --num_shards")
  if not 0 <= index < count:
    raise ShardError(f"shard index {index} is not one of the {count} shards 0..{count - 1}",
                     "flag --shard_index")


def in_shard(net_index: int, index: int, count: int) -> bool:
  return net_index % count == index


def lock_name(index: int, count: int) -> str:
  """The lock file of a generator: LOCK unsharded, LOCK.shard-I-of-K for a shard."""
  return "LOCK" if count == 1 else f"LOCK.shard-{index}-of-{count}"


def manifest_tmp(index: int, count: int) -> str:
  return MANIFEST + (".tmp" if count == 1 else f".shard-{index}-of-{count}.tmp")


def is_own_partial(name: str, index: int, count: int) -> bool:
  """A partial file (`*.tmp`) that this generator may remove: unsharded, any of the dataset's;
  a shard, only those of its own networks and its own manifest."""
  if not name.endswith(".tmp"):
    return False
  if count == 1:
    return name.startswith("net") or name.startswith(MANIFEST + ".")
  m = re.match(r"^net(\d{4})", name)
  if m:
    return in_shard(int(m[1]), index, count)
  return name == manifest_tmp(index, count)


def read_manifest(out_dir: str) -> dict:
  path = os.path.join(out_dir, MANIFEST)
  if not os.path.isfile(path):
    raise ShardError("no manifest: not a generated dataset (or no shard has started)", path)
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, json.JSONDecodeError) as err:
    raise ShardError(f"the manifest is unreadable ({err})", path) from None


def expected_files(out_dir: str, manifest: dict) -> tuple[set[str], list[int]]:
  """(the file names a finished dataset holds, the networks that are not finished)."""
  n, per = int(manifest["num_scenes"]), int(manifest["scenes_per_network"])
  names, unfinished = {MANIFEST}, []
  for j in range(-(-n // per)):
    asked = min(per, n - j * per)
    marker = f"net{j:04d}.done"
    try:
      with open(os.path.join(out_dir, marker)) as f:
        windows = int(json.load(f)["num_windows"])
    except (OSError, ValueError, KeyError, TypeError):
      unfinished.append(j)
      continue
    names.add(marker)
    names.update(f"net{j:04d}_scene{i:03d}.npz" for i in range(min(asked, windows)))
  return names, unfinished


def check_dataset(out_dir: str, want_manifest: dict | None = None,
                  num_shards: int | None = None) -> dict:
  """Verifies a (merged) dataset directory; raises ShardError naming the first problem.

  want_manifest: the manifest the generation flags would write (None: not compared).
  Returns {'out_dir', 'networks', 'scene_files'}.
  """
  from ilvm_jax import workdir_lock
  if not os.path.isdir(out_dir):
    raise ShardError("no such directory", out_dir)
  have = read_manifest(out_dir)
  path = os.path.join(out_dir, MANIFEST)
  if want_manifest is not None:
    for key in sorted(set(want_manifest) | set(have)):
      if json.dumps(have.get(key), sort_keys=True) != json.dumps(want_manifest.get(key),
                                                                  sort_keys=True):
        raise ShardError(f"the dataset was generated with data.{key}={have.get(key)!r}, the "
                         f"flags ask for {want_manifest.get(key)!r}", path)
  names, unfinished = expected_files(out_dir, have)
  present = set(os.listdir(out_dir))
  locks = sorted(p for p in present if p == "LOCK" or p.startswith("LOCK."))
  if locks:
    owner = workdir_lock.owner_if_live(os.path.join(out_dir, locks[0]))
    state = (f"pid {owner} is still generating" if owner else
             "left by a killed generator: run its command again (it completes and removes it)")
    raise ShardError(f"a generator's lock file is present ({state})",
                     os.path.join(out_dir, locks[0]))
  missing = sorted(names - present)
  if unfinished or missing:
    nets = sorted(set(unfinished) | {int(_NET_FILE.match(m)[1]) for m in missing
                                     if _NET_FILE.match(m)})
    rerun = ""
    if num_shards:
      shards = sorted({j % num_shards for j in nets})
      rerun = (f"; run shard{'s' if len(shards) > 1 else ''} "
               f"{', '.join(map(str, shards))} of {num_shards} again (--shard_index)")
    raise ShardError(f"{len(nets)} network(s) not finished (first: net{nets[0]:04d}"
                     f"{', missing ' + missing[0] if missing else ''}){rerun}", out_dir)
  extra = sorted(present - names)
  if extra:
    raise ShardError(f"{len(extra)} file(s) that the manifest does not account for (first: "
                     f"{extra[0]}); a partial or stray file: remove it, or generate again",
                     os.path.join(out_dir, extra[0]))
  return {"out_dir": out_dir, "networks": len([m for m in names if m.endswith(".done")]),
          "scene_files": len([m for m in names if m.endswith(".npz")])}


def _digest(path: str) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for block in iter(lambda: f.read(1 << 20), b""):
      h.update(block)
  return h.hexdigest()


def merge_shards(out_dir: str, shard_dirs: list[str]) -> dict:
  """Copies the files of shard directories into `out_dir` (atomically, file by file; a file
  already there must have the same bytes), then `check_dataset`. Returns its summary."""
  if not shard_dirs:
    raise ShardError("no shard directory given", "command line")
  manifests = {}
  for d in shard_dirs:
    manifests[d] = read_manifest(d)
  first = shard_dirs[0]
  for d in shard_dirs[1:]:
    if manifests[d] != manifests[first]:
      key = next(k for k in sorted(set(manifests[d]) | set(manifests[first]))
                 if manifests[d].get(k) != manifests[first].get(k))
      raise ShardError(f"its manifest differs from {first}'s in '{key}' "
                       f"({manifests[d].get(key)!r} vs {manifests[first].get(key)!r}): shards "
                       "of another dataset", os.path.join(d, MANIFEST))
  os.makedirs(out_dir, exist_ok=True)
  if os.path.exists(os.path.join(out_dir, MANIFEST)) and read_manifest(out_dir) != manifests[
      first]:
    raise ShardError("the target's manifest differs from the shards'", os.path.join(
        out_dir, MANIFEST))
  for d in shard_dirs:
    for name in sorted(os.listdir(d)):
      if name != MANIFEST and not _NET_FILE.match(name):
        continue  # locks and partial files are not copied (check names them in the shard)
      src, dest = os.path.join(d, name), os.path.join(out_dir, name)
      if os.path.abspath(src) == os.path.abspath(dest):
        continue
      if os.path.exists(dest):
        if _digest(src) != _digest(dest):
          raise ShardError(f"{name} differs from the file of the same name in {out_dir}", src)
        continue
      shutil.copyfile(src, dest + ".merge.tmp")
      os.replace(dest + ".merge.tmp", dest)
  return check_dataset(out_dir)
