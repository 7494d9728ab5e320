"""The one training loop: ``make_train(config) -> train(key)``, pure and compiled whole.

An epoch is ``steps_per_epoch`` environment steps, each followed by one gradient step (none during
warm-up), then a deterministic evaluation (with ``num_envs`` > 1, a loop iteration steps that many
environments, then takes that many gradient steps). Everything, environment included, is inside one
program; seeds are a ``jax.vmap`` over keys. Algorithms plug in two things: the critic's loss
(scalar or quantile, a ``CriticKind`` chosen once per program) and the behaviour policy.

The loop nests as Brax's SAC does, one concern per level: ``update`` (one gradient step, pure) ->
``env_step`` (one environment step in each of a seed's environments, then its gradient steps) ->
``epoch_steps`` (an epoch's steps as one scan) -> ``run_epochs`` (a chunk of epochs, over members).

Warm-up and evaluation are switched with ``lax.cond`` on the epoch index, which is shared by all
seeds (unbatched under ``vmap``), so the branch not taken costs nothing. With
``overlap_evaluation`` an epoch's evaluation episodes are instead stepped during the next epoch's
training steps, in the same batched environment call (``run_epochs``, ``mqes_jax/evaluation.py``):
half the sequential environment calls, which is what a latency-bound GPU step costs. With
``overlap_physics`` the gradient step is computed while the host steps the physics (the ``mujoco``
backend), with the same results (``_step_and_learn_overlapped``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mqes_jax import evaluation, losses, replay_buffer
from mqes_jax.algorithms import get_algorithm
from mqes_jax.behaviour import make_behaviour_policy
from mqes_jax.config import TrainConfig
from mqes_jax.envs import EpisodeState, Task, Transition, make_task, physics_group_size
from mqes_jax.envs.physics import during_host_step
from mqes_jax.envs.reward_choice import reward_choice_step
from mqes_jax.evaluation import PendingEvaluation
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
  max_abs_reward: jax.Array
  """The largest |reward| of the transitions stored so far: the reward scale of ``q_bound``."""
  learning_stopped: jax.Array
  """True once ``stop_diverged`` has stopped this member's learning (its gradient steps are no
  longer applied)."""
  max_alpha: jax.Array
  """The largest temperature of the gradient steps so far: the entropy-bonus scale of
  ``q_bound`` (0 before the first)."""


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
DIVERGENCE_COUNTS = (*NONFINITE_COUNTS, "q_over_bound_updates")
"""Per-epoch counts of which any above zero marks a member diverged: ``NONFINITE_COUNTS``, and
gradient steps with finite values whose |q_mean| passed ``q_bound`` (Q growing without bound)."""
EPOCH_COUNTS = (*DIVERGENCE_COUNTS, "rewarded_steps", "physics_unstable", "skipped_updates")
"""Step metrics summed over an epoch rather than averaged (``rewarded_steps``: training steps with a
positive reward, for a sparse task the steps that earned it; ``physics_unstable``: simulations the
physics backend flagged unstable, reported by the Gymnasium tasks only; ``skipped_updates``:
gradient steps not applied since the member diverged, with ``stop_diverged`` only)."""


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


MEMBER_AXIS = "members"
"""The name of the member axis that ``run_epochs`` vmaps (``map_in_groups``)."""


def map_in_groups(f: Callable, xs, group: int | None):
  """``jax.vmap(f, axis_name=MEMBER_AXIS)(xs)`` computed at most ``group`` members at a time (None:
  all at once), the groups one after another (a ``lax.map`` of vmapped groups). The groups are
  equal when a divisor of the member count is at least half of ``group`` (one vmapped body to
  compile); otherwise a smaller last group follows. Unlike ``lax.map(batch_size=...)`` it takes
  leaves of size 0 (MJX states have them)."""
  vmapped = jax.vmap(f, axis_name=MEMBER_AXIS)
  n = jax.tree.leaves(xs)[0].shape[0]
  if group is None or n <= group:
    return vmapped(xs)
  divisor = max(d for d in range(1, group + 1) if n % d == 0)
  group = divisor if 2 * divisor >= group else group
  full = n - n % group
  out = []
  if full:
    grouped = jax.tree.map(lambda a: a[:full].reshape((full // group, group) + a.shape[1:]), xs)
    out.append(jax.tree.map(lambda a: a.reshape((full,) + a.shape[2:]), jax.lax.map(vmapped, grouped)))
  if full < n:
    out.append(vmapped(jax.tree.map(lambda a: a[full:], xs)))
  return out[0] if len(out) == 1 else jax.tree.map(lambda *a: jnp.concatenate(a), *out)


# -- critic kinds ------------------------------------------------------------------------------------
# Chosen once per program: the program's critic is quantile if any member's is. A scalar-critic member
# (sac, oac) of such a program ("mixed") holds its critic as output 0: a scalar critic's parameters,
# zero-padded.


@dataclasses.dataclass(frozen=True)
class ScalarCritic:
  """Twin scalar critics (sac, oac): one output each, squared TD error."""

  nets: Networks

  def init(self, key, behaviour_index):
    return self.nets.critic_init(key)

  def values(self, params, obs, action, behaviour_index):
    return self.nets.critic_apply(params, obs, action)

  def loss(self, values, target, kappa, behaviour_index):
    return losses.scalar_critic_loss(values, target, kappa)


@dataclasses.dataclass(frozen=True)
class QuantileCritic(ScalarCritic):
  """Twin quantile critics (dsac, doac, mqes_*): N outputs each, quantile Huber loss."""

  def loss(self, values, target, kappa, behaviour_index):
    return losses.quantile_critic_loss(values, target, kappa)


@dataclasses.dataclass(frozen=True)
class MixedCritic(ScalarCritic):
  """Quantile critics of a program whose scalar members (``scalar_members[behaviour_index]``) use
  output 0 alone, broadcast over the N outputs, and the scalar loss."""

  scalar_nets: Networks
  scalar_members: jax.Array

  def init(self, key, behaviour_index):
    # a scalar member starts from the scalar critic its own run would (same key), padded
    params = self.nets.critic_init(key)
    padded = pad_outputs(self.scalar_nets.critic_init(key), params)
    is_scalar = self.scalar_members[behaviour_index]
    return jax.tree.map(lambda a, b: jnp.where(is_scalar, a, b), padded, params)

  def values(self, params, obs, action, behaviour_index):
    values = self.nets.critic_apply(params, obs, action)
    scalar = jnp.broadcast_to(values[..., :1], values.shape)
    return jnp.where(self.scalar_members[behaviour_index], scalar, values)

  def loss(self, values, target, kappa, behaviour_index):
    return jnp.where(self.scalar_members[behaviour_index], losses.scalar_critic_loss(values, target),
                     losses.quantile_critic_loss(values, target, kappa))


CriticKind = ScalarCritic | QuantileCritic | MixedCritic


def make_critic_kind(algos: Sequence[str], obs_size: int, action_size: int, hidden_sizes,
                     num_quantiles: int) -> CriticKind:
  """The critic of a program whose members use ``algos`` (indexed by ``behaviour_index``)."""
  kinds = [get_algorithm(a).critic for a in algos]
  if "quantile" not in kinds:
    return ScalarCritic(make_networks(obs_size, action_size, hidden_sizes, 1))
  nets = make_networks(obs_size, action_size, hidden_sizes, num_quantiles)
  if len(set(kinds)) == 1:
    return QuantileCritic(nets)
  return MixedCritic(nets, make_networks(obs_size, action_size, hidden_sizes, 1),
                     jnp.asarray([k == "scalar" for k in kinds]))


# -- gradient step ---------------------------------------------------------------------------------


def update(nets: Networks, optimiser, critic: CriticKind, target_entropy: float, state: SeedState,
           batch: Transition, key) -> tuple[SeedState, dict]:
  """One gradient step of critic, actor and temperature on ``batch`` (SAC's order), pure.

  Args:
    nets: the program's networks (``critic.nets``'s actor; the critic's apply is ``critic``'s).
    optimiser: the optax optimiser of all three (its learning rate lives in the states).
    critic: the program's critic kind: values and loss per member (``state.behaviour_index``).
    target_entropy: the temperature's target entropy, -|A|.

  Returns:
    The state after the step, and its metrics (``UPDATE_METRICS``).
  """
  hp, member = state.learning, state.behaviour_index
  k_next, k_actor = jax.random.split(key)
  alpha = jnp.exp(state.log_alpha)
  values_of = lambda params, obs, action: critic.values(params, obs, action, member)

  def critic_objective(critic_params):
    mu, sigma = nets.actor_apply(state.actor_params, batch.next_obs)
    next_action, next_log_prob = sample_tanh_gaussian(k_next, mu, sigma)
    next_values = values_of(state.target_critic_params, batch.next_obs, next_action)
    target = jax.vmap(losses.soft_target, in_axes=(0, 0, 0, 0, None, None))(
        next_values, next_log_prob, batch.reward, batch.terminated, hp.gamma, alpha)
    values = values_of(critic_params, batch.obs, batch.action)
    loss_fn = lambda v, t, kappa: critic.loss(v, t, kappa, member)
    loss = jax.vmap(loss_fn, in_axes=(0, 0, None))(values, target, hp.huber_kappa)
    return jnp.mean(loss), jnp.mean(values)

  (critic_loss, q_mean), grads = jax.value_and_grad(critic_objective, has_aux=True)(state.critic_params)
  updates, critic_opt_state = optimiser.update(grads, state.critic_opt_state, state.critic_params)
  critic_params = optax.apply_updates(state.critic_params, updates)

  def actor_objective(actor_params):
    mu, sigma = nets.actor_apply(actor_params, batch.obs)
    action, log_prob = sample_tanh_gaussian(k_actor, mu, sigma)
    values = values_of(critic_params, batch.obs, action)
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


# -- the program's parts ---------------------------------------------------------------------------


class Loop(NamedTuple):
  """The static parts of one program, which the loop's levels below take as their first argument."""

  config: TrainConfig
  task: Task
  nets: Networks
  critic: CriticKind
  policies: tuple[Callable, ...]
  """Behaviour policies, indexed by ``SeedState.behaviour_index``."""
  step_env: Callable
  """``step_env(env_state, action, task_index)``: the member's reward chosen (``envs.reward_choice``)."""
  optimiser: Any
  target_entropy: float
  transition_spec: Transition

  @property
  def num_envs(self) -> int:
    return self.config.num_envs

  def update(self, state: SeedState, batch: Transition, key):
    return update(self.nets, self.optimiser, self.critic, self.target_entropy, state, batch, key)

  def evaluate(self, actor_params, key, task_index=0):
    return evaluation.evaluate(self.task, self.nets, self.step_env, self.config.eval_episodes,
                               self.config.episode_length, actor_params, key, task_index)


