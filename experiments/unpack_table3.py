"""What a device call of ``experiments/gpu_table3.sh`` returned, laid into the results tree.

    python -m experiments.unpack_table3 FILES_AT [--into results/table3/table3_gym]
        [--cache .jax_cache_carry] [--no-report]

``FILES_AT`` is the folder the device's files came back in. There:
- ``table3-<process>.tgz`` (or its pieces ``.tgz.0``, ``.tgz.1``, ..., joined in order): one
  program's small files. A program is unpacked only once every run folder in it holds
  ``summary.json``: an unfinished one is resumed on its machine, or run again whole on a fresh one,
  never stitched. Its ``report/`` is left out (the tree's own report covers every program). A run
  folder already in the tree is left as it is when it holds the same finished run, and refused
  when it holds anything else.
- ``table3-logs.tgz``: the machine's logs, always unpacked (``logs/<machine>/``; a later call's
  logs of the same machine hold the earlier ones whole).
- ``jax_cache.tgz``: of the compilation cache, XLA's autotuning results and the checkpoint
  digest's program go to ``--cache`` (what later calls carry).

Each unpacked ``metrics.csv`` is kept as ``metrics.csv.xz`` (the checkout travels to the device,
64 MiB at most with the wheels; the report reads either). Then ``mqes-jax report`` runs on the tree.
"""

from __future__ import annotations

import argparse
import io
import lzma
import re
import sys
import tarfile
from pathlib import Path, PurePosixPath
from typing import NamedTuple

from mqes_jax.atomic_files import atomic_path

DEFAULT_INTO = "results/table3/table3_gym"
CACHE_KEPT = ("xla_gpu_per_fusion_autotune_cache_dir", "jit__digests")
"""Names (their start) of the compilation cache's entries worth carrying to a fresh machine."""

_PIECE = re.compile(r"^(table3-.+\.tgz)\.(\d+)$")


class Outcome(NamedTuple):
  """What became of one returned archive."""

  archive: str
  action: str
  """"unpacked", "already here", "unfinished" or "refused"."""
  runs: tuple[str, ...]
  """The run folders it holds (relative to the tree)."""
  why: str = ""


def program_archives(files_at: Path) -> dict[str, bytes]:
  """Each returned program archive's bytes by its name, pieces joined in their order; the logs'
  archive is not among them."""
  found: dict[str, bytes] = {}
  pieces: dict[str, list[tuple[int, Path]]] = {}
  for path in sorted(files_at.iterdir()):
    if path.name == "table3-logs.tgz":
      continue
    piece = _PIECE.match(path.name)
    if piece:
      pieces.setdefault(piece.group(1), []).append((int(piece.group(2)), path))
    elif path.name.startswith("table3-") and path.name.endswith(".tgz"):
      found[path.name] = path.read_bytes()
  for name, parts in pieces.items():
    numbers = sorted(n for n, _ in parts)
    if numbers != list(range(len(numbers))):
      raise ValueError(f"{files_at}: pieces of {name} are {numbers}; expected 0 to {len(numbers) - 1}")
    found[name] = b"".join(p.read_bytes() for _, p in sorted(parts))
  return found


def _member_path(member: tarfile.TarInfo) -> PurePosixPath:
  return PurePosixPath(member.name.removeprefix("./"))


def _run_folders(members: list[tarfile.TarInfo]) -> dict[PurePosixPath, bool]:
  """Each run folder (one holding config.json) in the archive, outside reports: finished or not."""
  files = {_member_path(m) for m in members if m.isfile()}
  runs = {p.parent for p in files if p.name == "config.json" and "report" not in p.parts}
  return {run: run / "summary.json" in files for run in sorted(runs)}


def _same_run(archive: tarfile.TarFile, by_path: dict, run: PurePosixPath, into: Path) -> bool:
  """Whether the tree's copy of ``run`` holds the archive's run, finished: the same config.json
  and summary.json."""
  for name in ("config.json", "summary.json"):
    here = into / run / name
    if not here.exists() or here.read_bytes() != archive.extractfile(by_path[run / name]).read():
      return False
  return True


