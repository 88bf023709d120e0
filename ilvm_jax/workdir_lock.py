"""One writer per workdir: an advisory lock file WORKDIR/LOCK that names its owner.

    with WorkdirLock(workdir, "training"):
      ...                                   # the only process writing into workdir

    @exclusive_workdir("training", validate=validate_train_config)
    def train_and_evaluate(config, workdir): ...

The lock is `fcntl.flock` on WORKDIR/LOCK, whose content is the owner's pid, host and
purpose. The kernel drops a flock when its process ends, however it ends, so a lock left by
a killed process (SIGKILL, OOM, power cut of one node) is never held: the next writer takes
it over and says so in one warning line naming the dead owner's pid. A live owner makes a
second writer fail at once with `WorkdirBusyError` naming the owner's pid. A clean release
removes the file (while still holding the lock; an acquirer that raced with the removal
notices that the path no longer names the file it locked and tries again).

The lock is per workdir path: `python -m ilvm_jax.experiments --workdir W` holds W/LOCK and
its end-to-end training holds W/ilvm_e2e/LOCK. It is re-entrant within one process. Under
`train.distributed=True` no lock is taken (the processes of one job share the workdir).
"""
from __future__ import annotations

import fcntl
import functools
import inspect
import os
import socket

LOCK_NAME = "LOCK"

_held: dict[str, list] = {}   # abspath of a lock file -> [fd, depth] held by this process


class WorkdirError(Exception):
  """A workdir that cannot be used; `what` and `where` (the path) for the error line."""

  def __init__(self, what: str, where: str):
    super().__init__(f"{what}, {where}")
    self.what, self.where = what, where


class WorkdirBusyError(WorkdirError):
  """Another live process holds the workdir's lock (its pid is named)."""


def _owner(fd: int) -> dict:
  """{'pid', 'host', 'purpose'} recorded in the lock file ({} when empty / unreadable)."""
  try:
    raw = os.pread(fd, 4096, 0).decode("utf-8", "replace").split()
  except OSError:
    return {}
  if not raw or not raw[0].isdigit():
    return {}
  return {"pid": int(raw[0]), "host": raw[1] if len(raw) > 1 else "?",
          "purpose": " ".join(raw[2:]) or "writing"}


def _describe(owner: dict) -> str:
  here = owner.get("host") == socket.gethostname()
  return f"pid {owner['pid']}" + ("" if here else f" on host {owner.get('host')}")


class WorkdirLock:
  """Exclusive lock of `workdir` (created when missing) for `purpose` (e.g. "training").

  name: the lock file's name (LOCK; a generation shard locks only its part of a directory,
  `LOCK.shard-I-of-K`, `ilvm_jax.data.shards`)."""

  def __init__(self, workdir: str, purpose: str = "writing", name: str = LOCK_NAME):
    self.workdir = os.path.abspath(os.fspath(workdir))
    self.path = os.path.join(self.workdir, name)
    self.purpose = purpose

  def acquire(self) -> "WorkdirLock":
    if self.path in _held:
      _held[self.path][1] += 1
      return self
    if os.path.exists(self.workdir) and not os.path.isdir(self.workdir):
      raise WorkdirError("the workdir is an existing file, not a directory; name a directory",
                         self.workdir)
    os.makedirs(self.workdir, exist_ok=True)
    while True:
      fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
      try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
      except BlockingIOError:
        owner = _owner(fd)
        os.close(fd)
        who = _describe(owner) if owner else "another process"
        raise WorkdirBusyError(
            f"the workdir is in use: {who} is {owner.get('purpose', 'writing')} in it; wait "
            "for it to end or use another --workdir", self.path) from None
      try:
        same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
      except FileNotFoundError:
        same = False
      if same:
        break
      os.close(fd)  # the previous owner removed the file after we opened it: retry
    previous = _owner(fd)
    if previous and previous["pid"] != os.getpid():
      from ilvm_jax import cli
      cli.warn(f"took over the stale lock of {_describe(previous)} (it ended without "
               "releasing it)", self.path)
    record = f"{os.getpid()} {socket.gethostname()} {self.purpose}\n".encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, record, 0)
    os.fsync(fd)
    _held[self.path] = [fd, 1]
    return self

  def release(self) -> None:
    entry = _held.get(self.path)
    if entry is None:
      return
    entry[1] -= 1
    if entry[1] > 0:
      return
    del _held[self.path]
    try:
      os.unlink(self.path)   # while still locked: see the module docstring
    except FileNotFoundError:
      pass
    os.close(entry[0])       # drops the flock

  def __enter__(self) -> "WorkdirLock":
    return self.acquire()

  def __exit__(self, *exc) -> None:
    self.release()


def owner_if_live(path: str) -> int | None:
  """The pid recorded in lock file `path` if a live process holds it, else None."""
  try:
    fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
  except FileNotFoundError:
    return None
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except BlockingIOError:
    return _owner(fd).get("pid", -1)
  finally:
    os.close(fd)   # also drops the flock taken to test it
  return None


def _distributed(config) -> bool:
  try:
    return bool(config.train.distributed)
  except AttributeError:
    return False


def exclusive_workdir(purpose: str, validate=None):
  """Decorator: the function's `workdir` argument is locked (`WorkdirLock`) while it runs.

  validate: optional `validate(config)` run first, so that a bad config is refused before
  the workdir is created. No lock when `config.train.distributed` is set.
  """
  def deco(fn):
    sig = inspect.signature(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
      bound = sig.bind(*args, **kwargs)
      config = bound.arguments.get("config")
      if validate is not None and config is not None:
        validate(config)
      if config is not None and _distributed(config):
        return fn(*args, **kwargs)
      with WorkdirLock(bound.arguments["workdir"], purpose):
        return fn(*args, **kwargs)
    return wrapper
  return deco
