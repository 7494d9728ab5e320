"""Members of a run: every grid point x every seed, one vmapped program.

A member is labelled ``{"seed": id, **point}``. A grid point varies traced hyperparameters (one
program serves them all), and may also name "algo" (members differ in behaviour policy and critic
losses: ``SeedState.behaviour_index``) or "task" (a task and its sparse variant step one
environment, and members differ in the reward they learn from: ``SeedState.task_index``). This
module builds, checks and indexes members; the runner, the sweep and ``acting.load_params`` use it.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence

import jax
import jax.numpy as jnp

from mqes_jax.algorithms import get_algorithm
from mqes_jax.config import ExplorationSettings, LearningHyperparams, TrainConfig, config_from_flat
from mqes_jax.envs import check_task_name
from mqes_jax.envs.sparse import reward_variants
from mqes_jax.errors import UserError

GRID_ALGO = "algo"
"""Grid field naming a member's algorithm (scalar critics live as output 0 of quantile ones)."""
GRID_TASK = "task"
"""Grid field naming a member's task: a task or its sparse variant, stepped as one environment."""


def traced_field_names() -> dict[str, str]:
  """Names a grid may vary (traced, so a grid shares one program), and where each lives."""
  names = {f.name: "learning" for f in dataclasses.fields(LearningHyperparams)}
  names |= {f.name: "exploration" for f in dataclasses.fields(ExplorationSettings)
            if f.metadata.get("pytree_node", True)}
  return names


def _named(points: Sequence[dict] | None, field: str) -> tuple[str, ...] | None:
  names = [p[field] for p in points or [] if field in p]
  if not names:
    return None
  if len(names) != len(points):
    raise ValueError(f"grid field {field!r} must be set in every grid point or in none")
  return tuple(dict.fromkeys(names))


def behaviour_algos(points: Sequence[dict] | None) -> tuple[str, ...] | None:
  """The algorithms that grid points (or members) name under "algo", in first-seen order (None:
  they name none)."""
  return _named(points, GRID_ALGO)


def member_tasks(points: Sequence[dict] | None) -> tuple[str, ...] | None:
  """The tasks that grid points (or members) name under "task", in first-seen order (None: none)."""
  return _named(points, GRID_TASK)


def check_behaviour_algos(algo: str, names) -> tuple[str, ...]:
  """The algorithms whose members one program runs (default: ``algo`` alone), checked."""
  names = tuple(names or (algo,))
  for name in names:
    get_algorithm(name)
  if len(set(names)) != len(names):
    raise ValueError(f"behaviour algorithms repeat: {names}")
  return names


def check_member_tasks(task: str, names) -> tuple[tuple[str, ...], str, tuple[bool, ...]]:
  """The tasks whose members one program runs (default: ``task`` alone), the task whose environment
  steps them, and per task whether its reward is that environment's dense reward; checked."""
  names = tuple(names or (task,))
  for name in names:
    check_task_name(name)
  if task not in names:
    raise ValueError(f"the run's task {task!r} must be one of its members' tasks {list(names)}")
  env_task, dense = reward_variants(names)
  return names, env_task, dense


def grid_members(config: TrainConfig, grid: Sequence[dict] | None = None) -> list[dict]:
  """The vmapped members of a run: every grid point x every seed, as labels {"seed": id, **point};
  every grid field and value checked (``UserError`` / ``ValueError``) before anything compiles."""
  valid = traced_field_names()
  for point in grid or []:
    for name in point:
      if name not in valid and name not in (GRID_ALGO, GRID_TASK):
        raise ValueError(f"grid field {name!r} is not a traced hyperparameter; valid: "
                         f"{', '.join([*valid, GRID_ALGO, GRID_TASK])}")
  for point in grid or []:  # every grid value in its field's range, as a config's
    try:
      config_from_flat({k: v for k, v in point.items() if k in valid}, config).validate()
    except ValueError as e:
      raise UserError(f"grid point {json.dumps(point)}: {e}") from None
  names = behaviour_algos(grid)
  if names:
    check_behaviour_algos(config.algo, names)
  tasks = member_tasks(grid)
  if tasks:
    check_member_tasks(config.task, tasks)
  return [{"seed": config.seed + i, **point} for point in (grid or [{}]) for i in range(config.seeds)]


