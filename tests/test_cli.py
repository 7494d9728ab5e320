"""`mqes-jax train` end to end on an MJX task: files written, JSON summary on stdout."""

import csv
import json
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_train_on_mjx_task_writes_results(tmp_path, subprocess_env):
  out = tmp_path / "run"
  env = subprocess_env()
  cmd = [sys.executable, "-m", "mqes_jax.cli", "train", "--task", "inverted_pendulum", "--algo", "dsac",
         "--seeds", "2", "--steps", "300", "--warmup-steps", "100", "--hidden-sizes", "32,32",
         "--batch-size", "32", "--num-quantiles", "5", "--out", str(out), "--no-progress"]
  done = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=600, env=env)
  assert done.returncode == 0, done.stderr[-3000:]
  lines = done.stdout.strip().splitlines()
  assert len(lines) == 1, done.stdout  # stdout is exactly the JSON summary line
  summary = json.loads(lines[0])
  assert summary["seeds"] == [0, 1] and len(summary["final_eval_return"]) == 2
  assert summary["env_steps_per_s"] > 0 and summary["wall_s"] > 0
  assert str(out) in done.stderr  # says where the results are
  config = json.loads((out / "config.json").read_text())
  assert config["task"] == "inverted_pendulum" and config["hidden_sizes"] == [32, 32]
  with open(out / "metrics.csv") as f:
    rows = list(csv.DictReader(f))
  assert {"seed", "env_steps", "eval_return"} <= set(rows[0])
  assert len(rows) == 2 * 3 and {r["seed"] for r in rows} == {"0", "1"}
  assert [int(r["env_steps"]) for r in rows if r["seed"] == "0"] == [100, 200, 300]
  finals = [float(r["eval_return"]) for r in rows if r["env_steps"] == "300"]
  assert finals == summary["final_eval_return"]


def test_every_subcommand_help_renders_from_any_directory(tmp_path, monkeypatch):
  # argparse %-formats help text; a literal "%" in a docstring used to crash `--help`.
  from mqes_jax import cli

  monkeypatch.chdir(tmp_path)  # `bench` lives in benchmarks/, outside the installed package
  parser = cli.build_parser()
  sub = next(a for a in parser._actions if isinstance(a, __import__("argparse")._SubParsersAction))
  assert {"train", "sweep", "report", "calibrate-sparse", "bench", "tasks", "algos"} <= set(sub.choices)
  assert "99.9%" in parser.format_help()
  for name, p in sub.choices.items():
    assert p.format_help().startswith("usage: "), name
