"""Per-cell results (seeds' scores, mean, std, IQM, status) and the tables written from them:
results.md, results.csv, cells.csv, scores.csv, orderings.csv and paper_table.md."""

from __future__ import annotations

import csv
import io
import math
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from mqes_jax import paper_results
from mqes_jax.atomic_files import atomic_write_text
from mqes_jax.report.loading import DIVERGED_RULE, Cell, SeedData, _algo_rank, _task_rank
from mqes_jax.report.stats import (
  DEFAULT_BOOTSTRAP,
  DEFAULT_SEED,
  PAPER_ORDERINGS,
  iqm_ci,
  orderings,
  sample_std,
)

DEFAULT_LAST_EPOCHS = 10


def seed_score(data: SeedData, last_epochs: int) -> tuple[float, int]:
  """(mean eval_return over the seed's last ``last_epochs`` evaluations, evaluations used)."""
  if data.eval_returns.size == 0:
    return math.nan, 0
  tail = data.eval_returns[-max(1, last_epochs):]
  return float(np.mean(tail)), int(tail.size)


def _cell_rng(seed: int, cell: Cell) -> np.random.Generator:
  """A generator for this cell alone: reproducible, and independent of which other cells exist."""
  return np.random.default_rng([seed, zlib.crc32(cell.task.encode()),
                                zlib.crc32(cell.label.encode()), cell.budget])


def cell_results(cell: Cell, last_epochs: int = DEFAULT_LAST_EPOCHS,
                 bootstrap: int = DEFAULT_BOOTSTRAP, seed: int = DEFAULT_SEED,
                 iqm_method: str = "trim") -> dict[str, Any]:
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


_VERDICT_WORDS = {"supports": "supported", "contradicts": "contradicted", "cannot tell": "can't tell"}


def _cell_name(task: str) -> str:
  """A task as the paper's Table 3 names it (``Sparse Ant-v2`` -> ``Sparse Ant``), else itself."""
  name = paper_results.paper_task_name(task)
  return task if name is None else name.rsplit("-v", 1)[0]


def paper_table_lines(tasks: list[str], groups, by_key: dict, order: list[dict]) -> list[str]:
  """The table of Table 3 as the paper lays it out: a row of ours per cell (mean ± std, then the
  IQM with its interval) and a row of the paper's under it; then each cell's verdict on each of
  the paper's orderings. For results/README.md."""
  columns = [(algo, label) for algo, labels in groups for label in labels]
  names = [label.upper() if label == algo else label for algo, label in columns]
  lines = ["| cell (budget) | " + " | ".join(names) + " |", "| --- " * (len(names) + 1) + "|"]
  for task in tasks:
    ours = []
    for _, label in columns:
      r = by_key.get((task, label))
      if r is None:
        ours.append("not run yet")
        continue
      mark = "" if r["complete"] else f" {INCOMPLETE_MARK}"
      ours.append(f"{mean_std_text(r['mean'], r['std'])} (IQM {iqm_text(r['iqm'], r['iqm_lo'], r['iqm_hi'])})"
                  + mark)
    budget = paper_results.paper_budget(task)
    lines.append(f"| {_cell_name(task)} ({_steps_text(budget) if budget else '—'}), ours | "
                 + " | ".join(ours) + " |")
    paper = [paper_results.paper_value(task, algo) for algo, _ in columns]
    if any(p is not None for p in paper):
      lines.append(f"| {_cell_name(task)}, paper | "
                   + " | ".join(mean_std_text(*p) if p else "—" for p in paper) + " |")
  claims = [f"{a} >= {b}" for a, b in PAPER_ORDERINGS]
  verdicts = {(o["task"], o["claim"]): o for o in order}
  if verdicts:
    lines += ["", "| cell | " + " | ".join(c.upper() for c in claims) + " |",
              "| --- " * (len(claims) + 1) + "|"]
    for task in tasks:
      row = []
      for claim in claims:
        o = verdicts.get((task, claim))
        if o is None:
          row.append("not run yet")
        elif not math.isfinite(o["difference"]):
          row.append(o["verdict"])
        else:
          words = _VERDICT_WORDS.get(o["verdict"], o["verdict"])
          row.append(f"{words}: {iqm_text(o['difference'], o['lo'], o['hi'])}")
      lines.append(f"| {_cell_name(task)} | " + " | ".join(row) + " |")
  return lines


