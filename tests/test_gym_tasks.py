"""Gymnasium's v5 tasks on both physics backends: Gymnasium's own environments are the oracle."""

import dataclasses

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqes_jax.config import TrainConfig
from mqes_jax.envs import make_task, task_backend
from mqes_jax.envs.gym_tasks import SPECS
from mqes_jax.envs.physics import host_batches
from mqes_jax.runner import _host_physics_note, train_run

ORACLE_STEPS = 250
EPISODE = 100  # the paper's time limit, as in training


def _gym_state(task, state):
  """qpos and qvel (float64) of a backend state, to set Gymnasium's environment to."""
  physics = state.env_state.pipeline_state.physics
  if task.env.physics.backend == "mujoco":
    qpos, qvel = task.env.physics.qpos_qvel(physics)
    return qpos[0], qvel[0]
  return np.asarray(physics.qpos, np.float64), np.asarray(physics.qvel, np.float64)


def _rollout_against_gymnasium(name, physics, steps, seed=0):
  """Steps our task and Gymnasium's environment with the same actions, resetting Gymnasium to our
  fresh initial state at every episode start; returns per-step (ours, theirs) records."""
  task = make_task(name, EPISODE, physics=physics, physics_threads=1)
  oracle = gym.make(SPECS[name].gym_id).unwrapped
  reset, step = jax.jit(task.reset), jax.jit(task.step)
  rng = np.random.default_rng(seed)
  key = jax.random.key(seed)

  def start(state):
    oracle.reset(seed=seed)  # clears the warm start, time and controls, as a fresh episode does
    oracle.set_state(*_gym_state(task, state))
    return oracle._get_obs()

  key, k = jax.random.split(key)
  state = reset(k)
  records = [{"kind": "reset", "ours": np.asarray(state.obs), "theirs": start(state)}]
  for _ in range(steps):
    action = rng.uniform(-1, 1, task.action_size).astype(np.float32)
    key, k = jax.random.split(key)
    next_state, transition, info = step(state, jnp.asarray(action), k)
    obs, reward, terminated, _, _ = oracle.step(
        np.asarray(task.env.ctrl(jnp.asarray(action)), np.float64))
    records.append({"kind": "step", "ours": np.asarray(transition.next_obs), "theirs": obs,
                        "reward": (float(transition.reward), reward),
                        "terminated": (bool(transition.terminated), bool(terminated)),
                        "done": bool(info.done)})
    state = next_state
    if info.done:
      records.append({"kind": "reset", "ours": np.asarray(state.obs), "theirs": start(state)})
  return records


@pytest.mark.parametrize("name", sorted(SPECS))
def test_mujoco_backend_equals_gymnasium_v5(name):
  records = _rollout_against_gymnasium(name, "mujoco", ORACLE_STEPS)
  for i, r in enumerate(records):
    # Observations: Gymnasium's float64 values rounded to float32, bit for bit.
    np.testing.assert_array_equal(r["ours"], np.float32(r["theirs"]),
                                  err_msg=f"{name} record {i} ({r['kind']})")
    if r["kind"] == "step":
      ours, theirs = r["reward"]
      # Rewards: Gymnasium's float64 arithmetic vs ours in float32 on float64 readouts.
      assert abs(ours - theirs) <= 1e-6 * max(1.0, abs(theirs)), (name, i, ours, theirs)
      assert r["terminated"][0] == r["terminated"][1], (name, i, r["terminated"])
  resets = sum(r["kind"] == "reset" for r in records)
  assert resets >= 3, f"{name}: the rollout must cross episode ends ({resets - 1} ended)"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["gym_hopper", "gym_halfcheetah"])
def test_mjx_backend_agrees_with_mujoco_over_the_first_steps(name):
  """MJX (float32) and MuJoCo C (float64) from the same initial state and actions agree to 1e-3
  over the first 10 steps. Later, and from the first contacts on Ant, they part: the step of each
  task where they do is measured by benchmarks/physics_agreement.py."""
  first = 10
  ours = {b: make_task(name, EPISODE, physics=b, physics_threads=1) for b in ("mujoco", "mjx")}
  rng = np.random.default_rng(1)
  actions = jnp.asarray(rng.uniform(-1, 1, (first, ours["mjx"].action_size)).astype(np.float32))
  observations = {}
  for b, task in ours.items():
    state = jax.jit(task.reset)(jax.random.key(3))

    def body(s, a, task=task):
      s = task.env.step(s, a)
      return s, s.obs

    _, obs = jax.jit(lambda s, task=task, body=body: jax.lax.scan(body, s, actions))(
        state.env_state)
    observations[b] = np.asarray(obs)
  np.testing.assert_allclose(observations["mjx"], observations["mujoco"], rtol=1e-3, atol=1e-3)


def test_bad_backend_pairings_are_refused_before_compiling():
  with pytest.raises(ValueError, match=r"cannot run on physics='mujoco'.*gym_hopper"):
    TrainConfig(task="hopper", physics="mujoco").validate()
  with pytest.raises(ValueError, match=r"PGS solver"):
    TrainConfig(task="gym_humanoid", physics="mjx").validate()
  with pytest.raises(ValueError,
                     match=r"physics must be one of 'mjx', 'mujoco' or None, got 'warp'"):
    TrainConfig(task="gym_hopper", physics="warp").validate()
  with pytest.raises(ValueError, match=r"physics_threads"):
    TrainConfig(task="gym_hopper", physics_threads=0).validate()
  assert task_backend("gym_hopper", None) == "mujoco" and task_backend("hopper", None) == "mjx"


