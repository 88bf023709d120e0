"""Shared command-line plumbing: flag parsing and the one-line error protocol.

Every command line of the project (train.py, evaluate.py, `python -m ilvm_jax.data.generate |
stats | show`, `python -m ilvm_jax.experiments`) ends on bad input and on the faults it knows
with ONE line on stderr and exit status 2:

    PROG: error: <what>, <where>

<where> names the culprit: a file, a directory, a config key or a flag. Warnings the commands
recover from (a corrupt checkpoint moved aside, a stale workdir lock taken over) use the same
form with `warning`. A traceback is shown only in debug mode (`--verbosity=1` on every
command). Anything else is a bug and keeps its traceback (exit status 1).

The project's own errors (`split_error`):
* `types.ValidationError` (bad data: its message is "PATH: field 'F': what"),
  `checkpoints.CheckpointMismatchError`, `train_lib.NonFiniteError`, and every exception with
  `what` and `where` attributes (`checkpoints.CheckpointError`, `workdir_lock.WorkdirError`);
* a ValueError / KeyError whose message names a "config key '...'" (the config validators'
  convention);
* an OSError with a file name (missing file, a file where a directory belongs, no
  permission, disk full);
* absl flag errors (a bad flag value, an unknown flag or config key) and argparse's.
"""
from __future__ import annotations

import argparse
import errno
import os
import re
import sys

EXIT_ERROR = 2

_prog: str | None = None

# (module, class) of the project's error types, looked up in sys.modules so that this module
# imports none of them (train.py parses its flags before jax is imported).
_PROJECT_ERRORS = (("ilvm_jax.types", "ValidationError"),
                   ("ilvm_jax.checkpoints", "CheckpointMismatchError"),
                   ("ilvm_jax.train_lib", "NonFiniteError"))
_OS_ERRORS = (FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError,
              PermissionError)
_CONFIG_KEY = re.compile(r"config key '([^']+)'")
_FIELD_AT_PATH = re.compile(r"^(?P<where>.+?): (?P<what>field '.*)$", re.S)
_AT_PATH = re.compile(r"^(?P<where>\S*/\S*(?: step \d+)?): (?P<what>.*)$", re.S)
_FIELD = re.compile(r"^field '(?P<field>[^']+)': (?P<what>.*)$", re.S)
_UNDER = re.compile(r" under (\S+)")


def set_prog(name: str) -> None:
  """The PROG of the error and warning lines (default: the script's file name)."""
  global _prog
  _prog = name


def prog() -> str:
  return _prog or os.path.basename(sys.argv[0] or "") or "ilvm_jax"


def format_line(kind: str, what: str, where: str | None = None) -> str:
  """`PROG: kind: what, where` on one line (whitespace runs, newlines included, collapsed)."""
  text = " ".join(str(what).split())
  if where:
    text += f", {' '.join(str(where).split())}"
  return f"{prog()}: {kind}: {text}"


def warn(what: str, where: str | None = None) -> None:
  """One warning line on stderr (a fault the command recovered from)."""
  print(format_line("warning", what, where), file=sys.stderr, flush=True)


def _is_project_error(err: BaseException) -> bool:
  for module, name in _PROJECT_ERRORS:
    cls = getattr(sys.modules.get(module), name, None)
    if cls is not None and isinstance(err, cls):
      return True
  return hasattr(err, "what") and hasattr(err, "where")


def split_error(err: BaseException) -> tuple[str, str | None] | None:
  """(what, where) of one of the project's own errors (see the module docstring), else None."""
  msg = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
  if hasattr(err, "what") and hasattr(err, "where"):
    return str(err.what), err.where
  if _is_project_error(err):
    m = _FIELD_AT_PATH.match(msg)
    if m:
      return m["what"], m["where"]
    m = _FIELD.match(msg)
    if m:
      return m["what"], f"field '{m['field']}'"
    m = _AT_PATH.match(msg)
    if m:
      return m["what"], m["where"]
    return _config_key_split(msg) or (msg, None)
  if isinstance(err, _OS_ERRORS) or (isinstance(err, OSError) and err.errno == errno.ENOSPC):
    if getattr(err, "filename", None) is not None:
      what = (err.strerror or msg).lower() if err.strerror else msg
      if getattr(err, "filename2", None):
        what += f" (and {err.filename2})"
      return what, str(err.filename)
    if isinstance(err, _OS_ERRORS):  # raised by the project with its own message
      m = _UNDER.search(msg)
      return (msg[:m.start()] + msg[m.end():], m[1]) if m else (msg, None)
    return None
  if isinstance(err, (ValueError, KeyError)):
    return _config_key_split(msg)
  return None


