"""Checkpoint/resume, sweeps that survive a kill, and seed sharding over simulated devices."""

import csv
import dataclasses
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from mqes_jax.config import TrainConfig
from mqes_jax.runner import train_run
from mqes_jax.sweep import load_sweep

CFG = TrainConfig(task="point_mass", algo="sac", steps=900, warmup_steps=200, hidden_sizes=(16, 16),
                  batch_size=32, epochs_per_chunk=3, seeds=4)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
  out = tmp_path_factory.mktemp("full")
  train_run(CFG, out, progress=False)
  return out


@pytest.mark.slow
def test_resume_equals_uninterrupted_bit_exact(uninterrupted, tmp_path):
  first = train_run(CFG, tmp_path, progress=False, max_chunks=1, checkpoint_every_s=0)
  assert first.summary is None and not (tmp_path / "summary.json").exists()
  second = train_run(CFG, tmp_path, progress=False)
  assert not second.skipped
  assert (tmp_path / "metrics.csv").read_text() == (uninterrupted / "metrics.csv").read_text()
  third = train_run(CFG, tmp_path, progress=False)
  assert third.skipped  # finished: nothing recomputed


@pytest.mark.slow
def test_a_run_killed_mid_append_resumes_to_the_uninterrupted_metrics(uninterrupted, tmp_path):
  # metrics.csv grows by appends: a kill can leave rows past the newest checkpoint (their chunk
  # is run again) and a torn last line. Neither may survive the resume.
  train_run(CFG, tmp_path, progress=False, max_chunks=1, checkpoint_every_s=0)
  whole = (uninterrupted / "metrics.csv").read_text().splitlines(keepends=True)
  done = len((tmp_path / "metrics.csv").read_text().splitlines())
  past = whole[done:done + CFG.seeds * CFG.epochs_per_chunk]  # the next chunk's rows
  nxt = whole[done + len(past)]
  torn = nxt[:nxt.index(",") + 1]  # cut before its epoch: a seed and nothing else
  with open(tmp_path / "metrics.csv", "a") as f:
    f.write("".join(past) + torn)
  train_run(CFG, tmp_path, progress=False)
  assert (tmp_path / "metrics.csv").read_text() == "".join(whole)


@pytest.mark.slow
def test_a_run_killed_after_its_final_params_and_before_its_summary_runs_its_last_chunk_again(
    uninterrupted, tmp_path, monkeypatch):
  # The final checkpoint holds params only; a run that stopped right after it (no summary.json)
  # resumes from the state before it and ends as the uninterrupted run did.
  import mqes_jax.runner as runner_module
  from mqes_jax import checkpoint

  real_write = runner_module.atomic_write_text

  def killed_at_summary(path, text):
    if Path(path).name == "summary.json":
      raise KeyboardInterrupt
    real_write(path, text)

  monkeypatch.setattr(runner_module, "atomic_write_text", killed_at_summary)
  with pytest.raises(KeyboardInterrupt):
    train_run(CFG, tmp_path, progress=False, checkpoint_every_s=0)
  monkeypatch.undo()
  last = CFG.num_epochs - CFG.epochs_per_chunk
  assert checkpoint.all_epochs(tmp_path) == [last, CFG.num_epochs]
  said = []
  resumed = train_run(CFG, tmp_path, progress=False, log=said.append)
  [note] = [line for line in said if "holds only the final params" in line]
  assert note.endswith(f"resuming from epoch {last}")
  assert resumed.epochs_run == CFG.epochs_per_chunk
  assert (tmp_path / "metrics.csv").read_text() == (uninterrupted / "metrics.csv").read_text()
  assert checkpoint.all_epochs(tmp_path) == [CFG.num_epochs]


@pytest.mark.slow
def test_sharded_over_four_devices_equals_one_device(uninterrupted, tmp_path):
  assert jax.device_count() == 4, "tests/conftest.py simulates 4 host devices"
  one = train_run(CFG, tmp_path, progress=False, devices=jax.devices()[:1])
  assert one.summary["devices"] == 1
  # Per-device batches of 1 seed vs one batch of 4 change matmul shapes, hence float rounding:
  # equal to float precision, not bitwise.
  read = lambda p: list(csv.DictReader((p / "metrics.csv").read_text().splitlines()))
  a, b = read(tmp_path), read(uninterrupted)
  assert [(r["seed"], r["epoch"]) for r in a] == [(r["seed"], r["epoch"]) for r in b]
  for k in ("eval_return", "critic_loss", "actor_loss", "train_return"):
    x = np.array([float(r[k]) if r[k] else np.nan for r in a])
    y = np.array([float(r[k]) if r[k] else np.nan for r in b])
    np.testing.assert_allclose(x, y, rtol=1e-3, atol=1e-3, equal_nan=True, err_msg=k)
  import json

  assert json.loads((uninterrupted / "summary.json").read_text())["devices"] == 4