SMALL = TrainConfig(task="gym_hopper", algo="mqes_g", steps=600, warmup_steps=200,
                    hidden_sizes=(16, 16), batch_size=32, epochs_per_chunk=2, seeds=2, seed=3,
                    eval_episodes=2)


@pytest.fixture(scope="module")
def mujoco_run(tmp_path_factory):
  out = tmp_path_factory.mktemp("gym_hopper_full")
  return out, train_run(SMALL, out, progress=False)


@pytest.mark.slow
def test_resume_on_the_mujoco_backend_equals_uninterrupted_bit_exact(mujoco_run, tmp_path):
  full_dir, _ = mujoco_run
  first = train_run(SMALL, tmp_path, progress=False, max_chunks=1, checkpoint_every_s=0)
  assert first.summary is None
  train_run(SMALL, tmp_path, progress=False)
  assert (tmp_path / "metrics.csv").read_text() == (full_dir / "metrics.csv").read_text()


@pytest.mark.slow
def test_member_of_a_vmapped_mujoco_run_equals_its_single_run(mujoco_run, tmp_path):
  _, full = mujoco_run
  single = train_run(dataclasses.replace(SMALL, seeds=1, seed=4), tmp_path, progress=False)
  vm = [r for r in full.rows if r["seed"] == 4]
  assert len(vm) == len(single.rows) == SMALL.num_epochs
  for a, b in zip(vm, single.rows):
    for k in ("eval_return", "critic_loss", "train_return"):
      np.testing.assert_allclose(a[k], b[k], rtol=1e-5, atol=1e-5,
                                 err_msg=f"{k} at epoch {a['epoch']}")
    assert a["physics_unstable"] == b["physics_unstable"] == 0


def test_an_unstable_simulation_ends_its_episode_with_finite_values():
  task = make_task("gym_hopper", EPISODE, physics="mujoco", physics_threads=1)
  env = task.env
  fresh = jax.jit(task.reset)(jax.random.key(0))
  # A state MuJoCo refuses: velocities far past its instability bound (mjWARN_BADQVEL). The state
  # row is time, qpos, qvel, ...
  row = np.asarray(fresh.env_state.pipeline_state.physics).view(np.float64).copy()
  row[1 + env.model.nq:1 + env.model.nq + env.model.nv] = 1e12
  state = fresh.replace(env_state=fresh.env_state.replace(
      pipeline_state=fresh.env_state.pipeline_state.replace(
          physics=jnp.asarray(row.view(np.uint32)))))
  next_state, transition, info = jax.jit(task.step)(state, jnp.zeros(task.action_size),
                                                    jax.random.key(1))
  assert float(info.done) == 1.0
  assert float(transition.reward) == 0.0
  assert np.all(np.isfinite(np.asarray(transition.next_obs)))
  assert float(next_state.env_state.metrics["physics_unstable"]) == 0.0  # a fresh episode follows
  stepped = jax.jit(env.step)(state.env_state, jnp.zeros(task.action_size))
  assert float(stepped.metrics["physics_unstable"]) == 1.0


def test_host_physics_is_timed_by_simulations_a_call():
  # A loop's training steps and its evaluations step different numbers of simulations a call;
  # the run's chunk lines split the host's seconds by that number.
  task = make_task("gym_hopper", EPISODE, physics="mujoco", physics_threads=1)
  host = host_batches(task.env)
  step = jax.jit(jax.vmap(task.env.step))
  for n in (2, 5, 5):
    states = jax.jit(jax.vmap(task.env.reset))(jax.random.split(jax.random.key(n), n))
    jax.block_until_ready(step(states, jnp.zeros((n, task.action_size))))
  assert sorted(host.step_seconds_by_size) == [2, 5]
  assert sum(host.step_seconds_by_size.values()) == pytest.approx(host.host_seconds["step"])
  assert host_batches(make_task("gym_hopper", EPISODE, physics="mjx").env) is None
  note = _host_physics_note({2: 1.0, 20: 4.0}, {2: 1.5, 20: 6.0, 40: 0.3})
  assert note == ("; host physics 2.8s (0.5s in calls of 2 simulations, 2.0s in calls of 20 "
                  "simulations, 0.3s in calls of 40 simulations)")
  assert _host_physics_note({2: 1.0}, {2: 1.0}) == ""


@pytest.mark.parametrize("name", ["gym_sparse_hopper", "gym_sparse_humanoidstandup", "gym_stochastic_ant"])
def test_gym_variants_step_on_the_mujoco_backend(name):
  task = make_task(name, EPISODE, physics="mujoco", physics_threads=1)
  state = jax.jit(task.reset)(jax.random.key(0))
  step = jax.jit(task.step)
  rewards = []
  for t in range(20):
    state, transition, _ = step(state, jnp.full(task.action_size, 0.5), jax.random.key(t))
    rewards.append(float(transition.reward))
  if "sparse" in name:  # the indicator of the base task's quantity reaching its threshold
    assert set(rewards) <= {0.0, 1.0}
  assert np.all(np.isfinite(np.asarray(state.obs)))
