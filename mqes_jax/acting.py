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


def params_spec(trainer, num_members: int) -> dict:
  """What restoring a run's acting params needs, written beside its checkpoints
  (``run_folder.PARAMS_SPEC``) so that ``load_params`` builds no environment."""
  return {"obs_size": trainer.task.obs_size, "action_size": trainer.task.action_size,
          "hidden_sizes": list(trainer.config.hidden_sizes), "num_outputs": trainer.networks.num_outputs,
          "behaviour_algos": list(trainer.behaviour_algos), "member_tasks": list(trainer.member_tasks),
          "members": num_members}


def _saved_params_spec(run_dir: Path, config, grid, members) -> dict:
  """The run's params_spec.json; for a run folder written before it existed, the same built from
  the run's trainer (which builds the task's environment)."""
  from mqes_jax import run_folder

  path = run_dir / run_folder.PARAMS_SPEC
  if path.exists():
    return json.loads(path.read_text())
  from mqes_jax.members import behaviour_algos, member_tasks
  from mqes_jax.train import make_trainer

  trainer = make_trainer(config, behaviour_algos=behaviour_algos(grid), member_tasks=member_tasks(grid))
  return params_spec(trainer, len(members))


def load_params(run_dir, seed: int | None = None, point: dict | None = None) -> ActingParams:
  """``ActingParams`` of one member of a finished (or checkpointed) run; default: its first seed.

  point: for a run with a grid, the grid point of the member (e.g. ``{"algo": "mqes_q"}`` or
  ``{"exploration_ratio": 0.4}``; in a program of a task and its sparse variant, e.g. ``{"task":
  "sparse_ant", "algo": "sac"}``); the returned params carry that member's algorithm and settings.
  """
  from mqes_jax import checkpoint
  from mqes_jax.config import TrainConfig
  from mqes_jax.members import grid_members, member_config, pick_member

  run_dir = Path(run_dir)
  record = json.loads((run_dir / "config.json").read_text())
  config, grid = TrainConfig.from_dict(record), record.get("grid") or None
  members = grid_members(config, grid)
  index = pick_member(members, grid, seed, point, where=str(run_dir))
  spec = _saved_params_spec(run_dir, config, grid, members)
  if spec["members"] != len(members):
    raise ValueError(f"{run_dir}: params_spec.json counts {spec['members']} members, config.json {len(members)}")
  obs_size, action_size = spec["obs_size"], spec["action_size"]
  nets = _networks(obs_size, action_size, tuple(spec["hidden_sizes"]), spec["num_outputs"])
  keys = jax.random.split(jax.random.key(0), len(members))
  like = {"actor": jax.eval_shape(jax.vmap(nets.actor_init), keys),
          "critic": jax.eval_shape(jax.vmap(nets.critic_init), keys)}
  params = checkpoint.restore_acting_params(run_dir, like)
  pick = lambda tree: jax.tree.map(lambda x: jnp.asarray(x[index]), tree)
  config = member_config(config, members[index])
  critic = pick(params["critic"])
  if get_algorithm(config.algo).critic == "scalar" and nets.num_outputs > 1:
    # a scalar member of a quantile program: its critic is output 0 of the padded head
    scalar = _networks(obs_size, action_size, tuple(spec["hidden_sizes"]), 1)
    critic = slice_outputs(critic, jax.eval_shape(scalar.critic_init, jax.random.key(0)))
  return acting_params_from_state(config, obs_size, action_size, pick(params["actor"]), critic)
