"""Task variants: sparse rewards, their calibration, and Stochastic Ant.

Few compiled programs, each built once per module: a sparse-Ant episode step with a traced
threshold, sparse Hopper's registered step, the Stochastic-Ant start and step, and one small
calibration sampler.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqes_jax.envs import (
  calibration,
  make_task,
  sparse,
  stochastic_ant,
  task_descriptions,
  task_names,
)
from mqes_jax.envs.time_limit import make_episode_fns

SPARSE = [f"sparse_{b}" for b in sparse.SPARSE_BASES if not b.startswith("gym_")]  # Brax's
VARIANTS = SPARSE + ["stochastic_ant"]
# Building an MJX model takes seconds: the default run builds one variant, the slow run all.
BUILT_BY_DEFAULT = {"stochastic_ant"}
OBS_SIZES = {"ant": 27, "hopper": 11, "halfcheetah": 17, "walker2d": 17, "humanoid": 244, "humanoidstandup": 244}


def _describe(tree):
  return jax.tree.structure(tree), [(x.shape, x.dtype, x.weak_type) for x in jax.tree.leaves(tree)]


def _random_actions(key, n, size):
  return jax.random.uniform(key, (n, size), minval=-1.0, maxval=1.0)


# -- registration ------------------------------------------------------------------------------


def test_variants_registered_with_descriptions_and_shipped_thresholds():
  names = task_names()
  descriptions = task_descriptions()
  recorded = sparse.load_thresholds()
  for name in VARIANTS:
    assert name in names and descriptions[name]
  for base in sparse.SPARSE_BASES:
    entry = recorded[base]
    assert entry["quantile"] == 0.999 and entry["num_samples"] == entry["episodes"] * entry["episode_length"]
    assert entry["command"].startswith(f"mqes-jax calibrate-sparse --task {base} ")
    assert entry["paper_threshold"] == sparse.PAPER_THRESHOLDS[base]
    assert f"{entry['threshold']:.3g}" in descriptions[sparse.sparse_name(base)]


@pytest.mark.parametrize("name", [n if n in BUILT_BY_DEFAULT else pytest.param(n, marks=pytest.mark.slow)
                                  for n in VARIANTS])
def test_variant_builds_with_fixed_avals(name):
  # Abstract evaluation only (no compile): sizes, and step outputs with the avals of reset's.
  task = make_task(name)
  base = name.split("_", 1)[1]
  assert task.obs_size == OBS_SIZES[base]
  state = jax.eval_shape(task.reset, jax.random.key(0))
  nxt, transition, _ = jax.eval_shape(task.step, state, jnp.zeros(task.action_size), jax.random.key(1))
  assert _describe(state) == _describe(nxt)
  assert transition.reward.shape == () and transition.reward.dtype == jnp.float32


def test_sparse_names_and_errors():
  assert sparse.base_name("sparse_ant") == sparse.base_name("ant") == "ant"
  with pytest.raises(ValueError, match="no sparse version"):
    sparse.base_name("pusher")


# -- sparse reward -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sparse_ant_probe():
  """A sparse-Ant episode step whose threshold is an argument (one program for all thresholds)."""
  base_env = make_task("sparse_ant").env.env  # the Brax Ant inside the registered wrapper
  reset = make_episode_fns(sparse.SparseReward(base_env, "ant", 0.0), 10).reset

  @jax.jit
  def step(state, action, key, threshold):
    episode_step = make_episode_fns(sparse.SparseReward(base_env, "ant", threshold), 10).step
    return episode_step(state, action, key)

  return jax.jit(reset), step, base_env.dt


@pytest.mark.slow
def test_sparse_reward_is_the_indicator_of_forward_velocity(sparse_ant_probe):
  reset, step, dt = sparse_ant_probe
  shipped = sparse.threshold("ant")
  key = jax.random.key(3)
  actions = _random_actions(jax.random.key(4), 30, 8)
  state = reset(key)
  rewards, checked, returns = [], 0, []
  for t in range(30):
    k = jax.random.fold_in(key, t)
    nxt, transition, info = step(state, actions[t], k, 0.0)
    _, transition_shipped, _ = step(state, actions[t], k, shipped)
    reward = float(transition.reward)
    assert reward in (0.0, 1.0) and float(transition_shipped.reward) in (0.0, 1.0)
    if float(info.done):
      returns.append(float(info.episode_return))
    else:  # nxt.env_state is the state the action reached (not a reset one)
      x0 = float(state.env_state.pipeline_state.x.pos[0, 0])
      x1 = float(nxt.env_state.pipeline_state.x.pos[0, 0])
      velocity = (x1 - x0) / dt
      np.testing.assert_allclose(float(nxt.env_state.metrics["sparse_progress"]), velocity, rtol=1e-4, atol=1e-4)
      if abs(velocity) > 1e-3:
        assert reward == float(velocity >= 0.0)
      if abs(velocity - shipped) > 1e-3:
        assert float(transition_shipped.reward) == float(velocity >= shipped)
      checked += 1
    rewards.append(reward)
    state = nxt
  assert checked >= 20
  assert 0 < sum(rewards) < 30  # both outcomes seen at threshold 0
  assert len(returns) >= 3 and all(0.0 <= r <= 10.0 for r in returns)  # at most the episode length


@pytest.fixture(scope="module")
def sparse_hopper():
  task = make_task("sparse_hopper", episode_length=10)
  return task, jax.jit(task.reset), jax.jit(task.step)


@pytest.mark.slow
def test_registered_sparse_hopper_steps_under_jit(sparse_hopper):
  task, reset, step = sparse_hopper
  thr = sparse.threshold("hopper")
  assert task.env.threshold == thr
  dt = task.env.dt
  key = jax.random.key(5)
  actions = _random_actions(jax.random.key(6), 25, task.action_size)
  state = reset(key)
  for t in range(25):
    nxt, transition, info = step(state, actions[t], jax.random.fold_in(key, t))
    assert float(transition.reward) in (0.0, 1.0)
    # Dense reward components stay out: the dense reward is recorded, the reward is not it.
    if not float(info.done):
      velocity = (float(nxt.env_state.pipeline_state.x.pos[0, 0])
                  - float(state.env_state.pipeline_state.x.pos[0, 0])) / dt
      np.testing.assert_allclose(float(nxt.env_state.metrics["sparse_progress"]), velocity, rtol=1e-4, atol=1e-4)
      assert float(transition.reward) == float(nxt.env_state.metrics["sparse_progress"] >= thr)
      assert float(nxt.env_state.metrics["dense_reward"]) != float(transition.reward)
    else:
      assert 0.0 <= float(info.episode_return) <= 10.0
    state = nxt


# -- calibration ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_calibration_is_reproducible_and_the_empirical_quantile():
  a = calibration.calibrate("sparse_ant", episodes=6, seed=7, policies=3, episode_length=20, return_samples=True)
  b = calibration.calibrate("ant", episodes=6, seed=7, policies=3, episode_length=20, return_samples=True)
  c = calibration.calibrate("ant", episodes=6, seed=8, policies=3, episode_length=20, return_samples=True)
  assert a["num_samples"] == 6 * 20 == a["samples"].size
  np.testing.assert_array_equal(a["samples"], b["samples"])
  assert a["threshold"] == b["threshold"]
  assert not np.array_equal(a["samples"], c["samples"])
  for r in (a, c):
    np.testing.assert_allclose(r["threshold"], np.quantile(r["samples"].astype(np.float64), 0.999), rtol=1e-5)
  assert a["seed"] == 7 and a["task"] == "sparse_ant" and a["quantile"] == 0.999
  json.dumps({k: v for k, v in a.items() if k != "samples"})  # the record is one JSON line


def test_calibration_reports_the_untrained_reward_rate_of_each_threshold():
  # gym v2 Hopper on MuJoCo C: the rate at a threshold is the fraction of the sampled steps at or
  # above it, recomputed here from the samples; at the computed 99.9% quantile it is about 0.1%.
  r = calibration.calibrate("gym_hopper", episodes=20, policies=2, episode_length=50,
                            return_samples=True, gym_version="v2")
  samples = r["samples"]
  rates = r["untrained_reward_rate"]
  assert set(rates) == {"this_threshold", "paper", "calibrated"}
  assert rates["paper"] == np.mean(samples >= sparse.PAPER_THRESHOLDS["gym_hopper"])
  assert rates["calibrated"] == np.mean(samples >= sparse.threshold("gym_hopper", "calibrated"))
  assert 0 < rates["this_threshold"] <= 2 / samples.size + 1e-3
  assert r["gym_version"] == "v2" and "--gym-version v2" in r["command"]


def test_calibrate_cli_refuses_to_record_v2_thresholds(capsys):
  import argparse

  parser = argparse.ArgumentParser()
  calibration.add_arguments(parser)
  assert calibration.run(parser.parse_args(["--task", "gym_hopper", "--gym-version", "v2", "--write"])) == 2
  assert "--write records thresholds of the v5 tasks" in capsys.readouterr().err


def test_calibrate_cli_rejects_unknown_task(capsys):
  import argparse

  parser = argparse.ArgumentParser()
  calibration.add_arguments(parser)
  ns = parser.parse_args(["--task", "pusher"])
  assert calibration.run(ns) == 2
  assert "no sparse version" in capsys.readouterr().err


# -- stochastic Ant ------------------------------------------------------------------------------

REGIONS = (-10.0, 3.0, 20.0)  # torso x where the std is about base, base + scale / 2, base + scale
PER_REGION = 16  # environments per region: 48 in all (small batches: see calibration.MAX_BATCH)
STEPS = 8  # noise draws per environment: 128 per region, x 27 observation components = 3,456


@pytest.fixture(scope="module")
def stochastic():
  task = make_task("stochastic_ant", episode_length=100)
  wrapped = task.env
  base = wrapped.env

  @jax.jit
  @jax.vmap
  def start(key, x):
    """The wrapped and base resets for ``key``, and the wrapped state moved to torso x = ``x``."""
    w, b = wrapped.reset(key), base.reset(key)
    q = w.pipeline_state.q.at[0].set(x)
    moved = w.replace(pipeline_state=base.pipeline_init(q, w.pipeline_state.qd))
    return w, b, moved

  @jax.jit
  @jax.vmap
  def step_both(env_state, action, key):
    """The registered episode step, and the base Ant's step from the same true state."""
    state = task.reset(key).replace(env_state=env_state)
    nxt, transition, info = task.step(state, action, key)
    return nxt, transition, info, base.step(env_state, action)

  n = len(REGIONS) * PER_REGION
  keys = jax.random.split(jax.random.key(11), n)
  xs = jnp.repeat(jnp.asarray(REGIONS, jnp.float32), PER_REGION)
  w, b, state = start(keys, xs)
  steps = []
  for t in range(STEPS):
    actions = _random_actions(jax.random.fold_in(jax.random.key(12), t), n, 8)
    out = step_both(state, actions, jax.random.split(jax.random.fold_in(jax.random.key(13), t), n))
    steps.append((state, *out))
    state = out[0].env_state
  return w, b, steps


