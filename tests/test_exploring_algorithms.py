"""OAC, DOAC, MQES_G and MQES_Q in the one training loop, and the public mqes_action API."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mqes_jax
from mqes_jax.config import TrainConfig
from mqes_jax.exploration import DIAGNOSTIC_KEYS
from mqes_jax.runner import train_run

BASE = TrainConfig(task="point_mass", steps=400, warmup_steps=200, hidden_sizes=(16, 16), batch_size=32,
                   epochs_per_chunk=4, seeds=2, num_quantiles=5)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  out = {}
  for algo in ("oac", "doac", "mqes_g", "mqes_q"):
    d = tmp_path_factory.mktemp(algo)
    out[algo] = (d, train_run(dataclasses.replace(BASE, algo=algo), d, progress=False))
  return out


@pytest.mark.parametrize("algo", ["oac", "doac", "mqes_g", "mqes_q"])
def test_short_runs_have_finite_losses_and_log_diagnostics(runs, algo):
  rows = runs[algo][1].rows
  learning = [r for r in rows if r["epoch"] > BASE.warmup_epochs]
  assert learning
  for r in learning:
    for k in ("critic_loss", "actor_loss", "eval_return", *DIAGNOSTIC_KEYS):
      assert np.isfinite(r[k]), (algo, k, r)
  for r in rows:
    if r["epoch"] <= BASE.warmup_epochs:  # warm-up: unshifted policy, no diagnostics
      assert r["shift_sigma_norm"] != r["shift_sigma_norm"]
  shift = np.array([r["shift_sigma_norm"] for r in learning])
  ratio = {"oac": np.sqrt(2 * BASE.exploration.oac_delta)}.get(algo, BASE.exploration.exploration_ratio)
  assert np.all(shift <= ratio * (1 + 1e-4)) and np.all(shift > 0)
  if algo in ("oac", "doac"):  # a single direction: the KL constraint is met with equality
    np.testing.assert_allclose(shift, ratio, rtol=1e-3)


@pytest.mark.slow
def test_mqes_with_zero_exploration_ratio_is_exactly_dsac(tmp_path):
  cfg = dataclasses.replace(BASE, steps=300, seeds=1)
  dsac = train_run(dataclasses.replace(cfg, algo="dsac"), tmp_path / "dsac", progress=False).rows
  zero = dataclasses.replace(cfg, algo="mqes_g", exploration=cfg.exploration.replace(exploration_ratio=0.0))
  mqes = train_run(zero, tmp_path / "mqes", progress=False).rows
  for a, b in zip(dsac, mqes):
    for k in ("eval_return", "train_return", "critic_loss", "actor_loss", "alpha"):
      assert a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]), (k, a[k], b[k])


@pytest.mark.slow
def test_mqes_action_api(runs):
  run_dir = runs["mqes_q"][0]
  params = mqes_jax.load_params(run_dir)
  assert params.algo == "mqes_q" and params.exploration.variant == "gaussian"  # run variant wins at act time
  obs = jax.random.normal(jax.random.key(3), (6, params.obs_size))
  key = jax.random.key(7)

  eager = mqes_jax.mqes_action(params, obs[0], key)
  jitted = jax.jit(mqes_jax.mqes_action)(params, obs[0], key)
  np.testing.assert_allclose(eager, jitted, atol=1e-6)
  assert eager.shape == (params.action_size,) and np.all(np.abs(eager) <= 1)
  np.testing.assert_array_equal(jax.jit(mqes_jax.mqes_action)(params, obs[0], key), jitted)  # deterministic
  assert not np.allclose(mqes_jax.mqes_action(params, obs[0], jax.random.key(8)), eager)  # differs by key

  keys = jax.random.split(key, 6)
  vmapped = jax.jit(jax.vmap(mqes_jax.mqes_action, in_axes=(None, 0, 0)))(params, obs, keys)
  rows = np.stack([mqes_jax.mqes_action(params, o, k) for o, k in zip(obs, keys)])
  np.testing.assert_allclose(vmapped, rows, atol=1e-6)
  assert mqes_jax.mqes_action(params, obs, key).shape == (6, params.action_size)  # batch in, batch out

  def rollout(params, key):  # inside another agent's own scan
    def step(carry, k):
      o = carry
      a = mqes_jax.mqes_action(params, o, k)
      return jnp.concatenate([o[2:], a]), a
    return jax.lax.scan(step, obs[0], jax.random.split(key, 5))[1]

  actions = jax.jit(rollout)(params, key)
  assert actions.shape == (5, params.action_size) and np.all(np.isfinite(actions))

  # The MQES action is the policy sample at a shifted mean: with ratio 0 it is the plain action.
  plain = dataclasses.replace(params, exploration=params.exploration.replace(exploration_ratio=0.0))
  k_shift, k_noise = jax.random.split(key)
  del k_shift
  mu, sigma = mqes_jax.acting._nets(params).actor_apply(params.actor, obs[0])
  np.testing.assert_allclose(mqes_jax.mqes_action(plain, obs[0], key),
                             jnp.tanh(mu + sigma * jax.random.normal(k_noise, mu.shape)), atol=1e-6)


def test_load_params_picks_seeds_and_refuses_unknown(runs):
  run_dir = runs["mqes_g"][0]
  p0, p1 = mqes_jax.load_params(run_dir, seed=0), mqes_jax.load_params(run_dir, seed=1)
  assert not np.allclose(jax.tree.leaves(p0.actor)[0], jax.tree.leaves(p1.actor)[0])
  with pytest.raises(ValueError, match=r"its seeds: \[0, 1\]"):
    mqes_jax.load_params(run_dir, seed=9)


def test_load_params_builds_no_environment(runs, tmp_path, monkeypatch):
  import shutil

  from mqes_jax import envs, train
  from mqes_jax.envs import tasks

  run_dir = runs["mqes_g"][0]
  assert (run_dir / "params_spec.json").exists()

  def no_task(*a, **k):
    raise AssertionError("load_params built an environment")

  for module in (train, envs, tasks):
    monkeypatch.setattr(module, "make_task", no_task)
  p = mqes_jax.load_params(run_dir, seed=1)
  monkeypatch.undo()
  # a run folder from before params_spec.json: the same params, by building the task
  old = tmp_path / "old"
  shutil.copytree(run_dir, old)
  (old / "params_spec.json").unlink()
  q = mqes_jax.load_params(old, seed=1)
  assert (p.obs_size, p.action_size, p.hidden_sizes, p.num_outputs) == (
      q.obs_size, q.action_size, q.hidden_sizes, q.num_outputs)
  jax.tree.map(np.testing.assert_array_equal, (p.actor, p.critic), (q.actor, q.critic))


def test_mqes_action_refuses_scalar_critics(runs):
  params = mqes_jax.load_params(runs["oac"][0])
  with pytest.raises(ValueError, match="quantile critics"):
    mqes_jax.mqes_action(params, jnp.zeros(params.obs_size), jax.random.key(0))


def _assert_members_follow_own_runs(merged, runs, algos, keys):
  """Each member of the merged run follows its algorithm's own run (to float precision: the batched
  program rounds differently)."""
  for algo in algos:
    alone = runs[algo][1].rows
    for seed in (0, 1):
      a = [r for r in merged.rows if r["algo"] == algo and r["seed"] == seed]
      b = [r for r in alone if r["seed"] == seed]
      assert len(a) == len(b) == BASE.num_epochs
      for k in keys:
        np.testing.assert_allclose([r[k] for r in a], [r[k] for r in b], rtol=1e-4, atol=1e-4, err_msg=(algo, k))


@pytest.mark.slow
def test_algorithms_as_members_of_one_program_match_their_own_runs(runs, tmp_path):
  # dsac, mqes_g and mqes_q train the same critics: one program runs them as members (a grid over
  # "algo"); each member must follow its own algorithm (to float precision: the batched program
  # rounds differently), and the report must see one cell per algorithm.
  from mqes_jax import report

  grid = [{"algo": "mqes_g"}, {"algo": "dsac"}, {"algo": "mqes_q"}]
  merged = train_run(dataclasses.replace(BASE, algo="dsac"), tmp_path / "merged", progress=False, grid=grid)
  assert merged.trainer.behaviour_algos == ("mqes_g", "dsac", "mqes_q")
  np.testing.assert_array_equal(merged.states.behaviour_index, [0, 0, 1, 1, 2, 2])
  _assert_members_follow_own_runs(merged, runs, ("mqes_g", "mqes_q"),
                                  ("eval_return", "train_return", "critic_loss", "shift_sigma_norm", "phi"))
  dsac_rows = [r for r in merged.rows if r["algo"] == "dsac"]
  assert all(r["shift_sigma_norm"] != r["shift_sigma_norm"] for r in dsac_rows)  # no shift: NaN diagnostics
  cells = report.load_cells(tmp_path / "merged")
  assert sorted((c.task, c.algo, c.label) for c in cells) == [
      ("point_mass", a, a) for a in ("dsac", "mqes_g", "mqes_q")]
  assert all(sorted(c.seeds) == [0, 1] and c.complete for c in cells)
  # acting params of one member: its own algorithm and parameters
  p = mqes_jax.load_params(tmp_path / "merged", seed=1, point={"algo": "mqes_q"})
  assert p.algo == "mqes_q"
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b[5]), p.actor, merged.states.actor_params)
  with pytest.raises(ValueError, match="has a grid: give point="):
    mqes_jax.load_params(tmp_path / "merged")
  # in chunks of 2 epochs, interrupted after the first and resumed: the same metrics, bit for bit
  cfg = dataclasses.replace(BASE, algo="dsac", epochs_per_chunk=2)
  first = train_run(cfg, tmp_path / "resumed", progress=False, grid=grid, max_chunks=1, checkpoint_every_s=0)
  assert first.summary is None
  train_run(cfg, tmp_path / "resumed", progress=False, grid=grid)
  assert (tmp_path / "resumed" / "metrics.csv").read_text() == (tmp_path / "merged" / "metrics.csv").read_text()


@pytest.mark.slow
def test_scalar_critic_algorithms_as_members_of_a_quantile_program_match_their_own_runs(runs, tmp_path):
  # oac (scalar critics, and a shift along their gradient) first, as a sweep lists sac first: the
  # program's critic is still quantile; the oac and sac members train output 0 of it (their other
  # outputs are zero and stay zero) and must follow their own runs; the mqes_g member its own.
  runs = {**runs, "sac": (None, train_run(dataclasses.replace(BASE, algo="sac"), tmp_path / "sac", progress=False))}
  grid = [{"algo": "oac"}, {"algo": "mqes_g"}, {"algo": "sac"}]
  merged = train_run(dataclasses.replace(BASE, algo="oac"), tmp_path / "mixed", progress=False, grid=grid)
  assert merged.trainer.networks.num_outputs == BASE.num_quantiles
  keys = ("eval_return", "train_return", "critic_loss", "actor_loss", "q_mean", "alpha")
  _assert_members_follow_own_runs(merged, runs, ("sac",), keys)  # a sac run logs no shift diagnostics
  _assert_members_follow_own_runs(merged, runs, ("oac", "mqes_g"), (*keys, "shift_sigma_norm"))
  head = jax.tree.leaves(merged.states.critic_params)  # oac and sac members: columns 1.. of the head are zero
  scalar = np.asarray([0, 1, 4, 5])
  assert any(leaf.shape[-1] == BASE.num_quantiles and np.all(leaf[scalar, ..., 1:] == 0)
             and np.any(leaf[2:4, ..., 1:] != 0) for leaf in head)
  from mqes_jax import report
  assert sorted((c.task, c.algo) for c in report.load_cells(tmp_path / "mixed")) == [
      ("point_mass", a) for a in ("mqes_g", "oac", "sac")]
  # its acting params are a scalar critic's, close to its own run's
  p = mqes_jax.load_params(tmp_path / "mixed", seed=1, point={"algo": "oac"})
  own = mqes_jax.load_params(runs["oac"][0], seed=1)
  assert p.algo == "oac" and p.num_outputs == 1
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-3), p.critic, own.critic)
  obs = jnp.ones(p.obs_size)
  np.testing.assert_allclose(mqes_jax.behaviour_action(p, obs, jax.random.key(1)),
                             mqes_jax.behaviour_action(own, obs, jax.random.key(1)), atol=1e-3)


def test_grid_algo_must_be_set_everywhere_or_nowhere():
  from mqes_jax.runner import grid_members

  with pytest.raises(ValueError, match="every grid point or in none"):
    grid_members(dataclasses.replace(BASE, algo="dsac"), [{"algo": "dsac"}, {"exploration_ratio": 0.4}])
  with pytest.raises(ValueError, match="unknown algorithm 'sacc'"):
    grid_members(dataclasses.replace(BASE, algo="dsac"), [{"algo": "sacc"}, {"algo": "dsac"}])


@pytest.mark.slow
def test_a_task_and_its_sparse_variant_as_members_of_one_program_match_their_own_runs(runs, tmp_path):
  # sparse_point_mass steps point_mass's environment and keeps its reward as metrics["dense_reward"]:
  # one program (one batched environment call per step) runs members of both tasks, each learning
  # from its own task's reward, and each must follow its own run.
  from mqes_jax import report

  sparse_alone = train_run(dataclasses.replace(BASE, task="sparse_point_mass", algo="mqes_g"), tmp_path / "sparse",
                           progress=False)
  runs = {"point_mass": runs["mqes_g"][1], "sparse_point_mass": sparse_alone}
  grid = [{"task": "sparse_point_mass"}, {"task": "point_mass"}]
  cfg = dataclasses.replace(BASE, algo="mqes_g")
  merged = train_run(cfg, tmp_path / "paired", progress=False, grid=grid)
  assert merged.trainer.member_tasks == ("sparse_point_mass", "point_mass")
  np.testing.assert_array_equal(merged.states.task_index, [0, 0, 1, 1])
  assert (merged.summary["task"], merged.summary["algo"]) == ("sparse_point_mass+point_mass", "mqes_g")
  for task, alone in runs.items():
    for seed in (0, 1):
      a = [r for r in merged.rows if r["task"] == task and r["seed"] == seed]
      b = [r for r in alone.rows if r["seed"] == seed]
      assert len(a) == len(b) == BASE.num_epochs
      for k in ("eval_return", "train_return", "critic_loss", "actor_loss", "shift_sigma_norm"):
        np.testing.assert_allclose([r[k] for r in a], [r[k] for r in b], rtol=1e-4, atol=1e-4, err_msg=(task, k))
  sparse_evals = np.array([r["eval_return"] for r in sparse_alone.rows])
  assert np.all((sparse_evals >= 0) & (sparse_evals <= BASE.episode_length))  # an indicator's return
  assert sorted((c.task, c.algo, c.label) for c in report.load_cells(tmp_path / "paired")) == [
      ("point_mass", "mqes_g", "mqes_g"), ("sparse_point_mass", "mqes_g", "mqes_g")]
  p = mqes_jax.load_params(tmp_path / "paired", seed=1, point={"task": "sparse_point_mass"})
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b[1]), p.actor, merged.states.actor_params)
  # evaluation stepped with training (one environment call for both) gives the same numbers
  overlapped = train_run(dataclasses.replace(cfg, overlap_evaluation=True), tmp_path / "overlap", progress=False,
                         grid=grid)
  for a, b in zip(overlapped.rows, merged.rows):
    for k in ("eval_return", "train_return", "critic_loss"):
      np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-4, err_msg=k)


def test_only_a_task_and_its_sparse_variant_share_an_environment():
  from mqes_jax.envs.sparse import reward_variants
  from mqes_jax.runner import grid_members

  assert reward_variants(["ant", "sparse_ant"]) == ("sparse_ant", (True, False))
  assert reward_variants(["sparse_hopper"]) == ("sparse_hopper", (False,))
  for tasks in (["ant", "hopper"], ["ant", "sparse_hopper"], ["pusher", "sparse_pusher"]):
    with pytest.raises(ValueError, match="only a task and its sparse variant"):
      reward_variants(tasks)
  with pytest.raises(ValueError, match="must be one of its members' tasks"):
    grid_members(BASE, [{"task": "ant"}, {"task": "sparse_ant"}])
  with pytest.raises(ValueError, match="every grid point or in none"):
    grid_members(BASE, [{"task": "point_mass"}, {"exploration_ratio": 0.4}])


@pytest.mark.slow
def test_members_stepped_in_groups_follow_their_own_runs(runs, tmp_path, monkeypatch):
  # On a CPU an MJX program steps its members in groups (lax.map over vmapped groups), since
  # jaxlib's batched LAPACK can hang there at large batches (tasks.physics_group_size). Forced here
  # on point_mass, 4 members per group of 6 (a full group and a remainder of 2): each member must
  # still follow its own run, with evaluation apart and overlapped.
  import mqes_jax.train as train_module
  from mqes_jax.envs import CPU_MAX_PHYSICS_BATCH, physics_group_size

  assert physics_group_size("hopper", 11, backend="cpu") == CPU_MAX_PHYSICS_BATCH // 11
  assert physics_group_size("hopper", 10 * CPU_MAX_PHYSICS_BATCH, backend="cpu") == 1
  assert physics_group_size("hopper", 11, backend="gpu") is None
  assert physics_group_size("point_mass", 11, backend="cpu") is None  # no MJX model, no LAPACK
  with pytest.raises(ValueError, match="unknown task 'hoper'"):
    physics_group_size("hoper", 11)
  groups = []
  monkeypatch.setattr(train_module, "physics_group_size",
                      lambda name, envs, **_: groups.append(envs) or 4)
  grid = [{"algo": "mqes_g"}, {"algo": "dsac"}, {"algo": "mqes_q"}]
  for overlap in (False, True):
    cfg = dataclasses.replace(BASE, algo="dsac", overlap_evaluation=overlap)
    grouped = train_run(cfg, tmp_path / f"overlap{overlap}", progress=False, grid=grid)
    _assert_members_follow_own_runs(grouped, runs, ("mqes_g", "mqes_q"),
                                    ("eval_return", "train_return", "critic_loss", "shift_sigma_norm"))
  assert sorted(set(groups)) == [BASE.eval_episodes, 1 + BASE.eval_episodes]


def test_map_in_groups_is_vmap_for_any_group_and_empty_leaves():
  from mqes_jax.train import map_in_groups

  xs = {"x": jnp.arange(7.0), "m": jnp.arange(14.0).reshape(7, 2), "empty": jnp.zeros((7, 0, 3))}
  f = lambda t: {"y": t["x"] * t["m"].sum(), "empty": t["empty"] + 1.0, "n": t["empty"].shape[0] + t["x"]}
  want = jax.vmap(f)(xs)
  for group in (1, 3, 5, 7, 10):  # 7 members: groups 1x7, 3+3+1, 5+2, 7, 7
    got = map_in_groups(f, xs, group)
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b), got, want)
    assert jax.tree.map(jnp.shape, got) == jax.tree.map(jnp.shape, want)
