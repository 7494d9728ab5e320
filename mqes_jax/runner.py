"""Host side of a run: compile once, run chunks of epochs, write metrics after each chunk.

The seeds' states live on the device between chunks (donated, never copied back); only the
per-epoch metrics come to the host. Files are written atomically (write, then rename).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mqes_jax import replay_buffer, run_folder
from mqes_jax.acting import params_spec
from mqes_jax.atomic_files import (
    append_synced,
    atomic_write_text,
    is_whole_row,
    remove_stale_temporaries,
)
from mqes_jax.config import TrainConfig
from mqes_jax.envs import task_backend
from mqes_jax.envs.physics import host_batches, threads_per_shard
from mqes_jax.field_names import RESUMABLE_SCHEDULING_FIELDS
from mqes_jax.members import (  # grid_members, member_inputs: also imported from here
    behaviour_algos,
    grid_members,
    member_inputs,
    member_key,
    member_name,
    member_tasks,
)
from mqes_jax.train import DIVERGENCE_COUNTS, Trainer, make_trainer

LEADING_COLUMNS = ("seed", "epoch", "env_steps", "eval_return", "train_return")


@dataclasses.dataclass(frozen=True)
class RunResult:
  """What ``train_run`` returns."""

  summary: dict | None
  """summary.json's content; None when the run stopped before its last epoch (max_chunks, stop_at)."""
  states: Any = None
  """The members' final ``SeedState``s (leading member axis); None when skipped."""
  rows: list[dict] = dataclasses.field(default_factory=list)
  """metrics.csv's rows so far, one per member per epoch."""
  trainer: Trainer | None = None
  """The compiled program's ``Trainer``; None when skipped."""
  skipped: bool = False
  """True: the folder held this run, finished; nothing was recomputed."""
  epoch: int = 0
  """Epochs done, in all (a resumed run's earlier ones included)."""
  epochs_run: int = 0
  """Epochs run by this call."""
  compile_s: float | None = None
  """Seconds to build and compile the program (None when skipped)."""
  last_chunk_s_per_epoch: float | None = None
  """Seconds per epoch of the last chunk this call ran (None: it ran none): about what the epochs
  still to run cost each, at least (a run grows slower as it learns)."""


def seed_keys(config: TrainConfig) -> jax.Array:
  """Seed id i trains from jax.random.key(i), whatever the number of seeds run beside it."""
  return jnp.stack([jax.random.key(config.seed + i) for i in range(config.seeds)])


def make_chunk_fn(trainer: Trainer, chunk_epochs: int, mesh: jax.sharding.Mesh | None = None,
                  per_device: bool = False):
  """``chunk(states, first_epoch) -> (states, metrics[chunk_epochs, seeds])``, jitted, states donated.

  With ``mesh``, the outputs keep the seed axis sharded over it, zero-size leaves included (MJX
  states have some, e.g. a model without actuator activations): left to XLA, those come back
  replicated and the next chunk, compiled for seed-sharded inputs, refuses them.
  ``per_device``: each device runs the program on its own members (``over_devices``), as a host
  physics call (the mujoco backend) needs.
  """

  def chunk(states, first_epoch):
    epochs = first_epoch + jnp.arange(chunk_epochs, dtype=jnp.int32)
    return trainer.run_epochs(states, epochs, batched=True)  # metrics [epochs, seeds]

  if mesh is None:
    return jax.jit(chunk, donate_argnums=0)
  by_epoch = jax.sharding.PartitionSpec(None, "seeds")
  if per_device:
    chunk = over_devices(chunk, mesh, (SEEDS, jax.sharding.PartitionSpec()), (SEEDS, by_epoch))
  metrics_sharding = jax.sharding.NamedSharding(mesh, by_epoch)
  return jax.jit(chunk, donate_argnums=0, out_shardings=(seed_sharding(mesh), metrics_sharding))


def over_devices(fn, mesh: jax.sharding.Mesh, in_specs, out_specs):
  """``fn`` run by every device of ``mesh`` on its own shard of the members (``shard_map``).

  A host callback in an automatically sharded program runs once, on the first device, with every
  member's data gathered there; under ``shard_map`` each device makes its own call with its own
  members, the devices at the same time, and under jax.distributed each process makes its own
  devices' calls on its own host. Members never meet in the program, so nothing else changes.
  ``check_vma`` is off: the program holds no collective for it to check, and it would ask code that
  knows nothing of devices (the cotangent basis of a vjp) to mark its constants device-varying."""
  return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)


