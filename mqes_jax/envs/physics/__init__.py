"""Physics backends: what steps a Gymnasium task's MuJoCo model inside the compiled loop.

A backend turns a model into two pure, vmappable functions of one simulation:

* ``reset(qpos_offset, qvel_offset) -> (state, readout)``: the model's initial pose plus the
  offsets (the task's reset noise), then ``mj_forward``, as Gymnasium's ``set_state`` does;
* ``step(state, ctrl) -> (state, readout, unstable)``: ``frame_skip`` calls of ``mj_step`` with
  ``ctrl`` held, as Gymnasium's ``do_simulation`` does.

``readout`` holds the MjData fields the task reads (``Readout``), taken after the call as
Gymnasium reads them. The loop, the buffer and the algorithms never see which backend runs.

Backends (``PHYSICS_BACKENDS``):

* ``mjx``: MuJoCo XLA, float32, traced into the program like any JAX function.
* ``mujoco``: MuJoCo C in float64 on the host's cores (``mujoco.batch``), called through
  ``jax.pure_callback``; one call steps every simulation of the batch (of a device's shard of the
  members, in a sharded run: each device makes its own call, on threads of its own). Inside
  ``during_host_step`` it splits the call into a start and an end, with the context's device work
  traced between them, so that the device computes while the host steps.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
from flax import struct

PHYSICS_BACKENDS = ("mjx", "mujoco")


@dataclasses.dataclass
class DuringStep:
  """Device work to trace into the next host physics step (``during_host_step``): ``fn(args)``.
  ``result`` is its output once a backend traced it; None where none did (``mjx``: nothing to
  overlap)."""

  fn: Callable
  args: Any
  result: Any = None
  taken: bool = False


_during: list[DuringStep] = []  # trace-time only: the open ``during_host_step`` contexts


@contextlib.contextmanager
def during_host_step(fn: Callable, args):
  """Traces ``fn(args)`` inside the next host physics step traced in this context, between the
  call that starts the host's step and the one that waits for it, so that the device computes it
  while the host steps; yields the ``DuringStep`` that then holds its result.

  Nothing but scheduling changes: ``fn`` sees only ``args`` (which must not depend on the step),
  and the step's results do not depend on ``fn``."""
  job = DuringStep(fn, args)
  _during.append(job)
  try:
    yield job
  finally:
    _during.remove(job)


def take_during_step() -> DuringStep | None:
  """The innermost open ``during_host_step`` not yet traced (the backend that traces it marks it
  taken), or None."""
  for job in reversed(_during):
    if not job.taken:
      job.taken = True
      return job
  return None

# MjData fields computed only by mj_rnePostConstraint, which Gymnasium calls after every step.
POST_CONSTRAINT_FIELDS = frozenset({"cfrc_ext", "cfrc_int", "cacc"})


@struct.dataclass
class Readout:
  """MjData fields after a call: ``hi`` is each field in float32, ``lo`` the float64 remainder.

  ``hi + lo`` carries a float64 value to about 48 bits, so that a difference of two nearby
  positions (a velocity over one control step) keeps float32 precision relative to the difference,
  as Gymnasium's float64 arithmetic does. The MJX backend is float32 throughout: its ``lo`` is 0."""

  hi: dict
  lo: dict

  def __getitem__(self, name: str) -> jax.Array:
    return self.hi[name]


def displacement(before: Readout, after: Readout, name: str) -> jax.Array:
  """``after[name] - before[name]`` from the float64 values, rounded once to float32."""
  return (after.hi[name] - before.hi[name]) + (after.lo[name] - before.lo[name])


class PhysicsOptions(NamedTuple):
  """How to step a task's model: the backend and its settings."""

  backend: str = "mujoco"
  iterations: int | None = None
  """Constraint solver iterations (None: the model's own)."""
  ls_iterations: int | None = None
  """Solver line-search iterations (None: the model's own)."""
  threads: int | None = None
  """Host threads of each ``mujoco.batch.Batch`` of the ``mujoco`` backend (None: all cores; a
  sharded run passes ``threads_per_shard``'s)."""


def check_backend(backend: str) -> None:
  if backend not in PHYSICS_BACKENDS:
    raise ValueError(f"unknown physics backend {backend!r}; valid: {', '.join(PHYSICS_BACKENDS)}")


def threads_per_shard(threads: int | None, local_shards: int) -> int:
  """Host threads that step each of a host's ``local_shards`` shards of the members on the
  ``mujoco`` backend: ``threads`` as given, or (None) the host's cores divided evenly among the
  shards, at least one each."""
  if threads is not None:
    return threads
  return max(1, (os.cpu_count() or 1) // max(1, local_shards))


def make_physics(model, readouts: tuple[str, ...], frame_skip: int, options: PhysicsOptions) -> Any:
  """The backend ``options.backend`` for ``model`` (an ``mujoco.MjModel``, not modified)."""
  check_backend(options.backend)
  model = _with_solver(model, options.iterations, options.ls_iterations)
  if options.backend == "mjx":
    from mqes_jax.envs.physics.mjx_backend import MjxPhysics

    return MjxPhysics(model, readouts, frame_skip)
  from mqes_jax.envs.physics.mujoco_backend import MujocoPhysics

  return MujocoPhysics(model, readouts, frame_skip, options.threads)


def host_batches(env):
  """The host side of ``env``'s physics (through any wrappers) on the mujoco backend, whose
  ``host_seconds`` and ``step_seconds_by_size`` count the time spent in MuJoCo; None on MJX."""
  physics = getattr(getattr(env, "unwrapped", env), "physics", None)
  return getattr(physics, "host", None)


def _with_solver(model, iterations, ls_iterations):
  import copy

  if iterations is None and ls_iterations is None:
    return model
  model = copy.copy(model)
  if iterations is not None:
    model.opt.iterations = iterations
  if ls_iterations is not None:
    model.opt.ls_iterations = ls_iterations
  return model


def field_shapes(model, names) -> dict[str, tuple[int, ...]]:
  """Per-simulation shapes of MjData fields."""
  import mujoco

  data = mujoco.MjData(model)
  return {n: tuple(getattr(data, n).shape) for n in names}

