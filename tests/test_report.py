"""Tests of ``mqes-jax report``: tables, IQM and bootstrap, labels, incomplete cells, plots.

Pure NumPy: synthetic sweep directories with known scores, no training and no JAX compiles.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from mqes_jax import paper_results
from mqes_jax import report as rp

K = 3  # --last-epochs used by the synthetic sweep
STEPS_PER_EPOCH = 100


def make_config(task, algo, steps=1000, seeds=5, seed=0, **extra):
  """A config.json as the runner writes it (TrainConfig.to_dict(): nested learning / exploration)."""
  exploration = {"exploration_ratio": 0.8, "beta": 1.6, "normaliser_c": 0.5, "num_samples": 10,
                 "variant": "gaussian"}
  exploration.update(extra.pop("exploration", {}))
  config = {"task": task, "algo": algo, "steps": steps, "seeds": seeds, "seed": seed, "episode_length": 100,
            "steps_per_epoch": STEPS_PER_EPOCH, "warmup_steps": None, "hidden_sizes": [256, 256],
            "eval_every": 1, "epochs_per_chunk": 10,
            "learning": {"gamma": 0.99, "tau": 0.005, "learning_rate": 3e-4},
            "exploration": exploration}
  config.update(extra)
  return config


def eval_series(score, epochs, eval_every=1):
  """Eval returns per epoch whose last K evaluations average exactly ``score`` (score-1, score, score+1),
  earlier evaluations far away (-1000) so that using the wrong epochs shows; None = no evaluation."""
  evaluated = [e for e in range(1, epochs + 1) if e % eval_every == 0]
  out = {}
  for e in range(1, epochs + 1):
    if e not in evaluated:
      out[e] = None
    else:
      j = len(evaluated) - 1 - evaluated.index(e)  # 0 = last evaluation
      out[e] = score + {0: 1.0, 1: 0.0, 2: -1.0}.get(j, -1000.0 - score)
  return out


def write_run(path: Path, config: dict, scores: dict, epochs_done=None, eval_every=1, extra_cols=None):
  """A run directory: config.json and metrics.csv with one row per seed per epoch (epoch-major)."""
  path.mkdir(parents=True, exist_ok=True)
  (path / "config.json").write_text(json.dumps(config, indent=2))
  epochs = config["steps"] // STEPS_PER_EPOCH if epochs_done is None else epochs_done
  cols = ["seed", "epoch", "env_steps", "eval_return", "train_return", "critic_loss"] + list(extra_cols or [])
  with open(path / "metrics.csv", "w", newline="") as f:
    w = csv.writer(f, lineterminator="\n")
    w.writerow(cols)
    series = {s: eval_series(v, epochs, eval_every) for s, v in scores.items()}
    for e in range(1, epochs + 1):
      for s in scores:
        ev = series[s][e]
        row = [s, e, e * STEPS_PER_EPOCH, "" if ev is None else repr(ev), 1.0, 0.5]
        row += [extra_cols[c] for c in extra_cols or []]
        w.writerow(row)


ANT_DSAC = [1.0, 2.0, 4.0, 8.0, 100.0]  # n=5: trim IQM = mean(2, 4, 8), fractional = .3*2 + .4*4 + .3*8
ANT_MQES_G = [10.0 * i for i in range(1, 9)]  # n=8: IQM = mean(30, 40, 50, 60) = 45
PM_DSAC = [-5.0, -4.0, -3.0, -2.0, -1.0]
PM_MQES_G = [3.0, 1.0, 4.0, 1.0, 5.0]
ANT_SAC = [7.0, 8.0, 9.0, 10.0]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
  root = tmp_path_factory.mktemp("sweep")
  # ant/dsac: seeds split over two run directories (merged into one cell of 5 seeds)
  write_run(root / "ant" / "dsac_a", make_config("ant", "dsac", seeds=3, seed=0), dict(zip(range(3), ANT_DSAC[:3])))
  write_run(root / "ant" / "dsac_b", make_config("ant", "dsac", seeds=2, seed=3),
            dict(zip(range(3, 5), ANT_DSAC[3:])))
  write_run(root / "ant" / "mqes_g", make_config("ant", "mqes_g", seeds=8), dict(enumerate(ANT_MQES_G)))
  # ant/sac: configured 5 seeds, only 4 present -> incomplete
  write_run(root / "ant" / "sac", make_config("ant", "sac", seeds=5), dict(enumerate(ANT_SAC)))
  # point_mass/dsac: 6 of 10 epochs -> incomplete
  write_run(root / "deep" / "cells" / "pm_dsac", make_config("point_mass", "dsac"), dict(enumerate(PM_DSAC)),
            epochs_done=6)
  # point_mass/mqes_g: evaluation every other epoch (empty eval_return between)
  write_run(root / "deep" / "cells" / "pm_mqes_g", make_config("point_mass", "mqes_g", eval_every=2),
            dict(enumerate(PM_MQES_G)), eval_every=2)
  # a sweep's own config (no task/algo) must be ignored
  (root / "config.json").write_text(json.dumps({"tasks": ["ant"], "algos": ["dsac"]}))
  result = rp.report(root, last_epochs=K, bootstrap=2000, seed=0)
  return root, result


def read_wide(path):
  with open(path) as f:
    return {row["task"]: row for row in csv.DictReader(f)}


def md_row(md: str, task: str) -> list[str]:
  for line in md.splitlines():
    cells = [c.strip() for c in line.strip().strip("|").split("|")]
    if cells and cells[0] == task:
      return cells
  raise AssertionError(f"no row for {task}")


def md_header(md: str) -> list[str]:
  line = next(l for l in md.splitlines() if l.startswith("| task"))
  return [c.strip() for c in line.strip().strip("|").split("|")]


def test_iqm_matches_references():
  assert rp.iqm(np.arange(1, 9)) == pytest.approx(4.5)
  assert rp.iqm(np.arange(1, 9), method="fractional") == pytest.approx(4.5)
  rng = np.random.default_rng(0)
  for n in range(1, 14):
    for _ in range(5):
      x = rng.normal(size=n) * 10
      assert rp.iqm(x) == pytest.approx(stats.trim_mean(x, 0.25), abs=1e-12)
      # brute force: with every score repeated 4 times, the middle 50% is exactly 2n whole samples
      sorted4 = np.sort(np.repeat(x, 4))
      assert rp.iqm(x, method="fractional") == pytest.approx(sorted4[n:3 * n].mean(), abs=1e-12)
  x = rng.normal(size=(3, 7))
  np.testing.assert_allclose(rp.iqm(x, axis=1), stats.trim_mean(x, 0.25, axis=1))
  np.testing.assert_allclose(rp.iqm(x, axis=0), stats.trim_mean(x, 0.25, axis=0))
  assert rp.iqm([1.0, 2.0, 4.0, 8.0, 100.0], method="fractional") == pytest.approx(0.3 * 2 + 0.4 * 4 + 0.3 * 8)
  assert np.isnan(rp.iqm([]))


def test_bootstrap_matches_enumerated_distribution():
  """For n=4 the bootstrap distribution of the IQM is known exactly (4^4 equally likely resamples)."""
  x = np.array([0.0, 1.0, 3.0, 7.0])
  exact = {}
  for idx in itertools.product(range(4), repeat=4):
    v = round(float(stats.trim_mean(x[list(idx)], 0.25)), 9)
    exact[v] = exact.get(v, 0) + 1 / 256
  boots = rp.stratified_bootstrap([x], rp.iqm, reps=40_000, rng=1)
  values, counts = np.unique(np.round(boots, 9), return_counts=True)
  assert set(values) <= set(exact)
  for v, c in zip(values, counts):
    assert c / boots.size == pytest.approx(exact[v], abs=0.01)
  # the percentile interval is the exact distribution's quantiles (up to sampling error)
  point, lo, hi = rp.iqm_ci(x, reps=40_000, rng=1)
  support = np.array(sorted(exact))
  cdf = np.cumsum([exact[v] for v in support])
  assert point == pytest.approx(2.0)
  assert lo == support[np.searchsorted(cdf, 0.025 - 1e-9)]
  assert hi == support[np.searchsorted(cdf, 0.975 - 1e-9)]


def test_bootstrap_is_stratified_and_seeded():
  a = np.array([0.1, 0.2, 0.3])
  b = np.array([100.0, 101.0, 102.0, 103.0, 104.0])
  boots = rp.stratified_bootstrap([a, b], lambda x, axis=-1: (x >= 100).sum(axis=axis), reps=500, rng=3)
  assert np.all(boots == b.size)  # every replicate resamples within each stratum at its own size
  r1 = rp.iqm_ci([a, b], reps=300, rng=5)
  r2 = rp.iqm_ci([a, b], reps=300, rng=5)
  r3 = rp.iqm_ci([a, b], reps=300, rng=6)
  assert r1 == r2 and r1[1:] != r3[1:]
  assert r1[0] == pytest.approx(stats.trim_mean(np.concatenate([a, b]), 0.25))
  assert r1[1] <= r1[0] <= r1[2]


def test_table_values(sweep):
  _, result = sweep
  wide = read_wide(result["results_csv"])
  assert set(wide) == {"ant", "point_mass"}
  for task, label, scores in [("ant", "dsac", ANT_DSAC), ("ant", "mqes_g", ANT_MQES_G),
                              ("ant", "sac", ANT_SAC), ("point_mass", "dsac", PM_DSAC),
                              ("point_mass", "mqes_g", PM_MQES_G)]:
    row = wide[task]
    s = np.array(scores)
    assert float(row[f"{label}:mean"]) == pytest.approx(s.mean())
    assert float(row[f"{label}:std"]) == pytest.approx(np.std(s, ddof=1))
    assert float(row[f"{label}:iqm"]) == pytest.approx(stats.trim_mean(s, 0.25))
    assert float(row[f"{label}:iqm_lo"]) <= float(row[f"{label}:iqm"]) <= float(row[f"{label}:iqm_hi"])
    assert int(row[f"{label}:seeds"]) == len(scores)
  assert float(wide["ant"]["mqes_g:iqm"]) == pytest.approx(45.0)
  assert float(wide["ant"]["dsac:iqm"]) == pytest.approx((2 + 4 + 8) / 3)
  assert int(wide["ant"]["dsac:seeds_expected"]) == 5  # the two run directories were merged

  md = Path(result["results_md"]).read_text()
  header, ant = md_header(md), md_row(md, "ant")
  dsac = ANT_DSAC
  assert ant[header.index("dsac mean ± std")] == f"{np.mean(dsac):.1f} ± {np.std(dsac, ddof=1):.1f}"
  assert ant[header.index("mqes_g mean ± std")] == f"45.0 ± {np.std(ANT_MQES_G, ddof=1):.1f}"
  assert ant[header.index("mqes_g IQM [95% CI]")].startswith("45.0 [")
  assert f"last {K} evaluations" in md
  # the long forms agree
  with open(result["scores_csv"]) as f:
    scores = [r for r in csv.DictReader(f) if r["task"] == "ant" and r["label"] == "dsac"]
  assert sorted(float(r["score"]) for r in scores) == sorted(ANT_DSAC)
  assert all(r["evals_used"] == str(K) for r in scores)


def test_paper_values_beside_ours(sweep):
  _, result = sweep
  md = Path(result["results_md"]).read_text()
  header, ant, pm = md_header(md), md_row(md, "ant"), md_row(md, "point_mass")
  for algo in ("sac", "dsac", "mqes_g"):
    col = header.index(f"{algo} paper (gym v2)")
    mean, std = paper_results.paper_value("ant", algo)
    assert ant[col] == f"{mean:.1f} ± {std:.1f}"
    assert pm[col] == "—"  # not one of the paper's tasks
    assert col == max(i for i, h in enumerate(header) if h.startswith(f"{algo} "))  # right after ours
  assert "456.5 ± 52.2" in ant and "507.5 ± 12.2" in ant and "276.0 ± 24.5" in ant
  assert ant[header.index("paper budget")] == "250k"
  wide = read_wide(result["results_csv"])
  assert float(wide["ant"]["dsac:paper (gym v2):mean"]) == 456.5
  assert float(wide["ant"]["dsac:paper (gym v2):std"]) == 52.2
  assert wide["point_mass"]["dsac:paper (gym v2):mean"] == ""
  assert "gym v2" in md and paper_results.SOURCE in md


def test_incomplete_cells_marked(sweep):
  _, result = sweep
  wide = read_wide(result["results_csv"])
  assert wide["point_mass"]["dsac:complete"] == "0"
  assert wide["point_mass"]["dsac:steps_min"] == "600" and wide["point_mass"]["dsac:budget"] == "1000"
  assert wide["ant"]["sac:complete"] == "0"  # 4 of 5 configured seeds
  assert "4 of 5 seeds" in wide["ant"]["sac:status"]
  for task, label in [("ant", "dsac"), ("ant", "mqes_g"), ("point_mass", "mqes_g")]:
    assert wide[task][f"{label}:complete"] == "1", (task, label)
  md = Path(result["results_md"]).read_text()
  header, pm, ant = md_header(md), md_row(md, "point_mass"), md_row(md, "ant")
  assert pm[header.index("dsac mean ± std")].endswith(rp.INCOMPLETE_MARK)
  assert "600 of 1k (incomplete)" in pm[header.index("dsac seeds, steps")]
  assert ant[header.index("sac seeds, steps")] == "4/5 seeds, 1k of 1k (incomplete)"
  assert not ant[header.index("dsac mean ± std")].endswith(rp.INCOMPLETE_MARK)
  assert "## Incomplete cells" in md
  assert sorted(result["incomplete"]) == sorted(x for x in result["incomplete"] if "incomplete" in x)
  assert len(result["incomplete"]) == 2
  assert "2 incomplete" in result["summary"]
  json.dumps(result)  # the sweep may record it


def test_plots_are_valid_pngs(sweep):
  import matplotlib.image as mpimg

  _, result = sweep
  assert set(result["plots"]) == {"ant", "point_mass"}
  for task, path in result["plots"].items():
    path = Path(path)
    assert path.name == f"{task}.png"
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
    assert img[..., :3].std() > 0.01  # not blank
    assert str(path) in result["summary"]


def test_curve_mean_and_std():
  cell = rp.Cell(task="t", algo="a", parts=(), budget=300, expected_seeds={0, 1})
  cell.seeds[0] = rp.SeedData(np.array([100, 200, 300]), np.array([100, 200, 300]), np.array([1.0, 2.0, 3.0]), "x")
  cell.seeds[1] = rp.SeedData(np.array([100, 200]), np.array([100, 200]), np.array([3.0, 6.0]), "y")
  steps, mean, std, count = rp.curve(cell)
  np.testing.assert_array_equal(steps, [100, 200, 300])
  np.testing.assert_allclose(mean, [2.0, 4.0, 3.0])
  np.testing.assert_allclose(std, [np.sqrt(2.0), np.sqrt(8.0), 0.0])
  np.testing.assert_array_equal(count, [2, 2, 1])
  assert not cell.complete  # seed 1 stopped at 200 of 300


def test_reproducible_for_a_seed(sweep, tmp_path):
  root, result = sweep
  again = rp.report(root, tmp_path / "again", last_epochs=K, bootstrap=2000, seed=0, plots=False)
  assert Path(again["results_csv"]).read_text() == Path(result["results_csv"]).read_text()
  assert Path(again["results_md"]).read_text() == Path(result["results_md"]).read_text()
  other = rp.report(root, tmp_path / "other", last_epochs=K, bootstrap=2000, seed=1, plots=False)
  a, b = read_wide(result["results_csv"]), read_wide(other["results_csv"])
  assert a["ant"]["mqes_g:iqm"] == b["ant"]["mqes_g:iqm"]
  assert any(a[t][c] != b[t][c] for t in a for c in a[t] if c.endswith((":iqm_lo", ":iqm_hi")))


def test_labels_by_differing_fields_and_grid(tmp_path):
  for r in (0.4, 0.8):
    write_run(tmp_path / f"mqes_g_r{r}", make_config("ant", "mqes_g", exploration={"exploration_ratio": r}),
              dict(enumerate([1.0, 2.0, 3.0, 4.0, 5.0])))
  # one run holding a vmapped grid: a grid column and a varying hyperparameter column
  grid = tmp_path / "grid_beta"
  grid.mkdir()
  (grid / "config.json").write_text(json.dumps(make_config("ant", "mqes_q", seeds=2)))
  with open(grid / "metrics.csv", "w") as f:
    f.write("seed,epoch,env_steps,eval_return,train_return,beta,grid\n")
    for e in range(1, 11):
      for g, beta in enumerate((0.5, 3.0)):
        f.writelines(f"{s},{e},{e * 100},{10 * g + s + e},0,{beta},beta{beta}\n" for s in range(2))
  result = rp.report(tmp_path, last_epochs=2, bootstrap=100, plots=False)
  labels = sorted(r["label"] for r in result["cells"])
  assert labels == ["mqes_g exploration_ratio=0.4", "mqes_g exploration_ratio=0.8",
                    "mqes_q beta0.5", "mqes_q beta3.0"]
  by_label = {r["label"]: r for r in result["cells"]}
  # grid point 1, seed s: last two evals (epochs 9, 10) = 10 + s + 9.5
  assert by_label["mqes_q beta3.0"]["mean"] == pytest.approx(10 + 0.5 + 9.5)
  assert by_label["mqes_q beta3.0"]["seeds"] == 2 and by_label["mqes_q beta3.0"]["complete"]
  header = md_header(Path(result["results_md"]).read_text())
  assert "mqes_g exploration_ratio=0.4 mean ± std" in header
  assert "mqes_q paper (gym v2)" in header


def test_cli_plugin(sweep, tmp_path, capsys):
  root, _ = sweep
  parser = argparse.ArgumentParser()
  rp.add_arguments(parser)
  ns = parser.parse_args([str(root), "--out", str(tmp_path / "cli"), "--last-epochs", "3", "--bootstrap", "200",
                          "--seed", "4", "--no-plots"])
  assert rp.run(ns) == 0
  out = capsys.readouterr().out
  assert "results.md" in out and (tmp_path / "cli" / "results.csv").exists()
  assert parser.parse_args([str(root)]).last_epochs == rp.DEFAULT_LAST_EPOCHS
  assert isinstance(rp.HELP, str) and "\n" not in rp.HELP
  assert rp.run(parser.parse_args([str(tmp_path / "empty_nothing")])) == 2


def test_hyper_columns_and_runs_without_metrics(tmp_path):
  """A grid run with varying config-field columns (no grid column) is split by them; a run with a
  config.json but no metrics.csv yet is reported as incomplete, with no numbers."""
  run = tmp_path / "grid_ratio"
  run.mkdir()
  (run / "config.json").write_text(json.dumps(make_config("sparse_ant", "mqes_g", seeds=3, steps=500)))
  with open(run / "metrics.csv", "w") as f:
    f.write("seed,epoch,env_steps,eval_return,train_return,exploration_ratio,alpha\n")
    for e in range(1, 6):
      for ratio in (0.4, 1.2):
        f.writelines(f"{s},{e},{e * 100},{ratio * 10 + s},0,{ratio},{0.1 * e}\n" for s in range(3))
  waiting = tmp_path / "waiting"
  waiting.mkdir()
  (waiting / "config.json").write_text(json.dumps(make_config("sparse_ant", "dsac", steps=500)))
  result = rp.report(tmp_path, last_epochs=2, bootstrap=200, seed=0)
  by_label = {r["label"]: r for r in result["cells"]}
  assert sorted(by_label) == ["dsac", "mqes_g exploration_ratio=0.4", "mqes_g exploration_ratio=1.2"]
  assert by_label["mqes_g exploration_ratio=1.2"]["mean"] == pytest.approx(13.0)
  assert by_label["mqes_g exploration_ratio=0.4"]["complete"]
  waiting_cell = by_label["dsac"]
  assert not waiting_cell["complete"] and "no metrics yet" in waiting_cell["status"]
  assert np.isnan(waiting_cell["mean"]) and waiting_cell["seeds"] == 0
  md = Path(result["results_md"]).read_text()
  row, header = md_row(md, "sparse_ant"), md_header(md)
  assert row[header.index("dsac mean ± std")] == "n/a " + rp.INCOMPLETE_MARK
  assert row[header.index("dsac paper (gym v2)")] == "60.3 ± 8.4"
  assert row[header.index("mqes_g paper (gym v2)")] == "66.4 ± 7.4"
  assert Path(result["plots"]["sparse_ant"]).exists()


def test_runner_grid_format(tmp_path):
  """As runner.train_run(grid=...) writes: config.json carries "grid": [points], metrics.csv one
  column per grid field; a grid point's fields are always in its label, even for a 1-point grid."""
  run = tmp_path / "ant_mqes_g_grid"
  config = make_config("ant", "mqes_g", seeds=2) | {"grid": [{"exploration_ratio": 0.4}, {"exploration_ratio": 1.6}]}
  run.mkdir()
  (run / "config.json").write_text(json.dumps(config))
  with open(run / "metrics.csv", "w") as f:
    f.write("seed,epoch,env_steps,eval_return,train_return,critic_loss,exploration_ratio\n")
    for e in range(1, 11):
      for ratio in (0.4, 1.6):
        f.writelines(f"{s},{e},{e * 100},{100 * ratio + s},0,1.0,{ratio}\n" for s in range(2))
  # the plain run at the default ratio is labelled alike
  write_run(tmp_path / "ant_mqes_g", make_config("ant", "mqes_g", seeds=2), {0: 5.0, 1: 6.0})
  one = tmp_path / "ant_mqes_q_beta"
  one.mkdir()
  (one / "config.json").write_text(json.dumps(make_config("ant", "mqes_q", seeds=2) | {"grid": [{"beta": 3.0}]}))
  with open(one / "metrics.csv", "w") as f:
    f.write("seed,epoch,env_steps,eval_return,train_return,beta\n")
    for e in range(1, 11):
      f.writelines(f"{s},{e},{e * 100},{7 + s},0,3.0\n" for s in range(2))
  pending = tmp_path / "pending"
  pending.mkdir()
  (pending / "config.json").write_text(json.dumps(
      make_config("ant", "doac", seeds=2) | {"grid": [{"beta": 0.5}, {"beta": 1.0}]}))
  result = rp.report(tmp_path, last_epochs=2, bootstrap=200, plots=False)
  by_label = {r["label"]: r for r in result["cells"]}
  assert sorted(by_label) == ["doac beta=0.5", "doac beta=1", "mqes_g exploration_ratio=0.4",
                              "mqes_g exploration_ratio=0.8", "mqes_g exploration_ratio=1.6", "mqes_q beta=3"]
  assert by_label["mqes_g exploration_ratio=1.6"]["mean"] == pytest.approx(160.5)
  assert by_label["mqes_g exploration_ratio=0.8"]["mean"] == pytest.approx(6.0)  # last 2 of write_run: s, s+1
  assert by_label["mqes_q beta=3"]["mean"] == pytest.approx(7.5) and by_label["mqes_q beta=3"]["complete"]
  assert not by_label["doac beta=1"]["complete"] and "no metrics yet" in by_label["doac beta=1"]["status"]