def init_state(loop: Loop, key, learning=None, exploration=None, behaviour_index=0, task_index=0) -> SeedState:
  """A member's initial state: fresh networks, optimisers, buffer and episodes."""
  config, num_envs = loop.config, loop.num_envs
  learning = _as_arrays(config.learning if learning is None else learning)
  exploration = config.exploration if exploration is None else exploration
  exploration = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), exploration)
  k_actor, k_critic, k_env, k_loop = jax.random.split(key, 4)
  actor_params = loop.nets.actor_init(k_actor)
  critic_params = loop.critic.init(k_critic, behaviour_index)
  log_alpha = jnp.log(learning.initial_alpha)
  env = (loop.task.reset(k_env) if num_envs == 1
         else jax.vmap(loop.task.reset)(jax.random.split(k_env, num_envs)))
  return SeedState(
      actor_params=actor_params,
      critic_params=critic_params,
      target_critic_params=critic_params,
      log_alpha=log_alpha,
      actor_opt_state=_adam_init(actor_params, learning.learning_rate),
      critic_opt_state=_adam_init(critic_params, learning.learning_rate),
      alpha_opt_state=_adam_init(log_alpha, learning.learning_rate),
      buffer=replay_buffer.init(loop.transition_spec, config.capacity),
      env=env,
      key=k_loop,
      learning=learning,
      exploration=exploration,
      env_steps=jnp.zeros((), jnp.int32),
      grad_steps=jnp.zeros((), jnp.int32),
      behaviour_index=jnp.asarray(behaviour_index, jnp.int32),
      task_index=jnp.asarray(task_index, jnp.int32),
      max_abs_reward=jnp.zeros((), jnp.float32),
      learning_stopped=jnp.zeros((), bool),
      max_alpha=jnp.zeros((), jnp.float32),
  )


