"""benchmarks/table3_projection.py's cost model: the costs it solves from timed chunks, and the
run it prices with them."""

import json

import pytest

from benchmarks import table3_projection as proj
from mqes_jax.config import TrainConfig
from mqes_jax.train import evaluation_due

WARM, TRAIN, EVAL = 0.7, 1.9, 0.45  # s per warm-up epoch, per training epoch, per evaluation


def _chunk(config, first_epoch):
  """A chunk's seconds under the known costs, epoch by epoch."""
  epochs = range(first_epoch, first_epoch + config.chunk_epochs)
  evaluations = sum(bool(evaluation_due(config, f)) for f in epochs)
  seconds = sum(WARM if f < config.warmup_epochs else TRAIN for f in epochs) + evaluations * EVAL
  return {"seconds": seconds, "evaluations": evaluations}


@pytest.mark.parametrize("eval_every, final", [(25, 10), (10, 10), (4, 5)])
def test_the_costs_solved_from_three_chunks_price_the_run_epoch_by_epoch(eval_every, final):
  config = TrainConfig(steps=125_000, warmup_steps=10_000, epochs_per_chunk=5,
                       eval_every=eval_every, eval_final_epochs=final)
  e, n = config.chunk_epochs, config.num_epochs
  warm = _chunk(config, 0)
  train = _chunk(config, min(range(config.warmup_epochs, n - e, e),
                             key=lambda f: proj._evaluations(config, f)))
  last = _chunk(config, n - e)
  assert last["evaluations"] == e  # the final window: every epoch evaluated
  warm_s, train_s, eval_s = proj.epoch_costs(warm, train, last, e)
  assert (warm_s, train_s, eval_s) == (pytest.approx(WARM), pytest.approx(TRAIN), pytest.approx(EVAL))
  every_epoch = sum(_chunk(config, f)["seconds"] for f in range(0, n, e))
  assert proj.run_seconds(config, warm_s, train_s, eval_s) == pytest.approx(every_epoch)


def test_when_every_epoch_is_evaluated_the_epochs_costs_hold_the_evaluations():
  config = TrainConfig(steps=20_000, warmup_steps=2_000, epochs_per_chunk=5, eval_every=1)
  chunk = lambda first: {"seconds": 5 * ((WARM if first < 20 else TRAIN) + EVAL), "evaluations": 5}
  warm_s, train_s, eval_s = proj.epoch_costs(chunk(0), chunk(100), chunk(195), 5)
  assert eval_s is None and train_s == pytest.approx(TRAIN + EVAL)
  assert proj.run_seconds(config, warm_s, train_s, eval_s) == pytest.approx(
      20 * (WARM + EVAL) + 180 * (TRAIN + EVAL))


def test_labelled_rows_are_totalled_apart_from_the_sweeps_own(tmp_path):
  row = lambda program, minutes, label="": {"program": program, "projected_minutes": minutes,
                                            "label": label}
  proj.write_projection(tmp_path, [row("hopper", 8.0), row("ant", 22.0)], {"card": "h200"})
  proj.write_projection(tmp_path, [row("hopper", 16.0, "before")], {"card": "h200"})
  data = proj.write_projection(tmp_path, [row("ant", 21.0)], {"card": "h200"})  # a re-measure
  assert data["total_device_minutes"] == 29.0 and data["longest_program_minutes"] == 21.0
  assert data["minutes_by_label"] == {"before": {"total": 16.0, "longest": 16.0}}
  assert len(data["programs"]) == 3
  assert json.loads((tmp_path / "projection.json").read_text()) == data


def test_the_fastest_settings_are_taken_only_a_margin_ahead_of_the_plain_order(tmp_path, capsys):
  """The H200's measured Humanoid rows: 2.9 minutes apart between two plain runs, so a 4% lead is
  noise and the plain order is kept; a 15% lead is taken; nothing measured keeps the plain order."""
  minutes = lambda **totals: {k: {"total": v, "longest": v} for k, v in totals.items()}
  assert proj.fastest_label(minutes(plain=18.2, overlap_physics=17.4)) == "plain"
  assert proj.fastest_label(minutes(plain=28.4, overlap_physics=24.2)) == "overlap_physics"
  assert proj.fastest_label(minutes(plain=10.4, overlap_physics=11.4, overlap_both=17.8)) == "plain"
  assert proj.fastest_label(minutes(plain=18.2, overlap_physics=17.4), margin=0.0) == "overlap_physics"
  assert proj.fastest_label({"plain": {"total": None}}) == "plain"
  assert proj.fastest_label(minutes(overlap_physics=17.4)) == "overlap_physics"  # no plain row: the one measured
  path = tmp_path / "projection.json"
  path.write_text(json.dumps({"programs": [], "minutes_by_label": minutes(plain=28.4, overlap_physics=24.2)}))
  assert proj.main(["--fastest", str(path)]) == 0
  assert capsys.readouterr().out.strip() == "overlap_physics"


def test_lanes_run_at_once_so_the_total_is_the_longest_lanes():
  row = lambda program, minutes, lane: {"program": program, "projected_minutes": minutes, "lane": lane}
  rows = [row("standup", 4.0, 1), row("hopper", 9.0, 1), row("ant", 22.0, 2), row("pusher", 12.0, 1)]
  assert proj.lane_minutes(rows) == 25.0  # lane 1: 4 + 9 + 12; lane 2: 22
  assert proj.lane_minutes([{**r, "lane": 0} for r in rows]) == 47.0  # one lane: one after another


def test_a_task_set_may_name_its_own_algorithms():
  specs = proj.program_specs(["gym_hopper,gym_sparse_hopper", "gym_humanoid:sac,dsac"], "sac mqes_g")
  assert specs == [(["gym_hopper", "gym_sparse_hopper"], ["sac"]),
                   (["gym_hopper", "gym_sparse_hopper"], ["mqes_g"]),
                   (["gym_humanoid"], ["sac", "dsac"])]
  assert proj.program_specs(None, None) == [(None, None)]


def test_chunks_are_timed_with_minibatches_gathered_from_the_whole_buffer():
  # A real run's minibatches gather rows spread over its buffer; an initial state's empty buffer
  # would give row 0 every time.
  import jax
  import jax.numpy as jnp
  from flax import struct

  from mqes_jax import replay_buffer

  @struct.dataclass
  class States:
    buffer: replay_buffer.BufferState

  capacity = 1000
  empty = replay_buffer.init(jax.ShapeDtypeStruct((), jnp.int32), capacity)
  empty = empty.replace(data=jnp.arange(capacity, dtype=jnp.int32))  # each row holds its index
  rows = lambda b: set(replay_buffer.sample(b, jax.random.key(0), 256).tolist())
  assert rows(empty) == {0}
  filled = proj._as_if_filled(States(buffer=empty), capacity).buffer
  assert int(filled.size) == capacity and len(rows(filled)) > 200
