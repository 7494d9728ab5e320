"""Sparse-reward MuJoCo tasks (paper Sec. 5.3, Appendix E).

The reward is 1.0 on a step whose per-step progress quantity reaches the task's threshold
(``quantity >= threshold``), else 0.0, so a 100-step episode returns at most 100. The dense
reward and all its components (healthy bonus, control and contact costs) are left out of it
entirely: the sparse reward is the indicator alone. The base environment's dynamics, observation
and termination are kept unchanged (Hopper, Walker2d, Ant and Humanoid still end when unhealthy).

Per-step quantity, per task (the paper does not say which; these are the readings of
``docs/protocol.md``, each taken from the state rather than recomputed from the physics):

=================  ==========================================================================
sparse_ant          forward (x) velocity of the torso, ``metrics['x_velocity']`` of Brax's Ant:
                    (torso x after - torso x before) / dt. The quantity Ant's dense forward
                    reward is built from.
sparse_hopper       forward (x) velocity of the torso, ``metrics['x_velocity']`` (same formula).
sparse_halfcheetah  forward (x) velocity of the torso, ``metrics['x_velocity']`` (same formula).
sparse_walker2d     forward (x) velocity of the torso, ``metrics['x_velocity']`` (same formula).
sparse_humanoid     forward (x) velocity of the centre of mass, ``metrics['x_velocity']``: Brax's
                    Humanoid (like gym's) measures progress by its centre of mass, not the torso.
                    The raw velocity, without the dense reward's 1.25 weight.
sparse_humanoid-    upward progress of the torso, (torso z after - torso z before) / dt, read
standup             from the pipeline states before and after the step. Brax's own
                    ``metrics['reward_linup']`` is z_after / dt (the height, not progress), so a
                    threshold on it would reward lying at a given height rather than rising.
=================  ==========================================================================

Forward velocity is the "move distance per step" divided by dt, the quantity the walkers' dense
rewards are built from; for HumanoidStandup, whose dense reward is about height, it is the rise
per step divided by dt.

Thresholds (``sparse_thresholds``): ``"paper"``, the paper's Table 2 values, on the same per-step
quantity; or ``"calibrated"``, the paper's rule (99.9% quantile of the per-step quantity under
untrained behaviour) re-run by ``mqes-jax calibrate-sparse`` and recorded, with the command that
made them, in ``sparse_thresholds.json``. Gymnasium's sparse tasks (the paper's own tasks) default
to the paper's; Brax's (other models) to the calibrated ones. The rule cannot re-derive the
paper's numbers on its tasks (``docs/gym_tasks.md``), so reproducing its sparse tasks means using
them.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp

THRESHOLDS_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "sparse_thresholds.json")

_PAPER = {  # the paper's Table 2 (gym v2 tasks)
    "ant": 0.13,
    "hopper": 0.605,
    "halfcheetah": 3.5,
    "walker2d": 0.525,
    "humanoid": 0.17,
    "humanoidstandup": 0.18,
}
PAPER_THRESHOLDS = _PAPER | {f"gym_{k}": v for k, v in _PAPER.items()}
"""The paper's threshold of each base task, Brax's and Gymnasium's versions alike."""

SPARSE_BASES = tuple(PAPER_THRESHOLDS)


def sparse_name(base: str) -> str:
  """``hopper`` -> ``sparse_hopper``; ``gym_hopper`` -> ``gym_sparse_hopper``."""
  return f"gym_sparse_{base[4:]}" if base.startswith("gym_") else f"sparse_{base}"


def _metric(name: str) -> Callable:
  def quantity(env, prev_state, next_state):
    del env, prev_state
    return next_state.metrics[name]

  return quantity


def _torso_rise(env, prev_state, next_state):
  z0 = prev_state.pipeline_state.x.pos[0, 2]
  z1 = next_state.pipeline_state.x.pos[0, 2]
  return (z1 - z0) / env.dt


