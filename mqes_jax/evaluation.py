"""Deterministic evaluation episodes (tanh of the policy mean), alone or overlapped with training.

``evaluate`` runs ``eval_episodes`` episodes in a loop of their own. With ``overlap_evaluation``
the trainer instead steps an epoch's evaluation episodes during the next epoch's training steps,
in the same batched environment call: ``eval_begin`` starts them, ``eval_action`` and
``eval_record`` advance them one step, ``eval_result`` reads the mean return.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mqes_jax.envs import Task
from mqes_jax.envs.time_limit import canonical
from mqes_jax.networks import Networks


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


def eval_begin(task: Task, num_episodes: int, key) -> EvaluationEpisodes:
  """``num_episodes`` fresh episodes, none counted yet."""
  states = canonical(jax.vmap(task.env.reset)(jax.random.split(key, num_episodes)))
  return EvaluationEpisodes(states, jnp.ones(num_episodes), jnp.zeros(num_episodes))


def eval_action(nets: Networks, actor_params, episodes: EvaluationEpisodes) -> jax.Array:
  """The deterministic action tanh(mu(obs)) of every episode."""
  return jnp.tanh(nets.actor_apply(actor_params, episodes.env_state.obs)[0])


def eval_record(episodes: EvaluationEpisodes, next_env_state, active=True) -> EvaluationEpisodes:
  """Adds a step's rewards of the episodes still running (``active``: the step counts at all)."""
  counted = (episodes.alive > 0) & active
  next_env_state = canonical(next_env_state)
  total = episodes.total + jnp.where(counted, next_env_state.reward, 0.0)
  alive = jnp.where(counted, 1.0 - next_env_state.done, episodes.alive)
  return EvaluationEpisodes(next_env_state, alive, total)


def eval_result(episodes: EvaluationEpisodes) -> jax.Array:
  return jnp.mean(episodes.total)


def evaluate(task: Task, nets: Networks, step_env: Callable, num_episodes: int, episode_length: int,
             actor_params, key, task_index=0) -> jax.Array:
  """Mean undiscounted return of ``num_episodes`` deterministic episodes of ``episode_length`` steps.

  Args:
    step_env: ``step_env(env_state, action, task_index)``, the member's reward chosen
      (``envs.reward_choice``).
    task_index: the member's task, whose reward is summed.
  """
  task_index = jnp.asarray(task_index, jnp.int32)

  def step(episodes, _):
    actions = eval_action(nets, actor_params, episodes)
    next_env_state = jax.vmap(step_env, in_axes=(0, 0, None))(episodes.env_state, actions, task_index)
    return eval_record(episodes, next_env_state), None

  episodes, _ = jax.lax.scan(step, eval_begin(task, num_episodes, key), None, episode_length)
  return eval_result(episodes)


def run_pending(evaluate_fn: Callable, pending: PendingEvaluation, task_index) -> jax.Array:
  """``evaluate_fn(actor_params, key, task_index)`` of ``pending`` if it is due, else NaN."""
  return jax.lax.cond(pending.due, lambda: evaluate_fn(pending.actor_params, pending.key, task_index),
                      lambda: jnp.full((), jnp.nan))
