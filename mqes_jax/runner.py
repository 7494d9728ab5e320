"""Host side of a run: compile once, run chunks of epochs, write metrics after each chunk.

The seeds' states live on the device between chunks (donated, never copied back); only the
per-epoch metrics come to the host. Files are written atomically (write, then rename).
"""

from __future__ import annotations

import csv
import io
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mqes_jax import replay_buffer
from mqes_jax.config import TrainConfig
from mqes_jax.train import Trainer, make_trainer

LEADING_COLUMNS = ("seed", "epoch", "env_steps", "eval_return", "train_return")


def atomic_write_text(path: Path, text: str) -> None:
  path = Path(path)
  tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
  with open(tmp, "w") as f:
    f.write(text)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


def seed_keys(config: TrainConfig) -> jax.Array:
  """Seed id i trains from jax.random.key(i), whatever the number of seeds run beside it."""
  return jnp.stack([jax.random.key(config.seed + i) for i in range(config.seeds)])


def make_chunk_fn(trainer: Trainer, chunk_epochs: int):
  """``chunk(states, first_epoch) -> (states, metrics[chunk_epochs, seeds])``, jitted, states donated."""

  def chunk(states, first_epoch):
    def one_epoch(states, epoch_index):
      return jax.vmap(trainer.run_epoch, in_axes=(0, None))(states, epoch_index)

    return jax.lax.scan(one_epoch, states, first_epoch + jnp.arange(chunk_epochs, dtype=jnp.int32))

  return jax.jit(chunk, donate_argnums=0)


def metrics_rows(metrics: dict[str, np.ndarray], seed_ids: Sequence[int], first_epoch: int) -> list[dict]:
  """One row per seed per epoch; epochs without an evaluation are kept (eval_return empty)."""
  num_epochs, num_seeds = np.asarray(metrics["env_steps"]).shape
  rows = []
  for e in range(num_epochs):
    for s in range(num_seeds):
      row = {"seed": seed_ids[s], "epoch": first_epoch + e + 1}
      for k, v in metrics.items():
        x = np.asarray(v)[e, s]
        row[k] = int(x) if np.issubdtype(x.dtype, np.integer) else float(x)
      rows.append(row)
  return rows


def rows_to_csv(rows: list[dict]) -> str:
  if not rows:
    return ""
  columns = list(LEADING_COLUMNS) + sorted(k for k in rows[0] if k not in LEADING_COLUMNS)
  out = io.StringIO()
  writer = csv.DictWriter(out, fieldnames=columns, lineterminator="\n")
  writer.writeheader()
  for r in rows:
    writer.writerow({k: ("" if isinstance(r.get(k), float) and np.isnan(r[k]) else r.get(k)) for k in columns})
  return out.getvalue()


class Progress:
  """A one-line progress bar with env steps/s (aggregate over seeds), on stderr."""

  def __init__(self, total_steps: int, seeds: int, enabled: bool = True):
    self.total, self.seeds, self.enabled = total_steps, seeds, enabled
    self.t0 = None

  def start(self):
    self.t0 = time.perf_counter()

  def update(self, steps_done: int, last_eval: float | None):
    if not self.enabled:
      return
    elapsed = time.perf_counter() - self.t0
    rate = steps_done * self.seeds / max(elapsed, 1e-9)
    frac = steps_done / self.total
    bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
    left = (self.total - steps_done) * self.seeds / max(rate, 1e-9)
    msg = (f"\r[{bar}] {steps_done}/{self.total} steps/seed  {rate:,.0f} env steps/s  "
           f"eval {last_eval:.1f}  ETA {left:,.0f}s " if last_eval is not None and np.isfinite(last_eval)
           else f"\r[{bar}] {steps_done}/{self.total} steps/seed  {rate:,.0f} env steps/s  ETA {left:,.0f}s ")
    sys.stderr.write(msg)
    sys.stderr.flush()

  def close(self):
    if self.enabled:
      sys.stderr.write("\n")


def train_run(config: TrainConfig, out_dir: str | os.PathLike, progress: bool = True,
              log=print) -> dict[str, Any]:
  """Trains ``config.seeds`` seeds of one configuration; writes config.json, metrics.csv, summary."""
  config.validate()
  out = Path(out_dir)
  out.mkdir(parents=True, exist_ok=True)
  atomic_write_text(out / "config.json", json.dumps(config.to_dict(), indent=2) + "\n")

  trainer = make_trainer(config)
  seed_ids = [config.seed + i for i in range(config.seeds)]
  item_bytes = replay_buffer.bytes_per_item(trainer.transition_spec)
  log(f"replay buffer: {config.seeds} seeds x {config.capacity:,} transitions x {item_bytes} B = "
      f"{config.seeds * config.capacity * item_bytes / 2**20:,.1f} MiB")

  t_start = time.perf_counter()
  states = jax.jit(jax.vmap(trainer.init))(seed_keys(config))
  chunk_epochs = config.chunk_epochs
  chunk = make_chunk_fn(trainer, chunk_epochs)
  compiled = chunk.lower(states, jnp.int32(0)).compile()
  compile_s = time.perf_counter() - t_start
  log(f"compiled in {compile_s:.1f}s; {config.num_epochs} epochs in chunks of {chunk_epochs}")

  rows: list[dict] = []
  bar = Progress(config.steps, config.seeds, enabled=progress)
  bar.start()
  t_run = time.perf_counter()
  for first_epoch in range(0, config.num_epochs, chunk_epochs):
    states, metrics = compiled(states, jnp.int32(first_epoch))
    metrics = jax.device_get(metrics)
    new_rows = metrics_rows(metrics, seed_ids, first_epoch)
    rows.extend(new_rows)
    atomic_write_text(out / "metrics.csv", rows_to_csv(rows))
    bar.update((first_epoch + chunk_epochs) * config.steps_per_epoch,
               float(np.nanmean(metrics["eval_return"][-1])) if np.isfinite(metrics["eval_return"][-1]).any() else None)
  jax.block_until_ready(states)
  run_s = time.perf_counter() - t_run
  bar.close()

  final = {}
  for r in rows:
    if r["eval_return"] == r["eval_return"]:  # not NaN
      final[r["seed"]] = r["eval_return"]
  summary = {
      "task": config.task,
      "algo": config.algo,
      "seeds": seed_ids,
      "final_eval_return": [final.get(s) for s in seed_ids],
      "env_steps_per_seed": config.steps,
      "compile_s": round(compile_s, 2),
      "run_s": round(run_s, 2),
      "wall_s": round(time.perf_counter() - t_start, 2),
      "env_steps_per_s": round(config.steps * config.seeds / run_s, 1),
      "out": str(out),
  }
  atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
  return {"summary": summary, "states": states, "rows": rows, "trainer": trainer}
