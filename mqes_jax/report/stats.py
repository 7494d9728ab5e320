"""Statistics over seeds' scores: interquartile mean, stratified-bootstrap intervals, sample std
and the paper's orderings judged on per-cell results."""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Sequence

import numpy as np

from mqes_jax.report.loading import _task_rank

DEFAULT_BOOTSTRAP = 2000
DEFAULT_SEED = 0
IQM_METHODS = ("trim", "fractional")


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
    # overlap of sample i's mass [i/n, (i+1)/n] with [1/4, 3/4], in units of 1/(4n), exact in
    # integers
    overlap = np.clip(np.minimum(4 * (i + 1), 3 * n) - np.maximum(4 * i, n), 0, None)
    weights = overlap / (2.0 * n)  # the overlaps sum to 2n
    return x @ weights
  raise ValueError(f"iqm method must be one of {IQM_METHODS}, got {method!r}")


def _as_rng(rng) -> np.random.Generator:
  return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def stratified_bootstrap(strata: Sequence[Sequence[float]],
                         statistic: Callable[..., np.ndarray] = iqm,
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
  pooled = (np.concatenate([np.asarray(s, dtype=np.float64).ravel() for s in strata])
            if strata else np.zeros(0))
  if pooled.size == 0:
    return (math.nan, math.nan, math.nan)
  point = float(statistic(pooled, axis=-1))
  if reps < 1:
    return (point, math.nan, math.nan)
  boots = stratified_bootstrap(strata, statistic, reps, rng)
  tail = 100.0 * (1.0 - confidence) / 2.0
  lo, hi = np.percentile(boots, [tail, 100.0 - tail])
  return (point, float(lo), float(hi))


def iqm_ci(scores: Sequence[float] | Sequence[Sequence[float]], reps: int = DEFAULT_BOOTSTRAP,
           rng=DEFAULT_SEED, method: str = "trim",
           confidence: float = 0.95) -> tuple[float, float, float]:
  """(IQM, low, high) with a stratified-bootstrap percentile interval. ``scores`` is one array
  (one stratum, e.g. a cell's seeds) or a list of arrays (one per task)."""
  scores = list(scores)
  strata = scores if scores and np.ndim(scores[0]) >= 1 else [scores]
  return bootstrap_ci(strata, lambda x, axis=-1: iqm(x, axis=axis, method=method), reps, rng,
                      confidence)


# The paper's claims (Sec. 5, Table 3): MQES >= DSAC >= SAC on each task.
PAPER_ORDERINGS = (("mqes_g", "dsac"), ("mqes_q", "dsac"), ("dsac", "sac"))


def difference_ci(a: Sequence[float], b: Sequence[float], reps: int = DEFAULT_BOOTSTRAP,
                  rng=DEFAULT_SEED, confidence: float = 0.95) -> tuple[float, float, float]:
  """(mean(a) - mean(b), low, high): percentile interval of the difference of means, each group's
  seeds resampled with replacement on their own (independent runs)."""
  a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
  if a.size == 0 or b.size == 0:
    return (math.nan, math.nan, math.nan)
  rng = _as_rng(rng)
  boots = (a[rng.integers(0, a.size, (reps, a.size))].mean(-1)
           - b[rng.integers(0, b.size, (reps, b.size))].mean(-1))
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


def orderings(results: list[dict], reps: int = DEFAULT_BOOTSTRAP,
              seed: int = DEFAULT_SEED) -> list[dict]:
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
      row = {"task": task, "claim": f"{better} >= {worse}",
             "seeds": f"{ra['seeds']} vs {rb['seeds']}"}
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
