"""``mqes-jax sweep experiments/NAME.toml``: tasks x algorithms x seeds (x a grid), resumable.

Each cell (one task, one algorithm) is one ``train_run``: its seeds and the points of its grid of
traced hyperparameters are members of one vmapped program, sharded over the visible devices. A
cell's directory is ``OUT/<task>/<algo>``. Rerunning the same command skips finished cells and
resumes unfinished ones from their newest checkpoint; every write is atomic. At the end the
report (tables and learning curves) is written to ``OUT/report``.

File format (TOML)::

    name = "smoke"              # default output directory: runs/<name>
    tasks = ["point_mass"]
    algos = ["sac", "dsac"]
    seeds = 2                   # and seed (the first seed id): here only, not in the tables below

    [config]                    # any `mqes-jax train` setting, for every cell
    steps = 2000

    [task.hopper]               # per-task settings (e.g. the paper's budgets)
    steps = 125000

    [algo.mqes_g]               # per-algorithm settings
    num_samples = 10

    [grid]                      # traced settings: the cartesian product runs inside each cell
    exploration_ratio = [0.2, 0.4, 0.8]

    share_programs = true       # optional: per task, all algorithms run as members of one program,
                                # in OUT/<task>/sac+dsac+mqes_g+mqes_q: one compile instead of four,
                                # and on a GPU one batched physics call per step for all of them
                                # (benchmarks/results/shared-program-cpu2-20261214/). A task and its sparse variant
                                # with the same settings also share it (OUT/ant+sparse_ant/...):
                                # they step the same model, so one physics call serves both.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

from mqes_jax import run_folder
from mqes_jax.algorithms import check_algo_name
from mqes_jax.config import TrainConfig, config_from_flat
from mqes_jax.envs import check_task_name
from mqes_jax.envs.sparse import strip_sparse
from mqes_jax.errors import UserError

HELP = "run a sweep of tasks x algorithms x seeds (x grid) from a TOML file; rerun to resume"

TOP_KEYS = {"name", "tasks", "algos", "seeds", "seed", "config", "task", "algo", "grid", "out", "description",
            "share_programs"}


@dataclasses.dataclass(frozen=True)
class Cell:
  task: str
  algo: str
  config: TrainConfig
  grid: tuple[dict, ...]

  @property
  def name(self) -> str:
    return f"{self.task}/{self.algo}"


@dataclasses.dataclass(frozen=True)
class Sweep:
  name: str
  out: Path
  cells: tuple[Cell, ...]


def _read_spec(path: Path) -> dict:
  """The sweep file's TOML, or a UserError that says why it cannot be had."""
  try:
    return tomllib.loads(path.read_text())
  except FileNotFoundError:
    raise UserError(f"sweep file {str(path)!r} does not exist") from None
  except tomllib.TOMLDecodeError as e:
    raise UserError(f"{path}: not valid TOML: {e}") from None
  except (OSError, UnicodeDecodeError) as e:  # a folder, no permission, not text
    why = getattr(e, "strerror", None) or e
    raise UserError(f"sweep file {str(path)!r} cannot be read: {why}") from None


def _check_spec(path: Path, spec: dict) -> None:
  """The file's structure, checked before any cell is built (ValueError naming the bad part)."""
  from mqes_jax.members import GRID_ALGO, GRID_TASK

  unknown = sorted(set(spec) - TOP_KEYS)
  if unknown:
    raise ValueError(f"{path}: unknown key(s) {unknown}; valid: {sorted(TOP_KEYS)}")
  tasks, algos = list(spec.get("tasks", [])), list(spec.get("algos", []))
  if not tasks or not algos:
    raise ValueError(f"{path}: needs non-empty 'tasks' and 'algos' lists")
  for t in tasks:
    check_task_name(t)
  for a in algos:
    check_algo_name(a)
  grid_spec = spec.get("grid", {})
  for k, v in grid_spec.items():
    if not isinstance(v, list) or not v:
      raise ValueError(f"{path}: grid.{k} must be a non-empty list, got {v!r}")
  for field, where in ((GRID_ALGO, "algorithms in 'algos'"), (GRID_TASK, "tasks in 'tasks'")):
    if field in grid_spec:
      raise ValueError(f"{path}: grid.{field} is not allowed; list {where} (and set share_programs)")
  # The sweep sets these per cell from its top level: inside a settings table they would be overwritten.
  sections = [("config", spec.get("config", {}))] + [
      (f"{kind}.{name}", table) for kind in ("task", "algo") for name, table in spec.get(kind, {}).items()]
  for where, table in sections:
    misplaced = sorted(set(table) & {"task", "algo", "seeds", "seed"})
    if misplaced:
      raise ValueError(f"{path}: [{where}] sets {misplaced}, which the sweep sets for each cell; put seeds and "
                       f"seed at the top level and list tasks and algorithms in 'tasks' and 'algos'")
  share = spec.get("share_programs", False)
  if not isinstance(share, bool):
    raise ValueError(f"{path}: share_programs must be true or false, got {share!r}")