QUANTITIES: dict[str, tuple[Callable, str]] = {
    "ant": (_metric("x_velocity"), "torso forward (x) velocity, metrics['x_velocity']"),
    "hopper": (_metric("x_velocity"), "torso forward (x) velocity, metrics['x_velocity']"),
    "halfcheetah": (_metric("x_velocity"), "torso forward (x) velocity, metrics['x_velocity']"),
    "walker2d": (_metric("x_velocity"), "torso forward (x) velocity, metrics['x_velocity']"),
    "humanoid": (_metric("x_velocity"), "centre-of-mass forward (x) velocity, metrics['x_velocity']"),
    "humanoidstandup": (_torso_rise, "torso upward velocity, (z_after - z_before) / dt"),
    # Gymnasium's tasks report their velocities as metrics (envs/gym_tasks.py), from float64 positions.
    "gym_ant": (_metric("x_velocity"), "torso forward (x) velocity, (x_after - x_before) / dt"),
    "gym_hopper": (_metric("x_velocity"), "torso forward (x) velocity, (x_after - x_before) / dt"),
    "gym_halfcheetah": (_metric("x_velocity"), "torso forward (x) velocity, (x_after - x_before) / dt"),
    "gym_walker2d": (_metric("x_velocity"), "torso forward (x) velocity, (x_after - x_before) / dt"),
    "gym_humanoid": (_metric("x_velocity"), "centre-of-mass forward (x) velocity, as Humanoid-v5's reward"),
    "gym_humanoidstandup": (_metric("z_velocity"), "torso upward velocity, (z_after - z_before) / dt"),
    # not a paper task: the pure-JAX test task, rewarded within POINT_MASS_RADIUS of its goal
    "point_mass": (lambda env, prev, nxt: -nxt.metrics["distance"], "minus the distance to the goal"),
}
POINT_MASS_RADIUS = 0.2
"""sparse_point_mass's fixed threshold (-distance >= -radius); a test task, not calibrated."""


def strip_sparse(task: str) -> str:
  """``sparse_ant`` -> ``ant``, ``gym_sparse_ant`` -> ``gym_ant``; other names unchanged."""
  if task.startswith("gym_sparse_"):
    return "gym_" + task[len("gym_sparse_"):]
  return task.removeprefix("sparse_")


def base_name(task: str) -> str:
  """``sparse_ant`` or ``ant`` -> ``ant`` (``gym_sparse_ant`` -> ``gym_ant``); raises a ValueError for
  tasks without a sparse version."""
  name = strip_sparse(task)
  if name not in QUANTITIES:
    raise ValueError(f"no sparse version of {task!r}; choose from: "
                     + ", ".join(sorted(SPARSE_BASES) + [sparse_name(b) for b in sorted(SPARSE_BASES)]))
  return name


def progress(base: str, env, prev_state, next_state) -> jax.Array:
  """The per-step quantity of ``base`` for the Brax step ``prev_state -> next_state`` (float32)."""
  fn, _ = QUANTITIES[base]
  return jnp.asarray(fn(env, prev_state, next_state), jnp.float32)


def load_thresholds(path: str = THRESHOLDS_FILE) -> dict:
  """The recorded calibrations: ``{base: {threshold, quantile, num_samples, seed, command, ...}}``."""
  if not os.path.exists(path):
    return {}
  with open(path) as f:
    return json.load(f).get("tasks", {})


def default_thresholds(base: str) -> str:
  """The thresholds a sparse task uses unless told: the paper's for Gymnasium's tasks (the paper's
  own tasks), our calibration for Brax's (other models than the paper's)."""
  return "paper" if base.startswith("gym_") else "calibrated"


def threshold(base: str, kind: str | None = None) -> float:
  """The threshold of ``base``'s sparse task: ``"paper"`` (Table 2, on the same per-step quantity)
  or ``"calibrated"`` (``sparse_thresholds.json``); None: ``default_thresholds(base)``."""
  kind = default_thresholds(base) if kind is None else kind
  if kind == "paper":
    return PAPER_THRESHOLDS[base]
  if kind != "calibrated":
    raise ValueError(f"unknown sparse_thresholds {kind!r}; valid: paper, calibrated")
  entry = load_thresholds().get(base)
  if entry is None:
    raise ValueError(f"no calibrated threshold for {sparse_name(base)} in {THRESHOLDS_FILE}; "
                     f"run: mqes-jax calibrate-sparse --task {base} --write")
  return float(entry["threshold"])


