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
    seeds = 2

    [config]                    # any `mqes-jax train` setting, for every cell
    steps = 2000

    [task.hopper]               # per-task settings (e.g. the paper's budgets)
    steps = 125000

    [algo.mqes_g]               # per-algorithm settings
    num_samples = 10

    [grid]                      # traced settings: the cartesian product runs inside each cell
    exploration_ratio = [0.2, 0.4, 0.8]
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

from mqes_jax.algorithms import check_algo_name
from mqes_jax.config import TrainConfig, config_from_flat
from mqes_jax.envs import check_task_name

HELP = "run a sweep of tasks x algorithms x seeds (x grid) from a TOML file; rerun to resume"

TOP_KEYS = {"name", "tasks", "algos", "seeds", "seed", "config", "task", "algo", "grid", "out", "description"}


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


def load_sweep(path, overrides: dict[str, Any] | None = None) -> Sweep:
  """Parses and validates a sweep file (nothing compiles); ``overrides`` win over the file."""
  path = Path(path)
  try:
    spec = tomllib.loads(path.read_text())
  except FileNotFoundError:
    raise ValueError(f"sweep file {str(path)!r} does not exist") from None
  overrides = dict(overrides or {})
  unknown = sorted(set(spec) - TOP_KEYS)
  if unknown:
    raise ValueError(f"{path}: unknown key(s) {unknown}; valid: {sorted(TOP_KEYS)}")
  for key in ("tasks", "algos", "seeds", "seed", "out"):
    if overrides.get(key) is not None:
      spec[key] = overrides.pop(key)
  name = spec.get("name", path.stem)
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
  grid = tuple(dict(zip(grid_spec, values)) for values in itertools.product(*grid_spec.values())) if grid_spec else ()

  cells = []
  for task, algo in itertools.product(tasks, algos):
    flat = {**spec.get("config", {}), **spec.get("task", {}).get(task, {}), **spec.get("algo", {}).get(algo, {}),
            **{k: v for k, v in overrides.items() if v is not None}}
    flat |= {"task": task, "algo": algo, "seeds": spec.get("seeds", 5), "seed": spec.get("seed", 0)}
    if "steps" in overrides and overrides["steps"] is not None:
      flat["steps"] = overrides["steps"]
    config = config_from_flat(flat).validate()
    cells.append(Cell(task, algo, config, grid))
  if grid:  # checked here, before anything compiles
    from mqes_jax.runner import grid_members

    grid_members(cells[0].config, grid)
  return Sweep(name=name, out=Path(spec.get("out", f"runs/{name}")), cells=tuple(cells))


def run_sweep(sweep: Sweep, progress: bool = True, log=print, checkpoint_every_s: float | None = 300.0) -> dict:
  from mqes_jax.report import report
  from mqes_jax.runner import train_run

  sweep.out.mkdir(parents=True, exist_ok=True)
  t0 = time.perf_counter()
  steps_done = 0
  total = sum(c.config.steps * c.config.seeds * max(1, len(c.grid)) for c in sweep.cells)
  summaries = []
  for i, cell in enumerate(sweep.cells):
    log(f"[{i + 1}/{len(sweep.cells)}] {cell.name}: {cell.config.seeds} seeds x {max(1, len(cell.grid))} grid "
        f"points x {cell.config.steps:,} steps")
    result = train_run(cell.config, sweep.out / cell.task / cell.algo, progress=progress, log=log,
                       grid=list(cell.grid) or None, checkpoint_every_s=checkpoint_every_s)
    summaries.append(result["summary"])
    steps = cell.config.steps * cell.config.seeds * max(1, len(cell.grid))
    total -= steps if result.get("skipped") else 0
    if not result.get("skipped"):
      steps_done += steps
    elapsed = time.perf_counter() - t0
    rate = steps_done / elapsed if steps_done else float("nan")
    left = total - steps_done
    log(f"cells done {i + 1}/{len(sweep.cells)}; {rate:,.0f} env steps/s over this sweep; "
        f"about {left / rate:,.0f}s left" if steps_done else f"cells done {i + 1}/{len(sweep.cells)}")
  written = report(sweep.out, sweep.out / "report")
  log(f"report: {sweep.out / 'report'}")
  return {"out": str(sweep.out), "cells": len(sweep.cells), "summaries": summaries, "report": written}


def add_arguments(parser) -> None:
  parser.add_argument("file", help="sweep file, e.g. experiments/smoke.toml")
  parser.add_argument("--out", default=None, help="output directory (default: the file's `out`, or runs/<name>)")
  parser.add_argument("--seeds", type=int, default=None, help="override the number of seeds")
  parser.add_argument("--steps", type=int, default=None, help="override every cell's steps")
  parser.add_argument("--tasks", default=None, help="comma-separated subset of tasks")
  parser.add_argument("--algos", default=None, help="comma-separated subset of algorithms")
  parser.add_argument("--checkpoint-every", type=float, default=300.0, help="seconds between checkpoints")
  parser.add_argument("--no-progress", action="store_true")


def run(ns) -> int:
  overrides = {"out": ns.out, "seeds": ns.seeds, "steps": ns.steps,
               "tasks": ns.tasks.split(",") if ns.tasks else None,
               "algos": ns.algos.split(",") if ns.algos else None}
  try:
    sweep = load_sweep(ns.file, overrides)
  except ValueError as e:
    print(f"mqes-jax sweep: error: {e}", file=sys.stderr)
    return 2
  result = run_sweep(sweep, progress=not ns.no_progress, log=lambda m: print(m, file=sys.stderr),
                     checkpoint_every_s=ns.checkpoint_every)
  print(json.dumps({"out": result["out"], "cells": result["cells"]}))
  return 0
