"""``mqes-jax report RUN_DIR``: learning curves and results tables of one run or a whole sweep.

Finds every run directory under RUN_DIR (a ``config.json`` with task and algo, normally beside a
``metrics.csv``, at any depth), groups runs into cells by (task, algorithm, and whatever else
differs between their configs), and writes, into ``RUN_DIR/report`` by default:

* ``<task>.png``: eval return against env steps, one line per cell (mean over seeds, +-1 std band);
* ``results.md`` / ``results.csv``: one row per task, one column group per cell: mean +- std over
  seeds of each seed's score at the budget (as the paper's Table 3), the interquartile mean with
  a stratified-bootstrap 95% interval (Agarwal et al. 2021), seeds and steps reached, and, for the
  paper's tasks and algorithms, the paper's Table 3 value beside ours, labelled "paper (gym v2)";
* ``cells.csv`` (one row per task x cell) and ``scores.csv`` (one row per seed): the same numbers
  in long form.
* ``orderings.csv`` and a section of ``results.md``: for each of the paper's orderings
  (MQES_G >= DSAC, MQES_Q >= DSAC, DSAC >= SAC) per task, whether our seeds support it, contradict
  it, or cannot tell (95% bootstrap interval of the difference of means).

A seed's score is the mean eval_return over its last K evaluations (``--last-epochs``). A cell
whose seeds have not all reached the configured budget, or that has fewer seeds than configured,
is marked incomplete everywhere it appears.

Diverged seeds (``DIVERGED_RULE``): a seed whose metrics.csv rows count a non-finite loss, Q-value
or transition (the runner's ``nonfinite_*`` columns) is left out of its cell's mean, std, IQM,
orderings and learning curve, and listed, with the first epoch it diverged, wherever the cell
appears: marked in results.md (and its "Diverged seeds" section), a ``diverged`` column of
scores.csv, ``diverged_seeds`` in cells.csv and the cell's status. Its evaluations after the
divergence are NaN (missing), so a score from the ones before would look like a result.

Pure NumPy + matplotlib (Agg); importing this module imports neither JAX nor matplotlib.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import sys
import zlib
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mqes_jax import paper_results
from mqes_jax.atomic_files import atomic_path, atomic_write_text
from mqes_jax.field_names import PHYSICS_FIELDS

HELP = "learning curves (PNG) and results tables (mean +- std, IQM + bootstrap CI, paper's Table 3) of a run or sweep"

DEFAULT_LAST_EPOCHS = 10
DEFAULT_BOOTSTRAP = 2000
DEFAULT_SEED = 0
IQM_METHODS = ("trim", "fractional")

IGNORED_CONFIG_FIELDS = frozenset({"seed", "seeds", "epochs_per_chunk", "overlap_evaluation", "out", "out_dir"})
"""Config fields that never distinguish cells: runs differing only in these are merged (seeds pooled)."""



PROTOCOL_FIELDS = {"num_envs": 1}
"""Settings that change the paper's protocol (with its value): named in the task like the physics."""
TASK_FIELDS = PHYSICS_FIELDS + tuple(PROTOCOL_FIELDS)

ALGO_ORDER = ("sac", "dsac", "oac", "doac", "mqes_g", "mqes_q")


# ------------------------------------------------------------------------------------------------
# Statistics
# ------------------------------------------------------------------------------------------------


def iqm(x, axis: int = -1, method: str = "trim") -> np.ndarray:
  """Interquartile mean along ``axis``.

  ``method="trim"``: drop floor(n/4) scores at each end and average the rest; this is
  ``scipy.stats.trim_mean(x, 0.25)``, which rliable (Agarwal et al. 2021) uses.
  ``method="fractional"``: the mean of the empirical distribution restricted to its quantile
  range [0.25, 0.75], boundary scores weighted by the fraction of their mass inside it.
  Both agree when n is a multiple of 4 (e.g. IQM([1..8]) = mean(3, 4, 5, 6) = 4.5); for n = 5
  "trim" averages the middle 3 scores, "fractional" weights them 0.3, 0.4, 0.3.
  """
  x = np.sort(np.asarray(x, dtype=np.float64), axis=axis)
  x = np.moveaxis(x, axis, -1)
  n = x.shape[-1]
  if n == 0:
    return np.full(x.shape[:-1], np.nan)
  if method == "trim":
    k = n // 4
    return x[..., k:n - k].mean(axis=-1)
  if method == "fractional":
    i = np.arange(n)
    # overlap of sample i's mass [i/n, (i+1)/n] with [1/4, 3/4], in units of 1/(4n), exact in integers
    overlap = np.clip(np.minimum(4 * (i + 1), 3 * n) - np.maximum(4 * i, n), 0, None)
    weights = overlap / (2.0 * n)  # the overlaps sum to 2n
    return x @ weights
  raise ValueError(f"iqm method must be one of {IQM_METHODS}, got {method!r}")