@pytest.mark.slow
def test_two_processes_with_disagreeing_clocks_train_as_one_program(uninterrupted, tmp_path, two_processes):
  # The multi-host path (jax.distributed) as two processes of 2 simulated devices each. A process
  # that stopped or checkpointed on its own clock while the other ran a chunk would leave both
  # waiting in mismatched collectives; process 0 decides for both, and the result is the
  # one-process run on 4 devices, bit for bit. Each process also builds an MJX task: its model must
  # be on the process's own devices (the worker asserts it).
  import json

  two_processes(CFG, tmp_path, devices_per_process=2)
  assert (tmp_path / "metrics.csv").read_text() == (uninterrupted / "metrics.csv").read_text()
  from mqes_jax import checkpoint

  assert checkpoint.latest_epoch(tmp_path) == CFG.num_epochs
  assert json.loads((tmp_path / "summary.json").read_text())["devices"] == 4


def test_members_that_do_not_divide_over_several_processes_are_refused(monkeypatch):
  from mqes_jax.runner import seed_mesh

  notes = []
  assert seed_mesh(3, None, notes.append).devices.size == 3 and "3 seeds do not divide" in notes[0]
  monkeypatch.setattr(jax, "process_count", lambda: 2)
  with pytest.raises(ValueError, match="3 members .* 4 devices of 2 processes"):
    seed_mesh(3, None, notes.append)
  assert seed_mesh(8, None, notes.append).devices.size == 4


def test_sharded_chunks_feed_back_with_zero_size_leaves():
  # MJX states hold zero-size leaves (hopper's act, history, eq_active...); left to XLA a chunk returns
  # them replicated, and the next call of the chunk, compiled for seed-sharded inputs, refuses them.
  import jax.numpy as jnp

  from mqes_jax.runner import make_chunk_fn, seed_mesh, seed_sharding

  class ZeroSizeLeafTrainer:
    def run_epochs(self, states, epochs, batched):
      metrics = {"x": jnp.broadcast_to(states["x"][:, 0], (epochs.shape[0], states["x"].shape[0]))}
      return {"x": states["x"] + 1.0, "empty": states["empty"] * 2.0}, metrics

  mesh = seed_mesh(4, None, print)
  assert mesh.devices.size == 4
  states = jax.device_put({"x": jnp.zeros((4, 3)), "empty": jnp.zeros((4, 0))}, seed_sharding(mesh))
  chunk = make_chunk_fn(ZeroSizeLeafTrainer(), 2, mesh)
  compiled = chunk.lower(states, jnp.int32(0)).compile()
  for first in (0, 2, 4):
    states, metrics = compiled(states, jnp.int32(first))
  np.testing.assert_array_equal(states["x"], 3.0)
  np.testing.assert_array_equal(metrics["x"], 2.0 * np.ones((2, 4)))
  assert all(leaf.sharding.spec == jax.sharding.PartitionSpec("seeds") for leaf in jax.tree.leaves(states))


@pytest.mark.slow
def test_grid_of_traced_settings_runs_as_members(tmp_path):
  cfg = dataclasses.replace(CFG, algo="mqes_g", seeds=2, steps=300, num_quantiles=5)
  grid = [{"exploration_ratio": 0.0}, {"exploration_ratio": 0.8}]
  result = train_run(cfg, tmp_path, progress=False, grid=grid)
  rows = result.rows
  assert {(r["seed"], r["exploration_ratio"]) for r in rows} == {(s, g) for s in (0, 1) for g in (0.0, 0.8)}
  shift = {g: [r["shift_sigma_norm"] for r in rows if r["exploration_ratio"] == g and r["epoch"] > 2] for g in (0.0, 0.8)}
  assert max(shift[0.0]) == 0.0 and min(shift[0.8]) > 0.0


