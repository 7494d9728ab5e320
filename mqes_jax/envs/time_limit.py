"""Episodes on top of a Brax environment: time limit, auto-reset, and the transition to store.

Brax's own ``EpisodeWrapper`` folds truncation into ``done`` and its ``AutoResetWrapper`` replaces
the observation with the reset one (and always resets to the same initial state). For off-policy
learning we need the opposite: the stored ``next_obs`` is the true observation reached by the
action (from before the reset), ``terminated`` is the environment's own terminal flag only, and a
time-limit truncation ends the episode without being a terminal state (the critic bootstraps
through it). Each reset starts from a fresh initial state supplied by the caller: ``step`` draws
it from a key; ``step_to`` takes one drawn beforehand, so a loop can draw the initial states of
many steps in one batched call (on a GPU a reset per step costs as much latency as the step).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct


class Transition(NamedTuple):
  """One stored step. ``terminated`` is 1.0 only for true terminal states, never for time limits."""

  obs: jax.Array
  action: jax.Array
  reward: jax.Array
  next_obs: jax.Array
  terminated: jax.Array


@struct.dataclass
class EpisodeState:
  """The environment's state plus what the time limit and the episode bookkeeping need."""

  env_state: Any
  """Brax ``State`` of the underlying environment."""
  steps: jax.Array
  """Steps taken in the current episode (int32)."""
  episode_return: jax.Array
  """Undiscounted return accumulated so far in the current episode (float32)."""

  @property
  def obs(self) -> jax.Array:
    return self.env_state.obs


class StepInfo(NamedTuple):
  """What the loop logs about a step, beside the stored transition."""

  done: jax.Array
  """1.0 when the episode ended at this step (terminated or truncated)."""
  truncated: jax.Array
  """1.0 when the episode ended by the time limit alone."""
  episode_return: jax.Array
  """Return of the episode that ended at this step (meaningful only where done)."""


def canonical(tree):
  # Fixed dtypes and no weak types: reset and step outputs must have identical avals, otherwise
  # ``jnp.where`` below or a ``lax.scan`` carry would promote or retrace.
  return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x)), tree)


class EpisodeFns(NamedTuple):
  reset: Callable
  """``reset(key) -> EpisodeState``"""
  step: Callable
  """``step(state, action, key) -> (next_state, transition, info)``: ``step_to`` with ``reset(key)``."""
  step_to: Callable
  """``step_to(state, action, fresh) -> (next_state, transition, info)``; where the episode ended,
  ``next_state`` is ``fresh`` (an ``EpisodeState`` from ``reset``)."""
  advance: Callable
  """``advance(state, action, next_env_state, fresh)``: ``step_to`` given the environment's own step
  ``env.step(state.env_state, action)``, computed by the caller (e.g. batched with other states)."""


def make_episode_fns(env, episode_length: int) -> EpisodeFns:
  """Pure ``reset``, ``step`` and ``step_to`` of episodes of ``env`` with a time limit."""
  if episode_length < 1:
    raise ValueError(f"episode_length must be >= 1, got {episode_length}")

  def reset(key: jax.Array) -> EpisodeState:
    env_state = canonical(env.reset(key))
    return EpisodeState(
        env_state=env_state,
        steps=jnp.zeros((), jnp.int32),
        episode_return=jnp.zeros((), jnp.float32),
    )

  def advance(state: EpisodeState, action: jax.Array, next_env_state, fresh: EpisodeState):
    next_env_state = canonical(next_env_state)
    steps = state.steps + 1
    reward = next_env_state.reward.astype(jnp.float32)
    terminated = next_env_state.done.astype(jnp.float32)
    truncated = jnp.where(
        (steps >= episode_length) & (terminated == 0), 1.0, 0.0
    ).astype(jnp.float32)
    done = jnp.maximum(terminated, truncated)
    episode_return = state.episode_return + reward

    transition = Transition(
        obs=state.obs,
        action=action,
        reward=reward,
        next_obs=next_env_state.obs,  # the true next observation, before any reset
        terminated=terminated,
    )
    info = StepInfo(done=done, truncated=truncated, episode_return=episode_return)

    continued = EpisodeState(env_state=next_env_state, steps=steps, episode_return=episode_return)
    # Brax states carry per-step bookkeeping (done, reward, metrics) that differ from reset's only
    # in value, so a leafwise select keeps the pytree and avals fixed.
    next_state = jax.tree.map(lambda a, b: jnp.where(done > 0, a, b), fresh, continued)
    return next_state, transition, info

  def step_to(state: EpisodeState, action: jax.Array, fresh: EpisodeState):
    return advance(state, action, env.step(state.env_state, action), fresh)

  def step(state: EpisodeState, action: jax.Array, key: jax.Array):
    return step_to(state, action, reset(key))

  return EpisodeFns(reset=reset, step=step, step_to=step_to, advance=advance)
