"""Three readings of the sparse tasks' per-step quantity, against the paper's Table 2.

For each gym v2 task and four untrained behaviours, the 99.9% quantile over 200 episodes of 100
steps (auto-reset on termination, as in training) of: the velocity (the task's x or z velocity,
what `sparse_thresholds` compares), the displacement per step (velocity x dt), and the
displacement from the episode's start (the sum of the displacements since its first step).

  python results/sparse-readings-v2-cpu2-20261222/sparse_readings.py > readings.json
"""

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from mqes_jax.envs import make_task
from mqes_jax.envs.sparse import PAPER_THRESHOLDS

TASKS = ("gym_ant", "gym_hopper", "gym_halfcheetah", "gym_walker2d", "gym_humanoid", "gym_humanoidstandup")
BEHAVIOURS = {
    "tanh N(0,1)": lambda k, n: jnp.tanh(jax.random.normal(k, (n,))),
    "uniform": lambda k, n: jax.random.uniform(k, (n,), minval=-1.0, maxval=1.0),
    "zero": lambda k, n: jnp.zeros((n,)),
    "tanh N(0,0.1)": lambda k, n: jnp.tanh(0.1 * jax.random.normal(k, (n,))),
}
EPISODES, LENGTH = 200, 100


def quantities(name: str, act, seed: int = 0):
  """Per-step velocity, displacement and displacement from the episode's start, [steps, episodes]."""
  task = make_task(name, LENGTH, physics="mujoco", gym_version="v2")
  quantity = "z_velocity" if name == "gym_humanoidstandup" else "x_velocity"
  env, dt = task.env, task.env.unwrapped.dt

  @jax.jit
  def run(key):
    k_reset, k_roll = jax.random.split(key)
    states = jax.vmap(env.reset)(jax.random.split(k_reset, EPISODES))

    def body(carry, k):
      states, since_start = carry
      k_act, k_env = jax.random.split(k)
      actions = jax.vmap(lambda kk: act(kk, task.action_size))(jax.random.split(k_act, EPISODES))
      stepped = jax.vmap(env.step)(states, actions)
      velocity = stepped.metrics[quantity]
      since_start = since_start + velocity * dt
      # a terminated episode starts afresh (the time limit is the scan's length)
      fresh = jax.vmap(env.reset)(jax.random.split(k_env, EPISODES))
      ended = stepped.done > 0
      pick = lambda f, s: jnp.where(ended.reshape(ended.shape + (1,) * (s.ndim - 1)), f, s)
      states = jax.tree.map(pick, fresh, stepped)
      return (states, jnp.where(ended, 0.0, since_start)), (velocity, velocity * dt, since_start)

    _, out = jax.lax.scan(body, (states, jnp.zeros(EPISODES)), jax.random.split(k_roll, LENGTH))
    return out

  return quantity, [np.asarray(x).reshape(-1) for x in run(jax.random.key(seed))]


def main():
  rows = []
  q = lambda x: round(float(np.quantile(x.astype(np.float64), 0.999)), 4)
  for name in TASKS:
    for behaviour, act in BEHAVIOURS.items():
      t = time.perf_counter()
      quantity, (velocity, per_step, since_start) = quantities(name, act)
      rows.append({"task": name, "behaviour": behaviour, "quantity": quantity,
                   "velocity": q(velocity), "displacement_per_step": q(per_step),
                   "displacement_from_start": q(since_start), "paper": PAPER_THRESHOLDS[name],
                   "samples": int(velocity.size), "seconds": round(time.perf_counter() - t, 1)})
      print(json.dumps(rows[-1]), file=sys.stderr)
  print(json.dumps({"episodes": EPISODES, "episode_length": LENGTH, "gym_version": "v2",
                    "quantile": 0.999, "rows": rows}, indent=2))


if __name__ == "__main__":
  main()
