"""Environments: Brax's and Gymnasium's tasks, physics backends, time limits, auto-reset, variants."""

from mqes_jax.envs.tasks import (
    CPU_MAX_PHYSICS_BATCH,
    DEFAULT_EPISODE_LENGTH,
    Task,
    check_physics_task,
    check_task_name,
    make_task,
    physics_group_size,
    register_task,
    task_backend,
    task_descriptions,
    task_names,
    task_spec,
)
from mqes_jax.envs.time_limit import (
    EpisodeFns,
    EpisodeState,
    StepInfo,
    Transition,
    make_episode_fns,
)

__all__ = [
    "CPU_MAX_PHYSICS_BATCH",
    "DEFAULT_EPISODE_LENGTH",
    "EpisodeFns",
    "EpisodeState",
    "StepInfo",
    "Task",
    "Transition",
    "check_physics_task",
    "check_task_name",
    "make_episode_fns",
    "make_task",
    "physics_group_size",
    "register_task",
    "task_backend",
    "task_descriptions",
    "task_names",
    "task_spec",
]
