"""Who owns a run folder: one process at a time, and only the run whose config.json it holds.

A run folder (``--out``, or a sweep's cell) is written by one process, under an exclusive
``flock`` on ``RUN/.lock``. The kernel drops that lock when its holder exits, however it exits (a
``kill -9`` included), so the lock file a killed run leaves behind never blocks the next one:
only a live process does. A folder holding a run with other settings is refused, naming each
difference, unless the caller asks to start afresh; the earlier run is then moved aside to
``RUN/.replaced/N`` (hidden, so ``mqes-jax report`` does not count it), never deleted.

Kept free of JAX so that these checks run before anything is imported or compiled.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

from mqes_jax.errors import UserError

LOCK = ".lock"
REPLACED = ".replaced"
PARAMS_SPEC = "params_spec.json"
"""The shapes of a run's acting params (``acting.params_spec``): loading them builds no environment."""
CHECKPOINT_EVERY_S = 300.0
"""Seconds between a run's checkpoints unless told otherwise (``--checkpoint-every``)."""
CHECKPOINT_HELP = (f"seconds between checkpoints of the training state (0: after every chunk of "
                   f"epochs; otherwise also at least 9 times the last one's write, so that they "
                   f"take at most a tenth of the run; default: {CHECKPOINT_EVERY_S:g}); a run "
                   f"stopped early is checkpointed where it stopped, a finished one keeps its "
                   f"final params")
RUN_FILES = ("config.json", PARAMS_SPEC, "metrics.csv", "summary.json", "checkpoints")
"""What a run writes; a folder holding any of them without a config.json is not taken over."""


def make_folder(folder: Path) -> None:
  """Creates ``folder`` (and its parents); a path that is a file is a ``UserError``."""
  try:
    folder.mkdir(parents=True, exist_ok=True)
  except FileExistsError:
    raise UserError(f"{folder} exists and is not a folder; give --out a folder for the run's "
                    f"files") from None
  except OSError as e:  # e.g. a parent that is a file, or no permission
    raise UserError(f"cannot create the run folder {folder}: {e.strerror}") from None


@contextlib.contextmanager
def lock(folder: Path) -> Iterator[None]:
  """Holds ``folder``'s lock while the block runs; if another process holds it, raises
  ``UserError`` at once (never waits), naming that process."""
  path = Path(folder) / LOCK
  fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except OSError as e:
    os.close(fd)
    if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
      raise
    holder = _read_pid(path)
    who = f" (pid {holder})" if holder else ""
    raise UserError(f"{folder} is in use by another process{who}: one process writes a run folder "
                    f"at a time; wait for it to end, or choose another --out") from None
  try:
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    yield
  finally:
    os.close(fd)  # releases the lock; the file stays (removing it could race a process locking it)


def _read_pid(path: Path) -> str:
  try:
    return path.read_text().strip()
  except OSError:
    return ""


def flatten(record: dict[str, Any]) -> dict[str, Any]:
  """A run record (config.json) as ``{setting: value}``, nested groups flattened by leaf name
  (``learning.gamma`` -> ``gamma``: the name the command line uses)."""
  out = {}
  for k, v in record.items():
    if isinstance(v, dict):
      out.update(flatten(v))
    else:
      out[k] = v
  return out


def differences(old: dict[str, Any], new: dict[str, Any], defaults: dict[str, Any],
                retired: dict[str, Any] | None = None, free: Collection[str] = ()) -> list[str]:
  """``"name: old -> new"`` for each setting whose value differs between two run records. A
  setting the old record lacks is taken at its default in ``defaults``: a setting is added with
  the default that keeps the earlier behaviour, so older run folders still resume. ``retired``:
  settings that no longer exist, with the value at which an old record's is today's behaviour.
  ``free``: settings left out of the comparison."""
  old, new, defaults = flatten(old), flatten(new), flatten(defaults)
  retired = retired or {}
  out = []
  for name in list(new) + [k for k in old if k not in new and old[k] != retired.get(k, "<unset>")]:
    if name in free:
      continue
    before = old.get(name, defaults.get(name, "<unset>"))
    after = new.get(name, "<unset>")
    if before != after:
      out.append(f"{name}: {_text(before)} -> {_text(after)}")
  return out


def _text(v) -> str:
  return v if isinstance(v, str) and v.startswith("<") else json.dumps(v)


def conflict(folder: Path, record: dict[str, Any], defaults: dict[str, Any],
             retired: dict[str, Any] | None = None, free: Collection[str] = ()) -> str | None:
  """Why ``folder`` cannot take the run described by ``record`` (None: it can: it is empty or new,
  or it holds this very run, finished or not, whatever its settings named in ``free``)."""
  config = folder / "config.json"
  if not config.exists():
    found = [name for name in RUN_FILES if (folder / name).exists()]
    return f"{folder} holds {', '.join(found)} but no config.json" if found else None
  try:
    old = json.loads(config.read_text())
  except (OSError, ValueError) as e:
    return f"{config} cannot be read ({e})"
  if not isinstance(old, dict):
    return f"{config} does not hold a run's settings"
  diff = differences(old, record, defaults, retired, free)
  return f"{folder} holds a run with other settings ({'; '.join(diff)})" if diff else None


def refusal(why: str) -> UserError:
  return UserError(f"{why}; rerun with its settings to resume it, pass --overwrite to move it "
                   f"aside and start afresh, or choose another --out")


def move_aside(folder: Path) -> Path:
  """Moves the run files in ``folder`` to ``folder/.replaced/N`` (the first free N); returns it."""
  base = folder / REPLACED
  n = 1
  while (base / str(n)).exists():
    n += 1
  target = base / str(n)
  target.mkdir(parents=True)
  for entry in folder.iterdir():
    if entry.name not in (LOCK, REPLACED):
      entry.rename(target / entry.name)
  return target
