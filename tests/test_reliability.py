"""Trustworthy runs: settings range-checked before compiling, run folders owned, damaged or cut
checkpoints survived, divergence detected and reported, and user errors told in one line."""

import asyncio
import contextlib
import csv
import dataclasses
import io
import json
import logging
import math
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
import types
from pathlib import Path
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mqes_jax import checkpoint, cli, run_folder
from mqes_jax import report as rp
from mqes_jax.algorithms import ALGORITHMS
from mqes_jax.config import LearningHyperparams, TrainConfig, config_from_flat, flat_field_names
from mqes_jax.envs import task_names, task_spec
from mqes_jax.errors import UserError
from mqes_jax.exploration import ExplorationSettings
from mqes_jax.ranges import field_ranges
from mqes_jax.runner import (
  RunResult,
  _read_rows,
  grid_members,
  metrics_rows,
  rows_to_csv,
  train_run,
)

# As tests/test_sweep.py's CFG, so that the two files share compiled programs in the cache.
CFG = TrainConfig(task="point_mass", algo="sac", steps=900, warmup_steps=200, hidden_sizes=(16, 16),
                  batch_size=32, epochs_per_chunk=3, seeds=4)
CFG_FLAGS = ["--task", "point_mass", "--algo", "sac", "--steps", "900", "--warmup-steps", "200",
             "--hidden-sizes", "16,16", "--batch-size", "32", "--epochs-per-chunk", "3",
             "--seeds", "4"]
GROUPS = (TrainConfig, LearningHyperparams, ExplorationSettings)


def _mqes(*args, env, timeout=600):
  return subprocess.run([sys.executable, "-m", "mqes_jax.cli", *args], capture_output=True,
                        text=True, timeout=timeout, env=env, check=False)


def _one_line_error(done, command="train") -> str:
  """The stderr of a refused command: exit code 2, no traceback, its last line the error."""
  assert done.returncode == 2, done.stderr[-3000:]
  assert "Traceback" not in done.stderr, done.stderr[-3000:]
  last = done.stderr.strip().splitlines()[-1]
  assert last.startswith(f"mqes-jax {command}: error: "), done.stderr[-3000:]
  return last


# ------------------------------------------------------------------------------------------------
# Ranges: every setting, before compiling
# ------------------------------------------------------------------------------------------------


def test_every_setting_declares_its_range_and_help_shows_it():
  for cls in GROUPS:  # a new field must declare one too
    fields = {f.name for f in dataclasses.fields(cls)} - {"learning", "exploration"}
    missing = fields - set(field_ranges(cls))
    assert not missing, f"{cls.__name__} fields without a Range in their annotation: {missing}"
  parser = cli.build_parser()
  train = parser._subparsers._group_actions[0].choices["train"]
  text = " ".join(train.format_help().split())
  assert "Discount factor. (valid: a number in (0, 1]; default: 0.99)" in text
  assert "(valid: a finite number > 0; default: 0.0003)" in text
  assert "(valid: a non-empty list of integers >= 1; default: (256, 256))" in text
  assert "(valid: one of 'gaussian', 'quantile'; default: gaussian)" in text


def _bad_values(r):
  """Values outside Range ``r``, of the types a TOML file or a Python caller could give."""
  junk = st.sampled_from(["", "abc", [1], {"a": 1}])
  if r.elements:
    return st.sampled_from([(), (0,), (16, -1), (2.5,), ("a",), "16"])
  if r.kind in ("integer", "number"):
    options = [junk, st.just(True)] + ([st.just(None)] if not r.optional else [])
    if r.kind == "integer":
      options.append(st.just(2.5))
      if r.low is not None:
        options.append(st.integers(max_value=int(r.low) - 1))
    else:
      options.append(st.sampled_from([math.nan, math.inf, -math.inf]))
      if r.low is not None:
        options.append(st.floats(max_value=r.low, exclude_max=not r.low_open, allow_nan=False,
                                 allow_infinity=False))
      if r.high is not None:
        options.append(st.floats(min_value=r.high, exclude_min=not r.high_open, allow_nan=False,
                                 allow_infinity=False))
    return st.one_of(*options)
  if r.kind == "boolean":
    return st.sampled_from([0, 1, "yes", None, 1.0])
  return st.one_of(junk, st.text(min_size=1, max_size=8).filter(lambda t: not r.accepts(t)))


def _good_values(r):
  if r.elements:
    return st.lists(st.integers(1, 512), min_size=1, max_size=3).map(tuple)
  if r.kind == "boolean":
    return st.booleans()
  if r.kind == "choice":
    return st.sampled_from(r.choices)
  if r.kind == "integer":
    out = st.integers(min_value=int(r.low) if r.low is not None else -10**6, max_value=10**6)
  else:
    out = st.floats(min_value=r.low, max_value=r.high, exclude_min=r.low_open,
                    exclude_max=r.high_open, allow_nan=False, allow_infinity=False)
  return st.one_of(st.none(), out) if r.optional else out


# Fields bound by rules between fields (multiples, the physics' task): drawn together when valid.
COUPLED = {"task", "algo", "steps", "steps_per_epoch", "num_envs", "episode_length", "warmup_steps",
           "overlap_evaluation", "overlap_physics", "physics_iterations", "physics_ls_iterations",
           "physics", "gym_version"}


