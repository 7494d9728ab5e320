"""One environment, two rewards: a task and its sparse variant stepped as one batched call.

The sparse variant keeps the dense reward in ``metrics["dense_reward"]``; each member picks the
reward of its own task (``task_index`` into the program's member tasks), so one physics call serves
the members of both.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax.numpy as jnp


def reward_choice_step(env_step: Callable, dense_rewards: Sequence[bool]) -> Callable:
  """``step(env_state, action, task_index)``: ``env_step`` with the reward of task ``task_index``.

  Args:
    env_step: ``env_step(env_state, action) -> env_state``, the environment's own step.
    dense_rewards: per member task, whether it learns from the dense reward (``metrics
      ["dense_reward"]``) rather than the environment's own (sparse) reward.

  Returns:
    The step; where no task takes the dense reward, ``env_step`` itself (``task_index`` unused).
  """
  if not any(dense_rewards):
    return lambda env_state, action, task_index: env_step(env_state, action)
  dense_members = jnp.asarray(dense_rewards)

  def step(env_state, action, task_index):
    stepped = env_step(env_state, action)
    reward = jnp.where(dense_members[task_index], stepped.metrics["dense_reward"], stepped.reward)
    return stepped.replace(reward=reward)

  return step