@pytest.mark.parametrize("tail,name", [("", "metrics.csv"), ("0,12,1200,5", "metrics.csv"),
                                       ("", "metrics.csv.xz")])
def test_reads_what_the_runner_writes(tail, name, tmp_path):
  """metrics.csv produced by the runner's own row/CSV functions (host side only, nothing compiled),
  whole, with a torn last line (a kill mid-append), which is not a row, or xz-compressed, as
  results kept in git are."""
  import lzma

  from mqes_jax import runner
  from mqes_jax.config import TrainConfig

  config = TrainConfig(task="ant", algo="mqes_g", steps=1000, seeds=3)
  grid = [{"exploration_ratio": 0.4}, {"exploration_ratio": 1.2}]
  members = runner.grid_members(config, grid)
  epochs, n = config.num_epochs, len(members)
  target = np.array([10.0 * (1 + j // config.seeds) + j % config.seeds for j in range(n)])
  metrics = {
      "env_steps": np.tile(np.arange(1, epochs + 1, dtype=np.int32)[:, None] * 100, (1, n)),
      "eval_return": np.tile(target[None, :], (epochs, 1)).astype(np.float32),
      "train_return": np.full((epochs, n), np.nan, np.float32),
      "critic_loss": np.ones((epochs, n), np.float32),
  }
  metrics["eval_return"][::2] = np.nan  # every other epoch without an evaluation
  run = tmp_path / "run"
  run.mkdir()
  (run / "config.json").write_text(json.dumps(runner._run_record(config, grid)))
  text = runner.rows_to_csv(runner.metrics_rows(metrics, members, 0)) + tail
  if name.endswith(".xz"):
    (run / name).write_bytes(lzma.compress(text.encode()))
  else:
    (run / name).write_text(text)
  result = rp.report(tmp_path, last_epochs=3, bootstrap=100, plots=False)
  by_label = {r["label"]: r for r in result["cells"]}
  assert sorted(by_label) == ["mqes_g exploration_ratio=0.4", "mqes_g exploration_ratio=1.2"]
  for ratio, base in (("0.4", 10.0), ("1.2", 20.0)):
    r = by_label[f"mqes_g exploration_ratio={ratio}"]
    assert r["seeds"] == 3 and r["complete"] and r["steps_min"] == 1000
    assert r["mean"] == pytest.approx(base + 1.0)
    assert all(used == 3 for _, used in r["scores"].values())


def test_difference_interval_and_verdicts():
  # constant groups: every resample has the same means, so the interval is the exact difference
  assert rp.difference_ci([5.0, 5.0, 5.0], [2.0, 2.0], reps=200, rng=0) == (3.0, 3.0, 3.0)
  lo_a, hi_b = [10.0, 11.0, 12.0, 13.0, 14.0], [0.0, 1.0, 2.0, 3.0, 4.0]
  d, lo, hi = rp.difference_ci(lo_a, hi_b, reps=4000, rng=1)
  # resampled means stay inside each group's range, so the interval lies in [10 - 4, 14 - 0]
  assert d == 10.0 and 6.0 <= lo < d < hi <= 14.0
  assert rp.ordering_verdict(lo, hi) == "supports"
  assert rp.ordering_verdict(*rp.difference_ci(hi_b, lo_a, reps=4000, rng=1)[1:]) == "contradicts"
  same = [1.0, 5.0, 2.0, 8.0, 3.0]
  d, lo, hi = rp.difference_ci(same, same, reps=4000, rng=2)
  assert d == 0.0 and lo < 0 < hi and rp.ordering_verdict(lo, hi) == "cannot tell"
  # brute force: a = {0, 2} resampled (2 draws) has mean 0, 1, 1, 2 with equal weight; b = {0}
  boots = [rp.difference_ci([0.0, 2.0], [0.0], reps=1, rng=s)[1] for s in range(400)]
  assert set(np.round(boots, 9)) == {0.0, 1.0, 2.0}
  assert abs(np.mean(np.isclose(boots, 1.0)) - 0.5) < 0.1


def test_orderings_section(sweep):
  _, result = sweep
  md = Path(result["results_md"]).read_text()
  assert "## The paper's orderings" in md
  with open(result["orderings_csv"]) as f:
    rows = {(r["task"], r["claim"]): r for r in csv.DictReader(f)}
  # ant: mqes_g (8 seeds, mean 45) vs dsac (5 seeds, mean 23 with one seed at 100): judged
  r = rows[("ant", "mqes_g >= dsac")]
  assert float(r["difference"]) == pytest.approx(np.mean(ANT_MQES_G) - np.mean(ANT_DSAC))
  assert float(r["lo"]) < float(r["difference"]) < float(r["hi"])
  assert r["verdict"] == rp.ordering_verdict(float(r["lo"]), float(r["hi"]))
  # ant/sac has 4 of 5 seeds and point_mass/dsac 6 of 10 epochs: not judged
  assert rows[("ant", "dsac >= sac")]["verdict"].startswith("not judged")
  assert rows[("point_mass", "mqes_g >= dsac")]["verdict"].startswith("not judged")
  assert ("ant", "mqes_q >= dsac") not in rows  # no mqes_q cell


def test_changed_physics_is_reported_as_a_task_of_its_own(tmp_path):
  # hopper with the task's own solver and the paper's one environment per seed, all four algorithms
  # again with the line search capped, and again with 4 environments per seed
  for algo, base in (("sac", 10.0), ("dsac", 20.0), ("mqes_g", 30.0), ("mqes_q", 40.0)):
    scores = {s: base + s for s in range(5)}
    write_run(tmp_path / f"own_{algo}", make_config("hopper", algo, physics_iterations=None,
                                                    physics_ls_iterations=None, num_envs=1), scores)
    write_run(tmp_path / f"ls4_{algo}", make_config("hopper", algo, physics_ls_iterations=4),
              {s: v + 100.0 for s, v in scores.items()})
    write_run(tmp_path / f"ne4_{algo}", make_config("hopper", algo, num_envs=4),
              {s: v + 200.0 for s, v in scores.items()})
  result = rp.report(tmp_path, last_epochs=2, bootstrap=100, plots=False)
  cells = {(r["task"], r["label"]): r for r in result["cells"]}
  variant = "hopper [physics_ls_iterations=4]"
  protocol = "hopper [num_envs=4]"
  assert set(cells) == {(t, a) for t in ("hopper", variant, protocol) for a in ("sac", "dsac", "mqes_g", "mqes_q")}
  assert cells[(variant, "sac")]["mean"] == pytest.approx(cells[("hopper", "sac")]["mean"] + 100.0)
  assert cells[(protocol, "sac")]["mean"] == pytest.approx(cells[("hopper", "sac")]["mean"] + 200.0)
  # the paper's hopper row sits beside both, and the orderings are judged within each task
  assert cells[(variant, "mqes_g")]["paper_mean"] == cells[("hopper", "mqes_g")]["paper_mean"] is not None
  verdicts = {(o["task"], o["claim"]): o["verdict"] for o in rp.orderings(result["cells"], reps=200)}
  assert verdicts[(variant, "mqes_g >= dsac")] == verdicts[("hopper", "mqes_g >= dsac")] == "supports"
  assert variant in Path(result["results_md"]).read_text()
  from mqes_jax.config import PHYSICS_FIELDS

  assert rp.PHYSICS_FIELDS == PHYSICS_FIELDS


def test_report_imports_neither_jax_nor_matplotlib():
  # mqes_jax/__init__.py imports the trainer (JAX): stand in an empty package for it, so that
  # only the report's own imports (and the modules they import) run
  import subprocess
  import sys

  package = Path(rp.__file__).resolve().parents[1]
  code = ("import sys, types\n"
          "pkg = types.ModuleType('mqes_jax')\n"
          f"pkg.__path__ = [{str(package)!r}]\n"
          "sys.modules['mqes_jax'] = pkg\n"
          "import mqes_jax.report\n"
          "print(sorted(m for m in ('jax', 'jaxlib', 'matplotlib') if m in sys.modules))\n")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
  assert out.stdout.strip() == "[]"


def test_paper_table_lays_ours_over_the_papers_per_cell(sweep):
  """paper_table.md: per cell a row of ours (mean ± std, IQM [CI], † where incomplete) over the
  paper's; columns the algorithms in the paper's order; a cell without an algorithm says so; the
  orderings' verdicts as orderings.csv has them."""
  _, result = sweep
  lines = Path(result["paper_table_md"]).read_text().splitlines()
  rows = {c[0]: c[1:] for c in ([x.strip() for x in line.strip("|").split("|")] for line in lines)
          if len(c) > 1}
  assert rows["cell (budget)"] == ["SAC", "DSAC", "MQES_G"]  # no mqes_q cell in the sweep
  cells = {(c["task"], c["algo"]): c for c in result["cells"]}
  dsac = cells[("ant", "dsac")]
  ours = rows["Ant (250k), ours"]
  assert ours[1] == (f"{dsac['mean']:.1f} ± {dsac['std']:.1f} (IQM {dsac['iqm']:.1f} "
                     f"[{dsac['iqm_lo']:.1f}, {dsac['iqm_hi']:.1f}])")
  assert ours[0].endswith("†") and not ours[1].endswith("†")  # ant/sac: 4 of 5 seeds
  assert rows["Ant, paper"] == ["276.0 ± 24.5", "456.5 ± 52.2", "507.5 ± 12.2"]
  assert rows["point_mass (—), ours"][0] == "not run yet"  # point_mass has dsac and mqes_g only
  assert "point_mass, paper" not in rows  # not one of the paper's tasks
  with open(result["orderings_csv"]) as f:
    verdict = {(r["task"], r["claim"]): r for r in csv.DictReader(f)}
  header = rows["cell"]
  assert header == ["MQES_G >= DSAC", "MQES_Q >= DSAC", "DSAC >= SAC"]
  ant = rows["Ant"]
  assert ant[1] == "not run yet" and ant[2].startswith("not judged")
  judged = verdict[("ant", "mqes_g >= dsac")]
  words = {"supports": "supported", "contradicts": "contradicted", "cannot tell": "can't tell"}
  assert ant[0].startswith(words[judged["verdict"]] + ": ")


def test_runs_differing_only_in_scheduling_settings_are_one_cell(tmp_path):
  """Scheduling settings (field_names.SCHEDULING_FIELDS) change no number: seeds of runs that
  differ only in them are pooled; a run with another learning rate stays a cell of its own."""
  from mqes_jax.field_names import SCHEDULING_FIELDS

  assert set(SCHEDULING_FIELDS) <= rp.IGNORED_CONFIG_FIELDS
  write_run(tmp_path / "a", make_config("ant", "sac", seeds=2, seed=0), {0: 10.0, 1: 20.0})
  write_run(tmp_path / "b", make_config("ant", "sac", seeds=2, seed=2, physics_threads=8,
                                        overlap_physics=True, overlap_evaluation=True),
            {2: 30.0, 3: 40.0})
  other = make_config("ant", "sac", seeds=2, seed=4)
  other["learning"]["learning_rate"] = 1e-3
  write_run(tmp_path / "c", other, {4: 90.0, 5: 90.0})
  cells = {r["label"]: r for r in rp.report(tmp_path, last_epochs=K, plots=False)["cells"]}
  assert len(cells) == 2
  pooled = next(r for r in cells.values() if r["seeds"] == 4)
  assert pooled["mean"] == pytest.approx(25.0) and sorted(pooled["seed_ids"]) == [0, 1, 2, 3]