@st.composite
def _coupled_valid(draw):
  num_envs = draw(st.integers(1, 4))
  steps_per_epoch = num_envs * draw(st.integers(1, 50))
  steps = steps_per_epoch * draw(st.integers(1, 20))
  overlap = draw(st.booleans())
  task = draw(st.sampled_from(task_names()))
  return {"task": task, "physics": draw(st.sampled_from([None, *task_spec(task).backends])),
          "algo": draw(st.sampled_from(list(ALGORITHMS))),
          "num_envs": num_envs, "steps_per_epoch": steps_per_epoch, "steps": steps,
          "warmup_steps": draw(st.one_of(st.none(), st.integers(0, steps))),
          "overlap_evaluation": overlap,
          # one environment per seed only
          "overlap_physics": draw(st.booleans()) if num_envs == 1 else False,
          "episode_length": draw(st.integers(1, steps_per_epoch // num_envs if overlap else 1000)),
          "physics_iterations": None, "physics_ls_iterations": None,
          # gym's v2 definition exists for the gym_* tasks only
          "gym_version": draw(st.sampled_from(["v5", "v2"] if task.startswith("gym_") else ["v5"]))}


@st.composite
def drawn_settings(draw):
  """(flat settings, names of the fields given an out-of-range value)."""
  ranges = {name: r for cls in GROUPS for name, r in field_ranges(cls).items()}
  flat = draw(_coupled_valid())
  bad = set()
  for name, r in ranges.items():
    kinds = ["default", "good", "bad"] if name not in COUPLED else ["good", "bad"]
    choice = draw(st.sampled_from(kinds))
    if choice == "bad" and draw(st.integers(0, 3)) == 0:  # few bad fields at a time, often none
      flat[name] = draw(_bad_values(r))
      bad.add(name)
    elif choice == "good" and name not in COUPLED:
      flat[name] = draw(_good_values(r))
  return flat, bad


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(drawn_settings())
def test_drawn_settings_are_accepted_or_refused_naming_each_bad_field(drawn):
  flat, bad = drawn
  with mock.patch("mqes_jax.train.make_trainer", side_effect=AssertionError("compiled")):
    try:
      config = config_from_flat(flat).validate()
    except UserError as e:
      assert bad, f"valid settings refused: {e}"
      message = str(e)
      assert "\n" not in message
      for name in bad:
        assert f"{name} must be" in message or f"{name}: " in message, (name, message)
      return
  assert not bad, f"accepted out-of-range {sorted(bad)}: {[flat[n] for n in bad]}"
  where = flat_field_names()
  for name, value in flat.items():
    group = config if where[name] == "run" else getattr(config, where[name])
    assert getattr(group, name) == value


_CLI_FIELDS = ("gamma", "tau", "learning_rate", "huber_kappa", "initial_alpha", "beta",
               "exploration_ratio", "normaliser_c", "steps", "seeds", "batch_size", "num_quantiles",
               "eval_episodes", "num_samples")


@st.composite
def drawn_flags(draw):
  """(argv of `mqes-jax train`, fields given an out-of-range value): numbers as typed."""
  ranges = {name: r for cls in GROUPS for name, r in field_ranges(cls).items()}
  argv, bad = [], set()
  for name in draw(st.lists(st.sampled_from(_CLI_FIELDS), unique=True, max_size=4)):
    r = ranges[name]
    if r.kind == "integer":
      value = draw(st.integers(-5, 3))
      ok = value >= r.low
    else:
      value = draw(st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1.0, 1.5, -0.1]),
                             st.floats(-2, 2)))
      ok = r.accepts(value)
    if name == "steps" and ok:
      value = 100 * value  # a multiple of steps_per_epoch: the rule between fields holds
    argv.append(f"--{name.replace('_', '-')}={value!r}")  # "=": "-inf" is not read as a flag
    bad |= set() if ok else {name}
  return argv, bad


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(drawn_flags())
def test_command_line_settings_are_checked_before_compiling(drawn):
  argv, bad = drawn
  calls, err = [], io.StringIO()
  fake = lambda c, *a, **k: calls.append(c) or RunResult(summary={})
  with mock.patch("mqes_jax.runner.train_run", side_effect=fake), contextlib.redirect_stderr(err), \
       contextlib.redirect_stdout(io.StringIO()):
    code = cli.main(["train", *argv, "--out", "/nonexistent/run"])
  if bad:
    line = err.getvalue().strip().splitlines()[-1]
    assert code == 2 and not calls and line.startswith("mqes-jax train: error: ")
    assert all(f"{name} must be" in line for name in bad), (bad, line)
  else:
    assert code == 0 and len(calls) == 1, err.getvalue()


TRACED = ["gamma", "tau", "learning_rate", "beta", "exploration_ratio", "normaliser_c"]


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(TRACED), st.floats(allow_nan=True, allow_infinity=True))
def test_every_grid_value_is_range_checked(name, value):
  config = dataclasses.replace(CFG, algo="mqes_g")
  r = {n: r for cls in GROUPS for n, r in field_ranges(cls).items()}[name]
  grid = [{name: 0.5}, {name: value}]
  if r.accepts(value):
    assert len(grid_members(config, grid)) == 2 * config.seeds
  else:
    with pytest.raises(UserError, match=f"grid point .*{name} must be"):
      grid_members(config, grid)


def test_sweep_files_are_range_checked_and_name_the_file(tmp_path):
  from mqes_jax.sweep import load_sweep

  f = tmp_path / "bad.toml"
  f.write_text('tasks = ["point_mass"]\nalgos = ["sac"]\n[config]\nlearning_rate = nan\n')
  with pytest.raises(UserError, match=f"{f}: cell point_mass/sac: learning_rate must be a finite "
                                      f"number > 0, got nan"):
    load_sweep(f)
  f.write_text('tasks = ["point_mass"]\nalgos = ["mqes_g"]\n[grid]\ngamma = [0.9, 1.5]\n')
  with pytest.raises(UserError, match=f"{f}: cell point_mass/mqes_g: grid point .*gamma must be"):
    load_sweep(f)
  f.write_text('tasks = ["point_mass"\nalgos = ["sac"]\n')
  with pytest.raises(UserError, match=f"{f}: not valid TOML: "):
    load_sweep(f)


# ------------------------------------------------------------------------------------------------
# One-line errors (subprocesses: what a user sees)
# ------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_user_errors_are_one_line_with_exit_code_2(tmp_path, subprocess_env):
  env = subprocess_env()
  a_file = tmp_path / "a_file"
  a_file.write_text("not a folder")
  bad_toml = tmp_path / "bad.toml"
  bad_toml.write_text('tasks = ["point_mass"\nalgos = ["sac"]\n')
  grid_toml = tmp_path / "grid.toml"
  grid_toml.write_text('tasks = ["point_mass"]\nalgos = ["mqes_g"]\n[grid]\ngamma = [0.9, 1.5]\n')
  cases = [
      (["train", "--gamma", "1.5", "--out", str(tmp_path / "r1")],
       "gamma must be a number in (0, 1], got 1.5"),
      (["train", "--learning-rate", "nan", "--out", str(tmp_path / "r2")],
       "learning_rate must be a finite number > 0, got nan"),
      (["train", "--out", str(a_file)], f"{a_file} exists and is not a folder"),
      (["sweep", str(bad_toml), "--out", str(tmp_path / "s")], f"{bad_toml}: not valid TOML: "),
      (["sweep", str(grid_toml), "--out", str(tmp_path / "s")],
       f"{grid_toml}: cell point_mass/mqes_g: grid point"),
      (["report", str(tmp_path / "nothing_here")], "no run"),
      (["train", "--checkpoint-every", "-1", "--out", str(tmp_path / "r3")],
       "--checkpoint-every must be a number of seconds >= 0, got -1.0"),
  ]
  for argv, expected in cases:
    line = _one_line_error(_mqes(*argv, env=env), argv[0])
    assert expected in line, (argv, line)
  assert not any((tmp_path / r).exists() for r in ("r1", "r2", "r3"))  # refused first


