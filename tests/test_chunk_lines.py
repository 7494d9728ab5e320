"""benchmarks.chunk_lines reads back the runner's own chunk lines."""

import pytest

from benchmarks import chunk_lines
from mqes_jax.config import TrainConfig
from mqes_jax.runner import _chunk_line, _host_physics_note

CFG = TrainConfig(task="point_mass", algo="sac", steps=2000, warmup_steps=500, epochs_per_chunk=5)


def _line(epoch, seconds, host_before, host_after, checkpoint_s=None):
  line = _chunk_line(CFG, epoch, seconds) + _host_physics_note(host_before, host_after)
  return line + (f"; checkpoint {checkpoint_s:.1f}s" if checkpoint_s is not None else "")


def test_a_chunk_line_reads_back_as_the_runner_wrote_it():
  warm = chunk_lines.parse_line(_line(0, 6.4, {}, {40: 3.4, 400: 1.0}, checkpoint_s=9.0))
  assert warm == chunk_lines.Chunk(0, 5, True, 6.4, pytest.approx(1e3 * 6.4 / 500), 4.4,
                                   {40: 3.4, 400: 1.0}, 9.0)
  trained = chunk_lines.parse_line(_line(5, 9.7, {40: 3.4, 400: 1.0}, {40: 7.4, 400: 1.0}))
  assert (trained.warmup, trained.host_s, trained.host_s_by_calls_of) == (False, 4.0, {40: 4.0})
  bare = chunk_lines.parse_line(_chunk_line(CFG, 10, 2.0))  # mjx: no host physics
  assert (bare.host_s, bare.host_s_by_calls_of, bare.checkpoint_s) == (0.0, {}, 0.0)
  assert chunk_lines.parse_line("compiled in 20.1s; 2500 epochs in chunks of 25") is None


def test_a_resumed_log_counts_each_chunk_once_and_writes_its_rows(tmp_path):
  log = tmp_path / "run.log"
  lines = [_line(0, 1.0, {}, {4: 0.5}), _line(5, 2.0, {}, {4: 1.0}), "resuming ... from epoch 5",
           _line(5, 3.0, {}, {4: 1.5}), _line(10, 4.0, {}, {4: 2.0, 40: 1.0})]
  log.write_text("\n".join(lines) + "\n")
  chunks = chunk_lines.read_log(log)
  assert [c.first_epoch for c in chunks] == [0, 5, 10] and chunks[1].seconds == 3.0
  t = chunk_lines.totals(chunks)
  assert (t.seconds, t.warmup_s, t.last_s, t.host_s) == (8.0, 1.0, 4.0, pytest.approx(5.0))
  assert chunk_lines.main([str(log), "--csv", str(tmp_path / "c.csv")]) == 0
  rows = (tmp_path / "c.csv").read_text().splitlines()
  assert rows[0].endswith("host_s_calls_of_4,host_s_calls_of_40,checkpoint_s") and len(rows) == 4
  assert chunk_lines.main([str(tmp_path / "absent.log")]) == 2


def test_a_running_sweeps_steps_left_at_its_last_chunks_rate(tmp_path):
  """40 epochs in chunks of 10: the chunk 10-20 took 3 s, so the 20 epochs left take 6 s."""
  config = TrainConfig(task="point_mass", steps=4000, epochs_per_chunk=10)
  log = tmp_path / "run.log"
  assert chunk_lines.steps_left(log) == "no chunk finished yet"
  log.write_text("compiled in 1.0s; 40 epochs in chunks of 10 on 1 device(s)\n")
  assert chunk_lines.steps_left(log) == "no chunk finished yet"
  with log.open("a") as f:
    f.write(_chunk_line(config, 0, 2.0) + "\n" + _chunk_line(config, 10, 3.0) + "\n")
  assert chunk_lines.steps_left(log) == ("epoch 20 of 40, about 6 s of steps left at its last "
                                         "chunk's rate")