@pytest.mark.parametrize("path", sorted(Path(__file__).parent.parent.glob("experiments/*.toml")), ids=lambda p: p.stem)
def test_shipped_sweep_files_load_with_their_tasks_and_algorithms(path):
  # The README's commands name these files; a typo in one would surface only at launch.
  import tomllib

  spec = tomllib.loads(path.read_text())
  sweep = load_sweep(path)
  assert {t for c in sweep.cells for t in c.task.split("+")} == set(spec["tasks"])  # shared programs join names
  cell_algos = {a for c in sweep.cells for a in c.algo.split("+")}
  assert cell_algos == set(spec["algos"]), (cell_algos, spec["algos"])
  for c in sweep.cells:
    assert 0 <= c.config.warmup_steps < c.config.steps, (c.name, c.config.warmup_steps, c.config.steps)


def test_bad_sweep_files_are_refused_before_compiling(tmp_path):
  f = tmp_path / "bad.toml"
  f.write_text('tasks = ["point_mass"]\nalgos = ["sac"]\n[grid]\nhidden_sizes = [[8], [16]]\n')
  with pytest.raises(ValueError, match="not a traced hyperparameter"):
    load_sweep(f)
  f.write_text('tasks = ["nope"]\nalgos = ["sac"]\n')
  with pytest.raises(ValueError, match="valid tasks"):
    load_sweep(f)
  f.write_text('tasks = ["point_mass"]\nalgos = ["sac"]\n[config]\nstepz = 3\n')
  with pytest.raises(ValueError, match="unknown setting.*'stepz'"):
    load_sweep(f)
  f.write_text('tasks = ["point_mass"]\nalgos = ["sac"]\n[config]\nseeds = 2\n')  # would be overwritten by 5
  with pytest.raises(ValueError, match=r"\[config\] sets \['seeds'\].*top level"):
    load_sweep(f)


def test_share_programs_runs_all_algorithms_of_a_task_in_one_program(tmp_path):
  f = tmp_path / "shared.toml"
  f.write_text('tasks = ["point_mass", "hopper"]\nalgos = ["sac", "dsac", "mqes_g", "oac", "mqes_q"]\n'
               'share_programs = true\n[grid]\nbeta = [1.0, 1.6]\n')
  sweep = load_sweep(f)
  names = [c.name for c in sweep.cells]
  assert names == ["point_mass/sac+dsac+mqes_g+oac+mqes_q", "hopper/sac+dsac+mqes_g+oac+mqes_q"]
  cell = sweep.cells[0]
  assert cell.config.algo == "sac"
  algos = ("sac", "dsac", "mqes_g", "oac", "mqes_q")
  assert list(cell.grid) == [{"beta": b, "algo": a} for b in (1.0, 1.6) for a in algos]
  # without the option: one cell per algorithm, as before
  f.write_text('tasks = ["point_mass"]\nalgos = ["sac", "dsac"]\n')
  assert [c.name for c in load_sweep(f).cells] == ["point_mass/sac", "point_mass/dsac"]
  assert [c.name for c in load_sweep(f, {"share_programs": True}).cells] == ["point_mass/sac+dsac"]
  f.write_text('tasks = ["point_mass"]\nalgos = ["dsac", "mqes_g"]\nshare_programs = true\n'
               '[algo.mqes_g]\nnum_samples = 4\n')
  with pytest.raises(ValueError, match="share a program.*settings differ"):
    load_sweep(f)
  # a task and its sparse variant with the same settings: one program, members labelled by task
  f.write_text('tasks = ["sparse_point_mass", "hopper", "point_mass", "sparse_hopper"]\nalgos = ["sac", "dsac"]\n'
               'share_programs = true\n[task.hopper]\nsteps = 2000\n')
  cells = load_sweep(f).cells
  assert [c.name for c in cells] == ["sparse_point_mass+point_mass/sac+dsac", "hopper/sac+dsac", "sparse_hopper/sac+dsac"]
  assert cells[0].config.task == "sparse_point_mass"
  assert list(cells[0].grid) == [{"task": t, "algo": a} for t in ("sparse_point_mass", "point_mass") for a in ("sac", "dsac")]
  assert [c.name for c in load_sweep(f, {"share_programs": False}).cells][:2] == ["sparse_point_mass/sac", "sparse_point_mass/dsac"]
  f.write_text('tasks = ["point_mass"]\nalgos = ["sac"]\n[grid]\ntask = ["point_mass"]\n')
  with pytest.raises(ValueError, match="grid.task is not allowed"):
    load_sweep(f)


SWEEP = """
name = "killme"
tasks = ["point_mass"]
algos = ["sac", "dsac"]
seeds = 2
[config]
steps = 1500
warmup_steps = 200
hidden_sizes = [16, 16]
batch_size = 32
epochs_per_chunk = 1
"""