@pytest.mark.slow
def test_stochastic_ant_reset_has_the_base_physics_and_noisy_obs(stochastic):
  w, b, _ = stochastic
  for a, c in zip(jax.tree.leaves(w.pipeline_state), jax.tree.leaves(b.pipeline_state)):
    np.testing.assert_array_equal(a, c)
  noise = np.asarray(w.obs - b.obs)
  assert np.all(noise != 0)
  documented = jax.vmap(stochastic_ant.noise_std)(b.pipeline_state)
  np.testing.assert_allclose(np.asarray(w.metrics["obs_noise_std"]), documented, rtol=1e-6)
  np.testing.assert_allclose(noise.std(), float(np.mean(w.metrics["obs_noise_std"])), rtol=0.1)


@pytest.mark.slow
def test_stochastic_ant_noise_is_zero_mean_with_the_documented_state_dependent_std(stochastic):
  _, _, steps = stochastic
  region_of = np.repeat(np.arange(len(REGIONS)), PER_REGION)
  noise, std, valid = [], [], []
  alive = np.ones(len(region_of), bool)  # not yet ended (an ended Ant restarts near x = 0)
  for _, nxt, transition, info, base_next in steps:
    done = np.asarray(info.done, bool)
    noise.append(np.asarray(transition.next_obs - base_next.obs))  # true next obs either way
    expected = np.asarray(jax.vmap(stochastic_ant.noise_std)(base_next.pipeline_state))
    np.testing.assert_allclose(np.asarray(nxt.env_state.metrics["obs_noise_std"])[~done], expected[~done], rtol=1e-6)
    std.append(expected)
    valid.append(alive.copy())
    alive &= ~done
  noise, std, valid = np.stack(noise, 1), np.stack(std, 1), np.stack(valid, 1)  # [env, step, ...]
  assert valid.mean() > 0.8
  d = stochastic_ant.DEFAULTS
  documented = [d["base_std"] + d["scale"] / (1 + np.exp(-d["slope"] * (x - d["x0"]))) for x in REGIONS]
  raw = []
  for r, x in enumerate(REGIONS):
    sel = valid & (region_of == r)[:, None]
    # the torso stays near where it was put over these few steps, so the std is about the documented one
    np.testing.assert_allclose(std[sel].mean(), documented[r], rtol=0.05)
    z = noise[sel] / std[sel][:, None]  # standardised: N(0, 1) if the std is as documented
    m = z.size
    assert m > 2500
    assert abs(z.mean()) < 4 / np.sqrt(m), (x, z.mean())  # zero mean, within 4 standard errors
    assert abs(z.std() - 1) < 0.05, (x, z.std())  # std within 5% (about 4 standard errors)
    raw.append(noise[sel].std())
  assert raw[0] < 0.06 and 0.15 < raw[1] < 0.20 and raw[2] > 0.28, raw  # varies with the state as documented


@pytest.mark.slow
def test_stochastic_ant_reward_and_physics_are_the_base_ants(stochastic):
  _, _, steps = stochastic
  for state, nxt, transition, info, base_next in steps:
    np.testing.assert_array_equal(transition.reward, base_next.reward)
    np.testing.assert_array_equal(transition.terminated, base_next.done)
    live = ~np.asarray(info.done, bool)  # where the episode ended, nxt is already a fresh reset
    for a, c in zip(jax.tree.leaves(nxt.env_state.pipeline_state), jax.tree.leaves(base_next.pipeline_state)):
      np.testing.assert_array_equal(np.asarray(a)[live], np.asarray(c)[live])
    assert not np.allclose(transition.next_obs, base_next.obs)  # only the observation differs
    # the noise key advances every step (a pure function of the state it came from)
    keys_before, keys_after = np.asarray(state.info["obs_noise_key"]), np.asarray(nxt.env_state.info["obs_noise_key"])
    assert not np.any(np.all(keys_after[live] == keys_before[live], axis=-1))