# -- one environment step (+ its gradient steps when learning) -------------------------------------
# With num_envs > 1 a seed's episode state, actions and transitions carry a leading axis of
# num_envs; with 1 they carry none (the paper's protocol, unchanged).


def behaviour_action(loop: Loop, state: SeedState, learn, obs, k_act):
  """The member's behaviour action at ``obs`` (exploring if ``learn``, else warm-up) and its
  exploration diagnostics."""
  policies = loop.policies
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
    return squashed_sample(*loop.nets.actor_apply(state.actor_params, obs), k_act), _nan_like(diagnostics)

  return jax.lax.cond(learn, explore, warm_up, None)


def _step_with_evaluation(loop: Loop, state: SeedState, action, evaluation_in):
  """The seed's environments and ``evaluation_in``'s episodes stepped in one batched call (latency:
  one call, not two); the seed's stepped states and the episodes advanced."""
  num_envs = loop.num_envs
  eval_params, episodes, active = evaluation_in
  own = state.env.env_state if num_envs > 1 else jax.tree.map(lambda a: a[None], state.env.env_state)
  both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), own, episodes.env_state)
  actions = jnp.concatenate([action.reshape((-1,) + action.shape[-1:]),
                             evaluation.eval_action(loop.nets, eval_params, episodes)])
  stepped = jax.vmap(loop.step_env, in_axes=(0, 0, None))(both, actions, state.task_index)
  episodes = evaluation.eval_record(episodes, jax.tree.map(lambda x: x[num_envs:], stepped), active)
  stepped = jax.tree.map(lambda x: x[0] if num_envs == 1 else x[:num_envs], stepped)
  return stepped, episodes