def load_sweep(path, overrides: dict[str, Any] | None = None) -> Sweep:
  """Parses and validates a sweep file (nothing compiles); ``overrides`` win over the file."""
  from mqes_jax.members import grid_members, shared_program_grid

  path = Path(path)
  spec = _read_spec(path)
  overrides = dict(overrides or {})
  for key in ("tasks", "algos", "seeds", "seed", "out", "share_programs"):
    if overrides.get(key) is not None:
      spec[key] = overrides.pop(key)
  _check_spec(path, spec)
  name = spec.get("name", path.stem)
  tasks, algos = list(spec["tasks"]), list(spec["algos"])
  grid_spec = spec.get("grid", {})
  grid = tuple(dict(zip(grid_spec, values)) for values in itertools.product(*grid_spec.values())) if grid_spec else ()
  share = spec.get("share_programs", False)
  # share_programs: every algorithm of a task in one program (see train.make_trainer)
  groups = [list(algos)] if share else [[a] for a in algos]

  def algo_settings(group):
    settings = [spec.get("algo", {}).get(a, {}) for a in group]
    if any(s != settings[0] for s in settings):
      raise ValueError(f"{path}: algorithms {group} share a program (share_programs) but their [algo.*] settings "
                       f"differ: {settings}; give them the same settings or set share_programs = false")
    return settings[0]

  def task_config(task, group):
    flat = {**spec.get("config", {}), **spec.get("task", {}).get(task, {}), **algo_settings(group),
            **{k: v for k, v in overrides.items() if v is not None}}
    flat |= {"task": task, "algo": group[0], "seeds": spec.get("seeds", 5), "seed": spec.get("seed", 0)}
    if "steps" in overrides and overrides["steps"] is not None:
      flat["steps"] = overrides["steps"]
    try:
      return config_from_flat(flat).validate()
    except ValueError as e:
      raise UserError(f"{path}: cell {task}/{'+'.join(group)}: {e}") from None

  def program_key(task):
    # share_programs: a task and its sparse variant (same base) with the same settings share a program
    if not share:
      return task
    base = strip_sparse(task)
    return base, dataclasses.replace(task_config(task, algos), task=base)

  task_groups: dict[Any, list[str]] = {}
  for task in tasks:
    task_groups.setdefault(program_key(task), []).append(task)

  cells = []
  for task_group, group in itertools.product(task_groups.values(), groups):
    config = task_config(task_group[0], group)
    cell_grid = grid
    if len(task_group) > 1 or len(group) > 1:  # members labelled by what varies among them
      cell_grid = shared_program_grid(grid, task_group, group)
    cells.append(Cell("+".join(task_group), "+".join(group), config, cell_grid))
  for cell in cells:  # checked here, before anything compiles
    if cell.grid:
      try:
        grid_members(cell.config, cell.grid)
      except ValueError as e:
        raise UserError(f"{path}: cell {cell.name}: {e}") from None
  return Sweep(name=name, out=Path(spec.get("out", f"runs/{name}")), cells=tuple(cells))


def check_devices(sweep: Sweep) -> None:
  """With several processes (jax.distributed), every cell's members must divide over all devices:
  checked for every cell before the first compiles (ValueError)."""
  import jax

  from mqes_jax.members import grid_members
  from mqes_jax.runner import seed_mesh

  if jax.process_count() > 1:
    for cell in sweep.cells:
      seed_mesh(len(grid_members(cell.config, list(cell.grid) or None)), log=lambda _: None)