def test_internal_errors_keep_their_traceback(monkeypatch):
  from mqes_jax import runner

  def broken(*a, **k):
    raise ZeroDivisionError("a bug")

  monkeypatch.setattr(runner, "train_run", broken)
  with pytest.raises(ZeroDivisionError):  # not turned into a one-line exit code 2
    cli.main(["train", "--task", "point_mass", "--out", "/nonexistent/run"])


# ------------------------------------------------------------------------------------------------
# Run folders: owned by one run and one process
# ------------------------------------------------------------------------------------------------


def _snapshot(folder: Path) -> dict[str, bytes]:
  return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
          if p.is_file() and p.name != run_folder.LOCK}


@pytest.mark.slow
def test_rerun_with_other_settings_is_refused_and_overwrite_moves_the_run_aside(tmp_path,
                                                                               subprocess_env):
  env, out = subprocess_env(), tmp_path / "run"
  first = _mqes("train", *CFG_FLAGS, "--out", str(out), "--no-progress", env=env)
  assert first.returncode == 0, first.stderr[-3000:]
  before = _snapshot(out)
  assert "config.json" in before and "summary.json" in before

  refused = _mqes("train", *CFG_FLAGS, "--learning-rate", "0.001", "--steps", "600",
                  "--out", str(out), env=env)
  line = _one_line_error(refused)
  assert (f"{out} holds a run with other settings (steps: 900 -> 600; learning_rate: 0.0003 -> "
          f"0.001)") in line
  assert "--overwrite" in line and "compiled" not in refused.stderr
  assert _snapshot(out) == before  # nothing of the finished run was touched

  again = _mqes("train", *CFG_FLAGS, "--learning-rate", "0.001", "--out", str(out), "--overwrite",
                "--no-progress", env=env)
  assert again.returncode == 0, again.stderr[-3000:]
  assert f"moved the earlier run to {out / '.replaced' / '1'}" in again.stderr
  assert _snapshot(out / ".replaced" / "1") == before  # moved, byte for byte
  assert json.loads((out / "config.json").read_text())["learning"]["learning_rate"] == 0.001
  # the report sees the new run only: the moved one is hidden
  assert [Path(p) for p in rp.load_cells(out)[0].sources] == [out]


def test_a_second_process_is_refused_and_a_killed_holders_lock_does_not_block(tmp_path,
                                                                              subprocess_env):
  env, out = subprocess_env(), tmp_path / "run"
  out.mkdir()
  holder = subprocess.Popen(
      [sys.executable, "-c", textwrap.dedent(f"""
          import time
          from pathlib import Path
          from mqes_jax import run_folder
          with run_folder.lock(Path({str(out)!r})):
            print("locked", flush=True)
            time.sleep(600)
          """)], stdout=subprocess.PIPE, text=True, env=env)
  try:
    assert holder.stdout.readline().strip() == "locked"
    line = _one_line_error(_mqes("train", *CFG_FLAGS, "--out", str(out), env=env))
    assert f"{out} is in use by another process (pid {holder.pid})" in line
  finally:
    holder.send_signal(signal.SIGKILL)  # no chance to clean up: its lock file stays behind
    holder.wait()
  assert (out / run_folder.LOCK).read_text().strip() == str(holder.pid)
  # the kernel dropped the dead holder's lock, and the new holder excludes others
  with run_folder.lock(out), pytest.raises(UserError, match="in use by another process"), \
      run_folder.lock(out):
    pass


def test_sweep_cells_holding_other_settings_are_refused_before_compiling(tmp_path, subprocess_env):
  spec = tmp_path / "s.toml"
  spec.write_text('tasks = ["point_mass"]\nalgos = ["sac", "dsac"]\nseeds = 4\n[config]\n'
                  'steps = 900\nwarmup_steps = 200\nhidden_sizes = [16, 16]\nbatch_size = 32\n'
                  'epochs_per_chunk = 3\n')
  out = tmp_path / "out"
  cell = out / "point_mass" / "dsac"
  cell.mkdir(parents=True)
  old = dataclasses.replace(CFG, algo="dsac", steps=600).to_dict()
  (cell / "config.json").write_text(json.dumps(old))
  done = _mqes("sweep", str(spec), "--out", str(out), env=subprocess_env())
  line = _one_line_error(done, "sweep")
  assert (f"1 of 2 cell folder(s) cannot take this sweep's cells: {cell} holds a run with other "
          f"settings (steps: 600 -> 900)") in line
  assert not (out / "point_mass" / "sac").exists()  # refused before the first cell ran


# ------------------------------------------------------------------------------------------------
# Checkpoints: two kept, damage survived
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
  out = tmp_path_factory.mktemp("full")
  train_run(CFG, out, progress=False)
  return out


CFG_12 = dataclasses.replace(CFG, steps=1200)
"""12 epochs: its checkpoint at epoch 9 holds a state (a run's last holds params only)."""
CFG_12_FLAGS = [("1200" if f == "900" else f) for f in CFG_FLAGS]


@pytest.fixture(scope="module")
def uninterrupted_12(tmp_path_factory):
  out = tmp_path_factory.mktemp("full_12")
  train_run(CFG_12, out, progress=False)
  return out


def _data_file(run: Path, epoch: int) -> Path:
  files = [p for p in (run / "checkpoints" / str(epoch) / "state").rglob("*")
           if p.is_file() and p.parent.name == "d"]
  return max(files, key=lambda p: p.stat().st_size)  # the replay buffer's


