"""Acting API for other JAX agents: ``mqes_action(params, obs, key)`` and ``load_params(run_dir)``.

``ActingParams`` is one pytree: the actor and critic parameters are its leaves; the settings the
step needs (network sizes, algorithm, exploration settings) are static pytree metadata, so
``mqes_action`` needs nothing else and works under ``jit``, ``vmap`` and ``lax.scan`` in the
caller's own program.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mqes_jax.algorithms import ALGORITHMS, get_algorithm
from mqes_jax.behaviour import make_behaviour_policy
from mqes_jax.exploration import ExplorationSettings
from mqes_jax.networks import make_networks, slice_outputs, squashed_sample


@struct.dataclass
class ActingParams:
  actor: Any
  """Actor parameters (flax variables)."""
  critic: Any
  """Twin critic parameters (flax variables)."""
  algo: str = struct.field(pytree_node=False)
  """The algorithm the run trained (sets the critic kind and the run's own behaviour policy)."""
  obs_size: int = struct.field(pytree_node=False)
  action_size: int = struct.field(pytree_node=False)
  hidden_sizes: tuple[int, ...] = struct.field(pytree_node=False)
  num_outputs: int = struct.field(pytree_node=False)
  """Critic outputs per member: N quantiles, or 1 for scalar critics."""
  exploration: ExplorationSettings = struct.field(pytree_node=False)
  """Exploration settings with plain Python floats (hashable static metadata)."""


@functools.cache
def _networks(obs_size, action_size, hidden_sizes, num_outputs):
  return make_networks(obs_size, action_size, hidden_sizes, num_outputs)


def _nets(params: ActingParams):
  return _networks(params.obs_size, params.action_size, params.hidden_sizes, params.num_outputs)


def _batched(fn, params: ActingParams, obs, key):
  """Applies a one-observation ``fn(obs, key)`` to one observation [O] or a batch [B, O]."""
  obs = jnp.asarray(obs)
  if obs.ndim == 1:
    return fn(obs, key)
  if obs.ndim != 2 or obs.shape[-1] != params.obs_size:
    raise ValueError(f"obs must have shape [{params.obs_size}] or [batch, {params.obs_size}], got {obs.shape}")
  return jax.vmap(fn)(obs, jax.random.split(key, obs.shape[0]))


def _mqes_algorithm(params: ActingParams):
  algo = get_algorithm(params.algo)
  if algo.critic != "quantile":
    raise ValueError(f"mqes_action needs quantile critics; run algorithm {params.algo!r} trained scalar ones "
                     f"(use one of {', '.join(a for a, v in ALGORITHMS.items() if v.critic == 'quantile')})")
  variant = algo.mqes_variant or params.exploration.variant
  return dataclasses.replace(ALGORITHMS["mqes_g"], mqes_variant=variant)


def mqes_action(params: ActingParams, obs: jax.Array, key: jax.Array) -> jax.Array:
  """The MQES behaviour action in [-1, 1] for one observation [O] or a batch [B, O].

  The run's own variant (mqes_g / mqes_q) is used; for dsac or doac runs the Gaussian variant
  (``params.exploration.variant``). Deterministic given ``key``; each batch row gets its own key.
  """
  behaviour = make_behaviour_policy(_mqes_algorithm(params), _nets(params), params.exploration)
  return _batched(lambda o, k: behaviour(params.actor, params.critic, o, k, params.exploration)[0], params, obs, key)


def behaviour_action(params: ActingParams, obs: jax.Array, key: jax.Array) -> jax.Array:
  """The run's own behaviour policy (sac/dsac: policy sample; oac/doac/mqes_*: shifted)."""
  behaviour = make_behaviour_policy(get_algorithm(params.algo), _nets(params), params.exploration)
  return _batched(lambda o, k: behaviour(params.actor, params.critic, o, k, params.exploration)[0], params, obs, key)


def policy_action(params: ActingParams, obs: jax.Array, key: jax.Array) -> jax.Array:
  """A plain sample tanh(mu + sigma xi) of the trained policy, with no exploration shift."""
  return _batched(lambda o, k: squashed_sample(*_nets(params).actor_apply(params.actor, o), k), params, obs, key)


def deterministic_action(params: ActingParams, obs: jax.Array) -> jax.Array:
  """The evaluation action tanh(mu(obs)), as the trainer evaluates."""
  mu, _ = _nets(params).actor_apply(params.actor, jnp.asarray(obs))
  return jnp.tanh(mu)


def _static_settings(settings: ExplorationSettings) -> ExplorationSettings:
  return jax.tree.map(float, settings)


def acting_params_from_state(config, obs_size: int, action_size: int, actor, critic) -> ActingParams:
  algo = get_algorithm(config.algo)
  return ActingParams(
      actor=actor, critic=critic, algo=config.algo, obs_size=obs_size, action_size=action_size,
      hidden_sizes=tuple(config.hidden_sizes),
      num_outputs=config.num_quantiles if algo.critic == "quantile" else 1,
      exploration=_static_settings(config.exploration))


def load_params(run_dir, seed: int | None = None, point: dict | None = None) -> ActingParams:
  """``ActingParams`` of one member of a finished (or checkpointed) run; default: its first seed.

  point: for a run with a grid, the grid point of the member (e.g. ``{"algo": "mqes_q"}`` or
  ``{"exploration_ratio": 0.4}``; in a program of a task and its sparse variant, e.g. ``{"task":
  "sparse_ant", "algo": "sac"}``); the returned params carry that member's algorithm and settings.
  """
  from mqes_jax import checkpoint
  from mqes_jax.config import TrainConfig
  from mqes_jax.runner import (
    GRID_ALGO,
    GRID_TASK,
    behaviour_algos,
    grid_members,
    member_inputs,
    member_tasks,
    traced_field_names,
  )
  from mqes_jax.train import make_trainer

  run_dir = Path(run_dir)
  record = json.loads((run_dir / "config.json").read_text())
  config, grid = TrainConfig.from_dict(record), record.get("grid") or None
  members = grid_members(config, grid)
  seed_ids = list(dict.fromkeys(m["seed"] for m in members))
  seed = seed_ids[0] if seed is None else seed
  if seed not in seed_ids:
    raise ValueError(f"seed {seed} is not in run {run_dir} (its seeds: {seed_ids})")
  points = [dict(p) for p in grid or [{}]]
  if point is None and len(points) > 1:
    raise ValueError(f"run {run_dir} has a grid: give point= one of {points}")
  chosen = [i for i, m in enumerate(members)
            if m["seed"] == seed and all(m.get(k) == v for k, v in (point or {}).items())]
  if len(chosen) != 1:
    raise ValueError(f"point {point} does not pick one member of run {run_dir}; its grid points: {points}")
  member = members[chosen[0]]
  trainer = make_trainer(config, behaviour_algos=behaviour_algos(grid), member_tasks=member_tasks(grid))
  like = jax.eval_shape(jax.vmap(trainer.init), *member_inputs(config, members))
  params = checkpoint.restore_acting_params(run_dir, checkpoint.acting_params(like))
  pick = lambda tree: jax.tree.map(lambda x: jnp.asarray(x[chosen[0]]), tree)
  where = traced_field_names()
  config = dataclasses.replace(
      config, algo=member.get(GRID_ALGO, config.algo), task=member.get(GRID_TASK, config.task),
      exploration=config.exploration.replace(**{k: v for k, v in member.items() if where.get(k) == "exploration"}))
  critic = pick(params["critic"])
  if get_algorithm(config.algo).critic == "scalar" and trainer.networks.num_outputs > 1:
    # a scalar member of a quantile program: its critic is output 0 of the padded head
    scalar = make_networks(trainer.task.obs_size, trainer.task.action_size, config.hidden_sizes, 1)
    critic = slice_outputs(critic, jax.eval_shape(scalar.critic_init, jax.random.key(0)))
  return acting_params_from_state(config, trainer.task.obs_size, trainer.task.action_size,
                                  pick(params["actor"]), critic)
