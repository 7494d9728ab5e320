"""Reading run directories into cells: configs and metrics.csv per seed, cell labels from the
fields that differ, task labels (changed physics or protocol), diverged seeds and sort orders."""

from __future__ import annotations

import csv
import dataclasses
import json
import lzma
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from mqes_jax import paper_results
from mqes_jax.atomic_files import is_whole_row
from mqes_jax.field_names import PHYSICS_FIELDS, SCHEDULING_FIELDS

IGNORED_CONFIG_FIELDS = frozenset({"seed", "seeds", "epochs_per_chunk", "out", "out_dir",
                                   "q_bound_factor", "stop_diverged", *SCHEDULING_FIELDS})
"""Config fields that never distinguish cells: runs differing only in these are merged (seeds
pooled). The divergence settings change only which seeds are flagged diverged (each by its own
metrics.csv) and what a diverged one does after, never a seed that is kept."""


PROTOCOL_FIELDS = {"num_envs": 1}
"""Settings that change the paper's protocol (with its value): named in the task like the
physics."""
TASK_FIELDS = PHYSICS_FIELDS + tuple(PROTOCOL_FIELDS) + ("gym_version", "sparse_thresholds")

ALGO_ORDER = ("sac", "dsac", "oac", "doac", "mqes_g", "mqes_q")

DIVERGENCE_COLUMNS = ("nonfinite_updates", "nonfinite_transitions", "q_over_bound_updates")
"""metrics.csv columns counting an epoch's non-finite gradient steps and transitions, and its
gradient steps whose |Q| passed the reward-scale bound (the runner's ``DIVERGENCE_COUNTS``,
spelled here so that the report imports no JAX)."""

DIVERGED_RULE = ("diverged seeds (a non-finite loss, Q-value or transition, or a |Q| past the "
                 "reward-scale bound, in metrics.csv) are left out of mean, std, IQM, orderings "
                 "and curves, and listed")

@dataclasses.dataclass
class SeedData:
  env_steps: np.ndarray  # [epochs] env steps of every logged epoch
  eval_steps: np.ndarray  # [evals] env steps of epochs with a finite eval_return, ascending
  eval_returns: np.ndarray  # [evals]
  source: str
  diverged_epoch: int | None = None  # first epoch with a non-finite count (None: never diverged)

  @property
  def steps_reached(self) -> int:
    return int(self.env_steps.max()) if self.env_steps.size else 0


@dataclasses.dataclass
class Cell:
  task: str
  algo: str
  parts: tuple[tuple[str, str], ...]  # distinguishing (field, value) pairs
  budget: int
  expected_seeds: set
  seeds: dict = dataclasses.field(default_factory=dict)  # seed id -> SeedData
  sources: list = dataclasses.field(default_factory=list)
  notes: list = dataclasses.field(default_factory=list)

  @property
  def label(self) -> str:
    return " ".join([self.algo] + [v if k == "grid" else f"{k}={v}" for k, v in self.parts])

  @property
  def steps_range(self) -> tuple[int, int]:
    reached = [d.steps_reached for d in self.seeds.values()] or [0]
    return min(reached), max(reached)

  @property
  def missing_seeds(self) -> list:
    return sorted(self.expected_seeds - set(self.seeds))

  @property
  def complete(self) -> bool:
    return bool(self.seeds) and not self.missing_seeds and self.steps_range[0] >= self.budget


def _float(text) -> float:
  if text is None:
    return math.nan
  text = str(text).strip()
  if not text:
    return math.nan
  try:
    return float(text)
  except ValueError:
    return math.nan


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
  out = {}
  for k, v in d.items():
    key = f"{prefix}{k}"
    if isinstance(v, dict):
      out.update(_flatten(v, key + "."))
    elif isinstance(v, list):
      out[key] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
    else:
      out[key] = v
  return out


_MISSING = object()


def _value_text(v) -> str:
  if v is _MISSING:
    return "<missing>"
  if isinstance(v, float):
    return f"{v:g}"
  if isinstance(v, (tuple, list)):
    return ",".join(_value_text(x) for x in v)
  return str(v)


def _grid_value(text: str):
  """A grid or hyperparameter column's text as a number where it is one."""
  x = _float(text)
  if math.isnan(x):
    return text
  return int(x) if x.is_integer() and "." not in text and "e" not in text.lower() else x


def find_runs(root: str | os.PathLike, skip: Iterable[str | os.PathLike] = ()) -> list[Path]:
  """Directories under ``root`` (itself included) holding a run's config.json, sorted."""
  root = Path(root)
  skip = {Path(s).resolve() for s in skip}
  found = []
  for dirpath, dirnames, filenames in os.walk(root):
    here = Path(dirpath)
    if here.resolve() in skip:
      dirnames[:] = []
      continue
    dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
    if "config.json" in filenames:
      found.append(here)
  return sorted(found)


def _read_config(run: Path) -> dict | None:
  try:
    with open(run / "config.json") as f:
      config = json.load(f)
  except (OSError, json.JSONDecodeError):
    return None
  if (not isinstance(config, dict) or not isinstance(config.get("task"), str)
      or not isinstance(config.get("algo"), str)):
    return None  # e.g. a sweep's own config
  return config