def q_bound(loop: Loop, state: SeedState, alpha):
  """|Q| past which a member counts as diverged: ``q_bound_factor`` times the largest discounted
  return that the rewards stored so far allow, (max |r| + alpha |A|) / (1 - gamma), with ``alpha``
  the largest temperature so far. alpha |A| is the scale of the soft return's entropy bonus
  -alpha log pi: the temperature holds the policy's entropy near the target -|A|, and it cannot
  rise above |A| log 2 (the uniform policy's). The largest, not the current, temperature: a value
  the critic learnt under a larger one lingers for many steps after it falls (on a sparse task
  before its first reward the temperature falls by orders of magnitude, the values far more
  slowly)."""
  bonus = alpha * abs(loop.target_entropy)
  return loop.config.q_bound_factor * (state.max_abs_reward + bonus) / (1 - state.learning.gamma)


_LEARNED_FIELDS = ("actor_params", "critic_params", "target_critic_params", "log_alpha",
                   "actor_opt_state", "critic_opt_state", "alpha_opt_state", "grad_steps")
"""The ``SeedState`` fields a gradient step (``update``) writes."""


def _checked_step(loop: Loop, before: SeedState, after: SeedState, metrics: dict):
  """A gradient step's divergence flags and ``q_bound``, added to its metrics; with
  ``stop_diverged``, the step is not applied once the member has diverged, at this step or before
  (its metrics are then those of the parameters it stopped with)."""
  finite = functools.reduce(jnp.logical_and, [jnp.isfinite(metrics[k]) for k in DIVERGENCE_METRICS])
  max_alpha = jnp.fmax(before.max_alpha, metrics["alpha"])  # a NaN temperature is not kept
  after = after.replace(max_alpha=max_alpha)
  bound = q_bound(loop, before, max_alpha)
  over = finite & (jnp.abs(metrics["q_mean"]) > bound)
  taken = ~before.learning_stopped  # False only with stop_diverged
  flags = {"q_bound": bound, "nonfinite_update": taken & ~finite, "q_over_bound_update": taken & over}
  if not loop.config.stop_diverged:
    return after, metrics | flags
  stopped = before.learning_stopped | ~finite | over
  kept = {f: jax.tree.map(lambda new, old: jnp.where(stopped, old, new), getattr(after, f),
                          getattr(before, f)) for f in _LEARNED_FIELDS}
  return (after.replace(**kept, learning_stopped=stopped),
          metrics | flags | {"skipped_update": stopped})


def _skipped_steps(state: SeedState, learn_steps: Callable):
  """What ``learn_steps(state)`` returns without its gradient steps (warm-up): the state as it
  was, NaN metrics and False flags."""
  shapes = jax.eval_shape(learn_steps, state)[1]
  return state, {k: jnp.full(v.shape, jnp.nan if v.dtype != bool else False, v.dtype)
                 for k, v in shapes.items()}


def _learn_steps(loop: Loop, state: SeedState, learn, k_update):
  """One gradient step per environment step just taken, one after another, if ``learn`` (an
  unbatched bool: a real branch); NaN metrics (and flags False) otherwise."""
  config, num_envs = loop.config, loop.num_envs

  def learn_step(state, k_update):
    k_sample, k = jax.random.split(k_update)
    stepped, metrics = loop.update(state, replay_buffer.sample(state.buffer, k_sample, config.batch_size), k)
    return _checked_step(loop, state, stepped, metrics)

  def learn_steps(state):
    if num_envs == 1:
      return learn_step(state, k_update)
    return jax.lax.scan(learn_step, state, jax.random.split(k_update, num_envs))

  return jax.lax.cond(learn, learn_steps, lambda s: _skipped_steps(s, learn_steps), state)