def metrics_rows(metrics: dict[str, np.ndarray], members: Sequence[dict], first_epoch: int) -> list[dict]:
  """One row per seed per epoch; epochs without an evaluation are kept (eval_return empty).

  A float32 metric is kept to 9 significant digits, which name each float32 value exactly (a
  float32 read back from them is the value itself), so rows read back from metrics.csv equal these
  and the file is about 30% smaller than at float64's 17 digits (small enough for a Table 3
  program's metrics to come back from a device).
  """
  num_epochs, num_seeds = np.asarray(metrics["env_steps"]).shape
  rows = []
  for e in range(num_epochs):
    for s in range(num_seeds):
      row = {**members[s], "epoch": first_epoch + e + 1}
      for k, v in metrics.items():
        x = np.asarray(v)[e, s]
        row[k] = int(x) if np.issubdtype(x.dtype, np.integer) else _float_cell(x)
      rows.append(row)
  return rows


def _float_cell(x: np.generic) -> float:
  return float(f"{x:.9g}") if x.dtype.itemsize <= 4 else float(x)  # 9 digits name a float32


def rows_to_csv(rows: list[dict], header: bool = True) -> str:
  """metrics.csv's text of ``rows`` (columns: LEADING_COLUMNS, then the rest by name; NaN empty).
  header=False: the lines that append these rows to a file begun with rows of the same keys."""
  if not rows:
    return ""
  columns = list(LEADING_COLUMNS) + sorted(k for k in rows[0] if k not in LEADING_COLUMNS)
  out = io.StringIO()
  writer = csv.DictWriter(out, fieldnames=columns, lineterminator="\n")
  if header:
    writer.writeheader()
  for r in rows:
    writer.writerow({k: ("" if isinstance(r.get(k), float) and np.isnan(r[k]) else r.get(k)) for k in columns})
  return out.getvalue()


class Progress:
  """A one-line progress bar on stderr: env steps/s (aggregate over seeds) and an ETA.

  Warm-up chunks (no gradient steps) run many times faster than learning ones, so the ETA prices
  the steps left by the latest chunk of each kind, and gives none until a learning chunk has run.
  A resumed run's rate counts only the steps run in this process.
  """

  def __init__(self, total_steps: int, seeds: int, warmup_steps: int = 0, first_steps: int = 0,
               enabled: bool = True, clock=time.perf_counter):
    self.total, self.seeds, self.warmup, self.first = total_steps, seeds, warmup_steps, first_steps
    self.enabled, self.clock = enabled, clock
    self.t0, self.steps_seen = None, first_steps
    self.s_per_step = {"warm-up": None, "learning": None}  # of the latest chunk of each kind

  def start(self):
    self.t0 = self.clock()

  def line(self, steps_done: int, last_eval: float | None, chunk_s: float) -> str:
    """Records the chunk that ended at ``steps_done`` steps per seed and took ``chunk_s``."""
    kind = "warm-up" if steps_done <= self.warmup else "learning"
    self.s_per_step[kind] = chunk_s / max(steps_done - self.steps_seen, 1)
    self.steps_seen = steps_done
    elapsed = self.clock() - self.t0
    rate = (steps_done - self.first) * self.seeds / max(elapsed, 1e-9)
    bar_len = int(30 * steps_done / self.total)
    msg = f"\r[{'#' * bar_len}{'-' * (30 - bar_len)}] {steps_done}/{self.total} steps/seed  {rate:,.0f} env steps/s  "
    if last_eval is not None and np.isfinite(last_eval):
      msg += f"eval {last_eval:.1f}  "
    warm_left = max(0, self.warmup - steps_done)
    learn_left = self.total - max(steps_done, self.warmup)
    if learn_left and self.s_per_step["learning"] is None:
      warm = f" (warm-up left: ~{warm_left * self.s_per_step['warm-up']:,.0f}s)" if warm_left else ""
      return msg + f"ETA after the first learning chunk{warm} "
    left = warm_left * (self.s_per_step["warm-up"] or 0.0) + learn_left * (self.s_per_step["learning"] or 0.0)
    return msg + f"ETA {left:,.0f}s "

  def update(self, steps_done: int, last_eval: float | None, chunk_s: float):
    if self.enabled:
      sys.stderr.write(self.line(steps_done, last_eval, chunk_s))
      sys.stderr.flush()

  def close(self):
    if self.enabled:
      sys.stderr.write("\n")