def check_cell_folders(sweep: Sweep) -> None:
  """Refuses (``UserError``) a sweep any of whose cell folders holds a run with other settings,
  naming each cell and difference, before the first cell compiles."""
  from mqes_jax.runner import folder_conflict

  conflicts = []
  for cell in sweep.cells:
    why = folder_conflict(cell.config, sweep.out / cell.task / cell.algo, list(cell.grid) or None)
    if why:
      conflicts.append(why)
  if conflicts:
    raise UserError(f"{len(conflicts)} of {len(sweep.cells)} cell folder(s) cannot take this "
                    f"sweep's cells: {'; '.join(conflicts)}; rerun with their settings to resume "
                    f"them, pass --overwrite to move them aside and start those cells afresh, or "
                    f"choose another --out")


def run_sweep(sweep: Sweep, progress: bool = True, log=print, checkpoint_every_s: float | None = run_folder.CHECKPOINT_EVERY_S,
              stop_at: float | None = None, overwrite: bool = False) -> dict:
  """Runs the cells in order (finished ones are skipped, interrupted ones resume). ``stop_at``: a
  wall-clock deadline (``time.time()``); cells stop checkpointed before it, later cells wait. A cell
  is not started once its compile, assumed as long as the last compile, would end past it (a
  compile cut at the deadline is lost device time). Each cell's folder is owned as a run's
  (``train_run``): one with other settings is refused, all cells checked first; ``overwrite``
  starts every cell afresh, the runs their folders hold moved aside."""
  import jax

  check_devices(sweep)
  if not overwrite:
    check_cell_folders(sweep)
  run_folder.make_folder(sweep.out)
  # one sweep process per output folder (each cell's run also holds its own folder's lock)
  with run_folder.lock(sweep.out) if jax.process_index() == 0 else contextlib.nullcontext():
    return _run_cells(sweep, progress, log, checkpoint_every_s, stop_at, overwrite)


def _run_cells(sweep: Sweep, progress: bool, log, checkpoint_every_s, stop_at, overwrite) -> dict:
  import jax

  from mqes_jax.report import report
  from mqes_jax.runner import agreed, train_run

  t0 = time.perf_counter()
  steps_done = 0
  total = sum(c.config.steps * c.config.seeds * max(1, len(c.grid)) for c in sweep.cells)
  summaries = []
  compile_s = 0.0  # the last cell's compile: the next one is assumed to take as long
  for i, cell in enumerate(sweep.cells):
    if stop_at is not None and agreed(time.time() + compile_s >= stop_at):
      why = "deadline reached" if time.time() >= stop_at else (
          f"deadline: a compile (~{compile_s:.0f}s, as the last cell's) would end past it")
      log(f"{why}: cells {i + 1}-{len(sweep.cells)} not started")
      break
    log(f"[{i + 1}/{len(sweep.cells)}] {cell.name}: {cell.config.seeds} seeds x {max(1, len(cell.grid))} grid "
        f"points x {cell.config.steps:,} steps")
    result = train_run(cell.config, sweep.out / cell.task / cell.algo, progress=progress, log=log,
                       grid=list(cell.grid) or None, checkpoint_every_s=checkpoint_every_s,
                       stop_at=stop_at, overwrite=overwrite)
    summaries.append(result.summary)
    # Only the steps this call ran count toward the rate; those done before it (all of a finished
    # cell's, a resumed cell's first epochs) are not left to do.
    epoch_steps = cell.config.steps_per_epoch * cell.config.seeds * max(1, len(cell.grid))
    total -= (result.epoch - result.epochs_run) * epoch_steps
    steps_done += result.epochs_run * epoch_steps
    if not result.skipped:
      compile_s = float(result.compile_s or 0.0)
    if result.summary is None:  # stopped at the deadline: say so, so a log's last lines never read as a finished cell
      epoch_s = result.last_chunk_s_per_epoch
      cell_left = (f"; about {(cell.config.num_epochs - result.epoch) * epoch_s:,.0f}s of steps left "
                   "at its last chunk's rate" if epoch_s else "")
      log(f"{cell.name}: not finished, stopped at {result.epoch * cell.config.steps_per_epoch:,} of "
          f"{cell.config.steps:,} steps, checkpointed{cell_left} (run the sweep again to resume it)")
    elapsed = time.perf_counter() - t0
    rate = steps_done / elapsed if steps_done else float("nan")
    left = total - steps_done
    finished = sum(s is not None for s in summaries)  # every step done, in this call or before
    head = f"cells finished {finished}/{len(sweep.cells)} (after cell {i + 1})"
    log(f"{head}; {rate:,.0f} env steps/s over this sweep; about {left / rate:,.0f}s of steps left"
        if steps_done else head)
  written = None
  if jax.process_index() == 0:  # the one writer, as of each run's files
    written = report(sweep.out, sweep.out / "report")
    log(f"report: {sweep.out / 'report'}")
  return {"out": str(sweep.out), "cells": len(sweep.cells),
          "finished": sum(s is not None for s in summaries), "summaries": summaries,
          "report": written}


