"""The one training loop: ``make_train(config) -> train(key)``, pure and compiled whole.

An epoch is ``steps_per_epoch`` environment steps, each followed by one gradient step (none during
warm-up), then a deterministic evaluation (with ``num_envs`` > 1, a loop iteration steps that many
environments, then takes that many gradient steps). Everything, environment included, is inside one
program; seeds are a ``jax.vmap`` over keys. Algorithms plug in two things: the critic's loss
(scalar or quantile) and the behaviour policy.

Warm-up and evaluation are switched with ``lax.cond`` on the epoch index, which is shared by all
seeds (unbatched under ``vmap``), so the branch not taken costs nothing. With
``overlap_evaluation`` an epoch's evaluation episodes are instead stepped during the next epoch's
training steps, in the same batched environment call (``run_epochs``): half the sequential
environment calls, which is what a latency-bound GPU step costs.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mqes_jax import losses, replay_buffer
from mqes_jax.algorithms import get_algorithm
from mqes_jax.behaviour import make_behaviour_policy
from mqes_jax.config import TrainConfig
from mqes_jax.envs import (
  EpisodeState,
  Task,
  Transition,
  make_task,
  physics_group_size,
)
from mqes_jax.envs.time_limit import canonical
from mqes_jax.members import check_behaviour_algos, check_member_tasks
from mqes_jax.networks import (
  Networks,
  make_networks,
  pad_outputs,
  sample_tanh_gaussian,
  squashed_sample,
)


@struct.dataclass
class SeedState:
  """Everything one seed's run carries from step to step (checkpointed whole)."""

  actor_params: Any
  critic_params: Any
  target_critic_params: Any
  log_alpha: jax.Array
  actor_opt_state: Any
  critic_opt_state: Any
  alpha_opt_state: Any
  buffer: replay_buffer.BufferState
  env: EpisodeState
  key: jax.Array
  learning: Any
  """LearningHyperparams with array leaves (traced)."""
  exploration: Any
  """ExplorationSettings with array leaves (traced)."""
  env_steps: jax.Array
  grad_steps: jax.Array
  behaviour_index: jax.Array
  """Index into ``Trainer.behaviour_algos``: the algorithm whose behaviour policy this member uses."""
  task_index: jax.Array
  """Index into ``Trainer.member_tasks``: the task (of a task and its sparse variant) whose reward this
  member is trained and evaluated on."""


class EvaluationEpisodes(NamedTuple):
  """Deterministic evaluation episodes in progress (batched over eval_episodes)."""

  env_state: Any
  alive: jax.Array
  total: jax.Array


class PendingEvaluation(NamedTuple):
  """An evaluation to run: the policy after an epoch, its key, and whether the schedule wants it."""

  actor_params: Any
  key: jax.Array
  due: jax.Array


class Trainer(NamedTuple):
  config: TrainConfig
  task: Task
  networks: Networks
  init: Callable
  """``init(key, learning=None, exploration=None, behaviour_index=0, task_index=0) -> SeedState``"""
  run_epoch: Callable
  """``run_epoch(state, epoch_index) -> (state, metrics)``; epoch_index is a shared int32."""
  run_epochs: Callable
  """``run_epochs(state, epoch_indices, batched=False) -> (state, metrics[E])``: consecutive epochs as
  one scan (the runner's chunk, batched over members; with ``overlap_evaluation`` it differs from
  scanning ``run_epoch``, see there)."""
  train: Callable
  """``train(key) -> (state, metrics stacked over epochs)``"""
  evaluate: Callable
  """``evaluate(actor_params, key, task_index=0) -> mean deterministic return``"""
  update: Callable
  """``update(state, batch, key) -> (state, metrics)``: one gradient step of critic, actor and
  temperature on a sampled batch, the function ``run_epoch`` steps with (exposed for benchmarks)."""
  transition_spec: Transition
  behaviour_algos: tuple[str, ...]
  """Algorithms whose behaviour policies and losses members may use (default: config.algo)."""
  member_tasks: tuple[str, ...]
  """Tasks whose rewards members may be trained on (default: config.task; or a task and its sparse
  variant, stepped as one environment)."""