def seed_mesh(num_seeds: int, devices=None, log=print):
  """A 1-D ``Mesh`` over the seed axis, on as many devices as divide the number of seeds."""
  devices = list(jax.devices() if devices is None else devices)
  n = len(devices)
  if jax.process_count() > 1 and num_seeds % n:
    # A mesh over some of the devices could leave a process with no seeds of its own, and the
    # processes' collectives (metrics, checkpoints) would not match.
    raise ValueError(f"{num_seeds} members (seeds x grid) do not divide over the {n} devices of "
                     f"{jax.process_count()} processes; with several processes choose a number of "
                     f"seeds that makes the members a multiple of {n}")
  while num_seeds % n:
    n -= 1
  if n < len(devices):
    log(f"note: {num_seeds} seeds do not divide over {len(devices)} devices; using {n} of them "
        f"(choose a seed count divisible by {len(devices)} to use all)")
  return jax.sharding.Mesh(np.array(devices[:n]), ("seeds",))


def local_shards(mesh: jax.sharding.Mesh) -> int:
  """The devices of ``mesh`` that this process drives (all of them without jax.distributed)."""
  return sum(d.process_index == jax.process_index() for d in mesh.devices.flat)


SEEDS = jax.sharding.PartitionSpec("seeds")
"""A leading (member) axis split across the mesh; nothing else split."""


def seed_sharding(mesh) -> jax.sharding.NamedSharding:
  """Every leaf's leading (member) axis split across the mesh; nothing else is split."""
  return jax.sharding.NamedSharding(mesh, SEEDS)


def to_host(tree):
  """Fetches a seed-sharded result; across hosts (jax.distributed) every process gets all of it."""
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)
  return jax.device_get(tree)


def agreed(flag: bool) -> bool:
  """Process 0's ``flag`` on every process (jax.distributed). Decisions taken from a host's own
  clock (stop before a deadline, checkpoint now) must be the same on all hosts: a process that
  skipped a chunk or a checkpoint the others entered would leave their collectives waiting."""
  if jax.process_count() == 1:
    return bool(flag)
  from jax.experimental import multihost_utils

  return bool(multihost_utils.broadcast_one_to_all(np.int32(bool(flag))))


def _sparse_tasks(config: TrainConfig, grid) -> list[str]:
  from mqes_jax.envs.sparse import strip_sparse

  tasks = member_tasks(grid) or (config.task,)
  return [t for t in tasks if strip_sparse(t) != t]


def _run_record(config: TrainConfig, grid) -> dict:
  """config.json's content. A sparse task's thresholds are recorded as used (``None`` resolved
  to the task's own kind), so the record says which ran."""
  record = config.to_dict()
  sparse = _sparse_tasks(config, grid)
  if sparse and config.sparse_thresholds is None:
    from mqes_jax.envs.sparse import default_thresholds, strip_sparse

    record["sparse_thresholds"] = default_thresholds(strip_sparse(sparse[0]))
  return json.loads(json.dumps(record | ({"grid": list(grid)} if grid else {})))


def _default_record(config: TrainConfig, grid) -> dict:
  """What a setting missing from an older config.json was: the default config's, and for a
  sparse task the calibrated thresholds (the only kind before ``sparse_thresholds``)."""
  record = _run_record(TrainConfig(), None)
  if _sparse_tasks(config, grid):
    record["sparse_thresholds"] = "calibrated"
  return record


RETIRED_SETTINGS = {"gym_model": "v5"}
"""Settings older config.json files may hold, at the value that means today's defaults."""


def folder_conflict(config: TrainConfig, out_dir, grid: Sequence[dict] | None = None) -> str | None:
  """Why ``out_dir`` cannot hold this run (another run's settings, files without a config.json),
  or None; reads only, so a sweep checks every cell before its first compile."""
  return run_folder.conflict(Path(out_dir), _run_record(config, grid), _default_record(config, grid),
                             RETIRED_SETTINGS, free=RESUMABLE_SCHEDULING_FIELDS)


def _count(v) -> int:
  """A metrics.csv count cell as an int: 0 when missing or NaN (a row that counted nothing)."""
  return int(v) if isinstance(v, (int, float)) and not math.isnan(v) else 0


