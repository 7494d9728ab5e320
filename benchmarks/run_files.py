"""What a run's files cost the host between chunks, at a Table 3 program's size.

Per chunk the training loop turns the chunk's metrics into rows and adds them to metrics.csv; now
and then it writes an orbax checkpoint of every member's state, replay buffer included. Neither
overlaps the device's work, so both add to a program's wall time. This times, on this machine:

- ``metrics``: a whole run's metrics.csv writes, chunk by chunk (members x epochs rows, the
  metric columns of a Table 3 program), as the loop writes them (each chunk's rows appended) and
  as a rewrite of the whole file after every chunk, for comparison;
- ``checkpoint``: ``checkpoint.save`` and ``restore_newest_readable`` of a replay buffer of
  ``--buffer-gb`` GB (random float32 observation rows with v2 Humanoid's 84 zero columns of 376),
  its size on disk beside its size in memory.

    python -m benchmarks.run_files --members 80 --epochs 2500 --out DIR   # the Ant pair's metrics
    python -m benchmarks.run_files --only checkpoint --buffer-gb 2 --out DIR

Writes DIR/run_files.json (every timing, the command, the machine) and prints it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

COUNTS = ("env_steps", "nonfinite_transitions", "nonfinite_updates", "physics_unstable",
          "q_over_bound_updates", "rewarded_steps", "train_episodes")
FLOATS = ("eval_return", "train_return", "actor_loss", "alpha", "cos_shift_grad", "critic_loss",
          "entropy", "frac_negative_m", "g", "phi", "q_bound", "q_mean", "shift_sigma_norm",
          "sigma_ale", "sigma_epi")
"""A Table 3 program's metric columns (those of results/table3/table3_gym's metrics.csv)."""


def time_metrics(members: int, epochs: int, chunk_epochs: int, folder: Path) -> dict:
  from mqes_jax.atomic_files import atomic_write_text
  from mqes_jax.runner import _write_metrics, metrics_rows, rows_to_csv

  rng = np.random.default_rng(0)
  member_labels = [{"seed": i % 10, "algo": "sac", "task": "gym_ant"} for i in range(members)]
  shape = (chunk_epochs, members)
  chunk = {k: np.full(shape, 100, np.int32) for k in COUNTS}
  chunk |= {k: rng.standard_normal(shape).astype(np.float32) for k in FLOATS}
  timings = {"rows_s": 0.0, "append_s": 0.0, "rewrite_s": 0.0}
  rows: list[dict] = []
  for first in range(0, epochs, chunk_epochs):
    t = time.perf_counter()
    new_rows = metrics_rows(chunk, member_labels, first)
    timings["rows_s"] += time.perf_counter() - t
    begun = bool(rows)
    rows.extend(new_rows)
    t = time.perf_counter()
    _write_metrics(folder / "appended.csv", new_rows, begun)
    timings["append_s"] += time.perf_counter() - t
    t = time.perf_counter()
    atomic_write_text(folder / "rewritten.csv", rows_to_csv(rows))
    timings["rewrite_s"] += time.perf_counter() - t
  same = (folder / "appended.csv").read_bytes() == (folder / "rewritten.csv").read_bytes()
  return {"members": members, "epochs": epochs, "chunk_epochs": chunk_epochs, "rows": len(rows),
          "file_bytes": (folder / "appended.csv").stat().st_size, "same_file": same,
          **{k: round(v, 2) for k, v in timings.items()}}


class _State(NamedTuple):  # what checkpoint.save reads of a SeedState
  actor_params: Any
  critic_params: Any
  buffer: Any


def time_checkpoint(buffer_gb: float, folder: Path) -> dict:
  import jax
  import jax.numpy as jnp

  from mqes_jax import checkpoint

  rows = int(buffer_gb * 1e9 / 4 / 376)
  obs = np.random.default_rng(0).standard_normal((rows, 376), dtype=np.float32)
  obs[:, 292:] = 0  # v2 Humanoid's contact forces, read as zero
  net = {"w": jnp.ones((256, 256))}
  states = _State(net, net, {"obs": jnp.asarray(obs)})
  saves = []
  for epoch in (1, 2, 3):  # the third save also drops the oldest, as a run's do
    t = time.perf_counter()
    checkpoint.save(folder, epoch, states)
    saves.append(round(time.perf_counter() - t, 2))
  on_disk = sum(p.stat().st_size for p in (folder / "checkpoints" / "3").rglob("*") if p.is_file())
  t = time.perf_counter()
  restored, _ = checkpoint.restore_newest_readable(folder, jax.eval_shape(lambda: states), print)
  jax.block_until_ready(restored)
  return {"buffer_bytes": obs.nbytes, "on_disk_bytes": on_disk,
          "on_disk_fraction": round(on_disk / obs.nbytes, 3), "save_s": saves,
          "restore_s": round(time.perf_counter() - t, 2)}


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--members", type=int, default=80)
  p.add_argument("--epochs", type=int, default=2500)
  p.add_argument("--chunk-epochs", type=int, default=25)
  p.add_argument("--buffer-gb", type=float, default=2.0)
  p.add_argument("--only", choices=("metrics", "checkpoint"), default=None)
  p.add_argument("--out", type=Path, required=True)
  ns = p.parse_args(argv)
  for name in ("members", "epochs", "chunk_epochs"):
    if getattr(ns, name) < 1:
      p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(ns, name)}")
  if not ns.buffer_gb > 0:
    p.error(f"--buffer-gb must be > 0, got {ns.buffer_gb}")
  result = {"command": " ".join(["python -m benchmarks.run_files", *(argv or sys.argv[1:])]),
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
            "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}
  with tempfile.TemporaryDirectory() as tmp:
    if ns.only in (None, "metrics"):
      folder = Path(tmp) / "metrics"
      folder.mkdir()
      result["metrics"] = time_metrics(ns.members, ns.epochs, ns.chunk_epochs, folder)
    if ns.only in (None, "checkpoint"):
      folder = Path(tmp) / "checkpoint"
      folder.mkdir()
      result["checkpoint"] = time_checkpoint(ns.buffer_gb, folder)
      shutil.rmtree(folder)
  ns.out.mkdir(parents=True, exist_ok=True)
  (ns.out / "run_files.json").write_text(json.dumps(result, indent=2) + "\n")
  print(json.dumps(result, indent=2))


if __name__ == "__main__":
  main()