def _any_member(flag):
  """``flag`` of any member vmapped with it (unbatched: a ``lax.cond`` on it stays a branch rather
  than both sides and a select); ``flag`` itself outside that vmap."""
  try:
    return jax.lax.pmax(flag.astype(jnp.int32), MEMBER_AXIS) > 0
  except NameError:  # not under run_epochs' member vmap: one member
    return flag


def _learned(stepped: SeedState) -> dict:
  return {f: getattr(stepped, f) for f in _LEARNED_FIELDS}


def _step_and_learn_overlapped(loop: Loop, state: SeedState, learn, action, fresh, evaluation_in,
                               k_update):
  """The environment step and the gradient step after it, the gradient step computed while the
  host steps the physics (``physics.during_host_step``): the same results as stepping, storing,
  then learning (``_record``, ``_learn_steps``).

  The gradient step needs the stored transition only where its minibatch draws it, so it is
  computed first on the minibatch that ``sample`` will draw once the transition is stored (the
  same key and size), gathered before it is. Where any member's minibatch holds the transition's
  row, or the transition is not stored (not finite: the buffer's size differs), every member's
  step is computed again after the store (a row of 256 of a buffer of n: 256 / n a member).

  Returns:
    ``(state, update_metrics, stepped, episodes, transition, info, finite)``.
  """
  config = loop.config
  k_sample, k = jax.random.split(k_update)  # as _learn_steps' learn_step splits it
  rows = replay_buffer.sample_indices(k_sample, replay_buffer.size_after_add(state.buffer),
                                      config.batch_size)
  held = (state.replace(buffer=None, env=None), replay_buffer.gather(state.buffer, rows))

  def gradient_step(held):
    s, batch = held
    stepped, metrics = loop.update(s, batch, k)
    return _learned(stepped), metrics

  def speculate(held):  # nothing to learn in warm-up
    zeros = lambda h: jax.tree.map(jnp.zeros_like, jax.eval_shape(gradient_step, h))
    return jax.lax.cond(learn, gradient_step, zeros, held)

  with during_host_step(speculate, held) as during:
    stepped, episodes = _step_envs(loop, state, action, evaluation_in)
  insert_index = state.buffer.insert_index
  state, transition, info, finite = _record(loop, state, action, stepped, fresh)
  if during.result is None:  # the physics ran on the device: nothing was overlapped
    return (*_learn_steps(loop, state, learn, k_update), stepped, episodes, transition, info, finite)
  redo = _any_member(jnp.any(rows == insert_index) | ~finite)

  def learn_step(state):
    learned, metrics = jax.lax.cond(
        redo, lambda: gradient_step((state, replay_buffer.sample(state.buffer, k_sample, config.batch_size))),
        lambda: during.result)
    return _checked_step(loop, state, state.replace(**learned), metrics)

  state, update_metrics = jax.lax.cond(learn, learn_step, lambda s: _skipped_steps(s, learn_step),
                                       state)
  return state, update_metrics, stepped, episodes, transition, info, finite


def _act(loop: Loop, state: SeedState, learn, k_act):
  """The behaviour action in each of the seed's environments, with its diagnostics."""
  if loop.num_envs == 1:
    return behaviour_action(loop, state, learn, state.env.obs, k_act)
  # the diagnostics of all environments' steps, averaged with the epoch's
  return jax.vmap(functools.partial(behaviour_action, loop), in_axes=(None, None, 0, 0))(
      state, learn, state.env.obs, jax.random.split(k_act, loop.num_envs))


def _step_envs(loop: Loop, state: SeedState, action, evaluation_in):
  """The seed's environments stepped (with ``evaluation_in``'s episodes, in the same call): the
  stepped states, and the episodes advanced (None without ``evaluation_in``)."""
  if evaluation_in is not None:
    return _step_with_evaluation(loop, state, action, evaluation_in)
  step_own = loop.step_env if loop.num_envs == 1 else jax.vmap(loop.step_env, in_axes=(0, 0, None))
  return step_own(state.env.env_state, action, state.task_index), None


