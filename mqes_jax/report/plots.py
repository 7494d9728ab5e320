"""Learning-curve PNGs: eval return against env steps per task, one line per cell (matplotlib,
imported only when a plot is drawn)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from mqes_jax import paper_results
from mqes_jax.atomic_files import atomic_path
from mqes_jax.report.loading import Cell
from mqes_jax.report.tables import INCOMPLETE_MARK, _steps_text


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
      ax.errorbar([paper_x * (1 + 0.006 * len(paper_drawn))], [p[0]], yerr=[p[1]], color=color,
                  marker="x", ms=7, capsize=3, lw=1, zorder=5)
  handles, labels = ax.get_legend_handles_labels()
  if paper_drawn:
    handles.append(Line2D([], [], color="0.4", marker="x", ls="none"))
    labels.append(f"{paper_results.LABEL}, Table 3 at its budget")
  ax.legend(handles, labels, fontsize=8, loc="best")
  counts = sorted({len(c.seeds) for c in cells if c.seeds}) or [0]
  n_text = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}–{counts[-1]}"
  name = paper_results.paper_task_name(task)
  # a task label with its settings is long: wrapped, so that the figure does not clip it
  title = f"{task}{f' (paper: {name})' if name else ''}: mean ± 1 std over {n_text} seed(s)"
  ax.set_title(textwrap.fill(title, 80), fontsize=10)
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