def _as_rng(rng) -> np.random.Generator:
  return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def stratified_bootstrap(strata: Sequence[Sequence[float]], statistic: Callable[..., np.ndarray] = iqm,
                         reps: int = DEFAULT_BOOTSTRAP, rng=DEFAULT_SEED) -> np.ndarray:
  """``reps`` bootstrap replicates of ``statistic`` of the pooled scores, each stratum (a task,
  or a cell's seeds) resampled with replacement at its own size. ``statistic(x, axis=-1)`` maps
  ``[reps, n]`` to ``[reps]``. Returns the replicates, shape ``[reps]``."""
  rng = _as_rng(rng)
  strata = [np.asarray(s, dtype=np.float64).ravel() for s in strata]
  strata = [s for s in strata if s.size]
  if not strata or reps < 1:
    return np.full(max(reps, 0), np.nan)
  samples = [s[rng.integers(0, s.size, size=(reps, s.size))] for s in strata]
  return np.asarray(statistic(np.concatenate(samples, axis=1), axis=-1), dtype=np.float64)


def bootstrap_ci(strata: Sequence[Sequence[float]], statistic: Callable[..., np.ndarray] = iqm,
                 reps: int = DEFAULT_BOOTSTRAP, rng=DEFAULT_SEED,
                 confidence: float = 0.95) -> tuple[float, float, float]:
  """(point estimate, low, high): ``statistic`` of the pooled scores and the percentile interval
  of its stratified bootstrap distribution (Agarwal et al. 2021). NaNs if there are no scores."""
  pooled = np.concatenate([np.asarray(s, dtype=np.float64).ravel() for s in strata]) if strata else np.zeros(0)
  if pooled.size == 0:
    return (math.nan, math.nan, math.nan)
  point = float(statistic(pooled, axis=-1))
  if reps < 1:
    return (point, math.nan, math.nan)
  boots = stratified_bootstrap(strata, statistic, reps, rng)
  tail = 100.0 * (1.0 - confidence) / 2.0
  lo, hi = np.percentile(boots, [tail, 100.0 - tail])
  return (point, float(lo), float(hi))


def iqm_ci(scores: Sequence[float] | Sequence[Sequence[float]], reps: int = DEFAULT_BOOTSTRAP, rng=DEFAULT_SEED,
           method: str = "trim", confidence: float = 0.95) -> tuple[float, float, float]:
  """(IQM, low, high) with a stratified-bootstrap percentile interval. ``scores`` is one array
  (one stratum, e.g. a cell's seeds) or a list of arrays (one per task)."""
  scores = list(scores)
  strata = scores if scores and np.ndim(scores[0]) >= 1 else [scores]
  return bootstrap_ci(strata, lambda x, axis=-1: iqm(x, axis=axis, method=method), reps, rng, confidence)


# The paper's claims (Sec. 5, Table 3): MQES >= DSAC >= SAC on each task.
PAPER_ORDERINGS = (("mqes_g", "dsac"), ("mqes_q", "dsac"), ("dsac", "sac"))


def difference_ci(a: Sequence[float], b: Sequence[float], reps: int = DEFAULT_BOOTSTRAP, rng=DEFAULT_SEED,
                  confidence: float = 0.95) -> tuple[float, float, float]:
  """(mean(a) - mean(b), low, high): percentile interval of the difference of means, each group's
  seeds resampled with replacement on their own (independent runs)."""
  a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
  if a.size == 0 or b.size == 0:
    return (math.nan, math.nan, math.nan)
  rng = _as_rng(rng)
  boots = (a[rng.integers(0, a.size, (reps, a.size))].mean(-1) - b[rng.integers(0, b.size, (reps, b.size))].mean(-1))
  tail = 100.0 * (1.0 - confidence) / 2.0
  lo, hi = np.percentile(boots, [tail, 100.0 - tail])
  return (float(a.mean() - b.mean()), float(lo), float(hi))


def ordering_verdict(lo: float, hi: float) -> str:
  """A claim "A >= B" against the 95% interval of mean(A) - mean(B)."""
  if not (math.isfinite(lo) and math.isfinite(hi)):
    return "cannot tell"
  if lo > 0:
    return "supports"
  if hi < 0:
    return "contradicts"
  return "cannot tell"