def _record(loop: Loop, state: SeedState, action, stepped, fresh):
  """The step's transitions stored (``task.advance``: the true next observation, then the reset
  where an episode ended): the state, the transitions, the episodes' info, and which transitions
  were finite (a transition with a NaN or inf is counted, not stored)."""
  num_envs = loop.num_envs
  per_env = (lambda f: f) if num_envs == 1 else jax.vmap
  env, transition, info = per_env(loop.task.advance)(state.env, action, stepped, fresh)
  add = replay_buffer.add if num_envs == 1 else replay_buffer.add_batch
  finite = replay_buffer.all_finite(transition, batched=num_envs > 1)
  stored_rewards = jnp.where(finite, jnp.abs(transition.reward), 0)  # those added to the buffer
  max_abs_reward = jnp.maximum(state.max_abs_reward, jnp.max(stored_rewards))
  state = state.replace(env=env, env_steps=state.env_steps + num_envs,
                        buffer=add(state.buffer, transition, finite), max_abs_reward=max_abs_reward)
  return state, transition, info, finite


def env_step(loop: Loop, state: SeedState, learn, fresh, evaluation_in=None):
  """One environment step in each of the seed's environments (resetting to ``fresh`` where an
  episode ends), then as many gradient steps if ``learn``. With ``config.overlap_physics`` (one
  environment per seed) the gradient step is computed while the host steps the physics, with the
  same results (``_step_and_learn_overlapped``).

  Args:
    evaluation_in: ``(actor_params, episodes, active)``: evaluation episodes stepped in the same
      batched environment call; returned advanced as a third output.

  Returns:
    ``(state, step_metrics)``, or ``(state, step_metrics, episodes)`` with ``evaluation_in``.
  """
  key, k_act, k_update = jax.random.split(state.key, 3)
  action, diagnostics = _act(loop, state, learn, k_act)
  if loop.config.overlap_physics and loop.num_envs == 1:
    state, update_metrics, stepped, episodes, transition, info, finite = _step_and_learn_overlapped(
        loop, state, learn, action, fresh, evaluation_in, k_update)
  else:
    stepped, episodes = _step_envs(loop, state, action, evaluation_in)
    state, transition, info, finite = _record(loop, state, action, stepped, fresh)
    state, update_metrics = _learn_steps(loop, state, learn, k_update)
  state = state.replace(key=key)
  count = lambda flag: jnp.sum(update_metrics.pop(flag), dtype=jnp.int32)  # False in warm-up
  counts = dict(nonfinite_updates=count("nonfinite_update"),
                q_over_bound_updates=count("q_over_bound_update"),
                **({"skipped_updates": count("skipped_update")} if loop.config.stop_diverged else {}))
  step_metrics = dict(done=info.done, episode_return=info.episode_return, **update_metrics,
                      **diagnostics, **counts,
                      nonfinite_transitions=jnp.sum(~finite, dtype=jnp.int32),
                      rewarded_steps=jnp.sum(transition.reward > 0, dtype=jnp.int32))
  if "physics_unstable" in stepped.metrics:  # simulations MuJoCo flagged unstable (episode ended)
    step_metrics["physics_unstable"] = stepped.metrics["physics_unstable"]
  if evaluation_in is None:
    return state, step_metrics
  return state, step_metrics, episodes


# -- one epoch ---------------------------------------------------------------------------------------


def _epoch_metrics(m: dict, env_steps) -> dict:
  """An epoch's metrics from its steps' (stacked over the epoch's loop iterations)."""
  done = m.pop("done")
  returns = m.pop("episode_return")
  counts = {k: jnp.sum(m.pop(k)).astype(jnp.int32) for k in EPOCH_COUNTS if k in m}
  episodes = jnp.sum(done)
  metrics = {k: jnp.mean(v) for k, v in m.items()} | counts
  # Mean return of the training episodes that ended in this epoch (NaN if none did).
  metrics["train_return"] = jnp.where(episodes > 0, jnp.sum(done * returns) / jnp.maximum(episodes, 1), jnp.nan)
  metrics["train_episodes"] = episodes.astype(jnp.int32)
  metrics["env_steps"] = env_steps
  return metrics


def evaluation_due(config: TrainConfig, epoch_index):
  """Whether epoch ``epoch_index``'s policy is evaluated: every ``eval_every``-th epoch, and each
  of the last ``eval_final_epochs``. Its key is drawn either way, so the schedule changes no other
  number of the run."""
  return (((epoch_index + 1) % config.eval_every == 0)
          | (epoch_index >= config.num_epochs - config.eval_final_epochs))