def diverged_members(rows: Sequence[dict], members: Sequence[dict]) -> list[dict]:
  """The members with a non-finite loss, Q-value or transition, or a |Q| past the bound, in any
  row: each member's label with ``epoch`` (the first such epoch), the totals of the counts
  (``DIVERGENCE_COUNTS``) and, where ``stop_diverged`` stopped its learning,
  ``learning_stopped_epoch`` (the epoch of the first gradient step not applied)."""
  found = {}
  for r in rows:
    counts = {k: r.get(k) for k in DIVERGENCE_COUNTS}
    if not any(_count(v) > 0 for v in counts.values()):
      continue
    key = member_key(r, members[0])
    entry = found.setdefault(key, {**{k: r[k] for k in members[0]}, "epoch": r["epoch"],
                                   **{k: 0 for k in DIVERGENCE_COUNTS}})
    entry["epoch"] = min(entry["epoch"], r["epoch"])
    for k, v in counts.items():
      entry[k] += _count(v)
  for r in rows:
    entry = found.get(member_key(r, members[0]))
    if entry is not None and _count(r.get("skipped_updates")) > 0:
      entry["learning_stopped_epoch"] = min(entry.get("learning_stopped_epoch", r["epoch"]),
                                            r["epoch"])
  order = [member_key(m, members[0]) for m in members]
  return sorted(found.values(),
                key=lambda e: order.index(member_key(e, members[0])))


def divergence_warning(entry: dict) -> str:
  label = {k: v for k, v in entry.items()
           if k not in ("epoch", "learning_stopped_epoch", *DIVERGENCE_COUNTS)}
  stopped = entry.get("learning_stopped_epoch")
  return (f"warning: {member_name(label)} diverged at epoch {entry['epoch']}: "
          f"{entry['nonfinite_updates']} gradient step(s) with a non-finite loss or Q-value, "
          f"{entry['q_over_bound_updates']} with |Q| past the reward-scale bound (q_bound), "
          f"{entry['nonfinite_transitions']} non-finite transition(s) left out of the replay "
          f"buffer" + (f"; its learning stopped at epoch {stopped}" if stopped else ""))


def _parse_cell(text: str):
  if text == "":
    return float("nan")
  for kind in (int, float):
    try:
      return kind(text)
    except ValueError:
      pass
  return text  # e.g. the "algo" of a shared program's member


def _read_rows(path: Path, last_epoch: int) -> list[dict]:
  """metrics.csv's rows up to ``last_epoch``; a torn last line (a kill mid-append: fewer cells than
  the header names, so its epoch is cut too or it lies past every checkpoint) is dropped."""
  if not path.exists():
    return []
  rows = []
  with open(path, newline="") as f:
    for r in csv.DictReader(f):
      if not is_whole_row(r) or int(r["epoch"]) > last_epoch:
        continue
      rows.append({k: _parse_cell(v) for k, v in r.items()})
  return rows


def _write_metrics(path: Path, new_rows: list[dict], begun: bool) -> None:
  """Adds a chunk's rows to metrics.csv: appended to a file begun by this process (one synced
  write, so the file grows in proportion to the run, not its square), or, as the first write of a
  process, the whole file atomically with its header."""
  if begun:
    append_synced(path, rows_to_csv(new_rows, header=False))
  else:
    atomic_write_text(path, rows_to_csv(new_rows))


def train_run(config: TrainConfig, out_dir: str | os.PathLike, progress: bool = True, log=print,
              resume: bool = True, checkpoint_every_s: float | None = run_folder.CHECKPOINT_EVERY_S, devices=None,
              max_chunks: int | None = None, grid: Sequence[dict] | None = None,
              stop_at: float | None = None, overwrite: bool = False) -> RunResult:
  """Trains ``config.seeds`` seeds of one configuration as one program; writes to ``out_dir``:
  config.json, metrics.csv (each chunk's rows appended, synced), orbax checkpoints, summary.json.

  The folder is this run's alone: a second process writing it is refused (``run_folder.lock``),
  and so is a folder holding a run with other settings (``UserError`` naming each difference).
  resume: continue from the newest readable checkpoint in ``out_dir`` when it holds this run
  (bit-identical to an uninterrupted run on the same device); a finished run is not recomputed.
  False: start afresh, as ``overwrite``.
  overwrite: start afresh: the run files the folder holds (this run's or another's) are moved
  aside to ``out_dir/.replaced/N`` first.
  checkpoint_every_s: seconds between checkpoints of the state (None: only where the run stops
    before its end; 0: after every chunk; otherwise also at least 9 times the last one's write,
    ``SAVE_SHARE``). A finished run keeps one checkpoint, of its final params (for load_params).
  devices: the seed axis is sharded over these (default: all visible devices).
  max_chunks: stop after this many chunks (for tests of interruption).
  stop_at: a wall-clock deadline (``time.time()``): the run stops, checkpointed, after the last
    chunk that its measured chunk time says will finish before it (resume later continues).
  grid: points of traced hyperparameters (e.g. [{"exploration_ratio": 0.4}, ...]); every point
    x every seed is one member of the same vmapped program. A point may set "algo": e.g.
    [{"algo": "sac"}, {"algo": "dsac"}, {"algo": "mqes_g"}] runs the three as members of one
    program (metrics rows carry "algo").
  """
  config.validate()
  members = grid_members(config, grid)
  out = Path(out_dir)
  run_folder.make_folder(out)
  writer = jax.process_index() == 0  # the one writer of the run's files
  with run_folder.lock(out) if writer else contextlib.nullcontext():
    conflict = folder_conflict(config, out, grid)
    # process 0's view decides for all (jax.distributed): they must all stop, or none
    if agreed(bool(conflict) and resume and not overwrite):
      raise run_folder.refusal(conflict or f"{out} holds another run")
    if writer:
      from mqes_jax import checkpoint

      remove_stale_temporaries(out)
      held = any((out / name).exists() for name in run_folder.RUN_FILES)
      if held and (overwrite or not resume):  # (a conflict without them was refused above)
        log(f"{out}: moved the earlier run to {run_folder.move_aside(out)}; starting afresh")
      checkpoint.remove_unfinished(out, log)
    if jax.process_count() > 1:
      from jax.experimental import multihost_utils

      multihost_utils.sync_global_devices(f"run folder {out} ready")
    return _train_in_folder(config, out, members, grid, progress, log, checkpoint_every_s, devices,
                            max_chunks, stop_at)