def _config_key_split(msg: str) -> tuple[str, str] | None:
  m = _CONFIG_KEY.search(msg)
  if not m:
    return None
  where = f"config key '{m[1]}'"
  what = msg[m.end():].lstrip(" :") if m.start() == 0 else msg
  return what or msg, where


def error_line(err: BaseException) -> str | None:
  """The one error line of a project error, None for anything else (a bug)."""
  parts = split_error(err)
  return None if parts is None else format_line("error", *parts)


def run(fn, *, debug: bool = False):
  """Returns fn(); a project error ends the process with its one line and exit status 2.

  In debug mode (and for any other exception) the exception propagates with its traceback.
  """
  try:
    return fn()
  except Exception as err:  # classified by error_line; anything unknown is re-raised
    line = None if debug else error_line(err)
    if line is None:
      raise
    print(line, file=sys.stderr, flush=True)
    sys.exit(EXIT_ERROR)


def _debug_requested(argv) -> bool:
  """--verbosity=N / -v N with N >= 1 on a command line (also before flags are parsed)."""
  for i, a in enumerate(argv):
    for name in ("--verbosity", "-v"):
      value = None
      if a.startswith(name + "="):
        value = a[len(name) + 1:]
      elif a == name and i + 1 < len(argv):
        value = argv[i + 1]
      if value is not None:
        try:
          return int(value) >= 1
        except ValueError:
          return False
  return False


# ------------------------------------------------------------------------------ absl commands


def parse_flags(argv):
  """absl flag parsing; a bad flag value or unknown (config) key exits with one line naming it.

  Use as `app.run(cli.absl_main(main, PROG), flags_parser=cli.parse_flags)` after defining
  the flags.
  """
  from absl import flags
  try:
    rest = flags.FLAGS(argv)
    _load_config_files(argv)
    return rest
  except (AttributeError, KeyError) as err:  # config_flags: a key the config does not have
    if _debug_requested(argv):
      raise
    found = re.search(r"[A-Za-z_]\w*", str(err))
    name = found.group(0) if found else str(err)
    args = [a for a in argv[1:] if a.startswith("--config.")]
    keys = [a[2:].split("=")[0][len("config."):] for a in args]
    hit = [(k, a) for k, a in zip(keys, args) if name in k.split(".")] or list(zip(keys, args))
    what = (f"unknown config key {', '.join(repr(k) for k, _ in hit)} "
            f"({name!r} is not in the config)")
    _exit(what, ", ".join(f"flag {a}" for _, a in hit) or "command line")
  except flags.Error as err:
    if _debug_requested(argv):
      raise
    msg = str(err)
    m = re.match(r"^flag (--\S+?): (.*)$", msg, re.S)
    if m:
      _exit(m[2], f"flag {m[1]}")
    name = getattr(err, "flagname", None)
    hit = [a for a in argv[1:] if name and re.match(rf"^--?(no)?{re.escape(name)}(=|$)", a)]
    _exit(msg, f"flag {hit[0]}" if hit else "command line")
  except (OSError, ValueError) as err:  # the --config file itself (missing, or get_config fails)
    parts = None if _debug_requested(argv) else split_error(err)
    if parts is None:
      raise
    _exit(*parts)


def _load_config_files(argv) -> None:
  """config_flags loads a --config file lazily: a missing one fails here, naming the flag."""
  from absl import flags
  for name in flags.FLAGS:
    holder = flags.FLAGS[name]
    if type(holder).__name__ != "_ConfigFlag":
      continue
    try:
      getattr(holder.value, "keys", None)
    except OSError as err:
      if _debug_requested(argv):
        raise
      given = [a for a in argv[1:] if re.match(rf"^--{re.escape(name)}(=|$)", a)]
      m = re.search(r"\[Errno \d+\] ([^\n]+)", str(err))
      _exit(f"cannot load the config file ({m[1] if m else ' '.join(str(err).split())})",
            f"flag {given[-1]}" if given else f"flag --{name}")


