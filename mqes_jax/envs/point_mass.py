"""``point_mass``: a pure-JAX 2-D reaching task with Brax's ``Env`` interface, for fast tests.

A point in [-1, 1]^2 moves by ``0.1 * action`` per step towards a goal drawn at reset; the reward
is minus the distance to the goal, so an untrained policy scores about -70 over 100 steps and a
good one about -10. It has no physics engine, so it compiles in seconds: the learning-threshold
tests use it (MJX tasks are covered by the episode and trainer tests).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State


class PointMass(Env):
  step_size = 0.1

  @property
  def observation_size(self) -> int:
    return 4

  @property
  def action_size(self) -> int:
    return 2

  @property
  def backend(self) -> str:
    return "jax"

  def _obs(self, pos, goal):
    return jnp.concatenate([pos, goal - pos])

  def reset(self, rng: jax.Array) -> State:
    k_pos, k_goal = jax.random.split(rng)
    pos = jax.random.uniform(k_pos, (2,), minval=-1.0, maxval=1.0)
    goal = jax.random.uniform(k_goal, (2,), minval=-1.0, maxval=1.0)
    zero = jnp.zeros((), jnp.float32)
    return State(pipeline_state={"pos": pos, "goal": goal}, obs=self._obs(pos, goal), reward=zero, done=zero,
                 metrics={"distance": jnp.linalg.norm(goal - pos)})

  def step(self, state: State, action: jax.Array) -> State:
    goal = state.pipeline_state["goal"]
    pos = jnp.clip(state.pipeline_state["pos"] + self.step_size * jnp.clip(action, -1.0, 1.0), -1.0, 1.0)
    distance = jnp.linalg.norm(goal - pos)
    return state.replace(pipeline_state={"pos": pos, "goal": goal}, obs=self._obs(pos, goal), reward=-distance,
                         done=jnp.zeros((), jnp.float32), metrics={**state.metrics, "distance": distance})