def _long_form_csvs(results: list[dict], out: Path) -> dict[str, Path]:
  """cells.csv (one row per cell) and scores.csv (one row per seed of a cell)."""
  cell_cols = ["task", "algo", "label", "seeds", "seeds_expected", "seed_ids", "diverged_seeds",
               "steps_min", "steps_max", "budget", "complete", "status", "mean", "std", "iqm",
               "iqm_lo", "iqm_hi", "paper_mean", "paper_std", "paper_budget", "sources"]
  paths = {"cells_csv": out / "cells.csv", "scores_csv": out / "scores.csv"}
  _write_csv(paths["cells_csv"], cell_cols,
             [r | {"seed_ids": " ".join(map(str, r["seed_ids"])), "sources": " ".join(r["sources"]),
                   "diverged_seeds": " ".join(map(str, r["diverged"])),
                   "paper_budget": r["paper_budget"] or ""} for r in results])
  score_rows = [{"task": r["task"], "label": r["label"], "seed": s, "score": score,
                 "evals_used": used, "diverged": r["diverged"].get(s, "")}
                for r in results for s, (score, used) in r["scores"].items()]
  _write_csv(paths["scores_csv"], ["task", "label", "seed", "score", "evals_used", "diverged"],
             score_rows)
  return paths


def _cell_texts(r: dict | None) -> list[str]:
  """A cell's three columns of results.md: mean ± std, IQM [95% CI], seeds and steps reached."""
  if r is None:
    return ["—", "—", "—"]
  mark = "" if r["complete"] else f" {INCOMPLETE_MARK}"
  mark += f" {DIVERGED_MARK}" if r["diverged"] else ""
  lo, hi = r["steps_min"], r["steps_max"]
  steps = _steps_text(lo) if lo == hi else f"{_steps_text(lo)}–{_steps_text(hi)}"
  where = f"{r['seeds']}/{r['seeds_expected']} seeds, {steps} of {_steps_text(r['budget'])}"
  if r["diverged"]:
    where += f" ({len(r['diverged'])} diverged, left out)"
  if not r["complete"]:
    where += " (incomplete)"
  return [mean_std_text(r["mean"], r["std"]) + mark,
          iqm_text(r["iqm"], r["iqm_lo"], r["iqm_hi"]) + mark, where]


def _results_table_lines(tasks: list[str], groups, by_key: dict) -> list[str]:
  """results.md's table: a row per task, each label's columns and the paper's value beside them."""
  header = ["task", "paper budget"]
  for algo, labels in groups:
    for label in labels:
      header += [f"{label} mean ± std", f"{label} IQM [95% CI]", f"{label} seeds, steps"]
    if _has_paper(algo, tasks):
      header.append(f"{algo} {paper_results.LABEL}")
  lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
  for task in tasks:
    budget = paper_results.paper_budget(task)
    cells = [task, _steps_text(budget) if budget else "—"]
    for algo, labels in groups:
      for label in labels:
        cells += _cell_texts(by_key.get((task, label)))
      if _has_paper(algo, tasks):
        p = paper_results.paper_value(task, algo)
        cells.append(mean_std_text(*p) if p else "—")
    lines.append("| " + " | ".join(cells) + " |")
  return lines