UPDATE_METRICS = ("critic_loss", "actor_loss", "alpha", "entropy", "q_mean")
DIVERGENCE_METRICS = ("critic_loss", "actor_loss", "q_mean")
"""A gradient step where any of these is not finite counts as diverged."""
NONFINITE_COUNTS = ("nonfinite_updates", "nonfinite_transitions")
"""Per-epoch counts (metrics.csv columns): gradient steps with a non-finite DIVERGENCE_METRICS
value, and environment transitions with a NaN or inf (left out of the replay buffer)."""


def _adam():
  # The learning rate lives in the optimiser state, so it is traced (vmappable across a grid).
  return optax.inject_hyperparams(optax.adam)(learning_rate=3e-4)


def _adam_init(params, learning_rate):
  state = _adam().init(params)
  return state._replace(hyperparams={**state.hyperparams, "learning_rate": jnp.asarray(learning_rate, jnp.float32)})


def _nan_like(tree):
  return jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), tree)


def _as_arrays(tree):
  return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), tree)


def _union_diagnostics(policies, *args):
  """Diagnostics of every policy in one structure (NaN where a policy has no such entry), so
  ``lax.switch`` over the policies has one output type."""
  shapes = [jax.eval_shape(p, *args)[1] for p in policies]
  union = {}
  for s in shapes:
    for k, v in s.items():
      if k in union and (union[k].shape, union[k].dtype) != (v.shape, v.dtype):
        raise ValueError(f"diagnostic {k!r} differs between behaviour policies: {union[k]} vs {v}")
      union.setdefault(k, v)
  return union


def _with_eval_return(metrics, eval_return):
  """The epoch's metrics in their column order: training metrics, eval_return, env_steps."""
  out = {k: v for k, v in metrics.items() if k != "env_steps"}
  return {**out, "eval_return": eval_return, "env_steps": metrics["env_steps"]}


