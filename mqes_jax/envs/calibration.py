"""``mqes-jax calibrate-sparse``: a sparse task's threshold by the paper's rule (Sec. 5.3, App. E).

The threshold is the 99.9% quantile of the task's per-step quantity (see ``mqes_jax.envs.sparse``)
under untrained behaviour; the record also gives the untrained reward rate (the fraction of those
steps a threshold rewards) at the computed, the paper's and the recorded threshold. Untrained
behaviour here is exactly the training loop's warm-up: a
freshly initialised actor of the package (``make_networks(obs, act, (256, 256), 1)``) acting with
``tanh(mu + sigma * xi)``, on the base (dense) task with the same time limit and auto-reset as
training (an episode that terminates early is followed by a fresh one within its 100-step slot).

Sampling: ``policies`` independent fresh initialisations (so the quantile is over untrained
behaviour in general, not one particular initialisation), each running ``episodes / policies``
parallel 100-step episode slots; ``num_samples = episodes * 100`` per-step quantities. Everything,
the quantile included, is one jitted, vmapped program, a pure function of the seed's key.

The environments are stepped in vmapped chunks of at most ``MAX_BATCH`` (``lax.map`` over the
chunks): with jaxlib 0.10.2 on a CPU, one vmapped batch of ~1000 MJX environments intermittently
deadlocked XLA's thread pool inside the batched LAPACK Cholesky kernel (jax::ParallelBatchMap);
batches of <= 100 never did in our trials. Chunking keeps every random draw as it is; the numbers
still move slightly with the chunk size (float reassociation in batched kernels, amplified by the
chaotic contact dynamics), so the recorded thresholds were made with this chunking.
"""

from __future__ import annotations

import datetime
import functools
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from mqes_jax.atomic_files import atomic_write_text
from mqes_jax.envs import sparse
from mqes_jax.envs.tasks import CPU_MAX_PHYSICS_BATCH

HELP = "calibrate a sparse task's threshold: the 99.9% quantile of its per-step quantity under the untrained policy"

QUANTILE = 0.999
HIDDEN_SIZES = (256, 256)  # the package's default actor (TrainConfig.hidden_sizes)
DEFAULT_EPISODES = 1000
DEFAULT_POLICIES = 100
# The Humanoids' MJX steps are slower on a CPU (HumanoidStandup, lying in contact, most): smaller default samples.
TASK_DEFAULT_EPISODES = {"humanoid": 500, "humanoidstandup": 500}


# Environments stepped together (vmapped) at most; the rest of the sample runs as a sequence of
# such chunks, on every backend (the recorded thresholds were made so). Why a cap at all:
# ``tasks.CPU_MAX_PHYSICS_BATCH``.
MAX_BATCH = CPU_MAX_PHYSICS_BATCH


def _policies_per_chunk(policies: int, per_policy: int) -> int:
  """The largest divisor of ``policies`` whose chunk holds at most MAX_BATCH environments (>= 1)."""
  return max([g for g in range(1, policies + 1) if policies % g == 0 and g * per_policy <= MAX_BATCH] or [1])


def _progress_as_reward(env, base: str):
  """The base env, unchanged except that its reward is the sparse task's per-step quantity."""
  from brax.envs.base import Wrapper

  class ProgressAsReward(Wrapper):
    def reset(self, rng):
      state = self.env.reset(rng)
      return state.replace(reward=jnp.zeros((), jnp.float32))

    def step(self, state, action):
      next_state = self.env.step(state.replace(metrics=dict(state.metrics)), action)
      return next_state.replace(reward=sparse.progress(base, self.env, state, next_state))

  return ProgressAsReward(env)