def _damage(run: Path, epoch: int, damage: str) -> None:
  if damage == "digest":  # arrays that differ from their recorded checksums, whatever the codec
    f = run / "checkpoints" / str(epoch) / "digest" / "metadata"  # orbax JsonSave writes it
    record = json.loads(f.read_text())
    name = next(iter(record["state"]))
    record["state"][name] ^= 1
    f.write_text(json.dumps(record))
    return
  f = _data_file(run, epoch)
  data = bytearray(f.read_bytes())
  if damage == "truncate":
    data = data[: len(data) // 2]
  else:  # a flipped byte: caught by the decompressor, or (where it decodes) by the checksum
    data[len(data) // 2] ^= 0xFF
  f.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["truncate", pytest.param("flip", marks=pytest.mark.slow),
                                    pytest.param("digest", marks=pytest.mark.slow)])
def test_damaged_newest_checkpoint_falls_back_to_the_previous_one(damage, uninterrupted, tmp_path):
  first = train_run(CFG, tmp_path, progress=False, max_chunks=2, checkpoint_every_s=0)
  assert first.summary is None and checkpoint.all_epochs(tmp_path) == [3, 6]  # two kept
  assert first.last_chunk_s_per_epoch > 0  # what the sweep prices the epochs left by
  _damage(tmp_path, 6, damage)
  logs = []
  second = train_run(CFG, tmp_path, progress=False, log=logs.append)
  said = [m for m in logs if "cannot be read" in m]
  assert len(said) == 1 and "\n" not in said[0], logs
  assert said[0].startswith(f"checkpoint {tmp_path / 'checkpoints' / '6'} cannot be read (")
  assert said[0].endswith(f"trying the previous one (epoch 3); details in "
                          f"{tmp_path / checkpoint.RECOVERY_LOG}")
  if damage == "digest":
    assert "checksum" in said[0], said[0]
  assert any(line.startswith(f"resuming {tmp_path} from epoch 3 (") for line in logs)
  assert second.summary is not None
  assert (tmp_path / "metrics.csv").read_text() == (uninterrupted / "metrics.csv").read_text()
  assert (tmp_path / checkpoint.UNREADABLE / "6").is_dir()  # set aside, not deleted


@pytest.mark.slow
def test_no_readable_checkpoint_is_refused_saying_how_to_start_afresh(tmp_path, subprocess_env):
  train_run(CFG, tmp_path, progress=False, max_chunks=2, checkpoint_every_s=0)
  for epoch in (3, 6):
    _data_file(tmp_path, epoch).write_bytes(b"")
  line = _one_line_error(_mqes("train", *CFG_FLAGS, "--out", str(tmp_path), env=subprocess_env()))
  assert f"no checkpoint in {tmp_path / 'checkpoints'} can be read (epoch 6: " in line
  assert "; epoch 3: " in line
  assert "pass --overwrite to move this run aside and start afresh" in line
  assert checkpoint.all_epochs(tmp_path) == [3, 6]  # left for the user to decide


def test_leftover_temporaries_are_removed_in_one_line_and_orbax_logs_nothing(tmp_path, caplog):
  # A killed write of a large state leaves a large temporary. orbax's own clean-up, run in the
  # background by every manager that opens the folder, raced itself over one (each logging the
  # files the other had removed, with a traceback); it is off, and the run removes it first.
  unfinished = tmp_path / "checkpoints" / f"9{checkpoint.UNFINISHED_MARK}"
  data = unfinished / f"state{checkpoint.UNFINISHED_MARK}" / "d"
  data.mkdir(parents=True)
  for i in range(20_000):
    (data / f"f{i}").write_bytes(b"x")
  with caplog.at_level(logging.WARNING):
    assert checkpoint.all_epochs(tmp_path) == [] and checkpoint.all_epochs(tmp_path) == []
    time.sleep(1)  # where a clean-up thread had started, its errors would be logged by now
    assert unfinished.is_dir()  # opening the folder removes nothing
    logs = []
    assert checkpoint.remove_unfinished(tmp_path, logs.append) == [unfinished]
  assert not unfinished.exists() and not caplog.records, [r.getMessage() for r in caplog.records]
  said = (f"removed 1 unfinished checkpoint write(s) in {tmp_path / 'checkpoints'} (epoch 9): "
          f"the run stopped while saving; the earlier checkpoints are intact")
  assert logs == [said]
  assert checkpoint.remove_unfinished(tmp_path, logs.append) == [] and len(logs) == 1


def _closed_loop_error() -> RuntimeError:
  """What a TensorStore thread gets when it hands a read's result to orbax's closed event loop."""
  loop = asyncio.new_event_loop()
  loop.close()
  try:
    loop.call_soon_threadsafe(print)
  except RuntimeError as e:
    return e
  raise AssertionError("a closed loop accepted a callback")


def test_a_failed_reads_late_errors_go_to_the_log_and_every_other_error_where_it_went(tmp_path,
                                                                                       monkeypatch):
  seen = []
  monkeypatch.setattr(sys, "excepthook", lambda *a: seen.append(("except", a[1])))
  monkeypatch.setattr(sys, "unraisablehook", lambda u: seen.append(("unraisable", u.exc_value)))
  late, other = _closed_loop_error(), ValueError("a bug of ours")
  log = tmp_path / checkpoint.RECOVERY_LOG
  diverter = checkpoint._LateReadErrors()
  diverter.divert_to(log)
  try:
    for e in (late, other):
      sys.excepthook(type(e), e, e.__traceback__)
      sys.unraisablehook(types.SimpleNamespace(exc_type=type(e), exc_value=e, object=None,
                                               exc_traceback=e.__traceback__, err_msg=None))
  finally:
    diverter.stop()
  assert seen == [("except", other), ("unraisable", other)]  # ours reach the hooks that were there
  lines = log.read_text().splitlines()
  assert len(lines) == 2 and all(
      l.endswith("left over from a failed read: RuntimeError: Event loop is closed") for l in lines)
  assert sys.excepthook is not diverter._excepthook  # stop() put the hooks back


_KILLED_IN_SAVE = """
import os, shutil, signal, sys
from orbax.checkpoint._src.path import atomicity
from mqes_jax.config import TrainConfig
from mqes_jax.runner import train_run

point, tmp = sys.argv[3], "9" + atomicity.TMP_DIR_SUFFIX
kill = lambda: os.kill(os.getpid(), signal.SIGKILL)
Path = atomicity.AtomicRenameTemporaryPath
create, finalize, rmtree = Path.create, Path.finalize, shutil.rmtree

async def created(self):  # epoch 9's folder is made; none of its arrays is written
  made = await create(self)
  if point == "folder created" and self.get().name == tmp:
    kill()
  return made

async def finalized(self):
  if point == "arrays written" and self.get().name.startswith("state") and self.get().parent.name == tmp:
    kill()  # the state's arrays are written, not yet renamed into place
  if point == "before the rename" and self.get_final().name == "9":
    kill()  # every item is in place; the checkpoint's rename never happens
  return await finalize(self)

def removed(path, *args, **kwargs):  # epoch 9 is in place; the oldest (3) is half deleted
  if point == "oldest half deleted" and os.path.basename(path) == "3":
    rmtree(os.path.join(path, "state"))
    kill()
  return rmtree(path, *args, **kwargs)

Path.create, Path.finalize, shutil.rmtree = created, finalized, removed
train_run(TrainConfig.from_dict(__import__("json").loads(sys.argv[1])), sys.argv[2], progress=False,
          checkpoint_every_s=0)
"""


def _scramble(run: Path, epoch: int) -> None:
  """Overwrites the checkpoint's array files with random bytes of the same sizes."""
  rng = np.random.default_rng(epoch)
  for f in (run / "checkpoints" / str(epoch) / "state" / "ocdbt.process_0" / "d").iterdir():
    f.write_bytes(rng.integers(0, 256, f.stat().st_size, dtype=np.uint8).tobytes())


@pytest.mark.slow
@pytest.mark.parametrize("point", ["folder created", "arrays written", "before the rename",
                                   "oldest half deleted"])
def test_a_killed_write_and_a_damaged_checkpoint_resume_in_a_few_lines(point, uninterrupted_12,
                                                                       tmp_path, subprocess_env):
  env = subprocess_env(devices=4)  # as this process: the same programs, the same results
  argv = [sys.executable, "-c", _KILLED_IN_SAVE, json.dumps(CFG_12.to_dict()), str(tmp_path), point]
  killed = subprocess.run(argv, capture_output=True, text=True, timeout=600, check=False, env=env)
  assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
  left = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
  unfinished = f"9{checkpoint.UNFINISHED_MARK}"
  assert left == (["3", "6", "9"] if point == "oldest half deleted" else ["3", "6", unfinished])
  newest = 9 if point == "oldest half deleted" else 6
  _scramble(tmp_path, newest)

  done = _mqes("train", *CFG_12_FLAGS, "--out", str(tmp_path), "--no-progress", env=env)
  assert done.returncode == 0, done.stderr[-3000:]
  lines = [l for l in (done.stderr + done.stdout).splitlines() if not l.startswith("epochs ")]
  assert len(lines) <= 10 and "Traceback" not in done.stderr, lines  # besides the progress lines
  damaged = [l for l in lines if "cannot be read" in l]
  assert len(damaged) == 1 and damaged[0].startswith(f"checkpoint {tmp_path / 'checkpoints'}/"
                                                     f"{newest} cannot be read (")
  assert damaged[0].endswith(f"trying the previous one (epoch {newest - 3}); details in "
                             f"{tmp_path / checkpoint.RECOVERY_LOG}")
  assert any(line.startswith(f"resuming {tmp_path} from epoch {newest - 3} (") for line in lines)
  assert any(l.startswith("removed 1 unfinished checkpoint write") for l in lines) == (
      unfinished in left)
  assert "Traceback" in (tmp_path / checkpoint.RECOVERY_LOG).read_text()  # the details
  with open(tmp_path / "metrics.csv") as f:
    epochs = [(int(r["seed"]), int(r["epoch"])) for r in csv.DictReader(f)]
  assert sorted(epochs) == sorted(set(epochs)) == [(s, e) for s in range(4) for e in range(1, 13)]
  assert (tmp_path / "metrics.csv").read_text() == (uninterrupted_12 / "metrics.csv").read_text()
  assert not any(checkpoint.UNFINISHED_MARK in p.name for p in (tmp_path / "checkpoints").iterdir())


# ------------------------------------------------------------------------------------------------
# Divergence: counted per member, kept out of the buffer, warned, listed, reported
# ------------------------------------------------------------------------------------------------


def test_replay_buffer_leaves_out_rows_marked_invalid():
  from mqes_jax import replay_buffer as rb

  item = lambda v: {"obs": jnp.full((2,), v, jnp.float32), "r": jnp.asarray(v, jnp.float32)}
  state = rb.init(item(0.0), capacity=4)
  for v in (1.0, 2.0):
    state = rb.add(state, item(v), rb.all_finite(item(v)))
  kept = rb.add(state, item(jnp.nan), rb.all_finite(item(jnp.nan)))
  assert not bool(rb.all_finite(item(jnp.nan))) and bool(rb.all_finite(item(3.0)))
  jax.tree.map(np.testing.assert_array_equal, kept, state)  # as if never added
  rows = jax.vmap(item)(jnp.array([3.0, np.inf, 4.0, 5.0]))
  batched = rb.add_batch(state, rows, rb.all_finite(rows, batched=True))
  one_by_one = state
  for v in (3.0, 4.0, 5.0):
    one_by_one = rb.add(one_by_one, item(v))
  jax.tree.map(np.testing.assert_array_equal, batched, one_by_one)
  assert int(batched.size) == 4 and np.isfinite(np.asarray(batched.data["obs"])).all()


def test_non_finite_transitions_are_counted_and_not_stored():
  # A member whose actor is NaN acts NaN: its environment's states and transitions are NaN.
  cfg = dataclasses.replace(CFG, seeds=2, warmup_steps=100)
  from mqes_jax.runner import member_inputs
  from mqes_jax.train import make_trainer

  trainer = make_trainer(cfg)
  states = jax.jit(jax.vmap(trainer.init))(*member_inputs(cfg, grid_members(cfg)))
  states = states.replace(actor_params=jax.tree.map(lambda a: a.at[1].set(jnp.nan), states.actor_params))
  run = jax.jit(lambda s, e: trainer.run_epochs(s, e, batched=True))
  states, metrics = run(states, jnp.arange(2, dtype=jnp.int32))  # a warm-up epoch, a learning one
  np.testing.assert_array_equal(metrics["nonfinite_transitions"], [[0, cfg.steps_per_epoch]] * 2)
  np.testing.assert_array_equal(metrics["nonfinite_updates"][:, 0], [0, 0])
  assert metrics["nonfinite_updates"][1, 1] == cfg.steps_per_epoch  # its losses are NaN too
  np.testing.assert_array_equal(states.buffer.size, [2 * cfg.steps_per_epoch, 0])
  assert np.isfinite(np.asarray(states.buffer.data.obs)).all()


def _member_states(cfg, grid=None):
  from mqes_jax.runner import member_inputs
  from mqes_jax.train import make_trainer

  trainer = make_trainer(cfg)
  return trainer, jax.jit(jax.vmap(trainer.init))(*member_inputs(cfg, grid_members(cfg, grid)))


def test_q_growing_past_the_reward_scale_bound_is_counted_while_finite():
  # Member 1's critic outputs about 1e8 where the rewards seen bound any return to a few hundred.
  cfg = dataclasses.replace(CFG, seeds=2, warmup_steps=100)
  trainer, states = _member_states(cfg)
  critic = jax.tree_util.tree_map_with_path(
      lambda path, a: a.at[1].add(1e7) if "bias" in jax.tree_util.keystr(path) else a,
      states.critic_params)
  states = states.replace(critic_params=critic, target_critic_params=critic)
  run = jax.jit(lambda s, e: trainer.run_epochs(s, e, batched=True))
  states, metrics = run(states, jnp.arange(2, dtype=jnp.int32))  # a warm-up epoch, a learning one
  learning = {k: np.asarray(v)[1] for k, v in metrics.items()}
  np.testing.assert_array_equal(learning["q_over_bound_updates"], [0, cfg.steps_per_epoch])
  np.testing.assert_array_equal(learning["nonfinite_updates"], [0, 0])  # finite all along
  assert abs(learning["q_mean"][1]) > 1e6 > learning["q_bound"][1] > 0
  np.testing.assert_array_equal(metrics["q_over_bound_updates"][:, 0], [0, 0])
  assert np.isnan(metrics["q_bound"][0]).all()  # no gradient step in warm-up
  # the bound's reward scale is the largest |reward| stored
  for m in range(2):
    size = int(states.buffer.size[m])
    assert size == 2 * cfg.steps_per_epoch
    stored = np.abs(np.asarray(states.buffer.data.reward[m, :size]))
    assert float(states.max_abs_reward[m]) == stored.max() > 0


def test_values_learnt_under_a_larger_temperature_are_not_flagged_after_it_falls():
  # As a sparse task's seeds before their first reward do: the temperature fell from 1 to 5e-5
  # while the critic's values, learnt under it, are still about 4.5 (seen on Sparse HalfCheetah,
  # gym v2, 2026-12-22: q_bound 4.5 at q_mean 4.5 after 50k steps). The bound takes the largest
  # temperature so far, 100 x (0 + 1 x 6) / (1 - 0.99) = 60,000; the current one would give
  # 100 x 3e-4 / 0.01 = 3 and flag a finite Q that is not growing.
  from mqes_jax.train import _checked_step, init_state, make_loop

  loop = make_loop(CFG)[0]
  state = jax.jit(lambda k: init_state(loop, k))(jax.random.key(0))
  gamma, size = float(state.learning.gamma), abs(loop.target_entropy)
  metrics = lambda alpha, q: {"critic_loss": jnp.float32(1.0), "actor_loss": jnp.float32(0.0),
                              "alpha": jnp.float32(alpha), "q_mean": jnp.float32(q)}
  state = state.replace(max_abs_reward=jnp.float32(0.0))
  after, m = _checked_step(loop, state, state, metrics(1.0, 4.5))  # the first gradient step
  assert float(after.max_alpha) == 1.0 and not bool(m["q_over_bound_update"])
  after, m = _checked_step(loop, after, after, metrics(5e-5, 4.5))  # much later
  assert float(m["q_bound"]) == pytest.approx(CFG.q_bound_factor * size / (1 - gamma))
  assert not bool(m["q_over_bound_update"]) and float(after.max_alpha) == 1.0
  # growth without bound is still flagged: past 100x the largest return the rewards allow
  _, m = _checked_step(loop, after, after, metrics(5e-5, 2 * float(m["q_bound"])))
  assert bool(m["q_over_bound_update"])


def test_a_checkpoint_without_the_divergence_fields_restores_them_as_zeros(tmp_path, monkeypatch):
  # written before SeedState had max_abs_reward and learning_stopped: it resumes
  _, states = _member_states(CFG)
  states = states.replace(max_abs_reward=states.max_abs_reward + 2.5,
                          learning_stopped=~states.learning_stopped)
  older = lambda tree: {k: v for k, v in full(tree).items()
                        if k not in (".max_abs_reward", ".learning_stopped")}
  full = checkpoint.keys_to_data
  monkeypatch.setattr(checkpoint, "keys_to_data", older)
  checkpoint.save(tmp_path, 3, states)
  monkeypatch.setattr(checkpoint, "keys_to_data", full)
  restored, epoch = checkpoint.restore_newest_readable(tmp_path, states, log=pytest.fail)
  assert epoch == 3
  np.testing.assert_array_equal(restored.max_abs_reward, np.zeros(CFG.seeds))
  np.testing.assert_array_equal(restored.learning_stopped, np.zeros(CFG.seeds, bool))
  jax.tree.map(np.testing.assert_array_equal, older(restored), older(states))  # all the rest


@pytest.mark.parametrize("disk", ["ample", "short"])
def test_a_short_disk_holds_two_checkpoints_at_most_and_a_finished_run_keeps_its_final_params(
    disk, tmp_path, monkeypatch):
  """Where the disk could not hold a third checkpoint (a large program's states are tens of GB
  each), the older kept one is deleted before the next is written; a finished run keeps one
  checkpoint, of params alone, which load_params reads."""
  import orbax.checkpoint as ocp

  on_disk_at_save = []
  real_save = ocp.CheckpointManager.save

  def save(manager, step, *args, **kwargs):
    on_disk_at_save.append(sorted(manager.all_steps()))
    return real_save(manager, step, *args, **kwargs)

  monkeypatch.setattr(ocp.CheckpointManager, "save", save)
  monkeypatch.setattr(checkpoint, "_free_bytes", lambda path: 0 if disk == "short" else 10**15)
  result = train_run(dataclasses.replace(CFG, steps=1200), tmp_path, progress=False,
                     checkpoint_every_s=0)
  # states at epochs 3, 6 and 9; at 12 the final params, written beside the last two states
  third = [6] if disk == "short" else [3, 6]
  assert on_disk_at_save == [[], [3], third, [6, 9]]
  assert checkpoint.all_epochs(tmp_path) == [12] and not checkpoint.holds_state(tmp_path, 12)
  final = checkpoint.acting_params(result.states)
  jax.tree.map(np.testing.assert_array_equal, checkpoint.restore_acting_params(tmp_path, final),
               final)


class _FakeClock:
  """The runner's clock, advanced only by what a test says takes time."""

  def __init__(self):
    self.now = 1_000.0

  def time(self):
    return self.now

  perf_counter = time


def test_a_run_under_a_deadline_stops_early_enough_for_its_last_checkpoint_to_be_written(
    tmp_path, monkeypatch):
  """A state's checkpoint grows with the replay buffer and may take minutes: the run stops when
  the next chunk and the save after it would end past the deadline, not the chunk alone."""
  import mqes_jax.runner as runner_module

  clock = _FakeClock()
  monkeypatch.setattr(runner_module, "time", clock)
  real_save = checkpoint.save

  def slow_save(run_dir, epoch, states, final=False, make_room=False):  # 1 s an epoch; chunks: 0
    real_save(run_dir, epoch, states, final=final, make_room=make_room)
    clock.now += 0.0 if final else 1.0 * epoch

  monkeypatch.setattr(checkpoint, "save", slow_save)
  stop_at = clock.now + 7.0
  result = train_run(CFG, tmp_path, progress=False, checkpoint_every_s=None, stop_at=stop_at)
  # warm-up ends in the first chunk: its checkpoint (epoch 3) took 3 s; the next chunk's would
  # take about 6, past the deadline, so the run stops at epoch 3, checkpointed
  assert result.summary is None and result.epoch == 3 and clock.now <= stop_at
  assert checkpoint.all_epochs(tmp_path) == [3]


def test_under_a_deadline_a_save_priced_up_from_a_small_one_is_timed_again(tmp_path, monkeypatch):
  """Saves dominated by fixed costs (3 s + 0.02 s an epoch; chunks 5 s): priced per epoch from the
  warm-up save alone, the price at epoch 36 is 40 s and the run would stop there, a third of its
  window unused. Timed again when the price has grown fourfold, the saves price it near the truth:
  the run ends within two chunks and a save of its deadline, with two extra saves."""
  import mqes_jax.runner as runner_module

  clock = _FakeClock()
  monkeypatch.setattr(runner_module, "time", clock)
  cost, chunk = (lambda epoch: 3.0 + 0.02 * epoch), 5.0
  saves, real_save, real_to_host = [], checkpoint.save, runner_module.to_host

  def timed_save(run_dir, epoch, states, final=False, make_room=False):
    real_save(run_dir, epoch, states, final=final, make_room=make_room)
    if not final:
      saves.append(epoch)
      clock.now += cost(epoch)

  def timed_chunk(tree):  # inside the chunk's timing, as its device work is
    clock.now += chunk
    return real_to_host(tree)

  monkeypatch.setattr(checkpoint, "save", timed_save)
  monkeypatch.setattr(runner_module, "to_host", timed_chunk)
  stop_at = clock.now + 100.0
  result = train_run(dataclasses.replace(CFG, steps=6000), tmp_path, progress=False,
                     checkpoint_every_s=None, stop_at=stop_at)
  assert result.summary is None and clock.now <= stop_at
  assert stop_at - clock.now < 2 * chunk + cost(result.epoch)
  assert saves[0] == 3 and saves[-1] == result.epoch and len(saves) == 4


def test_a_checkpoint_is_priced_from_the_latest_one_not_from_the_fixed_costs_of_early_ones():
  """Saves cost a + b * epoch: 2 s + 0.01 s an epoch. The warm-up save (epoch 10: 2.1 s) alone
  prices epoch 1000 at 210 s; after a read at epoch 500 (7 s, 0.014 s an epoch) the price is twice
  that rate, 28 s, still above the true 12 s; it never exceeds the early bound."""
  from mqes_jax.runner import _SaveTimes

  cost = lambda epoch: 2.0 + 0.01 * epoch
  times = _SaveTimes()
  times.record(cost(10), 10)
  assert times.predict(1000) == pytest.approx(210.0)
  times.record(cost(500), 500)
  assert times.predict(1000) == pytest.approx(28.0) and times.predict(1000) >= cost(1000)
  times.record(0.5 * cost(800), 800)  # a fast save, half the usual: still a bound after doubling
  assert times.predict(1000) >= cost(1000)
  assert all(times.predict(e) <= cost(10) / 10 * e for e in (900, 1000, 5000))


def test_checkpoint_due_periodic_share_and_the_end_of_warm_up_under_a_deadline():
  """CFG: 9 epochs in chunks of 3, warm-up 2 epochs. Periodic saves wait for checkpoint_every_s
  and for 9 times the last save (2 s: 18 s); under a deadline the chunk that ends warm-up (epoch
  3) is kept too, a later one not (no save measured yet, so none is worth measuring)."""
  from mqes_jax.runner import _SaveTimes, checkpoint_due

  times = _SaveTimes()
  times.record(2.0, 3)
  assert not checkpoint_due(CFG, 6, 17.9, times, 1.0, None)
  assert checkpoint_due(CFG, 6, 18.0, times, 1.0, None)
  assert checkpoint_due(CFG, 6, 0.0, times, 0, None)  # 0: after every chunk
  assert not checkpoint_due(CFG, 3, 1e6, times, None, None)  # None: only where the run stops
  fresh = _SaveTimes()
  assert checkpoint_due(CFG, 3, 0.0, fresh, None, 100.0)
  assert not checkpoint_due(CFG, 6, 0.0, fresh, None, 100.0)
  assert not checkpoint_due(CFG, 3, 0.0, fresh, None, None)


def test_periodic_checkpoints_take_at_most_a_tenth_of_the_run(tmp_path, monkeypatch):
  import mqes_jax.runner as runner_module

  clock = _FakeClock()
  monkeypatch.setattr(runner_module, "time", clock)
  saves = []
  real_save = checkpoint.save

  def timed(run_dir, epoch, states, final=False, make_room=False):  # a save: 2 s; a chunk: 5 s
    real_save(run_dir, epoch, states, final=final, make_room=make_room)
    if not final:
      saves.append(epoch)
      clock.now += 2.0

  real_chunk = runner_module.metrics_rows

  def chunk_rows(*args, **kwargs):  # called once per chunk, right after it ran
    clock.now += 5.0
    return real_chunk(*args, **kwargs)

  monkeypatch.setattr(checkpoint, "save", timed)
  monkeypatch.setattr(runner_module, "metrics_rows", chunk_rows)
  train_run(dataclasses.replace(CFG, steps=2700), tmp_path, progress=False, checkpoint_every_s=1.0)
  # due after 1 s, but only once 9 x 2 = 18 s have passed since the last save ended: the first
  # chunk's end, then the fifth's (20 s later); 7 saves without the share
  assert saves == [3, 15]


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(width=32, allow_nan=False), min_size=1, max_size=20))
def test_metrics_csv_gives_back_every_float32_and_the_rows_it_came_from(values):
  """metrics.csv's 9-digit floats: each float32 read back is the value itself (any magnitude,
  subnormals and infinities too), and a resumed run's rows read from the file equal the rows
  written, so its later rewrites are the same bytes."""
  q = np.asarray(values, np.float32)[None]  # one epoch, a member per value
  metrics = {"env_steps": np.full(q.shape, 100, np.int32), "q_mean": q}
  rows = metrics_rows(metrics, [{"seed": i} for i in range(q.shape[1])], first_epoch=0)
  with tempfile.TemporaryDirectory() as folder:
    path = Path(folder) / "metrics.csv"
    path.write_text(rows_to_csv(rows))
    back = _read_rows(path, last_epoch=1)
    assert rows_to_csv(back) == path.read_text()
    cells = [r["q_mean"] for r in csv.DictReader(io.StringIO(path.read_text()))]
  assert all(float(c) == float(f"{float(c):.9g}") for c in cells)  # 9 digits, not float64's 17
  assert [{k: r[k] for k in rows[0]} for r in back] == rows  # (the file adds empty eval columns)
  np.testing.assert_array_equal(np.float32([r["q_mean"] for r in back]).view(np.int32),
                                q[0].view(np.int32))