METRICS_FILES = ("metrics.csv", "metrics.csv.xz")
"""A run's metrics as the runner writes them, or xz-compressed as results kept in git are."""


def _read_metrics(run: Path) -> tuple[list[str], list[dict]]:
  path = next((run / name for name in METRICS_FILES if (run / name).exists()), run / "metrics.csv")
  opener = lzma.open if path.suffix == ".xz" else open
  try:
    with opener(path, "rt", newline="") as f:
      reader = csv.DictReader(f)
      # a torn last line (a run killed mid-append) has fewer cells than the header: not a row
      rows = [r for r in reader if is_whole_row(r)]
      return list(reader.fieldnames or []), rows
  except OSError:
    return [], []


def _run_units(run: Path, config: dict) -> list[tuple[dict, dict[Any, SeedData], set, list]]:
  """One run directory's (flat config, {seed: SeedData}, expected seed ids, grid keys) per grid
  point.

  The runner writes a grid run as config.json with ``"grid": [{"exploration_ratio": 0.4}, ...]``
  and metrics.csv with one column per grid field; a ``grid`` column of labels (or of indices into
  the config's grid) is read too, as are config-field columns that vary by row. A grid point's
  fields always appear in its cell's label."""
  config = dict(config)
  grid_spec = config.get("grid")
  if grid_spec is not None and not isinstance(grid_spec, (str, int, float, bool)):
    config.pop("grid")  # a grid's specification, not one point's label
  else:
    grid_spec = None
  points = [p for p in grid_spec if isinstance(p, dict)] if isinstance(grid_spec, list) else []
  flat = _flatten(config)
  leaf_to_key: dict[str, list[str]] = {}
  for key in flat:
    leaf_to_key.setdefault(key.rsplit(".", 1)[-1], []).append(key)

  def key_of(name: str) -> str:
    keys = leaf_to_key.get(name.rsplit(".", 1)[-1], [])
    return name if name in flat else keys[0] if len(keys) == 1 else name

  first = int(config.get("seed", 0) or 0)
  expected = set(range(first, first + int(config.get("seeds", 1) or 1)))

  columns, rows = _read_metrics(run)
  if "grid" in columns:  # a column of labels names the points by itself
    group_cols = ["grid"]
  else:
    spec_names = []
    for p in points:
      spec_names += [k for k in p if k not in spec_names]
    group_cols = [c for c in spec_names if c in columns]
    for col in columns:
      if col in group_cols or col in ("seed", "epoch", "env_steps", "eval_return", "train_return"):
        continue
      if key_of(col) in flat and len({r.get(col) for r in rows}) > 1:
        group_cols.append(col)

  def apply_point(point: dict, values: dict) -> list[str]:
    forced = []
    for k, v in _flatten(values).items():
      key = key_of(k)
      point[key] = tuple(v) if isinstance(v, list) else v
      forced.append(key)
    return forced

  if not rows:  # config.json but no metrics yet: cells with no data, still reported
    units = []
    for values in points or [{}]:
      point = dict(flat)
      units.append((point, {}, expected, apply_point(point, values)))
    return units

  groups: dict[tuple, list[dict]] = {}
  for r in rows:
    groups.setdefault(tuple(r.get(c, "") for c in group_cols), []).append(r)
  units = []
  for values, group_rows in groups.items():
    point, forced = dict(flat), []
    for col, text in zip(group_cols, values):
      if col == "grid":
        g = _grid_value(text)
        if isinstance(grid_spec, list) and isinstance(g, int) and 0 <= g < len(grid_spec):
          element = grid_spec[g]
          if isinstance(element, dict):
            forced += apply_point(point, element)
            continue
          g = element
        point["grid"] = _value_text(g)
        forced.append("grid")
      else:
        point[key_of(col)] = _grid_value(text)
        forced.append(key_of(col))
    units.append((point, _seed_data(group_rows, run), expected, forced))
  return units


def _seed_data(rows: list[dict], run: Path) -> dict[Any, SeedData]:
  """A grid point's metrics rows as each seed's steps and evaluations (in step order)."""
  by_seed: dict[Any, list[dict]] = {}
  for r in rows:
    by_seed.setdefault(_grid_value(r.get("seed", "")), []).append(r)
  seeds = {}
  for s, srows in by_seed.items():
    steps = np.array([_float(r.get("env_steps")) for r in srows])
    evals = np.array([_float(r.get("eval_return")) for r in srows])
    steps = np.where(np.isfinite(steps), steps, 0).astype(np.int64)
    ok = np.isfinite(evals)
    order = np.argsort(steps[ok], kind="stable")
    seeds[s] = SeedData(env_steps=steps, eval_steps=steps[ok][order],
                        eval_returns=evals[ok][order], source=str(run),
                        diverged_epoch=_diverged_epoch(srows))
  return seeds


