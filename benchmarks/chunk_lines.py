"""A device run's chunk lines as a table: what each chunk of a real program cost.

A run without a progress bar (a device call's) logs one line per chunk (``runner._chunk_line``,
with ``runner._host_physics_note`` on the ``mujoco`` backend): its epochs, seconds, ms per step,
and the host's physics seconds split by simulations a call (members a call for training steps,
members x evaluation episodes for evaluations). This reads such logs back, so that the real rates
of a program can be set beside its projection (``benchmarks.table3_projection``).

    python -m benchmarks.chunk_lines LOG [LOG ...] --csv OUT.csv
    python -m benchmarks.chunk_lines --left LOG     # a running sweep: epochs done, seconds left

Prints, per log, its chunks' seconds (warm-up, training, the last with its evaluations) and their
host physics share; ``--csv`` writes every chunk as a row. A log that holds several calls (a
sweep resumed on a warm machine appends to it) counts each call's chunks once: a chunk run again
after a resume replaces the earlier one.
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from pathlib import Path
from typing import NamedTuple

_CHUNK = re.compile(r"^epochs (\d+)-(\d+)( \(warm-up\))?: ([\d.]+)s, ([\d.]+) ms per step")
_HOST = re.compile(r"; host physics ([\d.]+)s \(([^)]*)\)")
_BY_SIZE = re.compile(r"([\d.]+)s in calls of (\d+) simulations")
_CHECKPOINT = re.compile(r"; checkpoint ([\d.]+)s")
_EPOCHS = re.compile(r"; (\d+) epochs in chunks of \d+")  # the run's compile line


class Chunk(NamedTuple):
  """One chunk line: epochs [first_epoch, last_epoch), its seconds, and its host physics (0 where
  the line has none: the mjx backend, or a log from before the host split)."""

  first_epoch: int
  last_epoch: int
  warmup: bool
  seconds: float
  ms_per_step: float
  host_s: float
  host_s_by_calls_of: dict[int, float]
  checkpoint_s: float


def parse_line(line: str) -> Chunk | None:
  """The chunk of one log line, None for any other line."""
  m = _CHUNK.match(line.strip())
  if not m:
    return None
  host = _HOST.search(line)
  by_size = {int(n): float(s) for s, n in _BY_SIZE.findall(host.group(2))} if host else {}
  save = _CHECKPOINT.search(line)
  return Chunk(int(m.group(1)), int(m.group(2)), bool(m.group(3)), float(m.group(4)),
               float(m.group(5)), float(host.group(1)) if host else 0.0, by_size,
               float(save.group(1)) if save else 0.0)


def read_log(path) -> list[Chunk]:
  """A log's chunks in epoch order, each epoch range once (the latest line of it)."""
  by_start: dict[int, Chunk] = {}
  for line in Path(path).read_text().splitlines():
    chunk = parse_line(line)
    if chunk is not None:
      by_start[chunk.first_epoch] = chunk
  return [by_start[e] for e in sorted(by_start)]


def steps_left(path) -> str:
  """A running sweep's progress, from its log: the epochs done of its run's, and the seconds the
  others take at its last chunk's rate (``gpu_table3.sh``'s note on a detached sweep)."""
  path = Path(path)
  epochs = _EPOCHS.findall(path.read_text()) if path.is_file() else []
  chunks = read_log(path) if epochs else []
  if not chunks:
    return "no chunk finished yet"
  total, last = int(epochs[-1]), chunks[-1]
  rate = last.seconds / (last.last_epoch - last.first_epoch)
  return (f"epoch {last.last_epoch} of {total}, about {(total - last.last_epoch) * rate:.0f} s of "
          "steps left at its last chunk's rate")


class Totals(NamedTuple):
  chunks: int
  seconds: float
  warmup_s: float
  last_s: float
  host_s: float
  checkpoint_s: float


def totals(chunks: list[Chunk]) -> Totals:
  """Seconds of a log's chunks: all, warm-up, the last one (the run's final evaluations), host
  physics, and the checkpoints written after chunks (not in ``seconds``)."""
  return Totals(len(chunks), sum(c.seconds for c in chunks),
                sum(c.seconds for c in chunks if c.warmup), chunks[-1].seconds if chunks else 0.0,
                sum(c.host_s for c in chunks), sum(c.checkpoint_s for c in chunks))


def _write_csv(path: Path, logs: dict[str, list[Chunk]]) -> None:
  sizes = sorted({n for chunks in logs.values() for c in chunks for n in c.host_s_by_calls_of})
  with open(path, "w", newline="") as f:
    out = csv.writer(f)
    out.writerow(["log", "first_epoch", "last_epoch", "warmup", "seconds", "ms_per_step",
                  "host_physics_s", *(f"host_s_calls_of_{n}" for n in sizes), "checkpoint_s"])
    for name, chunks in logs.items():
      for c in chunks:
        out.writerow([name, c.first_epoch, c.last_epoch, c.warmup, c.seconds, c.ms_per_step,
                      c.host_s, *(c.host_s_by_calls_of.get(n, "") for n in sizes), c.checkpoint_s])


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("logs", nargs="+", type=Path, help="run logs (a device call's sweep logs)")
  parser.add_argument("--csv", type=Path, help="write every chunk as a row here")
  parser.add_argument("--left", action="store_true",
                      help="only each log's epochs done and the seconds of steps left (a running sweep's)")
  ns = parser.parse_args(argv)
  if ns.left:
    for path in ns.logs:
      print(steps_left(path))
    return 0
  missing = [str(p) for p in ns.logs if not p.is_file()]
  if missing:
    print(f"chunk_lines: no such log: {', '.join(missing)}", file=sys.stderr)
    return 2
  logs = {p.name: read_log(p) for p in ns.logs}
  for name, chunks in logs.items():
    t = totals(chunks)
    if not t.chunks:
      print(f"{name}: no chunk lines")
      continue
    share = f", host physics {t.host_s:.0f}s ({100 * t.host_s / t.seconds:.0f}%)" if t.host_s else ""
    print(f"{name}: {t.chunks} chunks (epochs {chunks[0].first_epoch}-{chunks[-1].last_epoch}), "
          f"{t.seconds:.0f}s = {t.seconds / 60:.1f} min of chunks (warm-up {t.warmup_s:.0f}s, "
          f"last {t.last_s:.1f}s){share}; checkpoints after chunks {t.checkpoint_s:.0f}s")
  if ns.csv:
    _write_csv(ns.csv, logs)
    print(f"wrote {ns.csv}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