SAVE_SHARE = 0.1
"""Periodic checkpoints take at most this share of a run's time: one is due only once the time
since the last is at least checkpoint_every_s and (1 / SAVE_SHARE - 1) times that save's."""


@dataclasses.dataclass
class _SaveTimes:
  """How long this process's checkpoint writes (and its resume's read) took, to price the next.

  A state is mostly its replay buffer, whose filled part grows with the epochs done, so a save is
  priced per epoch done. Of a cost ``a + b * epoch`` (``a, b >= 0``), the seconds per epoch of the
  latest measurement (records come in epoch order: the resume's read, then later saves) bound
  every later one from above; early ones are generous, their fixed costs spread over few epochs.
  So the price is the latest one's seconds per epoch, doubled for the spread between saves of one
  size (7-12 s for 16 GB on one disk, ``benchmarks/results/run-files-h200-20261222/``), and never
  more than the most any has taken. Where fixed costs dominate (the first save also compiles its
  digest) the price grows far past the truth as the epochs pass, so under a deadline a save is
  timed again once ``worth_measuring``."""

  last_s: float = 0.0
  last_per_epoch_s: float = 0.0
  most_per_epoch_s: float = 0.0

  def record(self, seconds: float, epoch: int) -> None:
    self.last_s, self.last_per_epoch_s = seconds, seconds / max(epoch, 1)
    self.most_per_epoch_s = max(self.most_per_epoch_s, self.last_per_epoch_s)

  def predict(self, epoch: int) -> float:
    return min(self.most_per_epoch_s, 2.0 * self.last_per_epoch_s) * epoch

  def worth_measuring(self, epoch: int, seconds_left: float) -> bool:
    """Whether a save now, timed, may price the last one lower by more than it costs: its price
    has grown past four times the seconds measured (the epochs at least doubled since that save of
    a smaller state, whose fixed costs weigh most), and past a tenth of the time left, where it
    decides when to stop."""
    price = self.predict(epoch)
    return price > 4.0 * self.last_s and price > SAVE_SHARE * seconds_left


def _chunk_line(config: TrainConfig, epoch: int, chunk_s: float) -> str:
  """The log line of the chunk that started at ``epoch`` and took ``chunk_s``."""
  end = epoch + config.chunk_epochs
  per_step = 1e3 * chunk_s / (config.chunk_epochs * config.iterations_per_epoch)
  return (f"epochs {epoch}-{end}{' (warm-up)' if end <= config.warmup_epochs else ''}: "
          f"{chunk_s:.1f}s, {per_step:.2f} ms per step"
          + (f" (of {config.num_envs} environments each)" if config.num_envs > 1 else ""))


def _host_physics_note(before: dict[int, float], after: dict[int, float]) -> str:
  """A chunk's host physics seconds, split by simulations a call (``host_batches``): a loop's
  training steps and its evaluations step different numbers at once."""
  spent = {n: after[n] - before.get(n, 0.0) for n in sorted(after) if after[n] > before.get(n, 0.0)}
  if not spent:
    return ""
  parts = ", ".join(f"{s:.1f}s in calls of {n} simulations" for n, s in spent.items())
  return f"; host physics {sum(spent.values()):.1f}s ({parts})"


