import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqes_jax.envs import make_task, task_names


@pytest.fixture(scope="module")
def pendulum():
  return make_task("inverted_pendulum", episode_length=5)


def _rollout(task, actions, key):
  step = jax.jit(task.step)
  state = jax.jit(task.reset)(key)
  out = []
  for t, a in enumerate(actions):
    prev = state
    state, transition, info = step(state, jnp.asarray([a], jnp.float32), jax.random.fold_in(key, t))
    out.append((prev, state, transition, info))
  return out


def test_truncation_is_not_termination_and_keeps_true_next_obs(pendulum):
  key = jax.random.key(0)
  out = _rollout(pendulum, [0.0] * 5, key)
  prev, state, transition, info = out[-1]
  assert float(info.truncated) == 1.0 and float(info.done) == 1.0
  assert float(transition.terminated) == 0.0  # the critic bootstraps through the time limit
  # next_obs is the observation the action reached, not the reset observation that follows.
  true_next = jax.jit(pendulum.env.step)(prev.env_state, jnp.zeros(1)).obs
  np.testing.assert_array_equal(transition.next_obs, true_next)
  assert not np.allclose(transition.next_obs, state.obs)
  assert int(state.steps) == 0 and float(state.episode_return) == 0.0  # auto-reset happened
  for _, _, tr, inf in out[:-1]:
    assert float(inf.done) == 0.0 and float(tr.terminated) == 0.0


@pytest.mark.slow
def test_termination_is_terminal(pendulum):
  task = make_task("inverted_pendulum", episode_length=1000)
  out = _rollout(task, [1.0] * 60, jax.random.key(1))
  ends = [(tr, info) for _, _, tr, info in out if float(info.done)]
  assert ends, "pushing one way should drop the pole"
  tr, info = ends[0]
  assert float(tr.terminated) == 1.0 and float(info.truncated) == 0.0


def test_reset_draws_fresh_initial_states(pendulum):
  a = jax.jit(pendulum.reset)(jax.random.key(0)).obs
  b = jax.jit(pendulum.reset)(jax.random.key(1)).obs
  assert not np.allclose(a, b)


def test_step_output_avals_match_reset(pendulum):
  state = jax.eval_shape(pendulum.reset, jax.random.key(0))
  nxt, _, _ = jax.eval_shape(pendulum.step, state, jnp.zeros(1), jax.random.key(0))
  describe = lambda t: (jax.tree.structure(t), [(x.shape, x.dtype, x.weak_type) for x in jax.tree.leaves(t)])
  assert describe(state) == describe(nxt)


def test_paper_tasks_are_registered_and_sized_without_a_reset():
  for name in ["ant", "halfcheetah", "hopper", "walker2d", "humanoid", "humanoidstandup", "pusher"]:
    assert name in task_names()
  ant = make_task("ant")
  assert (ant.obs_size, ant.action_size, ant.episode_length) == (27, 8, 100)


def test_unknown_task_names_valid_ones():
  with pytest.raises(ValueError, match="valid tasks: .*ant"):
    make_task("antt")


@pytest.mark.slow
def test_physics_solver_override_reaches_the_stepped_model():
  # sparse_hopper: a wrapper around Brax's hopper, whose MJX model keeps the XML's 4 solver
  # iterations and MuJoCo's 50 line-search steps.
  default = make_task("sparse_hopper")
  fast = make_task("sparse_hopper", physics_iterations=1, physics_ls_iterations=3)
  assert (default.env.unwrapped.sys.opt.iterations, default.env.unwrapped.sys.opt.ls_iterations) == (4, 50)
  assert (fast.env.unwrapped.sys.opt.iterations, fast.env.unwrapped.sys.opt.ls_iterations) == (1, 3)

  def lowered_step(task):  # lowering only (no XLA compile): the program the training loop would run
    state = jax.eval_shape(task.reset, jax.random.key(0))
    return jax.jit(task.step).lower(state, jnp.zeros(task.action_size), jax.random.key(1)).as_text()

  # MJX runs its solver as a while loop only for more than one iteration, and the line search as a
  # scan of ls_iterations steps: the step that the task runs uses the model set here.
  default_text, fast_text = lowered_step(default), lowered_step(fast)
  assert fast_text.count("stablehlo.while") < default_text.count("stablehlo.while")
  assert "dense<50> : tensor<i32>" in default_text  # the line search's trip count
  assert "dense<50> : tensor<i32>" not in fast_text
  with pytest.raises(ValueError, match="no MuJoCo model"):
    make_task("point_mass", physics_iterations=1)