def orderings(results: list[dict], reps: int = DEFAULT_BOOTSTRAP, seed: int = DEFAULT_SEED) -> list[dict]:
  """The paper's orderings per task, judged on cells labelled by the bare algorithm name.

  "supports": the interval of mean(A) - mean(B) lies above 0 (A better); "contradicts": below 0;
  "cannot tell": it covers 0 at this number of seeds. Incomplete cells are not judged; diverged
  seeds are left out (``DIVERGED_RULE``).
  """
  by_key = {(r["task"], r["label"]): r for r in results}
  rows = []
  for task in sorted({r["task"] for r in results}, key=_task_rank):
    for better, worse in PAPER_ORDERINGS:
      ra, rb = by_key.get((task, better)), by_key.get((task, worse))
      if ra is None or rb is None:
        continue
      row = {"task": task, "claim": f"{better} >= {worse}", "seeds": f"{ra['seeds']} vs {rb['seeds']}"}
      if not (ra["complete"] and rb["complete"]):
        rows.append(row | {"difference": math.nan, "lo": math.nan, "hi": math.nan,
                           "verdict": "not judged (incomplete cell)"})
        continue
      rng = np.random.default_rng([seed, zlib.crc32(f"{task}|{better}|{worse}".encode())])
      kept = lambda r: [v for s, (v, _) in r["scores"].items() if s not in r["diverged"]]
      d, lo, hi = difference_ci(kept(ra), kept(rb), reps, rng)
      rows.append(row | {"difference": d, "lo": lo, "hi": hi, "verdict": ordering_verdict(lo, hi)})
  return rows


def sample_std(x) -> float:
  """Standard deviation over seeds with ddof=1 (NaN for fewer than 2 seeds)."""
  x = np.asarray(x, dtype=np.float64)
  return float(np.std(x, ddof=1)) if x.size >= 2 else math.nan


# ------------------------------------------------------------------------------------------------
# Loading runs
# ------------------------------------------------------------------------------------------------


DIVERGENCE_COLUMNS = ("nonfinite_updates", "nonfinite_transitions")
"""metrics.csv columns counting an epoch's non-finite gradient steps and transitions (the runner's
``NONFINITE_COUNTS``, spelled here so that the report imports no JAX)."""

DIVERGED_RULE = ("diverged seeds (a non-finite loss, Q-value or transition in metrics.csv) are "
                 "left out of mean, std, IQM, orderings and curves, and listed")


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
  if not isinstance(config, dict) or not isinstance(config.get("task"), str) or not isinstance(config.get("algo"), str):
    return None  # e.g. a sweep's own config
  return config


def _read_metrics(path: Path) -> tuple[list[str], list[dict]]:
  try:
    with open(path, newline="") as f:
      reader = csv.DictReader(f)
      rows = list(reader)
      return list(reader.fieldnames or []), rows
  except OSError:
    return [], []