class MemberProgram(NamedTuple):
  """A run's program over its members, sharded over ``mesh``, not yet compiled."""

  trainer: Trainer
  mesh: jax.sharding.Mesh
  init: Any
  """``init(*member_inputs) -> states``, jitted; the states are created sharded (on several hosts
  each process holds only its own members')."""
  chunk: Any
  """``make_chunk_fn``'s chunk of ``config.chunk_epochs`` epochs."""


def member_program(config: TrainConfig, grid, num_members: int, devices=None, log=print) -> MemberProgram:
  """The program of ``num_members`` members of ``config`` (and ``grid``), sharded over ``devices``
  (default: all). On the mujoco backend each device runs it on its own members (``over_devices``),
  each device's host physics on ``threads_per_shard`` threads."""
  mesh = seed_mesh(num_members, devices, log)
  host_physics = task_backend(config.task, config.physics) == "mujoco"
  if host_physics:
    threads = threads_per_shard(config.physics_threads, local_shards(mesh))
    config = dataclasses.replace(config, physics_threads=threads)
    log(f"physics=mujoco: each of {local_shards(mesh)} local device(s) steps its members' "
        f"simulations on {threads} host thread(s)")
  trainer = make_trainer(config, behaviour_algos=behaviour_algos(grid), member_tasks=member_tasks(grid))
  # on one device there is nothing to split: the program stays the plain one, bit for bit
  per_device = host_physics and mesh.devices.size > 1
  init = jax.vmap(trainer.init)
  if per_device:
    init = over_devices(init, mesh, SEEDS, SEEDS)
  init = jax.jit(init, out_shardings=seed_sharding(mesh))
  chunk = make_chunk_fn(trainer, config.chunk_epochs, mesh, per_device=per_device)
  return MemberProgram(trainer=trainer, mesh=mesh, init=init, chunk=chunk)


def _finished_run(config: TrainConfig, out: Path) -> RunResult:
  """The run that ``out`` holds, finished: its summary and rows, nothing recomputed."""
  return RunResult(summary=json.loads((out / "summary.json").read_text()),
                   rows=_read_rows(out / "metrics.csv", config.num_epochs), skipped=True,
                   epoch=config.num_epochs, epochs_run=0)


class _Start(NamedTuple):
  """Where a call of ``train_run`` starts: the members' states, their epoch, the rows before it."""

  states: Any
  epoch: int
  rows: list[dict]


def _start(config: TrainConfig, out: Path, grid, program: MemberProgram, inputs,
           save_times: _SaveTimes, log) -> _Start:
  """The newest readable checkpoint in ``out`` with its metrics rows (those past it dropped: they
  are run again), its read timed into ``save_times``; or, where there is none, fresh states, with
  config.json written."""
  from mqes_jax import checkpoint

  record = _run_record(config, grid)
  if not checkpoint.latest_epoch(out):
    if jax.process_index() == 0:
      atomic_write_text(out / "config.json", json.dumps(record, indent=2) + "\n")
    return _Start(states=program.init(*inputs), epoch=0, rows=[])
  like = jax.eval_shape(program.init, *inputs)
  t_read = time.perf_counter()
  states, epoch = checkpoint.restore_newest_readable(out, like, log)
  states = jax.device_put(states, seed_sharding(program.mesh))
  save_times.record(time.perf_counter() - t_read, epoch)  # a save writes what this read
  rows = _read_rows(out / "metrics.csv", epoch)
  if jax.process_index() == 0:
    atomic_write_text(out / "metrics.csv", rows_to_csv(rows))
  log(f"resuming {out} from epoch {epoch} (its checkpoint read in {save_times.last_s:.1f}s)")
  recorded = out / "config.json"
  changed = recorded.exists() and run_folder.differences(
      json.loads(recorded.read_text()), record, _default_record(config, grid), RETIRED_SETTINGS)
  if changed:  # the folder check let only these through; config.json keeps the first ones
    log(f"  with other scheduling settings than config.json's ({'; '.join(changed)}): the same numbers")
  return _Start(states=states, epoch=epoch, rows=rows)


