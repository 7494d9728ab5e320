"""Task registry: Brax environments on the MJX backend, by name, with the paper's time limit.

A task is built by a function returning a Brax ``Env``; variants (sparse rewards, observation
noise) are Brax wrappers registered here under their own names, so every name works wherever a
task is accepted (train, sweeps, calibration).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import warnings
from collections.abc import Callable
from typing import NamedTuple

import jax

from mqes_jax.envs.physics import PhysicsOptions, check_backend
from mqes_jax.envs.time_limit import make_episode_fns

DEFAULT_EPISODE_LENGTH = 100  # the paper's maximum episode length (Table 1)

GYM_VERSIONS = ("v5", "v2")
"""Definitions of the gym_* tasks: Gymnasium's current v5, or gym's v2 that the paper ran
(``envs/gym_tasks.py``)."""
SPARSE_THRESHOLDS = ("paper", "calibrated")
"""Thresholds of the sparse tasks: the paper's Table 2 values, or our calibration of its rule
(``envs/sparse.py``)."""


class TaskDefinition(NamedTuple):
  """Which definition of a task to build: the gym_* tasks' version and the sparse tasks'
  thresholds (None: the task's own, ``sparse.default_thresholds``)."""

  gym_version: str = "v5"
  sparse_thresholds: str | None = None


@dataclasses.dataclass(frozen=True)
class TaskSpec:
  name: str
  build: Callable[[PhysicsOptions, str], object]
  """``build(physics_options, definition: TaskDefinition)`` returns the environment (already wrapped
  for variants)."""
  description: str
  source: str = "Brax"
  """Where the task's definition comes from: Brax, Gymnasium, or JAX (a test task)."""
  backends: tuple[str, ...] = ("mjx",)
  """Physics backends that can step it, the default first (empty: no physics engine)."""

  @property
  def has_model(self) -> bool:
    """Whether the task steps a MuJoCo model whose solver settings apply."""
    return bool(self.backends)


_TASKS: dict[str, TaskSpec] = {}


def register_task(name: str, build: Callable, description: str, source: str = "Brax",
                  backends: tuple[str, ...] = ("mjx",)) -> None:
  """Registers ``build(physics_options, definition) -> env`` under ``name``."""
  _TASKS[name] = TaskSpec(name=name, build=build, description=description, source=source, backends=backends)


def task_spec(name: str) -> TaskSpec:
  check_task_name(name)
  return _TASKS[name]


def task_names() -> list[str]:
  return sorted(_TASKS)


def task_descriptions() -> dict[str, str]:
  return {n: _TASKS[n].description for n in task_names()}


def check_task_name(name: str) -> None:
  """Raises a ValueError naming the valid tasks; cheap, called before anything compiles."""
  if name not in _TASKS:
    raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(task_names())}")


def check_physics_task(name: str) -> None:
  """Raises a ValueError unless the task steps a MuJoCo model (the solver settings apply to it)."""
  check_task_name(name)
  if not _TASKS[name].has_model:
    raise ValueError(f"task {name!r} has no MuJoCo model, so physics_iterations and physics_ls_iterations do not "
                     f"apply; tasks with one: {', '.join(n for n in task_names() if _TASKS[n].has_model)}")


def task_backend(name: str, physics: str | None) -> str | None:
  """The backend that steps ``name`` (``physics``, or the task's default when None), checked;
  None for a task without physics. Raises a ValueError naming the task's backends."""
  spec = task_spec(name)
  if physics is None:
    return spec.backends[0] if spec.backends else None
  check_backend(physics)
  if physics not in spec.backends:
    gym_name = f"gym_{name}"  # gym_hopper, gym_sparse_hopper, gym_stochastic_ant, ...
    hint = ""
    if spec.source == "Brax" and gym_name in _TASKS:
      hint = f"; its Gymnasium version runs on both ({gym_name})"
    elif spec.source == "Gymnasium":
      hint = " (its model uses MuJoCo's PGS solver, which MJX does not implement)"
    raise ValueError(f"task {name!r} cannot run on physics={physics!r}; its backends: "
                     f"{', '.join(spec.backends) or 'none (no physics engine)'}{hint}")
  return physics