def load_config(spec: str, flag: str = "--config", overrides=()):
  """The ConfigDict of a config file: `configs/<spec>.py` for a bare name, else the file at
  `spec`; 'FILE:ARG' calls get_config(ARG) (as ml_collections' config_flags do); then the
  `--config.KEY=VALUE` overrides (`apply_overrides`).

  Raises:
    FileNotFoundError naming the file and the flag when there is no such file.
  """
  import importlib.util
  path, arg = spec, None
  if ":" in os.path.basename(spec):
    path, arg = spec.rsplit(":", 1)
  if not path.endswith(".py"):
    path = os.path.join("configs", f"{path}.py")
  if not os.path.isfile(path):
    raise FileNotFoundError(errno.ENOENT, f"no such config file ({flag}: a config name of "
                            "configs/ run from the repository root, or a path ending in .py)",
                            path)
  mod_spec = importlib.util.spec_from_file_location(f"ilvm_config_{abs(hash(path))}", path)
  mod = importlib.util.module_from_spec(mod_spec)
  mod_spec.loader.exec_module(mod)
  return apply_overrides(mod.get_config() if arg is None else mod.get_config(arg), overrides)


def apply_overrides(config, overrides):
  """Sets each `--config.KEY=VALUE` flag of `overrides` on `config` (as evaluate.py's absl
  config flags do): VALUE is parsed as a Python literal for non-string keys ('true' /
  'false' too) and must keep the key's type (an int is accepted for a float key).

  Raises:
    ValueError naming the flag for an unknown key or a value of the wrong type.
  """
  import ast
  for flag in overrides:
    key, _, raw = flag[len("--config."):].partition("=")
    *parents, leaf = key.split(".")
    node = config
    for name in parents:
      node = node.get(name) if hasattr(node, "get") else None
    if not hasattr(node, "get") or leaf not in node:
      raise ValueError(f"unknown config key {key!r} (flag {flag})")
    old = node[leaf]
    if isinstance(old, str):
      value = raw
    else:
      text = {"true": "True", "false": "False"}.get(raw.lower(), raw)
      try:
        value = ast.literal_eval(text)
      except (ValueError, SyntaxError):
        raise ValueError(f"config key '{key}': cannot parse {raw!r} (flag {flag})") from None
      if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
      if isinstance(old, (list, tuple)) and isinstance(value, (list, tuple)):
        value = type(old)(value)
      if type(value) is not type(old) and old is not None:
        raise ValueError(f"config key '{key}': want type {type(old).__name__}, got {raw!r} "
                         f"(flag {flag})")
    node[leaf] = value
  return config


def absl_main(main, prog_name: str):
  """`main(argv)` for `app.run`, with the project's errors as one line (see `run`)."""
  def wrapped(argv):
    from absl import app, flags
    set_prog(prog_name)
    try:
      return run(lambda: main(argv), debug=flags.FLAGS.verbosity >= 1)
    except app.UsageError as err:
      _exit(str(err), "command line")
  return wrapped


def _exit(what, where):
  print(format_line("error", what, where), file=sys.stderr, flush=True)
  sys.exit(EXIT_ERROR)


# ------------------------------------------------------------------------------ argparse commands


class ArgumentParser(argparse.ArgumentParser):
  """argparse with the one-line error protocol and the debug flag `--verbosity`."""

  def __init__(self, *args, **kwargs):
    super().__init__(*args, **kwargs)
    self.add_argument("--verbosity", type=int, default=0,
                      help="1: show the traceback of an error (debug)")

  def error(self, message):
    set_prog(self.prog)
    _exit(f"{message} (see --help)", "command line")


def argparse_main(prog_name: str, parser: argparse.ArgumentParser, argv, body, *,
                  config_overrides: bool = False):
  """Parses `argv` with `parser` and returns `body(args)` under `run` (debug: --verbosity).

  config_overrides: the command takes `--config.KEY=VALUE` flags (for `load_config`) in
  `args.config_overrides`; without it such a flag is an unrecognised argument."""
  previous = _prog
  set_prog(prog_name)
  try:
    parser.prog = prog_name
    argv = list(sys.argv[1:] if argv is None else argv)
    overrides = []
    if config_overrides:
      overrides = [a for a in argv if a.startswith("--config.")]
      argv = [a for a in argv if not a.startswith("--config.")]
    args = parser.parse_args(argv)
    args.config_overrides = overrides
    return run(lambda: body(args), debug=args.verbosity >= 1)
  finally:
    set_prog(previous)