def checkpoint_due(config: TrainConfig, epoch: int, since_save_s: float, save_times: _SaveTimes,
                   checkpoint_every_s: float | None, seconds_left: float | None) -> bool:
  """Whether to checkpoint after the chunk that ended at ``epoch`` (not the run's last), this
  process's view (``agreed`` makes it all processes').

  Periodic: once ``checkpoint_every_s`` have passed since the last save and, unless it is 0, at
  least (1 / SAVE_SHARE - 1) times that save's seconds. Under a deadline (``seconds_left`` not
  None), also at the end of warm-up (the first learning chunk, far slower than the warm-up ones,
  cannot be predicted from them and may be cut), and where a save's price, scaled up from a
  smaller one, would stop the run early (``_SaveTimes.worth_measuring``)."""
  periodic = checkpoint_every_s is not None and since_save_s >= checkpoint_every_s and (
      checkpoint_every_s == 0 or since_save_s >= (1 / SAVE_SHARE - 1) * save_times.last_s)
  if periodic or seconds_left is None:
    return periodic
  ends_warmup = epoch - config.chunk_epochs < config.warmup_epochs <= epoch
  return ends_warmup or save_times.worth_measuring(epoch, seconds_left)


def _summary(config: TrainConfig, trainer: Trainer, members: list[dict], grid, rows: list[dict],
             out: Path, devices: int, compile_s: float, run_s: float, wall_s: float,
             steps_run: int) -> dict:
  """summary.json's content for a finished run."""
  # each member's last evaluation (rows are in epoch order; NaN: no evaluation that epoch)
  final = {member_key(r, members[0]): r["eval_return"] for r in rows if not math.isnan(r["eval_return"])}
  return {
      "task": "+".join(trainer.member_tasks),  # e.g. "ant+sparse_ant" for a paired program
      "algo": "+".join(trainer.behaviour_algos),
      "seeds": [m["seed"] for m in members],
      **({"grid": [{k: v for k, v in m.items() if k != "seed"} for m in members]} if grid else {}),
      "final_eval_return": [final.get(member_key(m, members[0])) for m in members],
      # members with a non-finite loss, Q-value or transition, or |Q| past the bound, and the
      # first epoch it happened
      "diverged": diverged_members(rows, members),
      "env_steps_per_seed": config.steps,
      "compile_s": round(compile_s, 2),
      "run_s": round(run_s, 2),
      "wall_s": round(wall_s, 2),
      "env_steps_per_s": round(steps_run * len(members) / max(run_s, 1e-9), 1),
      "devices": devices,
      "device_kind": jax.devices()[0].device_kind,
      "physics": task_backend(config.task, config.physics),  # the backend that ran (None: no physics)
      "out": str(out),
  }


def _record_chunk(out: Path, members: list[dict], rows: list[dict], new_rows: list[dict],
                  warned: set, log) -> None:
  """Adds a chunk's rows to ``rows`` and to metrics.csv (process 0 writes), and warns once per
  member that diverged (``warned``: the members warned of so far)."""
  file_begun = bool(rows)  # by a resume or this process's earlier chunks
  rows.extend(new_rows)
  for entry in diverged_members(new_rows, members):
    key = member_key(entry, members[0])
    if key not in warned:
      warned.add(key)
      log(divergence_warning(entry))
  if jax.process_index() == 0:
    _write_metrics(out / "metrics.csv", new_rows, file_begun)