@pytest.mark.slow
def test_stopping_diverged_members_leaves_the_others_bit_identical(tmp_path):
  cfg = dataclasses.replace(CFG, seeds=2)
  grid = [{"learning_rate": 3e-4}, {"learning_rate": 1e6}]  # members 0, 1 learn; 2, 3 diverge
  off = train_run(cfg, tmp_path / "off", progress=False, grid=grid)
  on = train_run(dataclasses.replace(cfg, stop_diverged=True), tmp_path / "on", progress=False,
                 grid=grid)
  healthy = lambda rows: [r for r in rows if r["learning_rate"] == 3e-4]
  assert rows_to_csv(healthy(off.rows)) == rows_to_csv(  # floats written exactly, NaN empty
      [{k: v for k, v in r.items() if k != "skipped_updates"} for r in healthy(on.rows)])
  assert all(r["skipped_updates"] == 0 for r in healthy(on.rows))
  states = lambda result: jax.tree.map(lambda a: np.asarray(a)[:2], result.states.replace(
      key=jax.random.key_data(result.states.key)))
  jax.tree.map(np.testing.assert_array_equal, states(off), states(on))

  diverged = {(d["seed"], d["learning_rate"]): d for d in on.summary["diverged"]}
  assert set(diverged) == {(0, 1e6), (1, 1e6)}
  assert [d["seed"] for d in off.summary["diverged"]] == [0, 1]
  learning_steps = (cfg.num_epochs - cfg.warmup_epochs) * cfg.steps_per_epoch
  for m, (seed, lr) in [(2, (0, 1e6)), (3, (1, 1e6))]:
    entry, rows = diverged[(seed, lr)], [r for r in on.rows if r["seed"] == seed
                                         and r["learning_rate"] == lr]
    stop = entry["learning_stopped_epoch"]
    assert stop == entry["epoch"]  # learning stopped at the first gradient step that diverged
    skipped = [r["skipped_updates"] for r in rows]
    assert all(n == 0 for n in skipped[:stop - 1]) and skipped[stop - 1] > 0
    assert all(n == cfg.steps_per_epoch for n in skipped[stop:])  # every later one
    assert int(on.states.grad_steps[m]) == learning_steps - sum(skipped)  # none applied since
    assert bool(on.states.learning_stopped[m])
    for leaf in jax.tree.leaves((on.states.actor_params, on.states.critic_params)):
      assert np.isfinite(np.asarray(leaf)[m]).all()  # the parameters it had, not the diverged ones
    assert int(off.states.grad_steps[m]) == learning_steps
  saved = json.loads((tmp_path / "on" / "summary.json").read_text())["diverged"]
  assert [d["learning_stopped_epoch"] for d in saved] == [d["learning_stopped_epoch"]
                                                         for d in on.summary["diverged"]]