# jaxlib 0.10.2's batched CPU LAPACK kernels (the Cholesky factorisations of MJX's solver and mass
# matrix) split a large batch over XLA's intra-op thread pool and block a pool thread until it is
# done; when as many such calls run at once as the pool has threads, nothing is left to do the
# work, and the program hangs (all threads parked in jax::ParallelBatchMap, 0% CPU, forever). On a
# 2-core CPU batches of 220-1000 hung and batches of <= 100 never did
# (benchmarks/results/cpu-lapack-hang-20261215/). So on a CPU, MJX physics is stepped at most this
# many environments per batched call.
CPU_MAX_PHYSICS_BATCH = 50


def physics_group_size(name: str, envs_per_member: int, backend: str | None = None,
                       physics: str | None = None) -> int | None:
  """Members whose environments one batched physics call may step (None: all of them).

  A cap only on a CPU and for a task on MJX (``CPU_MAX_PHYSICS_BATCH``); GPUs solve without LAPACK's
  thread pool, the mujoco backend steps every simulation in one host call, and point_mass has no
  physics."""
  backend = backend or jax.default_backend()
  if backend != "cpu" or task_backend(name, physics) != "mjx":
    return None
  return max(1, CPU_MAX_PHYSICS_BATCH // max(1, envs_per_member))


def set_solver(env, iterations: int | None = None, ls_iterations: int | None = None):
  """Sets the MJX solver's iterations and line-search steps of ``env``'s model in place (None: keep)."""
  base = env.unwrapped  # variants are wrappers; the model lives on the innermost Brax env
  replace = {k: v for k, v in (("opt.iterations", iterations), ("opt.ls_iterations", ls_iterations)) if v is not None}
  if replace:
    base.sys = base.sys.tree_replace(replace)
  return env


def place_mjx_on_local_device() -> None:
  """Under jax.distributed, makes MJX default to this process's first device.

  MJX puts a model (and data) on ``jax.devices()[0]`` unless given a device, and Brax gives none;
  with several processes that is process 0's device, so every other process's Brax model would
  hold arrays it cannot read (the first compile then fails: "Closing over jax.Array that spans
  non-addressable devices"). MJX has no setting for this default, so its public constructors are
  wrapped, once; a single process is left untouched."""
  if jax.process_count() == 1:
    return
  from mujoco import mjx

  for name, device_arg in (("put_model", 1), ("make_data", 1), ("put_data", 2)):  # device's position
    make = getattr(mjx, name)
    if getattr(make, "on_local_device", False):
      continue

    def on_local_device(*args, _make=make, _at=device_arg, **kwargs):
      if len(args) <= _at and kwargs.get("device") is None:
        kwargs["device"] = jax.local_devices()[0]
      return _make(*args, **kwargs)

    on_local_device.on_local_device = True
    setattr(mjx, name, on_local_device)


@contextlib.contextmanager
def quiet_brax_import():
  """Brax's first import prints (to stdout) and warns about optional backends we do not use;
  stdout must stay clean for the CLI's JSON summary line."""
  with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
    warnings.simplefilter("ignore")
    import brax.envs  # noqa: F401

    yield


def brax_env(brax_name: str, **kwargs):
  with quiet_brax_import():  # imported lazily: brax's import is slow
    from brax import envs as brax_envs

    return brax_envs.get_environment(brax_name, backend="mjx", **kwargs)


class Task(NamedTuple):
  name: str
  env: object
  obs_size: int
  action_size: int
  episode_length: int
  reset: Callable
  """``reset(key) -> EpisodeState``"""
  step: Callable
  """``step(state, action, key) -> (EpisodeState, Transition, StepInfo)``; resets from ``reset(key)``"""
  step_to: Callable
  """``step_to(state, action, fresh) -> (EpisodeState, Transition, StepInfo)``; resets to ``fresh``"""
  advance: Callable
  """``advance(state, action, env.step(state.env_state, action), fresh)`` = ``step_to(state, action, fresh)``"""


def make_task(name: str, episode_length: int = DEFAULT_EPISODE_LENGTH, physics_iterations: int | None = None,
              physics_ls_iterations: int | None = None, physics: str | None = None,
              physics_threads: int | None = None, gym_version: str = "v5",
              sparse_thresholds: str | None = None) -> Task:
  """The task by name on ``physics`` (None: its default backend); ``physics_*`` override its
  model's solver settings (None: the task's own)."""
  backend = task_backend(name, physics)
  if (physics_iterations, physics_ls_iterations) != (None, None):
    check_physics_task(name)
  if backend == "mjx":
    place_mjx_on_local_device()
  options = PhysicsOptions(backend=backend or "mjx", iterations=physics_iterations,
                           ls_iterations=physics_ls_iterations, threads=physics_threads)
  spec = _TASKS[name]
  with quiet_brax_import():
    env = spec.build(options, TaskDefinition(gym_version, sparse_thresholds))
    if spec.source == "Brax":  # Gymnasium tasks take the solver settings through their backend
      env = set_solver(env, physics_iterations, physics_ls_iterations)
  reset, step, step_to, advance = make_episode_fns(env, episode_length)
  # Shapes by abstract evaluation: Brax's eager ``env.observation_size`` runs a real reset
  # (tens of seconds on CPU for MJX); ``eval_shape`` traces without compiling.
  obs_shape = jax.eval_shape(reset, jax.random.key(0)).obs.shape
  if len(obs_shape) != 1:
    raise ValueError(f"task {name!r} has observation shape {obs_shape}; only flat vectors are supported")
  return Task(
      name=name,
      env=env,
      obs_size=int(obs_shape[0]),
      action_size=int(env.action_size),
      episode_length=episode_length,
      reset=reset,
      step=step,
      step_to=step_to,
      advance=advance,
  )


_STANDARD = {
    "ant": "Ant (MJX): 8-dim action, quadruped locomotion.",
    "halfcheetah": "HalfCheetah (MJX): 6-dim action, planar running.",
    "hopper": "Hopper (MJX): 3-dim action, planar hopping; terminates when unhealthy.",
    "walker2d": "Walker2d (MJX): 6-dim action, planar walking; terminates when unhealthy.",
    "humanoid": "Humanoid (MJX): 17-dim action; terminates when the torso falls.",
    "humanoidstandup": "HumanoidStandup (MJX): 17-dim action, rewarded for raising the torso.",
    "pusher": "Pusher (MJX): 7-dim arm pushing an object to a goal.",
    "inverted_pendulum": "InvertedPendulum (MJX): 1-dim action; small task.",
    "inverted_double_pendulum": "InvertedDoublePendulum (MJX): 1-dim action; small task.",
    "reacher": "Reacher (MJX): 2-dim arm reaching a target; small task.",
}
for _name, _desc in _STANDARD.items():
  register_task(_name, lambda options, definition, _n=_name: brax_env(_n), _desc)


def _point_mass():
  from mqes_jax.envs.point_mass import PointMass

  return PointMass()


register_task("point_mass", lambda options, definition: _point_mass(),
              "Pure-JAX 2-D reaching (no physics engine); compiles in seconds, for tests.", source="JAX", backends=())


def _sparse_point_mass():
  from mqes_jax.envs import sparse

  return sparse.SparseReward(_point_mass(), "point_mass", -sparse.POINT_MASS_RADIUS)


register_task("sparse_point_mass", lambda options, definition: _sparse_point_mass(),
              "point_mass with reward 1 on a step within 0.2 of the goal, else 0 (for tests).", source="JAX",
              backends=())


# Gymnasium's MuJoCo v5 tasks, on both physics backends (the Humanoids' PGS solver: mujoco only).
def _register_gym_tasks() -> None:
  from mqes_jax.envs import gym_tasks

  for spec in gym_tasks.SPECS.values():
    backends = ("mujoco",) if spec.name in gym_tasks.PGS_TASKS else ("mujoco", "mjx")
    register_task(spec.name, lambda options, definition, _n=spec.name: gym_tasks.make_gym_env(
        _n, options, definition.gym_version),
                  spec.description, source="Gymnasium", backends=backends)


_register_gym_tasks()

# Task variants: sparse rewards (Sec. 5.3) and Stochastic Ant (Sec. 5.4.1), of the Brax and the
# Gymnasium tasks. Their modules import Brax only when a task is built, so registering stays cheap.
from mqes_jax.envs import sparse as _sparse
from mqes_jax.envs import stochastic_ant as _stochastic_ant

_sparse.register_all(register_task, task_spec)
_stochastic_ant.register_all(register_task, task_spec)