def unpack_program(name: str, data: bytes, into: Path) -> Outcome:
  """Unpacks one program archive into ``into`` (see the module's docstring for when it does not)."""
  with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as archive:
    members = archive.getmembers()
    by_path = {_member_path(m): m for m in members}
    runs = _run_folders(members)
    labels = tuple(str(r) for r in runs)
    if not runs:
      return Outcome(name, "refused", labels, "it holds no run folder (config.json)")
    unfinished = [str(r) for r, done in runs.items() if not done]
    if unfinished:
      return Outcome(name, "unfinished", labels, "no summary.json in " + ", ".join(unfinished))
    present = [r for r in runs if (into / r).exists()]
    if present:
      if len(present) == len(runs) and all(_same_run(archive, by_path, r, into) for r in runs):
        return Outcome(name, "already here", labels)
      return Outcome(name, "refused", labels,
                     "the tree already holds " + ", ".join(map(str, present))
                     + ", not as this finished program (move it aside first)")
    wanted = [m for m in members if "report" not in _member_path(m).parts]
    archive.extractall(into, members=wanted, filter="data")
  for run in runs:
    compress_metrics(into / run)
  return Outcome(name, "unpacked", labels)


def compress_metrics(folder: Path) -> list[Path]:
  """Replaces each metrics.csv under ``folder`` by metrics.csv.xz (written atomically)."""
  done = []
  for csv_path in sorted(folder.rglob("metrics.csv")):
    xz_path = csv_path.with_name("metrics.csv.xz")
    with atomic_path(xz_path) as tmp:
      tmp.write_bytes(lzma.compress(csv_path.read_bytes(), preset=9))
    csv_path.unlink()
    done.append(xz_path)
  return done


def unpack_logs(path: Path, into: Path) -> list[str]:
  """The logs' archive into ``into`` (files of the same machine's earlier calls are replaced by
  their later, longer, copies); the files it wrote."""
  with tarfile.open(path, mode="r:gz") as archive:
    files = [m for m in archive.getmembers() if m.isfile()]
    bad = [m.name for m in files if _member_path(m).parts[:1] != ("logs",)]
    if bad:
      raise ValueError(f"{path}: files outside logs/: {bad[:3]}")
    archive.extractall(into, members=files, filter="data")
  return [str(_member_path(m)) for m in files]


def keep_cache(path: Path, cache: Path) -> list[str]:
  """The compilation cache's entries worth carrying (``CACHE_KEPT``) into ``cache``."""
  with tarfile.open(path, mode="r:gz") as archive:
    kept = [m for m in archive.getmembers()
            if m.isfile() and _member_path(m).parts
            and _member_path(m).parts[0].startswith(CACHE_KEPT)]
    cache.mkdir(parents=True, exist_ok=True)
    archive.extractall(cache, members=kept, filter="data")
  return [str(_member_path(m)) for m in kept]


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("files_at", type=Path, help="the folder the device call's files came back in")
  parser.add_argument("--into", type=Path, default=Path(DEFAULT_INTO),
                      help=f"the results tree (default {DEFAULT_INTO})")
  parser.add_argument("--cache", type=Path, default=Path(".jax_cache_carry"),
                      help="where the compilation cache's carried entries go (default .jax_cache_carry)")
  parser.add_argument("--no-report", action="store_true", help="do not run mqes-jax report after")
  args = parser.parse_args(argv)
  if not args.files_at.is_dir():
    parser.error(f"FILES_AT {str(args.files_at)!r} is not a folder")
  args.into.mkdir(parents=True, exist_ok=True)

  outcomes = [unpack_program(name, data, args.into)
              for name, data in program_archives(args.files_at).items()]
  for o in outcomes:
    print(f"{o.archive}: {o.action} ({', '.join(o.runs) or 'no runs'})" + (f": {o.why}" if o.why else ""))
  logs = args.files_at / "table3-logs.tgz"
  if logs.exists():
    print(f"table3-logs.tgz: {len(unpack_logs(logs, args.into))} log files")
  cache = args.files_at / "jax_cache.tgz"
  if cache.exists():
    print(f"jax_cache.tgz: {len(keep_cache(cache, args.cache))} entries kept in {args.cache}")
  if any(o.action == "unpacked" for o in outcomes) and not args.no_report:
    from mqes_jax.report import report

    print(report(args.into)["summary"])
  return 1 if any(o.action == "refused" for o in outcomes) else 0


if __name__ == "__main__":
  sys.exit(main())
