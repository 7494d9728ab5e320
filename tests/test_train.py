"""The training loop: learning thresholds, seed handling, warm-up and compile-once."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqes_jax import cli
from mqes_jax.config import TrainConfig
from mqes_jax.runner import Progress, make_chunk_fn, seed_keys, train_run
from mqes_jax.train import make_trainer

# point_mass: untrained policies score about -100 over an episode, a good one about -10.
LEARN = {"task": "point_mass", "steps": 5000, "warmup_steps": 500, "hidden_sizes": (32, 32), "batch_size": 128,
         "epochs_per_chunk": 25}
LEARNING_THRESHOLD = -40.0


def _final_eval(rows, last=5):
  ev = [r["eval_return"] for r in rows if r["eval_return"] == r["eval_return"]]
  return float(np.mean(ev[-last:])), float(np.mean(ev[:5]))


@pytest.mark.slow
@pytest.mark.parametrize("algo, num_envs", [("sac", 1), ("dsac", 1), ("sac", 4)])
def test_learns_point_mass_past_threshold(algo, num_envs, tmp_path):
  result = train_run(TrainConfig(algo=algo, seeds=1, num_envs=num_envs, **LEARN), tmp_path, progress=False)
  final, first = _final_eval(result.rows)
  assert first < -70.0, first  # the untrained policy really is bad
  assert final > LEARNING_THRESHOLD, (algo, final)
  losses = [r["critic_loss"] for r in result.rows if r["critic_loss"] == r["critic_loss"]]
  assert np.all(np.isfinite(losses)) and len(losses) > 0


SMALL = TrainConfig(task="point_mass", algo="sac", steps=600, warmup_steps=200, hidden_sizes=(16, 16),
                    batch_size=32, epochs_per_chunk=3, seeds=3, seed=4)


@pytest.fixture(scope="module")
def vmapped_run(tmp_path_factory):
  return train_run(SMALL, tmp_path_factory.mktemp("vmapped"), progress=False)


@pytest.mark.slow
def test_seed_of_vmapped_run_equals_single_run(vmapped_run, tmp_path):
  single = train_run(dataclasses.replace(SMALL, seeds=1, seed=5), tmp_path, progress=False)
  vm = [r for r in vmapped_run.rows if r["seed"] == 5]
  assert len(vm) == len(single.rows) == SMALL.num_epochs
  for a, b in zip(vm, single.rows):
    for k in ("eval_return", "critic_loss", "train_return"):
      np.testing.assert_allclose(a[k], b[k], rtol=1e-5, atol=1e-5, err_msg=k)


def test_different_seeds_give_different_runs(vmapped_run):
  rows = vmapped_run.rows
  by_seed = {s: [r["eval_return"] for r in rows if r["seed"] == s] for s in (4, 5, 6)}
  assert by_seed[4] != by_seed[5] and by_seed[5] != by_seed[6]


def test_warmup_then_one_update_per_step(vmapped_run):
  states = vmapped_run.states
  np.testing.assert_array_equal(states.env_steps, SMALL.steps)
  np.testing.assert_array_equal(states.grad_steps, SMALL.steps - SMALL.warmup_epochs * SMALL.steps_per_epoch)
  rows = [r for r in vmapped_run.rows if r["seed"] == 4]
  warm = SMALL.warmup_epochs
  assert all(r["critic_loss"] != r["critic_loss"] for r in rows[:warm])  # NaN: no updates
  assert all(np.isfinite(r["critic_loss"]) for r in rows[warm:])


@pytest.mark.slow
def test_chunk_is_traced_once():
  cfg = dataclasses.replace(SMALL, seeds=2)
  trainer = make_trainer(cfg)
  traces = []
  counted = trainer._replace(run_epochs=lambda s, e, **k: (traces.append(1), trainer.run_epochs(s, e, **k))[1])
  chunk = make_chunk_fn(counted, cfg.chunk_epochs)
  states = jax.jit(jax.vmap(trainer.init))(seed_keys(cfg))
  for first in range(0, cfg.num_epochs, cfg.chunk_epochs):
    states, _ = chunk(states, jnp.int32(first))
  assert len(traces) == 1 and chunk._cache_size() == 1


@pytest.mark.slow
def test_pure_train_function_vmaps_over_keys():
  cfg = dataclasses.replace(SMALL, steps=300, warmup_steps=100, seeds=2)
  from mqes_jax.train import make_train

  keys = jax.random.split(jax.random.key(0), 2)
  states, metrics = jax.jit(jax.vmap(make_train(cfg)))(keys)
  assert metrics["eval_return"].shape == (2, cfg.num_epochs)
  np.testing.assert_array_equal(states.env_steps, [300, 300])
  # the same with the evaluations overlapped (unbatched scan, vmapped outside)
  _, overlapped = jax.jit(jax.vmap(make_train(dataclasses.replace(cfg, overlap_evaluation=True))))(keys)
  np.testing.assert_allclose(overlapped["eval_return"], metrics["eval_return"], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("argv, message", [
    (["--task", "antt"], "valid tasks"),
    (["--algo", "ppo"], "valid algorithms: sac, dsac"),
    (["--steps", "0"], "steps must be"),
    (["--seeds", "0"], "seeds must be"),
    (["--steps", "150"], "multiple of steps_per_epoch"),
    (["--variant", "cauchy"], "gaussian"),
    (["--physics-iterations", "0"], "physics_iterations must be an integer >= 1"),
    (["--task", "point_mass", "--physics-ls-iterations", "4"], "tasks with one: ant"),
])
def test_bad_arguments_are_refused_before_compiling(argv, message, capsys, monkeypatch):
  from mqes_jax import runner

  monkeypatch.setattr(runner, "train_run", lambda *a, **k: pytest.fail("compiled despite bad arguments"))
  assert cli.main(["train", *argv, "--out", "/nonexistent"]) == 2
  assert message in capsys.readouterr().err


@pytest.mark.slow
def test_resets_of_an_epoch_are_distinct_fresh_draws():
  # Episodes of 10 steps: 10 resets per 100-step epoch. The loop draws the epoch's initial states in
  # one batched call; the k-th reset of the epoch must start from row k of that draw.
  cfg = dataclasses.replace(SMALL, seeds=1, episode_length=10)
  trainer = make_trainer(cfg)
  state = jax.jit(trainer.init)(jax.random.key(0))
  _, k_resets = jax.random.split(state.key)
  expected = jax.vmap(trainer.task.reset)(jax.random.split(k_resets, cfg.steps_per_epoch)).obs
  state, _ = jax.jit(trainer.run_epoch)(state, jnp.int32(0))
  data = jax.tree.map(np.asarray, state.buffer.data)
  starts = data.obs[10:100:10]  # first observation of episodes 2..10 of the epoch
  np.testing.assert_array_equal(starts, np.asarray(expected[:9]))
  assert len({tuple(np.round(o, 6)) for o in starts}) == 9  # nine different initial states
  # the stored next_obs at each episode end is the true last observation, not the reset one
  ends = data.next_obs[9:99:10]
  assert not np.any(np.all(np.isclose(ends, starts), axis=-1))
  # a reset outside the loop from the same key gives the same state: step_to(reset(k)) == step(k)
  s0 = trainer.task.reset(jax.random.key(3))
  a = jnp.zeros(trainer.task.action_size)
  via_key = trainer.task.step(s0, a, jax.random.key(4))
  via_fresh = trainer.task.step_to(s0, a, trainer.task.reset(jax.random.key(4)))
  jax.tree.map(np.testing.assert_array_equal, via_key, via_fresh)


@pytest.mark.slow
def test_overlapped_evaluation_equals_the_separate_loop(vmapped_run, tmp_path):
  # The same run with each epoch's evaluation stepped during the next epoch's training steps (and
  # the chunk's last one after it): same training, same evaluations, epoch for epoch.
  overlapped = train_run(dataclasses.replace(SMALL, overlap_evaluation=True), tmp_path, progress=False)
  assert len(overlapped.rows) == len(vmapped_run.rows) == SMALL.num_epochs * SMALL.seeds
  for a, b in zip(vmapped_run.rows, overlapped.rows):
    assert (a["seed"], a["epoch"], a["env_steps"]) == (b["seed"], b["epoch"], b["env_steps"])
    for k in ("critic_loss", "actor_loss", "train_return", "eval_return"):
      np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6, err_msg=f"{k} at epoch {a['epoch']}")
  assert all(np.isfinite(r["eval_return"]) for r in overlapped.rows)


def test_thinned_evaluation_keeps_the_final_window_bit_for_bit(vmapped_run, tmp_path):
  # Every 4th epoch, plus each of the last 2: the evaluations made are those of the run that
  # evaluates every epoch (same policies, same keys), bit for bit, and training is untouched.
  thinned = train_run(dataclasses.replace(SMALL, eval_every=4, eval_final_epochs=2), tmp_path,
                      progress=False)
  assert len(thinned.rows) == len(vmapped_run.rows) == SMALL.num_epochs * SMALL.seeds
  due = {4, SMALL.num_epochs - 1, SMALL.num_epochs}  # metrics.csv counts epochs from 1
  for full, thin in zip(vmapped_run.rows, thinned.rows):
    assert (full["seed"], full["epoch"]) == (thin["seed"], thin["epoch"])
    if thin["epoch"] in due:
      assert thin["eval_return"] == full["eval_return"], thin["epoch"]
    else:
      assert np.isnan(thin["eval_return"]) and np.isfinite(full["eval_return"]), thin["epoch"]
    for k in ("critic_loss", "actor_loss", "train_return", "q_mean"):
      assert np.array_equal(thin[k], full[k], equal_nan=True), (k, thin["epoch"])


def test_overlapped_evaluation_needs_episodes_within_an_epoch():
  with pytest.raises(ValueError, match="episode_length <= steps_per_epoch.*episode_length=200"):
    dataclasses.replace(SMALL, overlap_evaluation=True, episode_length=200).validate()


# Four environments per seed: 25 loop iterations per 100-step epoch, 20-step episodes, so that each
# evaluation fits in one epoch's iterations (overlapped).
MULTI_ENV = dataclasses.replace(SMALL, num_envs=4, episode_length=20, seeds=2)


@pytest.fixture(scope="module")
def multi_env_run(tmp_path_factory):
  return train_run(dataclasses.replace(MULTI_ENV, overlap_evaluation=True), tmp_path_factory.mktemp("multi_env"),
                   progress=False)


@pytest.mark.slow
def test_num_envs_steps_each_environment_then_as_many_gradient_steps(multi_env_run):
  states = multi_env_run.states
  cfg = MULTI_ENV
  np.testing.assert_array_equal(states.env_steps, cfg.steps)
  np.testing.assert_array_equal(states.grad_steps, cfg.steps - cfg.warmup_epochs * cfg.steps_per_epoch)
  # Iteration t writes rows 4t..4t+3, environment i at row 4t+i. Each environment's stored steps
  # chain (next_obs = the next obs) except where its 20-step episode ended: there the next row
  # starts from a fresh reset, and the stored next_obs is the true one, not the reset one.
  data = jax.tree.map(np.asarray, states.buffer.data)
  iterations = cfg.steps // cfg.num_envs
  obs = data.obs.reshape(cfg.seeds, iterations, cfg.num_envs, -1)
  next_obs = data.next_obs.reshape(cfg.seeds, iterations, cfg.num_envs, -1)
  chained = np.all(np.isclose(next_obs[:, :-1], obs[:, 1:]), axis=-1)  # [seed, t, env]
  ends = (np.arange(iterations - 1) + 1) % cfg.episode_length == 0
  assert chained[:, ~ends].all()
  assert not chained[:, ends].any()
  # the environments are not copies of one another: four different initial states per seed
  assert all(len({tuple(np.round(o, 6)) for o in obs[s, 0]}) == cfg.num_envs for s in range(cfg.seeds))
  rows = [r for r in multi_env_run.rows if r["seed"] == cfg.seed]
  assert [r["env_steps"] for r in rows] == [cfg.steps_per_epoch * (e + 1) for e in range(cfg.num_epochs)]
  assert all(np.isfinite(r["critic_loss"]) for r in rows[cfg.warmup_epochs:])


@pytest.mark.slow
def test_num_envs_overlapped_evaluation_equals_the_separate_loop(multi_env_run, tmp_path):
  separate = train_run(MULTI_ENV, tmp_path, progress=False)
  assert len(separate.rows) == len(multi_env_run.rows) == MULTI_ENV.num_epochs * MULTI_ENV.seeds
  for a, b in zip(separate.rows, multi_env_run.rows):
    for k in ("critic_loss", "train_return", "eval_return"):
      np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6, err_msg=f"{k} at epoch {a['epoch']}")


def test_num_envs_must_divide_the_epoch_and_fit_an_overlapped_evaluation():
  with pytest.raises(ValueError, match="steps_per_epoch must be a multiple of num_envs \\(3\\), got 100; e.g. 99"):
    dataclasses.replace(SMALL, num_envs=3).validate()
  with pytest.raises(ValueError, match="steps_per_epoch / num_envs.*e.g. steps_per_epoch=400"):
    dataclasses.replace(SMALL, num_envs=4, overlap_evaluation=True).validate()
  with pytest.raises(ValueError, match="num_envs must be an integer >= 1, got 0"):
    dataclasses.replace(SMALL, num_envs=0).validate()


def test_progress_eta_prices_learning_steps_by_the_latest_learning_chunk():
  """Warm-up chunks are far faster than learning ones: their rate must not set the ETA (a 20-member
  CPU run's warm-up-based ETA said 16,000 s where 75,000 s were left), and a resumed run's rate
  counts only the steps this process ran."""
  now = [0.0]
  bar = Progress(total_steps=1000, seeds=2, warmup_steps=200, enabled=False, clock=lambda: now[0])
  bar.start()
  now[0] = 10.0  # warm-up: 100 steps in 10 s
  line = bar.line(100, None, chunk_s=10.0)
  assert "ETA after the first learning chunk (warm-up left: ~10s)" in line and "20 env steps/s" in line
  now[0] = 20.0
  bar.line(200, None, chunk_s=10.0)
  now[0] = 70.0  # learning: 100 steps in 50 s, so 700 steps left take 350 s
  line = bar.line(300, 1.5, chunk_s=50.0)
  assert "eval 1.5" in line and "ETA 350s" in line
  now[0] = 100.0  # a faster learning chunk re-prices what is left: 600 steps x 0.3 s
  assert "ETA 180s" in bar.line(400, 1.5, chunk_s=30.0)
  assert "ETA 0s" in bar.line(1000, 2.0, chunk_s=30.0)

  resumed = Progress(total_steps=1000, seeds=2, warmup_steps=200, first_steps=500, enabled=False,
                     clock=lambda: now[0])
  resumed.start()
  now[0] += 50.0  # 100 steps x 2 seeds in 50 s here, whatever ran before the resume
  line = resumed.line(600, None, chunk_s=50.0)
  assert "4 env steps/s" in line and "ETA 200s" in line