def _diverged_epoch(rows: list[dict]) -> int | None:
  """The first epoch whose row counts a non-finite update or transition (None: none does)."""
  epochs = [int(_float(r.get("epoch"))) for r in rows
            if any(_float(r.get(c)) > 0 for c in DIVERGENCE_COLUMNS)
            and math.isfinite(_float(r.get("epoch")))]
  return min(epochs) if epochs else None


def load_cells(root: str | os.PathLike, skip: Iterable[str | os.PathLike] = (),
               ignore_fields: Iterable[str] = IGNORED_CONFIG_FIELDS) -> list[Cell]:
  """All cells under ``root``: runs grouped by (task, algo), labelled by the config fields (or
  grid points) that differ between them; runs differing only in ``ignore_fields`` are merged."""
  ignore = set(ignore_fields)
  units = []  # (run, flat config, seeds, expected, grid keys)
  for run in find_runs(root, skip):
    config = _read_config(run)
    if config is None:
      continue
    for flat, seeds, expected, forced in _run_units(run, config):
      units.append((run, flat, seeds, expected, forced))

  by_pair: dict[tuple[str, str], list] = {}
  for u in units:
    by_pair.setdefault((_task_of(u[1]), u[1]["algo"]), []).append(u)

  cells: dict[tuple, Cell] = {}
  for (task, algo), group in by_pair.items():
    keys = list(dict.fromkeys(k for u in group for k in list(u[1]) + u[4]
                              if k not in ("task", "algo") + TASK_FIELDS))
    forced_any = {k for u in group for k in u[4]}
    label_keys = [k for k in keys if k in forced_any or (
        k not in ignore and len({_value_text(u[1].get(k, _MISSING)) for u in group}) > 1)]
    if "grid" in label_keys:
      label_keys.remove("grid")
      label_keys.insert(0, "grid")
    leaves = [k.rsplit(".", 1)[-1] for k in label_keys]
    names = [leaf if leaves.count(leaf) == 1 else k for k, leaf in zip(label_keys, leaves)]
    for run, flat, seeds, expected, forced in group:
      parts = tuple((name, _value_text(flat[k])) for name, k in zip(names, label_keys)
                    if k in flat and not (k == "grid" and flat[k] in (None, "")))
      budget = int(_float(flat.get("steps")) if flat.get("steps") is not None else 0)
      key = (task, algo, parts, budget)
      cell = cells.get(key)
      if cell is None:
        cell = cells[key] = Cell(task=task, algo=algo, parts=parts, budget=budget,
                                 expected_seeds=set())
      cell.expected_seeds |= expected
      if str(run) not in cell.sources:
        cell.sources.append(str(run))
      for s, data in seeds.items():
        old = cell.seeds.get(s)
        if old is not None:
          keep = data if data.steps_reached > old.steps_reached else old
          cell.notes.append(f"seed {s} found in both {old.source} and {data.source}; "
                            f"kept {keep.source}")
          data = keep
        cell.seeds[s] = data
  return sorted(cells.values(), key=_cell_sort_key)


def _task_of(flat: dict) -> str:
  """The task a run reports under: its task name, plus the physics and protocol settings it
  changed, e.g. ``"hopper [physics_ls_iterations=4]"`` or ``"hopper [num_envs=4]"`` (compared with
  the paper's hopper row, named so in every table)."""
  changed = []
  if flat["task"].startswith("gym_"):  # Gymnasium's tasks run on two backends, never pooled
    changed.append(f"physics={_value_text(flat.get('physics') or 'mujoco')}")
    changed.append(f"gym_version={_value_text(flat.get('gym_version') or 'v5')}")
    if flat["task"].startswith("gym_sparse_"):
      # runs made before the setting existed used the calibrated thresholds
      kind = flat.get("sparse_thresholds", "calibrated")
      changed.append(f"sparse_thresholds={_value_text(kind if kind not in (None, '', 'None') else 'paper')}")
  changed += [f"{k}={_value_text(flat[k])}" for k in PHYSICS_FIELDS
              if flat.get(k) not in (None, "", "None")]
  changed += [f"{k}={_value_text(flat[k])}" for k, paper in PROTOCOL_FIELDS.items()
              if flat.get(k) not in (None, "", "None")
              and _value_text(flat[k]) != _value_text(paper)]
  return flat["task"] + (f" [{', '.join(changed)}]" if changed else "")


def _algo_rank(algo: str) -> tuple:
  return (ALGO_ORDER.index(algo), "") if algo in ALGO_ORDER else (len(ALGO_ORDER), algo)


def _part_key(v: str) -> tuple:
  x = _float(v)
  return (0, x, "") if not math.isnan(x) else (1, 0.0, v)


def _cell_sort_key(c: Cell) -> tuple:
  return (_task_rank(c.task), _algo_rank(c.algo), tuple((k,) + _part_key(v) for k, v in c.parts),
          c.budget)


def _task_rank(task: str) -> tuple:
  tasks, base = paper_results.PAPER_TASKS, paper_results.base_task(task)
  return (tasks.index(base), task) if base in tasks else (len(tasks), task)