def epoch_steps(loop: Loop, state: SeedState, epoch_index, pending: PendingEvaluation | None):
  """One epoch of training steps; if ``pending`` is given, its evaluation episodes are stepped in
  the same loop iterations (one env call per step for both).

  Returns:
    The state, the epoch's training metrics, this epoch's own evaluation (to run, or to pass on)
    and ``pending``'s result (None without ``pending``).
  """
  config, num_envs = loop.config, loop.num_envs
  learn = epoch_index >= config.warmup_epochs
  key, k_resets = jax.random.split(state.key)
  # The initial states of this epoch's resets, drawn in one batched call rather than one per step
  # (on a GPU a reset costs as much latency as a step). At most one episode ends per step, so the
  # k-th reset of the epoch takes row k: every reset is still a fresh, independent draw. With
  # num_envs > 1, environment i of iteration t takes row t * num_envs + i instead.
  resets = jax.vmap(loop.task.reset)(jax.random.split(k_resets, config.steps_per_epoch))
  if num_envs > 1:
    resets = jax.tree.map(lambda x: x.reshape((config.iterations_per_epoch, num_envs) + x.shape[1:]), resets)
  episodes_in_flight = None if pending is None else evaluation.eval_begin(loop.task, config.eval_episodes,
                                                                           pending.key)

  def step(carry, t):
    s, used, ev = carry
    fresh = jax.tree.map(lambda x: x[used if num_envs == 1 else t], resets)
    if pending is None:
      s, m = env_step(loop, s, learn, fresh)
    else:  # eval episodes last episode_length <= iterations_per_epoch steps; later steps are not counted
      active = pending.due & (t < config.episode_length)
      s, m, ev = env_step(loop, s, learn, fresh, (pending.actor_params, ev, active))
    return (s, used + jnp.sum(m["done"]).astype(jnp.int32), ev), m

  (state, _, episodes_in_flight), m = jax.lax.scan(
      step, (state.replace(key=key), jnp.int32(0), episodes_in_flight),
      jnp.arange(config.iterations_per_epoch, dtype=jnp.int32))
  metrics = _epoch_metrics(m, state.env_steps)
  key, k_eval = jax.random.split(state.key)
  state = state.replace(key=key)
  own = PendingEvaluation(state.actor_params, k_eval, evaluation_due(config, epoch_index))
  pending_result = None
  if pending is not None:
    pending_result = jnp.where(pending.due, evaluation.eval_result(episodes_in_flight), jnp.nan)
  return state, metrics, own, pending_result


def run_epoch(loop: Loop, state: SeedState, epoch_index):
  """One epoch, then its evaluation (if due) in a loop of its own."""
  state, metrics, own, _ = epoch_steps(loop, state, epoch_index, None)
  return state, _with_eval_return(metrics, evaluation.run_pending(loop.evaluate, own, state.task_index))


# -- a chunk of epochs -----------------------------------------------------------------------------


def run_epochs(loop: Loop, member_group: int | None, states: SeedState, epoch_indices, batched: bool = False):
  """``run_epoch`` over ``epoch_indices`` (shared int32[E]), as one scan. With
  ``config.overlap_evaluation`` each epoch's evaluation is stepped during the next epoch's training
  steps (the last one's after the loop): the same evaluations, same keys and same training.
  ``batched``: ``states`` has a leading member axis, vmapped (in groups of ``member_group`` on a
  CPU) inside the scan over epochs (the runner's chunk; vmapping the whole scan instead measured
  about 4% slower on a 2-core CPU: sac, 1 seed, 5 benchmark runs each)."""

  def over_members(f):
    """``f(state, epoch_index)`` over a leading member axis of ``state``, in ``member_group``s."""
    return lambda states, epoch_index: map_in_groups(lambda s: f(s, epoch_index), states, member_group)

  lift = over_members if batched else (lambda f: f)
  if not loop.config.overlap_evaluation:
    return jax.lax.scan(lift(functools.partial(run_epoch, loop)), states, epoch_indices)

  def body(carry, epoch_index):
    state, pending = carry
    state, metrics, own, pending_result = epoch_steps(loop, state, epoch_index, pending)
    return (state, own), (metrics, pending_result)

  nothing_due = (jax.vmap if batched else (lambda f: f))(
      lambda s: PendingEvaluation(s.actor_params, s.key, jnp.zeros((), bool)))(states)
  (states, last), (metrics, pending_results) = jax.lax.scan(lift(body), (states, nothing_due), epoch_indices)
  # pending_results[e] is epoch e-1's evaluation; the last epoch's runs here.
  run_last = lambda pending, task_index: evaluation.run_pending(loop.evaluate, pending, task_index)
  last_result = (map_in_groups(lambda a: run_last(*a), (last, states.task_index), member_group) if batched
                 else run_last(last, states.task_index))
  return states, _with_eval_return(metrics, jnp.concatenate([pending_results[1:], last_result[None]]))