def map_in_groups(f: Callable, xs, group: int | None):
  """``jax.vmap(f)(xs)`` computed at most ``group`` members at a time (None: all at once), the groups
  one after another (a ``lax.map`` of vmapped groups). The groups are equal when a divisor of the
  member count is at least half of ``group`` (one vmapped body to compile); otherwise a smaller last
  group follows. Unlike ``lax.map(batch_size=...)`` it takes leaves of size 0 (MJX states have them)."""
  n = jax.tree.leaves(xs)[0].shape[0]
  if group is None or n <= group:
    return jax.vmap(f)(xs)
  divisor = max(d for d in range(1, group + 1) if n % d == 0)
  group = divisor if 2 * divisor >= group else group
  full = n - n % group
  out = []
  if full:
    grouped = jax.tree.map(lambda a: a[:full].reshape((full // group, group) + a.shape[1:]), xs)
    out.append(jax.tree.map(lambda a: a.reshape((full,) + a.shape[2:]), jax.lax.map(jax.vmap(f), grouped)))
  if full < n:
    out.append(jax.vmap(f)(jax.tree.map(lambda a: a[full:], xs)))
  return out[0] if len(out) == 1 else jax.tree.map(lambda *a: jnp.concatenate(a), *out)


def make_trainer(config: TrainConfig, task: Task | None = None, behaviour_algos=None, member_tasks=None) -> Trainer:
  """The training functions of ``config``. ``behaviour_algos`` (default ``(config.algo,)``): the
  algorithms members of one program may explore with, chosen per member by ``behaviour_index``;
  each trains its own critic's losses (e.g. sac, dsac, mqes_g and mqes_q in one program: sac's
  members train a scalar critic held as output 0 of the program's quantile critic).
  ``member_tasks`` (default ``(config.task,)``): a task and its sparse variant, chosen per member by
  ``task_index``; both step one environment (the sparse one, which keeps the dense reward), so one
  batched physics call serves the members of both."""
  config.validate()
  behaviour_algos = check_behaviour_algos(config.algo, behaviour_algos)
  member_tasks, env_task, dense_rewards = check_member_tasks(config.task, member_tasks)
  if task is not None and len(member_tasks) > 1:
    raise ValueError("a given Task serves one task; leave task=None for member_tasks")
  # The program's critic is quantile if any member's is. A scalar-critic member (sac, oac) of such a
  # program ("mixed") holds its critic as output 0: a scalar critic's parameters, zero-padded.
  kinds = [get_algorithm(a).critic for a in behaviour_algos]
  critic = "quantile" if "quantile" in kinds else "scalar"
  mixed = len(set(kinds)) > 1
  task = task or make_task(env_task, config.episode_length, config.physics_iterations,
                           config.physics_ls_iterations, config.physics, config.physics_threads, config.gym_model)
  if any(dense_rewards):  # indexed by task_index: which members take the dense reward
    dense_members = jnp.asarray(dense_rewards)

    def step_env(env_state, action, task_index):
      stepped = task.env.step(env_state, action)
      reward = jnp.where(dense_members[task_index], stepped.metrics["dense_reward"], stepped.reward)
      return stepped.replace(reward=reward)
  else:
    step_env = lambda env_state, action, task_index: task.env.step(env_state, action)
  num_outputs = config.num_quantiles if critic == "quantile" else 1
  nets = make_networks(task.obs_size, task.action_size, config.hidden_sizes, num_outputs)
  # indexed by behaviour_index: which members train scalar critics
  scalar_members = jnp.asarray([k == "scalar" for k in kinds]) if mixed else None
  scalar_nets = make_networks(task.obs_size, task.action_size, config.hidden_sizes, 1) if mixed else None
  policies = [make_behaviour_policy(get_algorithm(a), nets, config.exploration) for a in behaviour_algos]
  target_entropy = -float(task.action_size)
  optimiser = _adam()

  transition_spec = Transition(
      obs=jax.ShapeDtypeStruct((task.obs_size,), jnp.float32),
      action=jax.ShapeDtypeStruct((task.action_size,), jnp.float32),
      reward=jax.ShapeDtypeStruct((), jnp.float32),
      next_obs=jax.ShapeDtypeStruct((task.obs_size,), jnp.float32),
      terminated=jax.ShapeDtypeStruct((), jnp.float32),
  )

  def init(key, learning=None, exploration=None, behaviour_index=0, task_index=0) -> SeedState:
    learning = _as_arrays(config.learning if learning is None else learning)
    exploration = config.exploration if exploration is None else exploration
    exploration = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), exploration)
    k_actor, k_critic, k_env, k_loop = jax.random.split(key, 4)
    actor_params = nets.actor_init(k_actor)
    critic_params = nets.critic_init(k_critic)
    if mixed:  # a scalar member starts from the scalar critic its own run would (same key), padded
      padded = pad_outputs(scalar_nets.critic_init(k_critic), critic_params)
      is_scalar = scalar_members[behaviour_index]
      critic_params = jax.tree.map(lambda a, b: jnp.where(is_scalar, a, b), padded, critic_params)
    log_alpha = jnp.log(learning.initial_alpha)
    return SeedState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        log_alpha=log_alpha,
        actor_opt_state=_adam_init(actor_params, learning.learning_rate),
        critic_opt_state=_adam_init(critic_params, learning.learning_rate),
        alpha_opt_state=_adam_init(log_alpha, learning.learning_rate),
        buffer=replay_buffer.init(transition_spec, config.capacity),
        env=task.reset(k_env) if num_envs == 1 else jax.vmap(task.reset)(jax.random.split(k_env, num_envs)),
        key=k_loop,
        learning=learning,
        exploration=exploration,
        env_steps=jnp.zeros((), jnp.int32),
        grad_steps=jnp.zeros((), jnp.int32),
        behaviour_index=jnp.asarray(behaviour_index, jnp.int32),
        task_index=jnp.asarray(task_index, jnp.int32),
    )

  # -- gradient step -------------------------------------------------------------------------------
  def update(state: SeedState, batch: Transition, key):
    hp = state.learning
    k_next, k_actor = jax.random.split(key)
    alpha = jnp.exp(state.log_alpha)

    if mixed:
      is_scalar = scalar_members[state.behaviour_index]

      def critic_values(params, obs, action):  # a scalar member's output 0, broadcast over the N outputs
        values = nets.critic_apply(params, obs, action)
        return jnp.where(is_scalar, jnp.broadcast_to(values[..., :1], values.shape), values)

      def critic_loss_fn(values, target, kappa):
        return jnp.where(is_scalar, losses.scalar_critic_loss(values, target),
                         losses.quantile_critic_loss(values, target, kappa))
    else:
      critic_values = nets.critic_apply
      critic_loss_fn = losses.quantile_critic_loss if critic == "quantile" else losses.scalar_critic_loss

    def critic_objective(critic_params):
      mu, sigma = nets.actor_apply(state.actor_params, batch.next_obs)
      next_action, next_log_prob = sample_tanh_gaussian(k_next, mu, sigma)
      next_values = critic_values(state.target_critic_params, batch.next_obs, next_action)
      target = jax.vmap(losses.soft_target, in_axes=(0, 0, 0, 0, None, None))(
          next_values, next_log_prob, batch.reward, batch.terminated, hp.gamma, alpha)
      values = critic_values(critic_params, batch.obs, batch.action)
      loss = jax.vmap(critic_loss_fn, in_axes=(0, 0, None))(values, target, hp.huber_kappa)
      return jnp.mean(loss), jnp.mean(values)

    (critic_loss, q_mean), grads = jax.value_and_grad(critic_objective, has_aux=True)(state.critic_params)
    updates, critic_opt_state = optimiser.update(grads, state.critic_opt_state, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, updates)

    def actor_objective(actor_params):
      mu, sigma = nets.actor_apply(actor_params, batch.obs)
      action, log_prob = sample_tanh_gaussian(k_actor, mu, sigma)
      values = critic_values(critic_params, batch.obs, action)
      return jnp.mean(jax.vmap(losses.actor_loss, in_axes=(0, 0, None))(values, log_prob, alpha)), log_prob

    (actor_loss, log_prob), grads = jax.value_and_grad(actor_objective, has_aux=True)(state.actor_params)
    updates, actor_opt_state = optimiser.update(grads, state.actor_opt_state, state.actor_params)
    actor_params = optax.apply_updates(state.actor_params, updates)

    alpha_grad = jax.grad(lambda la: jnp.mean(losses.temperature_loss(la, log_prob, target_entropy)))(state.log_alpha)
    updates, alpha_opt_state = optimiser.update(alpha_grad, state.alpha_opt_state, state.log_alpha)
    log_alpha = optax.apply_updates(state.log_alpha, updates)

    target_critic_params = optax.incremental_update(critic_params, state.target_critic_params, hp.tau)
    metrics = {"critic_loss": critic_loss, "actor_loss": actor_loss, "alpha": alpha,
                 "entropy": -jnp.mean(log_prob), "q_mean": q_mean}
    state = state.replace(
        actor_params=actor_params, critic_params=critic_params, target_critic_params=target_critic_params,
        log_alpha=log_alpha, actor_opt_state=actor_opt_state, critic_opt_state=critic_opt_state,
        alpha_opt_state=alpha_opt_state, grad_steps=state.grad_steps + 1)
    return state, metrics

  # -- one environment step (+ one gradient step when learning) -------------------------------------
  # With num_envs > 1 a seed's episode state, actions and transitions carry a leading axis of
  # num_envs; with 1 they carry none (the paper's protocol, unchanged).
  num_envs = config.num_envs
  per_env = (lambda f: f) if num_envs == 1 else jax.vmap
  step_own = step_env if num_envs == 1 else jax.vmap(step_env, in_axes=(0, 0, None))

  def env_step(state: SeedState, learn, fresh, evaluation=None):
    """One environment step in each of the seed's environments (resetting to ``fresh`` where an
    episode ends), then as many gradient steps if ``learn`` (an unbatched bool: a real branch).
    ``evaluation``: ``(actor_params, episodes, active)`` evaluation episodes stepped in the same
    batched environment call (latency: one call, not two); returns them advanced as a third output."""
    key, k_act, k_update = jax.random.split(state.key, 3)
    if num_envs == 1:
      action, diagnostics = behaviour_action(state, learn, state.env.obs, k_act)
    else:  # the diagnostics of all environments' steps, averaged with the epoch's
      action, diagnostics = jax.vmap(behaviour_action, in_axes=(None, None, 0, 0))(
          state, learn, state.env.obs, jax.random.split(k_act, num_envs))
    if evaluation is None:  # = task.step_to(state.env, action, fresh), with the member's reward
      stepped = step_own(state.env.env_state, action, state.task_index)
    else:
      eval_params, episodes, active = evaluation
      own = state.env.env_state if num_envs > 1 else jax.tree.map(lambda a: a[None], state.env.env_state)
      both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), own, episodes.env_state)
      actions = jnp.concatenate([action.reshape((-1,) + action.shape[-1:]), eval_action(eval_params, episodes)])
      stepped = jax.vmap(step_env, in_axes=(0, 0, None))(both, actions, state.task_index)
      episodes = eval_record(episodes, jax.tree.map(lambda x: x[num_envs:], stepped), active)
      stepped = jax.tree.map(lambda x: x[0] if num_envs == 1 else x[:num_envs], stepped)
    env, transition, info = per_env(task.advance)(state.env, action, stepped, fresh)
    add = replay_buffer.add if num_envs == 1 else replay_buffer.add_batch
    # a transition with a NaN or inf is counted, not stored
    finite = replay_buffer.all_finite(transition, batched=num_envs > 1)
    state = state.replace(env=env, key=key, env_steps=state.env_steps + num_envs,
                          buffer=add(state.buffer, transition, finite))

    def learn_step(state, k_update):
      k_sample, k = jax.random.split(k_update)
      return update(state, replay_buffer.sample(state.buffer, k_sample, config.batch_size), k)

    def learn_steps(state):  # one gradient step per environment step, one after another
      if num_envs == 1:
        return learn_step(state, k_update)
      return jax.lax.scan(learn_step, state, jax.random.split(k_update, num_envs))

    def skip_steps(state):
      return state, {k: jnp.full(() if num_envs == 1 else (num_envs,), jnp.nan) for k in UPDATE_METRICS}

    state, update_metrics = jax.lax.cond(learn, learn_steps, skip_steps, state)
    finite_update = functools.reduce(
        jnp.logical_and, [jnp.isfinite(update_metrics[k]) for k in DIVERGENCE_METRICS])
    step_metrics = dict(done=info.done, episode_return=info.episode_return, **update_metrics,
                        **diagnostics,
                        nonfinite_updates=jnp.sum(learn & ~finite_update, dtype=jnp.int32),
                        nonfinite_transitions=jnp.sum(~finite, dtype=jnp.int32))
    if "physics_unstable" in stepped.metrics:  # simulations MuJoCo flagged unstable (episode ended)
      step_metrics["physics_unstable"] = stepped.metrics["physics_unstable"]
    if evaluation is None:
      return state, step_metrics
    return state, step_metrics, episodes

  def behaviour_action(state: SeedState, learn, obs, k_act):
    """The member's behaviour action at ``obs`` (exploring if ``learn``, else warm-up) and its
    exploration diagnostics."""
    args = (state.actor_params, state.critic_params, obs, k_act, state.exploration)

    def explore(_):
      if len(policies) == 1:
        return policies[0](*args)
      # Under vmap over members this computes every policy and selects: cheap where a step is
      # latency-bound (a GPU), and it lets seeds of several algorithms share one program.
      union = _union_diagnostics(policies, *args)

      def branch(policy):
        def run(_):
          action, diag = policy(*args)
          return action, {k: diag[k] if k in diag else jnp.full(v.shape, jnp.nan, v.dtype) for k, v in union.items()}
        return run

      return jax.lax.switch(state.behaviour_index, [branch(p) for p in policies], None)

    def warm_up(_):  # the untrained policy, unshifted; diagnostics are NaN
      diagnostics = jax.eval_shape(explore, None)[1]
      return squashed_sample(*nets.actor_apply(state.actor_params, obs), k_act), _nan_like(diagnostics)

    return jax.lax.cond(learn, explore, warm_up, None)

  def epoch(state: SeedState, epoch_index, pending: PendingEvaluation | None):
    """One epoch of training steps; if ``pending`` is given, its evaluation episodes are stepped in
    the same loop iterations (one env call per step for both). Returns the state, the epoch's
    training metrics, this epoch's own evaluation (to run, or to pass on) and ``pending``'s result."""
    learn = epoch_index >= config.warmup_epochs
    key, k_resets = jax.random.split(state.key)
    # The initial states of this epoch's resets, drawn in one batched call rather than one per step
    # (on a GPU a reset costs as much latency as a step). At most one episode ends per step, so the
    # k-th reset of the epoch takes row k: every reset is still a fresh, independent draw. With
    # num_envs > 1, environment i of iteration t takes row t * num_envs + i instead.
    resets = jax.vmap(task.reset)(jax.random.split(k_resets, config.steps_per_epoch))
    if num_envs > 1:
      resets = jax.tree.map(lambda x: x.reshape((config.iterations_per_epoch, num_envs) + x.shape[1:]), resets)
    episodes_in_flight = None if pending is None else eval_begin(pending.key)

    def step(carry, t):
      s, used, ev = carry
      fresh = jax.tree.map(lambda x: x[used if num_envs == 1 else t], resets)
      if pending is None:
        s, m = env_step(s, learn, fresh)
      else:  # eval episodes last episode_length <= iterations_per_epoch steps; later steps are not counted
        s, m, ev = env_step(s, learn, fresh, (pending.actor_params, ev, pending.due & (t < config.episode_length)))
      return (s, used + jnp.sum(m["done"]).astype(jnp.int32), ev), m

    (state, _, episodes_in_flight), m = jax.lax.scan(
        step, (state.replace(key=key), jnp.int32(0), episodes_in_flight),
        jnp.arange(config.iterations_per_epoch, dtype=jnp.int32))
    done = m.pop("done")
    returns = m.pop("episode_return")
    unstable = m.pop("physics_unstable", None)
    counts = {k: jnp.sum(m.pop(k), dtype=jnp.int32) for k in NONFINITE_COUNTS}
    episodes = jnp.sum(done)
    metrics = {k: jnp.mean(v) for k, v in m.items()} | counts
    if unstable is not None:
      metrics["physics_unstable"] = jnp.sum(unstable).astype(jnp.int32)
    # Mean return of the training episodes that ended in this epoch (NaN if none did).
    metrics["train_return"] = jnp.where(episodes > 0, jnp.sum(done * returns) / jnp.maximum(episodes, 1), jnp.nan)
    metrics["train_episodes"] = episodes.astype(jnp.int32)
    metrics["env_steps"] = state.env_steps
    key, k_eval = jax.random.split(state.key)
    state = state.replace(key=key)
    own = PendingEvaluation(state.actor_params, k_eval, (epoch_index + 1) % config.eval_every == 0)
    pending_result = None
    if pending is not None:
      pending_result = jnp.where(pending.due, eval_result(episodes_in_flight), jnp.nan)
    return state, metrics, own, pending_result

  def run_pending(pending: PendingEvaluation, task_index):
    return jax.lax.cond(pending.due, lambda: evaluate(pending.actor_params, pending.key, task_index),
                        lambda: jnp.full((), jnp.nan))

  def run_epoch(state: SeedState, epoch_index):
    state, metrics, own, _ = epoch(state, epoch_index, None)
    return state, _with_eval_return(metrics, run_pending(own, state.task_index))

  # Members per batched physics call: all of them, except for MJX on a CPU (tasks.physics_group_size:
  # jaxlib's batched LAPACK can deadlock there at large batches), where groups of members run one
  # after another (``lax.map``), each group vmapped: as fast on a compute-bound CPU (README, Known issues).
  envs_per_member = num_envs + config.eval_episodes if config.overlap_evaluation else max(num_envs, config.eval_episodes)
  member_group = physics_group_size(env_task, envs_per_member, physics=config.physics)

  def over_members(f):
    """``f(state, epoch_index)`` over a leading member axis of ``state``, in ``member_group``s."""
    return lambda states, epoch_index: map_in_groups(lambda s: f(s, epoch_index), states, member_group)

  def run_epochs(states: SeedState, epoch_indices, batched: bool = False):
    """``run_epoch`` over ``epoch_indices`` (shared int32[E]), as one scan. With
    ``config.overlap_evaluation`` each epoch's evaluation is stepped during the next epoch's training
    steps (the last one's after the loop): the same evaluations, same keys and same training.
    ``batched``: ``states`` has a leading member axis, vmapped (in groups on a CPU, see
    ``member_group``) inside the scan over epochs (the runner's chunk; vmapping the whole scan
    instead measured about 4% slower on a 2-core CPU: sac, 1 seed, 5 benchmark runs each)."""
    lift = over_members if batched else (lambda f: f)
    if not config.overlap_evaluation:
      return jax.lax.scan(lift(run_epoch), states, epoch_indices)

    def body(carry, epoch_index):
      state, pending = carry
      state, metrics, own, pending_result = epoch(state, epoch_index, pending)
      return (state, own), (metrics, pending_result)

    nothing_due = (jax.vmap if batched else (lambda f: f))(
        lambda s: PendingEvaluation(s.actor_params, s.key, jnp.zeros((), bool)))(states)
    (states, last), (metrics, pending_results) = jax.lax.scan(lift(body), (states, nothing_due), epoch_indices)
    # pending_results[e] is epoch e-1's evaluation; the last epoch's runs here.
    last_result = (map_in_groups(lambda a: run_pending(*a), (last, states.task_index), member_group) if batched
                   else run_pending(last, states.task_index))
    return states, _with_eval_return(metrics, jnp.concatenate([pending_results[1:], last_result[None]]))

  def eval_begin(key) -> EvaluationEpisodes:
    states = canonical(jax.vmap(task.env.reset)(jax.random.split(key, config.eval_episodes)))
    return EvaluationEpisodes(states, jnp.ones(config.eval_episodes), jnp.zeros(config.eval_episodes))

  def eval_action(actor_params, episodes: EvaluationEpisodes):
    return jnp.tanh(nets.actor_apply(actor_params, episodes.env_state.obs)[0])

  def eval_record(episodes: EvaluationEpisodes, next_env_state, active=True) -> EvaluationEpisodes:
    """Adds a step's rewards of the episodes still running (``active``: the step counts at all)."""
    counted = (episodes.alive > 0) & active
    next_env_state = canonical(next_env_state)
    total = episodes.total + jnp.where(counted, next_env_state.reward, 0.0)
    alive = jnp.where(counted, 1.0 - next_env_state.done, episodes.alive)
    return EvaluationEpisodes(next_env_state, alive, total)

  def eval_step(actor_params, episodes: EvaluationEpisodes, task_index) -> EvaluationEpisodes:
    next_env_state = jax.vmap(step_env, in_axes=(0, 0, None))(episodes.env_state, eval_action(actor_params, episodes),
                                                              task_index)
    return eval_record(episodes, next_env_state)

  def eval_result(episodes: EvaluationEpisodes):
    return jnp.mean(episodes.total)

  def evaluate(actor_params, key, task_index=0):
    """Mean undiscounted return of eval_episodes deterministic episodes (tanh of the mean action)."""
    task_index = jnp.asarray(task_index, jnp.int32)
    episodes, _ = jax.lax.scan(lambda e, _: (eval_step(actor_params, e, task_index), None), eval_begin(key), None,
                               config.episode_length)
    return eval_result(episodes)

  def train(key):
    return run_epochs(init(key), jnp.arange(config.num_epochs, dtype=jnp.int32))

  return Trainer(config=config, task=task, networks=nets, init=init, run_epoch=run_epoch, run_epochs=run_epochs, train=train, update=update,
                 evaluate=evaluate, transition_spec=transition_spec, behaviour_algos=behaviour_algos,
                 member_tasks=member_tasks)


def make_train(config: TrainConfig) -> Callable:
  """PureJaxRL-style entry: ``jax.jit(jax.vmap(make_train(cfg)))(keys)`` trains many seeds at once."""
  return make_trainer(config).train