def _run_units(run: Path, config: dict) -> list[tuple[dict, dict[Any, SeedData], set, list]]:
  """One run directory's (flat config, {seed: SeedData}, expected seed ids, grid keys) per grid point.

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

  columns, rows = _read_metrics(run / "metrics.csv")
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
    by_seed: dict[Any, list[dict]] = {}
    for r in group_rows:
      by_seed.setdefault(_grid_value(r.get("seed", "")), []).append(r)
    seeds = {}
    for s, srows in by_seed.items():
      steps = np.array([_float(r.get("env_steps")) for r in srows])
      evals = np.array([_float(r.get("eval_return")) for r in srows])
      steps = np.where(np.isfinite(steps), steps, 0).astype(np.int64)
      ok = np.isfinite(evals)
      order = np.argsort(steps[ok], kind="stable")
      seeds[s] = SeedData(env_steps=steps, eval_steps=steps[ok][order], eval_returns=evals[ok][order],
                          source=str(run), diverged_epoch=_diverged_epoch(srows))
    units.append((point, seeds, expected, forced))
  return units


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
        cell = cells[key] = Cell(task=task, algo=algo, parts=parts, budget=budget, expected_seeds=set())
      cell.expected_seeds |= expected
      if str(run) not in cell.sources:
        cell.sources.append(str(run))
      for s, data in seeds.items():
        old = cell.seeds.get(s)
        if old is not None:
          keep = data if data.steps_reached > old.steps_reached else old
          cell.notes.append(f"seed {s} found in both {old.source} and {data.source}; kept {keep.source}")
          data = keep
        cell.seeds[s] = data
  return sorted(cells.values(), key=_cell_sort_key)


def _task_of(flat: dict) -> str:
  """The task a run reports under: its task name, plus the physics and protocol settings it changed,
  e.g. ``"hopper [physics_ls_iterations=4]"`` or ``"hopper [num_envs=4]"`` (compared with the paper's
  hopper row, named so in every table)."""
  changed = []
  if flat["task"].startswith("gym_"):  # Gymnasium's tasks run on two backends, never pooled
    changed.append(f"physics={_value_text(flat.get('physics') or 'mujoco')}")
    if flat.get("gym_model") not in (None, "", "None", "v5"):
      changed.append(f"gym_model={_value_text(flat['gym_model'])}")
  changed += [f"{k}={_value_text(flat[k])}" for k in PHYSICS_FIELDS if flat.get(k) not in (None, "", "None")]
  changed += [f"{k}={_value_text(flat[k])}" for k, paper in PROTOCOL_FIELDS.items()
              if flat.get(k) not in (None, "", "None") and _value_text(flat[k]) != _value_text(paper)]
  return flat["task"] + (f" [{', '.join(changed)}]" if changed else "")


def _algo_rank(algo: str) -> tuple:
  return (ALGO_ORDER.index(algo), "") if algo in ALGO_ORDER else (len(ALGO_ORDER), algo)


def _part_key(v: str) -> tuple:
  x = _float(v)
  return (0, x, "") if not math.isnan(x) else (1, 0.0, v)


def _cell_sort_key(c: Cell) -> tuple:
  return (_task_rank(c.task), _algo_rank(c.algo), tuple((k,) + _part_key(v) for k, v in c.parts), c.budget)


def _task_rank(task: str) -> tuple:
  tasks, base = paper_results.PAPER_TASKS, paper_results.base_task(task)
  return (tasks.index(base), task) if base in tasks else (len(tasks), task)


# ------------------------------------------------------------------------------------------------
# Per-cell results
# ------------------------------------------------------------------------------------------------


def seed_score(data: SeedData, last_epochs: int) -> tuple[float, int]:
  """(mean eval_return over the seed's last ``last_epochs`` evaluations, evaluations used)."""
  if data.eval_returns.size == 0:
    return math.nan, 0
  tail = data.eval_returns[-max(1, last_epochs):]
  return float(np.mean(tail)), int(tail.size)


def _cell_rng(seed: int, cell: Cell) -> np.random.Generator:
  """A generator for this cell alone: reproducible, and independent of which other cells exist."""
  return np.random.default_rng([seed, zlib.crc32(cell.task.encode()), zlib.crc32(cell.label.encode()), cell.budget])


def cell_results(cell: Cell, last_epochs: int = DEFAULT_LAST_EPOCHS, bootstrap: int = DEFAULT_BOOTSTRAP,
                 seed: int = DEFAULT_SEED, iqm_method: str = "trim") -> dict[str, Any]:
  seed_ids = sorted(cell.seeds, key=lambda s: (str(type(s)), s))
  scored = {s: seed_score(cell.seeds[s], last_epochs) for s in seed_ids}
  diverged = {s: cell.seeds[s].diverged_epoch for s in seed_ids
              if cell.seeds[s].diverged_epoch is not None}
  scores = np.array([scored[s][0] for s in seed_ids
                     if np.isfinite(scored[s][0]) and s not in diverged])
  lo_steps, hi_steps = cell.steps_range
  point, ci_lo, ci_hi = iqm_ci(scores, reps=bootstrap, rng=_cell_rng(seed, cell), method=iqm_method)
  paper = paper_results.paper_value(cell.task, cell.algo)
  status = "complete" if cell.complete else "incomplete"
  why = []
  if not cell.seeds:
    why.append("no metrics yet")
  elif lo_steps < cell.budget:
    why.append(f"steps {_steps_text(lo_steps)} of {_steps_text(cell.budget)}")
  if cell.missing_seeds and cell.seeds:
    why.append(f"{len(cell.seeds)} of {len(cell.expected_seeds | set(cell.seeds))} seeds")
  unscored = [s for s in seed_ids if not np.isfinite(scored[s][0]) and s not in diverged]
  if unscored:
    why.append(f"{len(unscored)} seed(s) without an evaluation")
  if diverged:
    why.append(f"{len(diverged)} diverged seed(s) left out: {diverged_text(diverged)}")
  return {
      "task": cell.task,
      "algo": cell.algo,
      "label": cell.label,
      "parts": dict(cell.parts),
      "seeds": int(scores.size),
      "seeds_expected": len(cell.expected_seeds | set(cell.seeds)),
      "seeds_diverged": len(diverged),
      "seed_ids": seed_ids,
      "steps_min": lo_steps,
      "steps_max": hi_steps,
      "budget": cell.budget,
      "complete": cell.complete,
      "status": status if not why else f"{status}: " + "; ".join(why),
      "mean": float(np.mean(scores)) if scores.size else math.nan,
      "std": sample_std(scores),
      "iqm": point,
      "iqm_lo": ci_lo,
      "iqm_hi": ci_hi,
      "scores": {s: scored[s] for s in seed_ids},
      "diverged": diverged,
      "paper_mean": paper[0] if paper else math.nan,
      "paper_std": paper[1] if paper else math.nan,
      "paper_budget": paper_results.paper_budget(cell.task) if paper else None,
      "sources": list(cell.sources),
      "notes": list(cell.notes),
  }


# ------------------------------------------------------------------------------------------------
# Formatting
# ------------------------------------------------------------------------------------------------


def diverged_text(diverged: dict) -> str:
  """{3: 12, 4: 20} -> "seed 3 (epoch 12), seed 4 (epoch 20)"."""
  return ", ".join(f"seed {s} (epoch {e})" for s, e in diverged.items())


def _num(x: float, like: float | None = None) -> str:
  """1 decimal, as the paper's Table 3; 3 significant digits for small values. ``like``: format as
  that number would be (so that a std or an interval reads at its mean's precision)."""
  if x is None or not np.isfinite(x):
    return "n/a"
  ref = x if like is None or not np.isfinite(like) else like
  return f"{x:.1f}" if abs(ref) >= 1 or ref == 0 else f"{x:.3g}"


def _steps_text(s: int | None) -> str:
  if s is None:
    return "n/a"
  s = int(s)
  if s >= 1000:
    return f"{s // 1000}k" if s % 1000 == 0 else f"{s / 1000:.1f}k"
  return str(s)


def mean_std_text(mean: float, std: float) -> str:
  if not np.isfinite(mean):
    return "n/a"
  return f"{_num(mean)} ± {_num(std, like=mean)}"


def iqm_text(point: float, lo: float, hi: float) -> str:
  if not np.isfinite(point):
    return "n/a"
  return f"{_num(point)} [{_num(lo, like=point)}, {_num(hi, like=point)}]"


INCOMPLETE_MARK = "†"
DIVERGED_MARK = "‡"


def _csv_value(v) -> Any:
  if isinstance(v, float) and not np.isfinite(v):
    return ""
  if isinstance(v, bool):
    return int(v)
  return v


def _write_csv(path: Path, columns: list[str], rows: list[dict]) -> None:
  out = io.StringIO()
  writer = csv.DictWriter(out, fieldnames=columns, lineterminator="\n", extrasaction="ignore")
  writer.writeheader()
  for r in rows:
    writer.writerow({k: _csv_value(r.get(k, "")) for k in columns})
  atomic_write_text(path, out.getvalue())


WIDE_FIELDS = ("mean", "std", "iqm", "iqm_lo", "iqm_hi", "seeds", "seeds_expected",
               "seeds_diverged", "steps_min", "steps_max", "budget", "complete", "status")


def _column_groups(results: list[dict]) -> list[tuple[str, list[str]]]:
  """[(algo, [cell labels in order])], algorithms in the paper's order."""
  groups: dict[str, list[str]] = {}
  for r in results:
    labels = groups.setdefault(r["algo"], [])
    if r["label"] not in labels:
      labels.append(r["label"])
  return [(a, groups[a]) for a in sorted(groups, key=_algo_rank)]


def _has_paper(algo: str, tasks: Iterable[str]) -> bool:
  return any(paper_results.paper_value(t, algo) is not None for t in tasks)


def _wide_table(tasks: list[str], groups, by_key: dict) -> tuple[list[str], list[dict]]:
  """results.csv's columns and rows: one row per task, one column group per cell (+ the paper's
  value per algorithm)."""
  paper_label = paper_results.LABEL
  columns = ["task", "paper_task", "paper_budget"]
  for algo, labels in groups:
    for label in labels:
      columns += [f"{label}:{f}" for f in WIDE_FIELDS]
    if _has_paper(algo, tasks):
      columns += [f"{algo}:{paper_label}:mean", f"{algo}:{paper_label}:std"]
  rows = []
  for task in tasks:
    row = {"task": task, "paper_task": paper_results.paper_task_name(task) or "",
           "paper_budget": paper_results.paper_budget(task) or ""}
    for algo, labels in groups:
      for label in labels:
        r = by_key.get((task, label))
        if r is not None:
          row.update({f"{label}:{f}": r[f] for f in WIDE_FIELDS})
      p = paper_results.paper_value(task, algo)
      if p is not None:
        row[f"{algo}:{paper_label}:mean"], row[f"{algo}:{paper_label}:std"] = p
    rows.append(row)
  return columns, rows


def write_tables(results: list[dict], out: Path, last_epochs: int, bootstrap: int, seed: int,
                 iqm_method: str) -> dict[str, Path]:
  tasks = sorted({r["task"] for r in results}, key=_task_rank)
  groups = _column_groups(results)
  by_key = {(r["task"], r["label"]): r for r in results}
  paper_label = paper_results.LABEL

  columns, rows = _wide_table(tasks, groups, by_key)
  paths = {"results_csv": out / "results.csv"}
  _write_csv(paths["results_csv"], columns, rows)

  # --- cells.csv / scores.csv: long form
  cell_cols = ["task", "algo", "label", "seeds", "seeds_expected", "seed_ids", "diverged_seeds",
               "steps_min", "steps_max", "budget", "complete", "status", "mean", "std", "iqm",
               "iqm_lo", "iqm_hi", "paper_mean", "paper_std", "paper_budget", "sources"]
  paths["cells_csv"] = out / "cells.csv"
  _write_csv(paths["cells_csv"], cell_cols,
             [r | {"seed_ids": " ".join(map(str, r["seed_ids"])), "sources": " ".join(r["sources"]),
                   "diverged_seeds": " ".join(map(str, r["diverged"])),
                   "paper_budget": r["paper_budget"] or ""} for r in results])
  score_rows = []
  for r in results:
    for s, (score, used) in r["scores"].items():
      score_rows.append({"task": r["task"], "label": r["label"], "seed": s, "score": score,
                         "evals_used": used, "diverged": r["diverged"].get(s, "")})
  paths["scores_csv"] = out / "scores.csv"
  _write_csv(paths["scores_csv"], ["task", "label", "seed", "score", "evals_used", "diverged"],
             score_rows)

  # --- results.md
  header = ["task", "paper budget"]
  for algo, labels in groups:
    for label in labels:
      header += [f"{label} mean ± std", f"{label} IQM [95% CI]", f"{label} seeds, steps"]
    if _has_paper(algo, tasks):
      header.append(f"{algo} {paper_label}")
  lines = ["# Results at the budget", "",
           "| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
  for task in tasks:
    cells = [task, _steps_text(paper_results.paper_budget(task)) if paper_results.paper_budget(task) else "—"]
    for algo, labels in groups:
      for label in labels:
        r = by_key.get((task, label))
        if r is None:
          cells += ["—", "—", "—"]
          continue
        mark = "" if r["complete"] else f" {INCOMPLETE_MARK}"
        mark += f" {DIVERGED_MARK}" if r["diverged"] else ""
        lo, hi = r["steps_min"], r["steps_max"]
        steps = _steps_text(lo) if lo == hi else f"{_steps_text(lo)}–{_steps_text(hi)}"
        where = f"{r['seeds']}/{r['seeds_expected']} seeds, {steps} of {_steps_text(r['budget'])}"
        if r["diverged"]:
          where += f" ({len(r['diverged'])} diverged, left out)"
        if not r["complete"]:
          where += " (incomplete)"
        cells += [mean_std_text(r["mean"], r["std"]) + mark, iqm_text(r["iqm"], r["iqm_lo"], r["iqm_hi"]) + mark,
                  where]
      if _has_paper(algo, tasks):
        p = paper_results.paper_value(task, algo)
        cells.append(mean_std_text(*p) if p else "—")
    lines.append("| " + " | ".join(cells) + " |")
  iqm_desc = ("scipy.stats.trim_mean(scores, 0.25), as in rliable: floor(n/4) scores dropped at each end"
              if iqm_method == "trim" else
              "mean over the quantile range [0.25, 0.75], boundary scores fractionally weighted")
  lines += [
      "",
      (f"Score of a seed: the mean eval_return (undiscounted return of deterministic evaluation episodes) over "
      f"its last {last_epochs} evaluations, i.e. at the budget (or at the last step reached, for incomplete "
      f"cells). mean ± std: over seeds, sample std (ddof=1). IQM: interquartile mean over seeds ({iqm_desc}), "
      f"with a 95% percentile interval from a stratified bootstrap ({bootstrap} resamples of the seeds with "
      f"replacement, seed {seed}). \"seeds, steps\": seeds scored / configured, env steps per seed reached of "
      f"the configured budget."),
      (f"{INCOMPLETE_MARK} incomplete: fewer steps than the configured budget or fewer seeds than configured; "
       f"these are not final results."),
      f"{DIVERGED_MARK} diverged seeds: {DIVERGED_RULE} (under \"Diverged seeds\").",
      (f"{paper_label}: {paper_results.SOURCE}; the paper's tasks differ from these Brax MJX tasks "
       f"(observations, dynamics), so absolute values compare only loosely."),
  ]
  order = orderings(results, bootstrap, seed)
  if order:
    lines += ["", "## The paper's orderings", "",
              "| task | claim | seeds | mean difference [95% CI] | our runs |", "| --- | --- | --- | --- | --- |"]
    for o in order:
      diff = "—" if not math.isfinite(o["difference"]) else iqm_text(o["difference"], o["lo"], o["hi"])
      lines.append(f"| {o['task']} | {o['claim']} | {o['seeds']} | {diff} | {o['verdict']} |")
    lines += ["", ("Claim \"A >= B\" (paper, Table 3) against the 95% percentile interval of mean(A) - mean(B) "
                   f"over seeds' scores ({bootstrap} bootstrap resamples, each algorithm's seeds resampled on their "
                   "own): supports = interval above 0, contradicts = below 0, cannot tell = it covers 0.")]
  paths["orderings_csv"] = out / "orderings.csv"
  _write_csv(paths["orderings_csv"], ["task", "claim", "seeds", "difference", "lo", "hi", "verdict"], order)
  incomplete = [r for r in results if not r["complete"]]
  if incomplete:
    lines += ["", "## Incomplete cells", ""]
    lines += [f"- {r['task']} / {r['label']}: {r['status']}" for r in incomplete]
  diverged = [r for r in results if r["diverged"]]
  if diverged:
    lines += ["", "## Diverged seeds", "", f"Rule: {DIVERGED_RULE}.", ""]
    lines += [f"- {r['task']} / {r['label']}: {diverged_text(r['diverged'])}" for r in diverged]
  notes = [(r, n) for r in results for n in r["notes"]]
  if notes:
    lines += ["", "## Notes", ""] + [f"- {r['task']} / {r['label']}: {n}" for r, n in notes]
  paths["results_md"] = out / "results.md"
  atomic_write_text(paths["results_md"], "\n".join(lines) + "\n")
  return paths


# ------------------------------------------------------------------------------------------------
# Learning curves
# ------------------------------------------------------------------------------------------------


def curve(cell: Cell) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """(env steps, mean, std, seeds counted) of the eval return over the cell's seeds (diverged ones
  left out), at every env step where any seed has an evaluation (std with ddof=1; 0 where one seed
  has a value)."""
  seeds = [d for d in cell.seeds.values() if d.eval_steps.size and d.diverged_epoch is None]
  if not seeds:
    z = np.zeros(0)
    return z, z, z, z
  steps = np.unique(np.concatenate([d.eval_steps for d in seeds]))
  table = np.full((len(seeds), steps.size), np.nan)
  for i, d in enumerate(seeds):
    # last evaluation logged at each step (duplicates would be a rerun's rows)
    idx = np.searchsorted(steps, d.eval_steps)
    table[i, idx] = d.eval_returns
  count = np.isfinite(table).sum(axis=0)
  mean = np.nansum(table, axis=0) / count
  dev = np.where(np.isfinite(table), table - mean, 0.0)
  var = np.where(count > 1, (dev**2).sum(axis=0) / np.maximum(count - 1, 1), 0.0)
  return steps, mean, np.sqrt(var), count


def plot_task(task: str, cells: list[Cell], results: dict[str, dict], path: Path) -> Path:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from matplotlib.lines import Line2D
  from matplotlib.ticker import FuncFormatter

  fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=120)
  # the paper's points only where they fall inside our runs' range (no rescaling for short runs)
  paper_x = paper_results.paper_budget(task)
  x_max = max([c.budget for c in cells] + [c.steps_range[1] for c in cells])
  show_paper = paper_x is not None and paper_x <= 1.05 * x_max
  colors = plt.get_cmap("tab10" if len(cells) <= 10 else "tab20")
  paper_drawn = set()
  for i, cell in enumerate(cells):
    color = colors(i % colors.N)
    steps, mean, std, _ = curve(cell)
    diverged = sum(d.diverged_epoch is not None for d in cell.seeds.values())
    left_out = f", {diverged} diverged left out" if diverged else ""
    label = f"{cell.label} (n={len(cell.seeds) - diverged}{left_out})"
    if not cell.complete:
      label += f" {INCOMPLETE_MARK} {results[cell.label]['status']}"
    if steps.size:
      ax.plot(steps, mean, color=color, lw=1.4, label=label)
      ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2, lw=0)
    else:
      ax.plot([], [], color=color, label=label + " (no evaluations)")
    p = paper_results.paper_value(task, cell.algo)
    if show_paper and p is not None and cell.algo not in paper_drawn:
      paper_drawn.add(cell.algo)
      # nudged apart so that the algorithms' points do not hide each other
      ax.errorbar([paper_x * (1 + 0.006 * len(paper_drawn))], [p[0]], yerr=[p[1]], color=color, marker="x",
                  ms=7, capsize=3, lw=1, zorder=5)
  handles, labels = ax.get_legend_handles_labels()
  if paper_drawn:
    handles.append(Line2D([], [], color="0.4", marker="x", ls="none"))
    labels.append(f"{paper_results.LABEL}, Table 3 at its budget")
  ax.legend(handles, labels, fontsize=8, loc="best")
  counts = sorted({len(c.seeds) for c in cells if c.seeds}) or [0]
  n_text = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}–{counts[-1]}"
  name = paper_results.paper_task_name(task)
  ax.set_title(f"{task}{f' (paper: {name})' if name else ''}: mean ± 1 std over {n_text} seed(s)")
  ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: _steps_text(int(x)) if x >= 0 else ""))
  ax.set_xlabel("env steps (per seed)")
  ax.set_ylabel("eval return")
  ax.grid(alpha=0.3)
  fig.tight_layout()
  with atomic_path(path) as tmp:
    fig.savefig(tmp, format="png")
  plt.close(fig)
  return path


