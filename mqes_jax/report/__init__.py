"""``mqes-jax report RUN_DIR``: learning curves and results tables of one run or a whole sweep.

Finds every run directory under RUN_DIR (a ``config.json`` with task and algo, normally beside a
``metrics.csv``, or ``metrics.csv.xz`` as results kept in git are, at any depth), groups runs into
cells by (task, algorithm, and whatever else differs between their configs), and writes, into
``RUN_DIR/report`` by default:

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
or transition, or a |Q| past the reward-scale bound (the runner's ``nonfinite_*`` and
``q_over_bound_updates`` columns) is left out of its cell's mean, std, IQM,
orderings and learning curve, and listed, with the first epoch it diverged, wherever the cell
appears: marked in results.md (and its "Diverged seeds" section), a ``diverged`` column of
scores.csv, ``diverged_seeds`` in cells.csv and the cell's status. Its evaluations after the
divergence are NaN (missing), so a score from the ones before would look like a result.

Pure NumPy + matplotlib (Agg); importing this package imports neither JAX nor matplotlib.
Modules: ``stats`` (IQM, bootstrap intervals, orderings), ``loading`` (run directories into cells),
``tables`` (per-cell results and the tables), ``plots`` (learning curves), ``cli`` (``report()``
and the command line).
"""

from mqes_jax.report.cli import HELP, add_arguments, report, run
from mqes_jax.report.loading import (
    ALGO_ORDER,
    DIVERGED_RULE,
    DIVERGENCE_COLUMNS,
    IGNORED_CONFIG_FIELDS,
    PHYSICS_FIELDS,
    PROTOCOL_FIELDS,
    TASK_FIELDS,
    Cell,
    SeedData,
    find_runs,
    load_cells,
)
from mqes_jax.report.plots import curve, plot_task
from mqes_jax.report.stats import (
    DEFAULT_BOOTSTRAP,
    DEFAULT_SEED,
    IQM_METHODS,
    PAPER_ORDERINGS,
    bootstrap_ci,
    difference_ci,
    iqm,
    iqm_ci,
    ordering_verdict,
    orderings,
    sample_std,
    stratified_bootstrap,
)
from mqes_jax.report.tables import (
    DEFAULT_LAST_EPOCHS,
    DIVERGED_MARK,
    INCOMPLETE_MARK,
    WIDE_FIELDS,
    cell_results,
    diverged_text,
    iqm_text,
    mean_std_text,
    seed_score,
    write_tables,
)

__all__ = [
    "ALGO_ORDER",
    "DEFAULT_BOOTSTRAP",
    "DEFAULT_LAST_EPOCHS",
    "DEFAULT_SEED",
    "DIVERGED_MARK",
    "DIVERGED_RULE",
    "DIVERGENCE_COLUMNS",
    "HELP",
    "IGNORED_CONFIG_FIELDS",
    "INCOMPLETE_MARK",
    "IQM_METHODS",
    "PAPER_ORDERINGS",
    "PHYSICS_FIELDS",
    "PROTOCOL_FIELDS",
    "TASK_FIELDS",
    "WIDE_FIELDS",
    "Cell",
    "SeedData",
    "add_arguments",
    "bootstrap_ci",
    "cell_results",
    "curve",
    "difference_ci",
    "diverged_text",
    "find_runs",
    "iqm",
    "iqm_ci",
    "iqm_text",
    "load_cells",
    "mean_std_text",
    "ordering_verdict",
    "orderings",
    "plot_task",
    "report",
    "run",
    "sample_std",
    "seed_score",
    "stratified_bootstrap",
    "write_tables",
]
