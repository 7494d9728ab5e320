"""overlap_physics: the gradient step computed while the host steps the physics changes no number."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqes_jax import replay_buffer
from mqes_jax.checkpoint import keys_to_data
from mqes_jax.config import TrainConfig
from mqes_jax.envs import make_task
from mqes_jax.envs.physics import during_host_step, host_batches
from mqes_jax.errors import UserError
from mqes_jax.runner import train_run

# A buffer of 300 rows and minibatches of 32: a minibatch draws the newest transition's row in
# about one step of ten, so the gradient step is computed again after the store many times.
GYM = TrainConfig(task="gym_hopper", algo="sac", steps=600, warmup_steps=200, hidden_sizes=(16, 16),
                  batch_size=32, epochs_per_chunk=3, seeds=2, buffer_capacity=300, gym_version="v2")


def _run(config, out, grid=None):
  result = train_run(config, out, progress=False, log=lambda *a: None, grid=grid)
  return keys_to_data(result.states), result.rows


def _assert_same_runs(a, b):
  (states_a, rows_a), (states_b, rows_b) = a, b
  assert states_a.keys() == states_b.keys()
  for k in states_a:
    np.testing.assert_array_equal(np.asarray(states_a[k]), np.asarray(states_b[k]), err_msg=k)
  assert len(rows_a) == len(rows_b)
  for ra, rb in zip(rows_a, rows_b):
    assert ra.keys() == rb.keys()
    for k in ra:
      assert ra[k] == rb[k] or (ra[k] != ra[k] and rb[k] != rb[k]), (k, ra[k], rb[k])


@pytest.mark.slow
@pytest.mark.parametrize("overlap_evaluation", [False, True])
def test_a_run_with_the_physics_overlapped_equals_one_without_bit_for_bit(tmp_path, overlap_evaluation):
  """Scalar and quantile critics in one program (sac, mqes_q), the evaluation in its own loop or
  stepped with the training steps (the physics call then steps both under a vmap of its own)."""
  config = dataclasses.replace(GYM, overlap_evaluation=overlap_evaluation)
  grid = [{"algo": "sac"}, {"algo": "mqes_q"}]
  plain = _run(config, tmp_path / "plain", grid)
  overlapped = _run(dataclasses.replace(config, overlap_physics=True), tmp_path / "overlapped", grid)
  _assert_same_runs(plain, overlapped)
  assert (np.asarray(plain[0][".grad_steps"]) == 400).all()  # 4 learning epochs of 100 steps


@pytest.mark.slow
def test_transitions_not_stored_are_learnt_from_as_without_the_overlap(tmp_path, monkeypatch):
  """A transition with a NaN or inf is not stored, so the buffer's size is not the one the early
  minibatch was drawn for: every such step is computed again. Here none is stored (every
  transition counted non-finite): the runs still agree."""
  monkeypatch.setattr(replay_buffer, "all_finite", lambda item, batched=False: jnp.zeros((), bool))
  config = dataclasses.replace(GYM, seeds=1, steps=500)
  plain = _run(config, tmp_path / "plain")
  overlapped = _run(dataclasses.replace(config, overlap_physics=True), tmp_path / "overlapped")
  _assert_same_runs(plain, overlapped)
  assert all(r["nonfinite_transitions"] == 100 for r in overlapped[1])


@pytest.mark.slow
def test_a_run_resumes_with_the_physics_overlapped_and_other_threads_to_the_same_numbers(tmp_path):
  """Scheduling settings may change on resume (a run stopped plain goes on overlapped, on one
  thread); overlap_evaluation, which changes what a checkpoint holds, may not."""
  config = dataclasses.replace(GYM, seeds=1, steps=500)
  whole = _run(config, tmp_path / "whole")
  out = tmp_path / "resumed"
  train_run(config, out, progress=False, log=lambda *a: None, max_chunks=1)
  lines = []
  resumed = train_run(dataclasses.replace(config, overlap_physics=True, physics_threads=1), out,
                      progress=False, log=lines.append)
  _assert_same_runs(whole, (keys_to_data(resumed.states), resumed.rows))
  assert any("overlap_physics: false -> true; physics_threads: null -> 1" in line for line in lines), lines
  with pytest.raises(UserError, match=r"other settings \(overlap_evaluation: false -> true\)"):
    train_run(dataclasses.replace(config, overlap_evaluation=True), tmp_path / "whole",
              progress=False, log=lambda *a: None)


def test_on_the_device_physics_overlap_changes_nothing(tmp_path):
  """point_mass (pure JAX, no host step): nothing to overlap; the flag leaves the run as it was."""
  config = TrainConfig(task="point_mass", algo="sac", steps=400, warmup_steps=100, hidden_sizes=(16, 16),
                       batch_size=32, epochs_per_chunk=2, seeds=2)
  _assert_same_runs(_run(config, tmp_path / "plain"),
                    _run(dataclasses.replace(config, overlap_physics=True), tmp_path / "overlapped"))


def test_the_work_runs_between_the_start_and_the_end_of_the_host_step():
  """``during_host_step`` traces its work into the physics step: the step's results are the plain
  step's, the work's result is its own, and the host started the step before the work's result
  reached the end call."""
  task = make_task("gym_hopper", physics="mujoco")
  env = task.env
  state = jax.jit(env.reset)(jax.random.key(0))
  action = jnp.full(env.action_size, 0.3)
  plain = jax.jit(env.step)(state, action)
  host = host_batches(env)
  calls = []
  real_begin, real_end = host.step_begin, host.step_end
  host.step_begin = lambda *a: calls.append("begin") or real_begin(*a)
  host.step_end = lambda *a: calls.append("end") or real_end(*a)

  def step_with_work(state, action, x):
    with during_host_step(lambda v: jnp.sin(v) * 2.0, x) as during:
      stepped = env.step(state, action)
    return stepped, during.result

  stepped, work = jax.jit(step_with_work)(state, action, jnp.arange(3.0))
  assert calls == ["begin", "end"]
  np.testing.assert_array_equal(work, jnp.sin(jnp.arange(3.0)) * 2.0)
  jax.tree.map(np.testing.assert_array_equal, stepped, plain)


def test_an_end_without_its_start_steps_there():
  """XLA may run a pure call twice or drop a result: an end whose ticket no start holds steps the
  same simulations itself, and the started steps kept are bounded."""
  env = make_task("gym_hopper", physics="mujoco").env
  state = jax.jit(env.reset)(jax.random.key(1))
  host = host_batches(env)
  words = np.asarray(state.pipeline_state.physics)[None]
  ctrl = np.full((1, env.action_size), -0.2, np.float32)
  expected = host.step(words, ctrl)
  ticket = host.step_begin(words, ctrl)
  for got, want in zip(host.step_end(ticket, words, ctrl, None), expected):
    np.testing.assert_array_equal(got, want)
  for got, want in zip(host.step_end(ticket, words, ctrl, None), expected):  # its start is gone
    np.testing.assert_array_equal(got, want)
  for _ in range(host._MOST_STARTED + 5):
    host.step_begin(words, ctrl)
  assert len(host._started) == host._MOST_STARTED


def test_overlap_physics_with_several_environments_is_refused_in_one_line():
  with pytest.raises(UserError, match=r"overlap_physics needs num_envs = 1 .* got num_envs=5"):
    TrainConfig(task="gym_hopper", num_envs=5, steps_per_epoch=500, overlap_physics=True).validate()


def test_any_member_is_one_flag_for_the_vmapped_members_and_the_flag_outside():
  from mqes_jax.train import MEMBER_AXIS, _any_member

  flags = jnp.array([False, True, False])
  together = jax.jit(jax.vmap(_any_member, axis_name=MEMBER_AXIS))(flags)
  np.testing.assert_array_equal(together, [True, True, True])
  np.testing.assert_array_equal(jax.jit(jax.vmap(_any_member, axis_name=MEMBER_AXIS))(~jnp.ones(3, bool)),
                                [False] * 3)
  assert bool(jax.jit(_any_member)(jnp.bool_(True))) and not bool(jax.jit(_any_member)(jnp.bool_(False)))