def _safe_name(task: str) -> str:
  return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in task) or "task"


# ------------------------------------------------------------------------------------------------
# API and CLI
# ------------------------------------------------------------------------------------------------


def report(run_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None,
           last_epochs: int = DEFAULT_LAST_EPOCHS, bootstrap: int = DEFAULT_BOOTSTRAP, seed: int = DEFAULT_SEED,
           iqm_method: str = "trim", plots: bool = True,
           ignore_fields: Iterable[str] = IGNORED_CONFIG_FIELDS) -> dict[str, Any]:
  """Writes the report of every run under ``run_dir`` into ``out_dir`` (default run_dir/report).

  Returns (JSON-serialisable; paths as strings) {"out_dir", "results_md", "results_csv", "cells_csv",
  "scores_csv", "plots" {task: path}, "cells" [per-cell result dicts, see cell_results],
  "incomplete" ["task / label (why)", ...], "summary" (text: what was written)}.
  Raises FileNotFoundError if no run is found.
  """
  if last_epochs < 1:
    raise ValueError(f"last_epochs must be >= 1, got {last_epochs}")
  if iqm_method not in IQM_METHODS:
    raise ValueError(f"iqm_method must be one of {IQM_METHODS}, got {iqm_method!r}")
  run_dir = Path(run_dir)
  out = Path(out_dir) if out_dir is not None else run_dir / "report"
  cells = load_cells(run_dir, skip=[out], ignore_fields=ignore_fields)
  if not cells:
    raise FileNotFoundError(f"no run (config.json with task and algo) found under {run_dir}")
  out.mkdir(parents=True, exist_ok=True)
  results = [cell_results(c, last_epochs, bootstrap, seed, iqm_method) for c in cells]
  paths = write_tables(results, out, last_epochs, bootstrap, seed, iqm_method)

  plot_paths = {}
  if plots:
    for task in sorted({c.task for c in cells}, key=_task_rank):
      task_cells = [c for c in cells if c.task == task]
      task_results = {r["label"]: r for r in results if r["task"] == task}
      plot_paths[task] = plot_task(task, task_cells, task_results, out / f"{_safe_name(task)}.png")

  incomplete = [f"{r['task']} / {r['label']} ({r['status']})" for r in results if not r["complete"]]
  tasks = {c.task for c in cells}
  lines = [(f"report of {run_dir}: {len(cells)} cell(s) over {len(tasks)} task(s), "
            f"{len(cells) - len(incomplete)} complete, {len(incomplete)} incomplete")]
  lines += [f"  incomplete: {x}" for x in incomplete]
  lines += [f"  diverged, left out: {r['task']} / {r['label']}: {diverged_text(r['diverged'])}"
            for r in results if r["diverged"]]
  lines += [f"  {paths['results_md']}", f"  {paths['results_csv']}", f"  {paths['cells_csv']}",
            f"  {paths['scores_csv']}", f"  {paths['orderings_csv']}"]
  lines += [f"  {p}" for p in plot_paths.values()]
  return {"out_dir": str(out), **{k: str(v) for k, v in paths.items()},
          "plots": {t: str(p) for t, p in plot_paths.items()}, "cells": results, "incomplete": incomplete,
          "summary": "\n".join(lines)}