def SparseReward(env, base: str, threshold_value):
  """Returns the Brax wrapper of ``env`` whose reward is ``1[progress >= threshold_value]``.

  ``threshold_value`` may be a Python float or a traced scalar. ``state.metrics`` gains
  ``sparse_progress`` (the quantity) and ``dense_reward`` (the base env's reward, for diagnostics
  only; it never enters the sparse reward). The class is created on first use so that importing
  this module (done by the task registry) does not import Brax.
  """
  return _sparse_class()(env, base, threshold_value)


_CLASS = None


def _sparse_class():
  global _CLASS
  if _CLASS is not None:
    return _CLASS
  from brax.envs.base import Wrapper

  class SparseRewardWrapper(Wrapper):
    def __init__(self, env, base, threshold_value):
      super().__init__(env)
      if base not in QUANTITIES:
        raise ValueError(f"no sparse quantity for {base!r}")
      self.base = base
      self.threshold = threshold_value

    def reset(self, rng):
      state = self.env.reset(rng)
      zero = jnp.zeros((), jnp.float32)
      metrics = {**state.metrics, "sparse_progress": zero, "dense_reward": jnp.asarray(state.reward, jnp.float32)}
      return state.replace(reward=zero, metrics=metrics)

    def step(self, state, action):
      # A copy of the metrics: Brax's step updates the dict it is given in place.
      next_state = self.env.step(state.replace(metrics=dict(state.metrics)), action)
      quantity = progress(self.base, self.env, state, next_state)
      reward = (quantity >= self.threshold).astype(jnp.float32)
      metrics = {**next_state.metrics, "sparse_progress": quantity,
                 "dense_reward": jnp.asarray(next_state.reward, jnp.float32)}
      return next_state.replace(reward=reward, metrics=metrics)

  _CLASS = SparseRewardWrapper
  return _CLASS


def make_sparse(base_env, base: str, threshold_value: float | None = None, kind: str | None = None):
  """``base_env`` (the task ``base``'s environment) with the threshold given, else ``kind``'s
  (``threshold``)."""
  thr = threshold(base, kind) if threshold_value is None else threshold_value
  return SparseReward(base_env, base, thr)


def reward_variants(tasks) -> tuple[str, tuple[bool, ...]]:
  """For tasks that differ only in their reward (a task and its sparse variant: the same model,
  observations and termination), the task whose environment steps them all and, per task, whether
  its reward is that environment's ``metrics['dense_reward']`` (the base task's own reward, which the
  sparse wrapper keeps) rather than its reward. One batched physics call then serves both.
  Raises a ValueError naming the valid combinations otherwise."""
  tasks = tuple(tasks)
  bases = {strip_sparse(t) for t in tasks}
  base = next(iter(bases))
  if len(tasks) == 1:
    return tasks[0], (False,)
  if len(bases) != 1 or base not in QUANTITIES or len(set(tasks)) != len(tasks):
    raise ValueError(f"tasks {list(tasks)} cannot share one environment: only a task and its sparse variant can "
                     f"(e.g. ant and sparse_ant); bases with a sparse variant: {', '.join(sorted(QUANTITIES))}")
  return sparse_name(base), tuple(t == base for t in tasks)


_SHORT = {
    "ant": "torso x velocity", "hopper": "torso x velocity", "halfcheetah": "torso x velocity",
    "walker2d": "torso x velocity", "humanoid": "centre-of-mass x velocity",
    "humanoidstandup": "torso z velocity",
}


def register_all(register_task, task_spec) -> None:
  entries = load_thresholds()
  for base in SPARSE_BASES:
    thr = entries.get(base, {}).get("threshold")
    calibrated = f"calibrated {thr:.3g}" if thr is not None else "not calibrated yet"
    paper = f"paper {PAPER_THRESHOLDS[base]}"
    shown = (f"{paper} (default; {calibrated})" if default_thresholds(base) == "paper"
             else f"{calibrated} (default; {paper})")
    spec = task_spec(base)
    register_task(
        sparse_name(base),
        lambda options, definition, b=base, build=spec.build: make_sparse(
            build(options, definition), b, kind=definition.sparse_thresholds),
        f"Sparse {base}: reward 1 on a step with {_SHORT[base.removeprefix('gym_')]} >= the "
        f"threshold, {shown}, else 0.",
        source=spec.source, backends=spec.backends,
    )