# -- the program -----------------------------------------------------------------------------------


def make_loop(config: TrainConfig, task: Task | None = None, behaviour_algos=None,
              member_tasks=None) -> tuple[Loop, tuple[str, ...], tuple[str, ...], str]:
  """The static parts of ``config``'s program (see ``make_trainer``), checked, with its behaviour
  algorithms, member tasks and the task whose environment steps them."""
  config.validate()
  behaviour_algos = check_behaviour_algos(config.algo, behaviour_algos)
  member_tasks, env_task, dense_rewards = check_member_tasks(config.task, member_tasks)
  if task is not None and len(member_tasks) > 1:
    raise ValueError("a given Task serves one task; leave task=None for member_tasks")
  task = task or make_task(env_task, config.episode_length, config.physics_iterations,
                           config.physics_ls_iterations, config.physics, config.physics_threads,
                           config.gym_version, config.sparse_thresholds)
  critic = make_critic_kind(behaviour_algos, task.obs_size, task.action_size, config.hidden_sizes,
                            config.num_quantiles)
  nets = critic.nets
  policies = tuple(make_behaviour_policy(get_algorithm(a), nets, config.exploration) for a in behaviour_algos)
  transition_spec = Transition(
      obs=jax.ShapeDtypeStruct((task.obs_size,), jnp.float32),
      action=jax.ShapeDtypeStruct((task.action_size,), jnp.float32),
      reward=jax.ShapeDtypeStruct((), jnp.float32),
      next_obs=jax.ShapeDtypeStruct((task.obs_size,), jnp.float32),
      terminated=jax.ShapeDtypeStruct((), jnp.float32),
  )
  loop = Loop(config=config, task=task, nets=nets, critic=critic, policies=policies,
              step_env=reward_choice_step(task.env.step, dense_rewards), optimiser=_adam(),
              target_entropy=-float(task.action_size), transition_spec=transition_spec)
  return loop, behaviour_algos, member_tasks, env_task


def make_trainer(config: TrainConfig, task: Task | None = None, behaviour_algos=None, member_tasks=None) -> Trainer:
  """The training functions of ``config``. ``behaviour_algos`` (default ``(config.algo,)``): the
  algorithms members of one program may explore with, chosen per member by ``behaviour_index``;
  each trains its own critic's losses (e.g. sac, dsac, mqes_g and mqes_q in one program: sac's
  members train a scalar critic held as output 0 of the program's quantile critic).
  ``member_tasks`` (default ``(config.task,)``): a task and its sparse variant, chosen per member by
  ``task_index``; both step one environment (the sparse one, which keeps the dense reward), so one
  batched physics call serves the members of both."""
  loop, behaviour_algos, member_tasks, env_task = make_loop(config, task, behaviour_algos, member_tasks)
  # Members per batched physics call: all of them, except for MJX on a CPU (tasks.physics_group_size:
  # jaxlib's batched LAPACK can deadlock there at large batches), where groups of members run one
  # after another (``lax.map``), each group vmapped: as fast on a compute-bound CPU (README, Known issues).
  num_envs = config.num_envs
  envs_per_member = (num_envs + config.eval_episodes if config.overlap_evaluation
                     else max(num_envs, config.eval_episodes))
  member_group = physics_group_size(env_task, envs_per_member, physics=config.physics)
  init = functools.partial(init_state, loop)
  chunk = functools.partial(run_epochs, loop, member_group)

  def train(key):
    return chunk(init(key), jnp.arange(config.num_epochs, dtype=jnp.int32))

  return Trainer(config=config, task=loop.task, networks=loop.nets, init=init,
                 run_epoch=functools.partial(run_epoch, loop), run_epochs=chunk, train=train,
                 update=loop.update, evaluate=loop.evaluate, transition_spec=loop.transition_spec,
                 behaviour_algos=behaviour_algos, member_tasks=member_tasks)


def make_train(config: TrainConfig) -> Callable:
  """PureJaxRL-style entry: ``jax.jit(jax.vmap(make_train(cfg)))(keys)`` trains many seeds at once."""
  return make_trainer(config).train