@functools.cache
def make_sampler(task: str, episodes: int, policies: int = DEFAULT_POLICIES, episode_length: int = 100,
                 quantile: float = QUANTILE, physics: str | None = None, gym_version: str = "v5"):
  """Returns jitted ``sample(key) -> (samples[episodes * episode_length], quantile_value)``."""
  from mqes_jax.envs.tasks import make_task
  from mqes_jax.envs.time_limit import make_episode_fns
  from mqes_jax.networks import make_networks

  base = sparse.base_name(task)
  if episodes < 1 or policies < 1 or episodes % policies:
    raise ValueError(f"episodes ({episodes}) must be a positive multiple of policies ({policies})")
  per_policy = episodes // policies
  dense = make_task(base, episode_length, physics=physics, gym_version=gym_version)
  env = _progress_as_reward(dense.env, base)
  reset, step = make_episode_fns(env, episode_length)[:2]
  nets = make_networks(dense.obs_size, dense.action_size, HIDDEN_SIZES, 1)

  def one_policy(key):
    k_init, k_reset, k_roll = jax.random.split(key, 3)
    params = nets.actor_init(k_init)
    states = jax.vmap(reset)(jax.random.split(k_reset, per_policy))

    def body(states, k):
      k_act, k_env = jax.random.split(k)
      mu, sigma = nets.actor_apply(params, states.obs)
      action = jnp.tanh(mu + sigma * jax.random.normal(k_act, mu.shape))  # as the warm-up does
      states, transition, _ = jax.vmap(step)(states, action, jax.random.split(k_env, per_policy))
      return states, transition.reward

    _, q = jax.lax.scan(body, states, jax.random.split(k_roll, episode_length))
    return q  # [episode_length, per_policy]

  group = _policies_per_chunk(policies, per_policy)

  @jax.jit
  def sample(key):
    keys = jax.random.split(key, policies).reshape(policies // group, group)
    # Chunks of at most MAX_BATCH environments, one after another (see MAX_BATCH).
    q = jax.lax.map(jax.vmap(one_policy), keys)  # [chunks, group, episode_length, per_policy]
    samples = q.reshape(-1)
    return samples, jnp.quantile(samples, quantile)

  return sample


def default_episodes(task: str) -> int:
  return TASK_DEFAULT_EPISODES.get(sparse.base_name(task), DEFAULT_EPISODES)


def reward_rates(samples: np.ndarray, thresholds: dict) -> dict:
  """The fraction of untrained steps a sparse task rewards (``quantity >= threshold``), per named
  threshold: how sparse the task is for the warm-up's behaviour."""
  return {name: float(np.mean(samples >= value)) for name, value in thresholds.items()}


def calibrate(task: str, episodes: int | None = None, seed: int = 0, policies: int = DEFAULT_POLICIES,
              episode_length: int = 100, return_samples: bool = False, physics: str | None = None,
              gym_version: str = "v5") -> dict:
  """Runs the calibration; returns its record (and the samples under ``"samples"`` if asked):
  the threshold by the paper's rule, and the untrained reward rates at it, at the paper's and at
  the recorded calibrated threshold."""
  from mqes_jax.envs.tasks import task_backend

  base = sparse.base_name(task)
  physics = task_backend(base, physics)
  if not base.startswith("gym_"):
    gym_version = "v5"  # Brax's tasks have one definition
  episodes = default_episodes(base) if episodes is None else episodes
  t0 = time.perf_counter()
  sample = make_sampler(base, episodes, policies, episode_length, physics=physics,
                        gym_version=gym_version)
  samples, value = jax.device_get(sample(jax.random.key(seed)))
  seconds = time.perf_counter() - t0
  samples = np.asarray(samples)
  record = {
      "task": sparse.sparse_name(base),
      "quantity": sparse.QUANTITIES[base][1],
      "threshold": round(float(value), 6),
      "quantile": QUANTILE,
      "num_samples": int(samples.size),
      "episodes": episodes,
      "episode_length": episode_length,
      "policies": policies,
      "seed": seed,
      "paper_threshold": sparse.PAPER_THRESHOLDS[base],
      "fraction_at_or_above": float(np.mean(samples >= value)),
      "sample_mean": float(samples.mean()),
      "sample_max": float(samples.max()),
      "command": (f"mqes-jax calibrate-sparse --task {base} --episodes {episodes} --policies {policies} "
                  f"--seed {seed}" + (f" --physics {physics} --gym-version {gym_version}"
                                      if base.startswith("gym_") else "")),
      "physics": physics,
      "gym_version": gym_version,
      "date": datetime.date.today().isoformat(),
      "backend": jax.default_backend(),
      "jax": jax.__version__,
      "seconds": round(seconds, 1),
  }
  recorded = sparse.load_thresholds().get(base, {}).get("threshold")
  named = {"this_threshold": float(value)}
  if base in sparse.PAPER_THRESHOLDS:
    named["paper"] = sparse.PAPER_THRESHOLDS[base]
  if recorded is not None:
    named["calibrated"] = float(recorded)
  record["untrained_reward_rate"] = reward_rates(samples, named)
  if return_samples:
    record["samples"] = samples
  return record


def write_record(record: dict, path: str = sparse.THRESHOLDS_FILE) -> None:
  data = {}
  if os.path.exists(path):
    with open(path) as f:
      data = json.load(f)
  data.setdefault("description", (
      "Sparse-task thresholds: the 99.9% quantile of each task's per-step quantity under the untrained "
      "policy (the paper's rule, Sec. 5.3 / App. E), made by the command recorded with each; "
      "paper_threshold is the paper's Table 2 value for the gym v2 task."))
  tasks = data.setdefault("tasks", {})
  base = sparse.base_name(record["task"])
  tasks[base] = {k: v for k, v in record.items() if k != "samples"}
  data["tasks"] = {k: tasks[k] for k in sorted(tasks)}
  atomic_write_text(path, json.dumps(data, indent=2) + "\n")


def add_arguments(parser) -> None:
  parser.add_argument("--task", required=True,
                      help=f"task: one of {', '.join(sparse.SPARSE_BASES)}, with or without the sparse_ prefix")
  parser.add_argument("--episodes", type=int, default=None,
                      help=f"100-step episode slots sampled (default {DEFAULT_EPISODES}; "
                           + ", ".join(f"{k} {v}" for k, v in TASK_DEFAULT_EPISODES.items()) + ")")
  parser.add_argument("--policies", type=int, default=DEFAULT_POLICIES,
                      help=f"fresh policy initialisations the episodes are split over (default {DEFAULT_POLICIES})")
  parser.add_argument("--seed", type=int, default=0, help="seed of the sampling key (default 0)")
  parser.add_argument("--physics", default=None,
                      help="physics backend (mjx or mujoco; default: the task's own, mujoco for gym_* tasks)")
  parser.add_argument("--gym-version", default="v5", choices=("v5", "v2"),
                      help="definition of a gym_* task (default v5; see mqes-jax train --help)")
  parser.add_argument("--write", action="store_true",
                      help=f"record the result in {os.path.relpath(sparse.THRESHOLDS_FILE)}")


def run(ns) -> int:
  try:
    if ns.write and ns.gym_version != "v5":
      raise ValueError(f"--write records thresholds of the v5 tasks, got --gym-version {ns.gym_version}")
    base = sparse.base_name(ns.task)
    record = calibrate(base, ns.episodes, ns.seed, ns.policies, physics=ns.physics,
                       gym_version=ns.gym_version)
  except ValueError as e:
    print(f"mqes-jax calibrate-sparse: error: {e}", file=sys.stderr)
    return 2
  print(json.dumps(record))
  if ns.write:
    write_record(record)
    print(f"recorded in {sparse.THRESHOLDS_FILE}", file=sys.stderr)
  return 0