def _train_in_folder(config: TrainConfig, out: Path, members: list[dict], grid, progress: bool, log,
                     checkpoint_every_s, devices, max_chunks, stop_at) -> RunResult:
  """``train_run`` in a folder that is this run's alone: empty, or holding this very run."""
  from mqes_jax import checkpoint

  if (out / "summary.json").exists():
    log(f"{out}: already finished; skipping")
    return _finished_run(config, out)

  n = len(members)
  t_start = time.perf_counter()
  program = member_program(config, grid, n, devices, log)
  trainer, mesh = program.trainer, program.mesh
  item_bytes = replay_buffer.bytes_per_item(trainer.transition_spec)
  log(f"replay buffer: {n} members (seeds x grid) x {config.capacity:,} transitions x {item_bytes} B = "
      f"{n * config.capacity * item_bytes / 2**20:,.1f} MiB")
  save_times = _SaveTimes()
  states, first_epoch, rows = _start(config, out, grid, program, member_inputs(config, members),
                                     save_times, log)
  if jax.process_index() == 0 and not (out / run_folder.PARAMS_SPEC).exists():
    spec = params_spec(trainer, n)  # load_params restores from it without building the task
    atomic_write_text(out / run_folder.PARAMS_SPEC, json.dumps(spec, indent=2) + "\n")

  chunk_epochs = config.chunk_epochs
  compiled = program.chunk.lower(states, jnp.int32(0)).compile()
  compile_s = time.perf_counter() - t_start
  log(f"compiled in {compile_s:.1f}s; {config.num_epochs} epochs in chunks of {chunk_epochs} "
      f"on {mesh.devices.size} device(s)")

  bar = Progress(config.steps, n, warmup_steps=config.warmup_epochs * config.steps_per_epoch,
                 first_steps=first_epoch * config.steps_per_epoch, enabled=progress)
  bar.start()
  def save_state(states, epoch: int) -> float:
    """Checkpoints the states (making room first where the disk is short); its seconds."""
    t_save = time.perf_counter()
    checkpoint.save(out, epoch, states, make_room=agreed(checkpoint.short_of_room(out, epoch)))
    save_times.record(time.perf_counter() - t_save, epoch)
    return save_times.last_s

  t_run, last_save = time.perf_counter(), time.perf_counter()
  steps_run, chunks_run, epoch = 0, 0, first_epoch
  # members whose divergence has been reported (before a resume too: one warning per member)
  warned = {member_key(e, members[0]) for e in diverged_members(rows, members)}
  chunk_s = 0.0  # the longest chunk so far: the next one is assumed to take as long
  last_chunk_s_per_epoch = None
  host = host_batches(trainer.task.env)
  while epoch < config.num_epochs and (max_chunks is None or chunks_run < max_chunks):
    # a chunk that does not end the run is followed, at the deadline, by a checkpoint of the state
    next_epoch = epoch + chunk_epochs
    save_s = save_times.predict(next_epoch) if next_epoch < config.num_epochs else 0.0
    if stop_at is not None and agreed(time.time() + chunk_s + save_s > stop_at):
      log(f"stopping at epoch {epoch}: the next chunk (~{chunk_s:.0f}s) and the checkpoint after "
          f"it (~{save_s:.0f}s) would end past the deadline")
      break
    host_before = dict(host.step_seconds_by_size) if host else {}
    t_chunk = time.perf_counter()
    states, metrics = compiled(states, jnp.int32(epoch))
    metrics = to_host(metrics)
    this_chunk_s = time.perf_counter() - t_chunk
    chunk_s = max(chunk_s, this_chunk_s)
    last_chunk_s_per_epoch = this_chunk_s / chunk_epochs
    chunk_line = _chunk_line(config, epoch, this_chunk_s)
    if host:
      chunk_line += _host_physics_note(host_before, host.step_seconds_by_size)
    _record_chunk(out, members, rows, metrics_rows(metrics, members, epoch), warned, log)
    chunks_run += 1
    steps_run += chunk_epochs * config.steps_per_epoch
    epoch += chunk_epochs
    last_eval = metrics["eval_return"][-1]
    bar.update(epoch * config.steps_per_epoch, float(np.nanmean(last_eval)) if np.isfinite(last_eval).any() else None,
               this_chunk_s)
    if epoch >= config.num_epochs:
      checkpoint.save(out, epoch, states, final=True)
    elif agreed(checkpoint_due(config, epoch, time.perf_counter() - last_save, save_times,
                               checkpoint_every_s, None if stop_at is None else stop_at - time.time())):
      chunk_line += f"; checkpoint {save_state(states, epoch):.1f}s"
      last_save = time.perf_counter()
    if not progress:  # logs (e.g. a device run's) keep the time of one sequential step, chunk by chunk
      log(chunk_line)
  jax.block_until_ready(states)
  run_s = time.perf_counter() - t_run
  bar.close()
  if epoch < config.num_epochs:  # stopped on purpose (max_chunks, stop_at): keep the newest state
    if checkpoint.latest_epoch(out) != epoch:
      seconds = save_state(states, epoch)
      if not progress:
        log(f"checkpoint at epoch {epoch}: {seconds:.1f}s")
    return RunResult(summary=None, states=states, rows=rows, trainer=trainer, compile_s=compile_s,
                     epoch=epoch, epochs_run=epoch - first_epoch,
                     last_chunk_s_per_epoch=last_chunk_s_per_epoch)

  summary = _summary(config, trainer, members, grid, rows, out, int(mesh.devices.size), compile_s,
                     run_s, time.perf_counter() - t_start, steps_run)
  if summary["diverged"]:  # the last lines of a log must not read as a normal run
    log(f"warning: {len(summary['diverged'])} of {n} member(s) diverged (summary.json lists them): "
        + "; ".join(member_name({k: e[k] for k in members[0]}) for e in summary["diverged"]))
  if jax.process_index() == 0:
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
  checkpoint.keep_only_newest(out)  # finished: the last states are not resumed from
  return RunResult(summary=summary, states=states, rows=rows, trainer=trainer, compile_s=compile_s,
                   epoch=epoch, epochs_run=epoch - first_epoch,
                   last_chunk_s_per_epoch=last_chunk_s_per_epoch)