@pytest.mark.slow
def test_diverged_run_is_warned_listed_and_reported(tmp_path, subprocess_env):
  out = tmp_path / "run"
  done = _mqes("train", *CFG_FLAGS, "--learning-rate", "1e6", "--out", str(out), "--no-progress",
               env=subprocess_env())
  assert done.returncode == 0, done.stderr[-3000:]
  with open(out / "metrics.csv") as f:
    rows = list(csv.DictReader(f))
  first = {}
  for r in rows:
    if any(int(r[k]) for k in rp.DIVERGENCE_COLUMNS):
      first.setdefault(int(r["seed"]), int(r["epoch"]))
  assert first, "a learning rate of 1e6 should make the Q-values grow past the bound"
  warnings = [l for l in done.stderr.splitlines() if l.startswith("warning: seed")]
  for seed, epoch in first.items():  # one line per member, naming its seed and first epoch
    start = f"warning: seed {seed} diverged at epoch {epoch}: "
    assert len([line for line in warnings if line.startswith(start)]) == 1
  assert len(warnings) == len(first), warnings
  last = f"warning: {len(first)} of {CFG.seeds} member(s) diverged (summary.json lists them): "
  assert last in done.stderr
  summary = json.loads((out / "summary.json").read_text())
  assert {(d["seed"], d["epoch"]) for d in summary["diverged"]} == set(first.items())
  result = rp.report(out, out / "report", bootstrap=10, plots=False)
  md = (out / "report" / "results.md").read_text()
  assert "## Diverged seeds" in md and rp.DIVERGED_MARK in md
  for seed, epoch in first.items():
    assert f"seed {seed} (epoch {epoch})" in md
  assert result["cells"][0]["seeds"] == CFG.seeds - len(first)  # left out of the statistics