def add_arguments(parser) -> None:
  parser.add_argument("run_dir", metavar="RUN_DIR", help="a run directory or a sweep directory (searched recursively)")
  parser.add_argument("--out", default=None, help="output directory (default: RUN_DIR/report)")
  parser.add_argument("--last-epochs", type=int, default=DEFAULT_LAST_EPOCHS, metavar="K",
                      help="a seed's score is its mean eval return over its last K evaluations "
                           f"(default: {DEFAULT_LAST_EPOCHS})")
  parser.add_argument("--bootstrap", type=int, default=DEFAULT_BOOTSTRAP, metavar="REPS",
                      help=f"bootstrap resamples for the IQM's 95%% interval (default: {DEFAULT_BOOTSTRAP})")
  parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"bootstrap RNG seed (default: {DEFAULT_SEED})")
  parser.add_argument("--iqm", dest="iqm_method", choices=IQM_METHODS, default="trim",
                      help="trim: scipy.stats.trim_mean(x, 0.25) as rliable; fractional: exact quantile-range "
                           "mean with fractional boundary weights (default: trim)")
  parser.add_argument("--no-plots", action="store_true", help="tables only")


def run(ns) -> int:
  try:
    result = report(ns.run_dir, ns.out, last_epochs=ns.last_epochs, bootstrap=ns.bootstrap, seed=ns.seed,
                    iqm_method=getattr(ns, "iqm_method", "trim"), plots=not getattr(ns, "no_plots", False))
  except (FileNotFoundError, ValueError) as e:
    print(f"mqes-jax report: error: {e}", file=sys.stderr)
    return 2
  print(result["summary"])
  return 0
