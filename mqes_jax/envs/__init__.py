"""Environments: Brax MJX tasks with time limits, auto-reset and the task variants."""

from mqes_jax.envs.tasks import (
    CPU_MAX_PHYSICS_BATCH,
    DEFAULT_EPISODE_LENGTH,
    Task,
    check_physics_task,
    check_task_name,
    make_task,
    physics_group_size,
    register_task,
    task_descriptions,
    task_names,
)
from mqes_jax.envs.time_limit import EpisodeFns, EpisodeState, StepInfo, Transition, make_episode_fns

__all__ = [
    "CPU_MAX_PHYSICS_BATCH",
    "DEFAULT_EPISODE_LENGTH",
    "EpisodeState",
    "StepInfo",
    "Task",
    "Transition",
    "check_physics_task",
    "check_task_name",
    "EpisodeFns",
    "make_episode_fns",
    "make_task",
    "physics_group_size",
    "register_task",
    "task_descriptions",
    "task_names",
]