def test_report_leaves_diverged_seeds_out_of_the_statistics_and_lists_them(tmp_path):
  run = tmp_path / "run"
  run.mkdir()
  config = dataclasses.replace(CFG, seeds=5, steps=300).to_dict()
  (run / "config.json").write_text(json.dumps(config))
  scores = {0: 10.0, 1: 20.0, 2: 30.0, 3: 40.0, 4: 1e9}  # seed 4 "scores" 1e9 before its NaNs
  lines = ["seed,epoch,env_steps,eval_return,nonfinite_transitions,nonfinite_updates,train_return"]
  for epoch in (1, 2, 3):
    for s, v in scores.items():
      bad = s == 4 and epoch >= 2
      lines.append(f"{s},{epoch},{100 * epoch},{'' if bad else v},0,{100 if bad else 0},1.0")
  (run / "metrics.csv").write_text("\n".join(lines) + "\n")
  result = rp.report(run, tmp_path / "rep", last_epochs=1, bootstrap=10, plots=False)
  cell = result["cells"][0]
  assert cell["diverged"] == {4: 2} and cell["seeds"] == 4 and cell["mean"] == pytest.approx(25.0)
  assert "1 diverged seed(s) left out: seed 4 (epoch 2)" in cell["status"]
  with open(tmp_path / "rep" / "scores.csv") as f:
    marked = {r["seed"]: r["diverged"] for r in csv.DictReader(f)}
  assert marked == {"0": "", "1": "", "2": "", "3": "", "4": "2"}
  md = (tmp_path / "rep" / "results.md").read_text()
  assert "4/5 seeds, 300 of 300 (1 diverged, left out)" in md and rp.DIVERGED_RULE in md
  assert "diverged, left out: point_mass / sac: seed 4 (epoch 2)" in result["summary"]


def test_a_sweep_folder_in_use_is_refused(tmp_path):
  from mqes_jax.sweep import load_sweep, run_sweep

  spec = tmp_path / "s.toml"
  spec.write_text(f'tasks = ["point_mass"]\nalgos = ["sac"]\nout = "{tmp_path / "out"}"\n')
  (tmp_path / "out").mkdir()
  with run_folder.lock(tmp_path / "out"), \
      pytest.raises(UserError, match="is in use by another process"):  # as another sweep would
    run_sweep(load_sweep(spec), progress=False, log=lambda _: None)
  assert not (tmp_path / "out" / "point_mass").exists()


def test_the_report_reads_the_columns_the_loop_writes():
  from mqes_jax.train import DIVERGENCE_COUNTS

  assert rp.DIVERGENCE_COLUMNS == DIVERGENCE_COUNTS  # spelled twice: the report imports no JAX