def add_arguments(parser) -> None:
  parser.add_argument("file", help="sweep file, e.g. experiments/smoke.toml")
  parser.add_argument("--out", default=None, help="output directory (default: the file's `out`, or runs/<name>)")
  parser.add_argument("--seeds", type=int, default=None, help="override the number of seeds")
  parser.add_argument("--steps", type=int, default=None, help="override every cell's steps")
  parser.add_argument("--tasks", default=None, help="comma-separated subset of tasks")
  parser.add_argument("--algos", default=None, help="comma-separated subset of algorithms")
  parser.add_argument("--checkpoint-every", type=float, default=run_folder.CHECKPOINT_EVERY_S,
                      help=run_folder.CHECKPOINT_HELP)
  parser.add_argument("--share-programs", action="store_true",
                      help="run all algorithms of a task as members of one program "
                           "(as the file's share_programs = true)")
  parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="settings",
                      help="a `mqes-jax train` setting for every cell, over the file's (TOML value, repeatable), "
                           "e.g. --set overlap_evaluation=true")
  parser.add_argument("--stop-after", type=float, default=None, metavar="SECONDS",
                      help="stop cleanly, checkpointed, before this many seconds from now (rerun to resume)")
  parser.add_argument("--overwrite", action="store_true",
                      help="start every cell afresh: the runs its folders hold are moved aside "
                           "to CELL/.replaced/N (without it, a cell folder holding a run with "
                           "other settings refuses the sweep before any compile)")
  parser.add_argument("--no-progress", action="store_true")


def parse_settings(items) -> dict[str, Any]:
  """``["beta=2.0", "overlap_evaluation=true"]`` -> ``{"beta": 2.0, "overlap_evaluation": True}`` (TOML values)."""
  out = {}
  for item in items:
    name, sep, value = item.partition("=")
    try:
      if not sep or not name.strip():
        raise ValueError
      out[name.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
    except (ValueError, tomllib.TOMLDecodeError):
      raise ValueError(f"--set expects NAME=VALUE with a TOML value (e.g. beta=2.0, overlap_evaluation=true), "
                       f"got {item!r}") from None
  return out


def run(ns) -> int:
  overrides = {"out": ns.out, "seeds": ns.seeds, "steps": ns.steps,
               "share_programs": True if ns.share_programs else None,
               "tasks": ns.tasks.split(",") if ns.tasks else None,
               "algos": ns.algos.split(",") if ns.algos else None}
  try:
    overrides |= parse_settings(ns.settings)
    sweep = load_sweep(ns.file, overrides)
    check_devices(sweep)
  except ValueError as e:
    print(f"mqes-jax sweep: error: {e}", file=sys.stderr)
    return 2
  if not ns.checkpoint_every >= 0:  # NaN too
    print(f"mqes-jax sweep: error: --checkpoint-every must be a number of seconds >= 0, got "
          f"{ns.checkpoint_every}", file=sys.stderr)
    return 2
  if ns.stop_after is not None and ns.stop_after <= 0:
    print(f"mqes-jax sweep: error: --stop-after must be > 0 seconds, got {ns.stop_after}", file=sys.stderr)
    return 2
  stop_at = None if ns.stop_after is None else time.time() + ns.stop_after
  result = run_sweep(sweep, progress=not ns.no_progress, log=lambda m: print(m, file=sys.stderr),
                     checkpoint_every_s=ns.checkpoint_every, stop_at=stop_at,
                     overwrite=ns.overwrite)
  print(json.dumps({"out": result["out"], "cells": result["cells"], "finished": result["finished"]}))
  return 0