def _sweep_cmd(path, out):
  return [sys.executable, "-m", "mqes_jax.cli", "sweep", str(path), "--out", str(out), "--no-progress",
          "--checkpoint-every", "0"]


@pytest.mark.slow
def test_sweep_killed_midway_then_rerun_completes_every_cell_once(tmp_path, subprocess_env):
  path = tmp_path / "killme.toml"
  path.write_text(textwrap.dedent(SWEEP))
  out = tmp_path / "out"
  proc = subprocess.Popen(_sweep_cmd(path, out), env=subprocess_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
  second_cell = out / "point_mass" / "dsac" / "checkpoints"
  deadline = time.time() + 300
  while time.time() < deadline and proc.poll() is None:
    if second_cell.exists() and any(p.name.isdigit() for p in second_cell.iterdir()):
      break
    time.sleep(0.2)
  assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
  proc.send_signal(signal.SIGKILL)  # no chance to clean up
  proc.wait()
  assert (out / "point_mass" / "sac" / "summary.json").exists()
  assert not (out / "point_mass" / "dsac" / "summary.json").exists()
  # a kill can land inside an atomic write; its temporary file must not outlive the rerun
  (out / "point_mass" / "dsac" / ".metrics.csv.tmp99999999").write_text("seed,epoch\n0,")

  done = subprocess.run(_sweep_cmd(path, out), check=False, env=subprocess_env(), capture_output=True, text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-2000:]
  assert "point_mass/sac: already finished; skipping" in done.stderr.replace(str(out) + "/", "")
  assert "resuming" in done.stderr
  for algo in ("sac", "dsac"):
    with open(out / "point_mass" / algo / "metrics.csv") as f:
      keys = [(r["seed"], r["epoch"]) for r in csv.DictReader(f)]
    assert sorted(keys) == sorted({(str(s), str(e)) for s in (0, 1) for e in range(1, 16)})  # each exactly once
  assert (out / "report" / "results.md").exists() and (out / "report" / "point_mass.png").exists()
  assert not list(out.rglob("*.tmp*"))  # no half-written file left behind


def test_set_overrides_every_cell_with_typed_values(tmp_path):
  from mqes_jax.sweep import parse_settings

  settings = parse_settings(["overlap_evaluation=true", "beta = 2.0", "eval_every=5"])
  assert settings == {"overlap_evaluation": True, "beta": 2.0, "eval_every": 5}
  f = tmp_path / "s.toml"
  f.write_text('tasks = ["point_mass"]\nalgos = ["sac", "dsac"]\n[config]\neval_every = 2\n')
  cells = load_sweep(f, settings).cells
  assert all(c.config.overlap_evaluation and c.config.eval_every == 5 and c.config.exploration.beta == 2.0
             for c in cells)
  for bad in ("overlap_evaluation", "=3", "beta=two"):
    with pytest.raises(ValueError, match="NAME=VALUE"):
      parse_settings([bad])
  with pytest.raises(ValueError, match="unknown setting.*'betta'"):
    load_sweep(f, parse_settings(["betta=1.0"]))


@pytest.mark.slow
def test_deadline_stops_after_a_whole_chunk_checkpointed_and_resumes_bit_exact(uninterrupted, tmp_path, monkeypatch):
  # A clock that reads "far past the deadline" from its second reading on: the run must finish the
  # chunk it started, checkpoint it, and stop; resuming then completes it exactly as uninterrupted.
  import time as real_time
  import types

  from mqes_jax import checkpoint, runner

  readings = []
  fake_time = lambda: (readings.append(1), 0.0 if len(readings) == 1 else 1e9)[1]
  monkeypatch.setattr(runner, "time", types.SimpleNamespace(time=fake_time, perf_counter=real_time.perf_counter))
  logs = []
  first = train_run(CFG, tmp_path, progress=False, stop_at=100.0, log=logs.append)
  assert first.summary is None and len(first.rows) == CFG.chunk_epochs * CFG.seeds
  # without a progress bar the log keeps each chunk's time per sequential step (device runs' logs)
  assert [line.split(":")[0] for line in logs if "ms per step" in line] == [
      f"epochs 0-{CFG.chunk_epochs}" + (" (warm-up)" if CFG.chunk_epochs <= CFG.warmup_epochs else "")]
  assert checkpoint.latest_epoch(tmp_path) == CFG.chunk_epochs
  monkeypatch.undo()
  train_run(CFG, tmp_path, progress=False)
  assert (tmp_path / "metrics.csv").read_text() == (uninterrupted / "metrics.csv").read_text()


def test_stop_after_must_be_positive(tmp_path, capsys):
  from mqes_jax import cli

  f = tmp_path / "s.toml"
  f.write_text('tasks = ["point_mass"]\nalgos = ["sac"]\n')
  assert cli.main(["sweep", str(f), "--stop-after", "0", "--out", str(tmp_path / "o")]) == 2
  assert "--stop-after must be > 0 seconds, got 0.0" in capsys.readouterr().err
  assert cli.main(["sweep", str(f), "--checkpoint-every", "-5", "--out", str(tmp_path / "o")]) == 2
  assert "--checkpoint-every must be a number of seconds >= 0, got -5.0" in capsys.readouterr().err
  assert not (tmp_path / "o").exists()  # refused before any run folder or compile


def test_a_cell_whose_compile_would_end_past_the_deadline_is_not_started(tmp_path, monkeypatch):
  # Three cells; each (stubbed) run takes 100 s of the clock and reports a 100 s compile. Deadline
  # 150 s: the first cell starts (no compile seen yet), the second would compile past it.
  import types

  import mqes_jax.report as report_module
  from mqes_jax import runner
  from mqes_jax import sweep as sweep_module

  now = [0.0]

  def clock():
    return now[0]

  started = []

  def fake_train_run(config, out, **kwargs):
    started.append(config.algo)
    now[0] += 100.0
    return runner.RunResult(summary={"compile_s": 100.0}, skipped=False, compile_s=100.0,
                            epoch=config.num_epochs, epochs_run=config.num_epochs)

  monkeypatch.setattr(sweep_module, "time", types.SimpleNamespace(time=clock, perf_counter=clock))
  monkeypatch.setattr(runner, "train_run", fake_train_run)
  monkeypatch.setattr(report_module, "report", lambda *a, **k: {})
  spec = tmp_path / "s.toml"
  spec.write_text(f'name = "s"\ntasks = ["point_mass"]\nalgos = ["sac", "dsac", "mqes_g"]\nout = "{tmp_path / "out"}"\n')
  logs = []
  sweep_module.run_sweep(load_sweep(spec), progress=False, log=logs.append, stop_at=150.0)
  assert started == ["sac"]
  assert any("a compile (~100s, as the last cell's) would end past it: cells 2-3 not started" in line for line in logs)
  # with time for one more compile, the second cell starts and the third does not
  now[0], started[:] = 0.0, []
  sweep_module.run_sweep(load_sweep(spec), progress=False, log=logs.append, stop_at=260.0)
  assert started == ["sac", "dsac"]


def test_a_cell_stopped_at_the_deadline_is_logged_as_not_finished(tmp_path, monkeypatch):
  # A (stubbed) run resumed at epoch 2 that ran 3 more epochs in 100 s and stopped short: the sweep
  # must not count it finished, and its rate and time left count only the steps this call ran.
  import types

  import mqes_jax.report as report_module
  from mqes_jax import runner
  from mqes_jax import sweep as sweep_module

  now = [0.0]

  def fake_train_run(config, out, **kwargs):
    now[0] += 100.0
    return runner.RunResult(summary=None, skipped=False, compile_s=10.0, epoch=5, epochs_run=3,
                            last_chunk_s_per_epoch=12.0)

  monkeypatch.setattr(sweep_module, "time", types.SimpleNamespace(time=lambda: now[0], perf_counter=lambda: now[0]))
  monkeypatch.setattr(runner, "train_run", fake_train_run)
  monkeypatch.setattr(report_module, "report", lambda *a, **k: {})
  spec = tmp_path / "s.toml"
  spec.write_text(f'name = "s"\ntasks = ["point_mass"]\nalgos = ["sac"]\nseeds = 2\nout = "{tmp_path / "out"}"\n'
                  '[config]\nsteps = 1000\nsteps_per_epoch = 100\n')
  logs = []
  result = sweep_module.run_sweep(load_sweep(spec), progress=False, log=logs.append)
  assert result["finished"] == 0 and result["cells"] == 1
  # 5 epochs left at the last chunk's 12 s an epoch
  assert ("point_mass/sac: not finished, stopped at 500 of 1,000 steps, checkpointed; about 60s of "
          "steps left at its last chunk's rate (run the sweep again to resume it)") in logs
  # 3 epochs x 100 steps x 2 seeds = 600 steps in 100 s; 5 epochs x 100 x 2 = 1,000 left: 167 s
  assert logs[-2] == "cells finished 0/1 (after cell 1); 6 env steps/s over this sweep; about 167s of steps left"