def shared_program_grid(grid: Sequence[dict], tasks: Sequence[str], algos: Sequence[str]) -> tuple[dict, ...]:
  """The grid of one program shared by ``tasks`` x ``algos``: each point once per (task, algo),
  labelled by what varies among them (a lone task or algorithm is the config's, not a label)."""
  labels = [({GRID_TASK: t} if len(tasks) > 1 else {}) | ({GRID_ALGO: a} if len(algos) > 1 else {})
            for t in tasks for a in algos]
  return tuple({**p, **label} for p in (grid or ({},)) for label in labels)


def member_inputs(config: TrainConfig, members: Sequence[dict]):
  """Keys and per-member traced settings, stacked along the member axis: ``(keys, learning,
  exploration, behaviour_index, task_index)``, the arguments of a vmapped ``Trainer.init``."""
  where = traced_field_names()

  def settings(m, group, base):
    return base.replace(**{k: v for k, v in m.items() if where.get(k) == group})

  def stack(trees):
    return jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v, jnp.float32) for v in x]), *trees)

  keys = jnp.stack([jax.random.key(m["seed"]) for m in members])
  learning = stack([settings(m, "learning", config.learning) for m in members])
  exploration = stack([settings(m, "exploration", config.exploration) for m in members])
  names = behaviour_algos(members) or (config.algo,)  # the order make_trainer's behaviour_algos get
  index = jnp.asarray([names.index(m.get(GRID_ALGO, config.algo)) for m in members], jnp.int32)
  tasks = member_tasks(members) or (config.task,)  # and its member_tasks
  task_index = jnp.asarray([tasks.index(m.get(GRID_TASK, config.task)) for m in members], jnp.int32)
  return keys, learning, exploration, index, task_index


def pick_member(members: Sequence[dict], grid: Sequence[dict] | None, seed: int | None = None,
                point: dict | None = None, where: str = "the run") -> int:
  """Index of the one member with ``seed`` (default: the first seed) at grid ``point``.

  Raises:
    ValueError: the seed is not a member's, or the point does not pick exactly one member.
  """
  seed_ids = list(dict.fromkeys(m["seed"] for m in members))
  seed = seed_ids[0] if seed is None else seed
  if seed not in seed_ids:
    raise ValueError(f"seed {seed} is not in run {where} (its seeds: {seed_ids})")
  points = [dict(p) for p in grid or [{}]]
  if point is None and len(points) > 1:
    raise ValueError(f"run {where} has a grid: give point= one of {points}")
  chosen = [i for i, m in enumerate(members)
            if m["seed"] == seed and all(m.get(k) == v for k, v in (point or {}).items())]
  if len(chosen) != 1:
    raise ValueError(f"point {point} does not pick one member of run {where}; its grid points: {points}")
  return chosen[0]


def member_config(config: TrainConfig, member: dict) -> TrainConfig:
  """The config of one member alone: its algorithm, task and exploration settings."""
  where = traced_field_names()
  exploration = config.exploration.replace(
      **{k: v for k, v in member.items() if where.get(k) == "exploration"})
  return dataclasses.replace(config, algo=member.get(GRID_ALGO, config.algo),
                             task=member.get(GRID_TASK, config.task), exploration=exploration)


def member_key(row: dict, label: dict) -> str:
  """The member a metrics row (or a member label) belongs to, as a hashable key; ``label`` is any
  member's label, naming the fields that tell members apart."""
  return json.dumps({k: row[k] for k in label})


def member_name(member: dict) -> str:
  """"seed 3", or "seed 3 (learning_rate=0.1)" for a grid point's member."""
  point = ", ".join(f"{k}={v}" for k, v in member.items() if k != "seed")
  return f"seed {member['seed']}" + (f" ({point})" if point else "")
