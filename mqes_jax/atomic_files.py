"""Atomic file writes: a reader (or a resumed sweep) sees the old file or the new one, never half;
and synced appends, for a file that grows (metrics.csv), whose readers drop a torn last line.

Kept free of JAX so the report and the CLI's fast paths can import it.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

_TMP_MARK = ".tmp"  # temporaries are named ".STEM.tmpPID.SUFFIX"


@contextlib.contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
  """Yields a temporary path beside `path`; on a clean exit it is synced and renamed onto `path`.

  The temporary is `.STEM.tmpPID.SUFFIX` (a hidden file in the same folder, so the rename
  is atomic); a write cut short by a kill leaves only that, which `remove_stale_temporaries` drops.
  """
  path = Path(path)
  tmp = path.with_name(f".{path.stem}{_TMP_MARK}{os.getpid()}{path.suffix}")
  try:
    yield tmp
    with open(tmp, "rb") as f:  # the data reaches the disk before the name points at it
      os.fsync(f.fileno())
    os.replace(tmp, path)
  finally:
    if tmp.exists():
      tmp.unlink()


def atomic_write_text(path: Path | str, text: str) -> None:
  with atomic_path(path) as tmp:
    tmp.write_text(text)


def append_synced(path: Path | str, text: str) -> None:
  """Appends ``text`` to ``path`` in one write and syncs it to the disk. A kill mid-write can leave
  a torn last line: readers of an appended file must drop a line that is not whole."""
  with open(path, "a") as f:
    f.write(text)
    f.flush()
    os.fsync(f.fileno())


def is_whole_row(row: dict) -> bool:
  """Whether a ``csv.DictReader`` row of an appended file is whole: a torn last line (a kill
  mid-append) has fewer cells than the header names, or more."""
  return None not in row.values() and None not in row


def remove_stale_temporaries(folder: Path | str) -> None:
  """Deletes the temporaries in ``folder`` that killed writes left (never read, so nothing is lost).

  Call it only where no other process is writing into ``folder``.
  """
  for stale in Path(folder).glob(f".*{_TMP_MARK}*"):
    if stale.is_file():
      stale.unlink()