def _method_lines(last_epochs: int, bootstrap: int, seed: int, iqm_method: str) -> list[str]:
  """How the table's numbers are made, and what its marks mean."""
  iqm_desc = ("scipy.stats.trim_mean(scores, 0.25), as in rliable: floor(n/4) scores dropped at "
              "each end"
              if iqm_method == "trim" else
              "mean over the quantile range [0.25, 0.75], boundary scores fractionally weighted")
  return [
      ("Score of a seed: the mean eval_return (undiscounted return of deterministic evaluation "
       f"episodes) over its last {last_epochs} evaluations, i.e. at the budget (or at the last "
       "step reached, for incomplete cells). mean ± std: over seeds, sample std (ddof=1). IQM: "
       f"interquartile mean over seeds ({iqm_desc}), with a 95% percentile interval from a "
       f"stratified bootstrap ({bootstrap} resamples of the seeds with replacement, seed {seed}). "
       "\"seeds, steps\": seeds scored / configured, env steps per seed reached of the configured "
       "budget."),
      (f"{INCOMPLETE_MARK} incomplete: fewer steps than the configured budget or fewer seeds than "
       "configured; these are not final results."),
      f"{DIVERGED_MARK} diverged seeds: {DIVERGED_RULE} (under \"Diverged seeds\").",
      (f"{paper_results.LABEL}: {paper_results.SOURCE}. Brax's MJX tasks (names without gym_) differ "
       "from the paper's in observations and dynamics, so their values compare only loosely; "
       "Gymnasium's v5 tasks (gym_*) differ from v2 as docs/gym_tasks.md lists."),
  ]


def _orderings_lines(order: list[dict], bootstrap: int) -> list[str]:
  """results.md's section on the paper's orderings (none: no lines)."""
  if not order:
    return []
  lines = ["", "## The paper's orderings", "",
           "| task | claim | seeds | mean difference [95% CI] | our runs |",
           "| --- | --- | --- | --- | --- |"]
  for o in order:
    diff = ("—" if not math.isfinite(o["difference"])
            else iqm_text(o["difference"], o["lo"], o["hi"]))
    lines.append(f"| {o['task']} | {o['claim']} | {o['seeds']} | {diff} | {o['verdict']} |")
  return lines + ["", ("Claim \"A >= B\" (paper, Table 3) against the 95% percentile interval of "
                       f"mean(A) - mean(B) over seeds' scores ({bootstrap} bootstrap resamples, each "
                       "algorithm's seeds resampled on their own): supports = interval above 0, "
                       "contradicts = below 0, cannot tell = it covers 0.")]


def _caveat_lines(results: list[dict]) -> list[str]:
  """results.md's closing sections: incomplete cells, diverged seeds, the cells' notes."""
  lines = []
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
  return lines


def write_tables(results: list[dict], out: Path, last_epochs: int, bootstrap: int, seed: int,
                 iqm_method: str) -> dict[str, Path]:
  """The report's tables in ``out``: results.csv (wide), cells.csv and scores.csv (long),
  orderings.csv, results.md and paper_table.md; returns their paths by name."""
  tasks = sorted({r["task"] for r in results}, key=_task_rank)
  groups = _column_groups(results)
  by_key = {(r["task"], r["label"]): r for r in results}
  order = orderings(results, bootstrap, seed)

  columns, rows = _wide_table(tasks, groups, by_key)
  paths = {"results_csv": out / "results.csv"}
  _write_csv(paths["results_csv"], columns, rows)
  paths |= _long_form_csvs(results, out)
  paths["orderings_csv"] = out / "orderings.csv"
  _write_csv(paths["orderings_csv"],
             ["task", "claim", "seeds", "difference", "lo", "hi", "verdict"], order)
  paths["paper_table_md"] = out / "paper_table.md"
  atomic_write_text(paths["paper_table_md"],
                    "\n".join(paper_table_lines(tasks, groups, by_key, order)) + "\n")
  lines = (["# Results at the budget", ""] + _results_table_lines(tasks, groups, by_key) + [""]
           + _method_lines(last_epochs, bootstrap, seed, iqm_method)
           + _orderings_lines(order, bootstrap) + _caveat_lines(results))
  paths["results_md"] = out / "results.md"
  atomic_write_text(paths["results_md"], "\n".join(lines) + "\n")
  return paths
