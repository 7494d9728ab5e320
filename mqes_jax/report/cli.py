"""``report()``, which writes every table and plot of a run directory, and the ``mqes-jax report``
command line."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mqes_jax.report.loading import IGNORED_CONFIG_FIELDS, _task_rank, load_cells
from mqes_jax.report.plots import _safe_name, plot_task
from mqes_jax.report.stats import DEFAULT_BOOTSTRAP, DEFAULT_SEED, IQM_METHODS
from mqes_jax.report.tables import DEFAULT_LAST_EPOCHS, cell_results, diverged_text, write_tables

HELP = ("learning curves (PNG) and results tables (mean +- std, IQM + bootstrap CI, "
        "paper's Table 3) of a run or sweep")


def report(run_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None,
           last_epochs: int = DEFAULT_LAST_EPOCHS, bootstrap: int = DEFAULT_BOOTSTRAP,
           seed: int = DEFAULT_SEED, iqm_method: str = "trim", plots: bool = True,
           ignore_fields: Iterable[str] = IGNORED_CONFIG_FIELDS) -> dict[str, Any]:
  """Writes the report of every run under ``run_dir`` into ``out_dir`` (default run_dir/report).

  Returns (JSON-serialisable; paths as strings) {"out_dir", "results_md", "results_csv",
  "cells_csv", "scores_csv", "plots" {task: path}, "cells" [per-cell result dicts, see
  cell_results],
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

  incomplete = [f"{r['task']} / {r['label']} ({r['status']})"
                for r in results if not r["complete"]]
  tasks = {c.task for c in cells}
  lines = [(f"report of {run_dir}: {len(cells)} cell(s) over {len(tasks)} task(s), "
            f"{len(cells) - len(incomplete)} complete, {len(incomplete)} incomplete")]
  lines += [f"  incomplete: {x}" for x in incomplete]
  lines += [f"  diverged, left out: {r['task']} / {r['label']}: {diverged_text(r['diverged'])}"
            for r in results if r["diverged"]]
  lines += [f"  {paths['results_md']}", f"  {paths['results_csv']}", f"  {paths['cells_csv']}",
            f"  {paths['scores_csv']}", f"  {paths['orderings_csv']}", f"  {paths['paper_table_md']}"]
  lines += [f"  {p}" for p in plot_paths.values()]
  return {"out_dir": str(out), **{k: str(v) for k, v in paths.items()},
          "plots": {t: str(p) for t, p in plot_paths.items()}, "cells": results,
          "incomplete": incomplete, "summary": "\n".join(lines)}


def add_arguments(parser) -> None:
  parser.add_argument("run_dir", metavar="RUN_DIR",
                      help="a run directory or a sweep directory (searched recursively)")
  parser.add_argument("--out", default=None, help="output directory (default: RUN_DIR/report)")
  parser.add_argument("--last-epochs", type=int, default=DEFAULT_LAST_EPOCHS, metavar="K",
                      help="a seed's score is its mean eval return over its last K evaluations "
                           f"(default: {DEFAULT_LAST_EPOCHS})")
  parser.add_argument("--bootstrap", type=int, default=DEFAULT_BOOTSTRAP, metavar="REPS",
                      help=("bootstrap resamples for the IQM's 95%% interval "
                            f"(default: {DEFAULT_BOOTSTRAP})"))
  parser.add_argument("--seed", type=int, default=DEFAULT_SEED,
                      help=f"bootstrap RNG seed (default: {DEFAULT_SEED})")
  parser.add_argument("--iqm", dest="iqm_method", choices=IQM_METHODS, default="trim",
                      help=("trim: scipy.stats.trim_mean(x, 0.25) as rliable; fractional: exact "
                            "quantile-range mean with fractional boundary weights (default: trim)"))
  parser.add_argument("--no-plots", action="store_true", help="tables only")


def run(ns) -> int:
  try:
    result = report(ns.run_dir, ns.out, last_epochs=ns.last_epochs, bootstrap=ns.bootstrap,
                    seed=ns.seed, iqm_method=getattr(ns, "iqm_method", "trim"),
                    plots=not getattr(ns, "no_plots", False))
  except (FileNotFoundError, ValueError) as e:
    print(f"mqes-jax report: error: {e}", file=sys.stderr)
    return 2
  print(result["summary"])
  return 0
