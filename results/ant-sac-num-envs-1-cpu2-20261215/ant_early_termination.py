"""Why untrained Ant episodes end early: which of the healthy-z bounds they cross, and when.

  python results/ant-sac-num-envs-1-cpu2-20261215/ant_early_termination.py [ITERATIONS LS_ITERATIONS]

Steps Brax's MJX Ant (our ``ant`` task's model; optionally with other solver settings) under
uniform random actions in [-1, 1], 64 episodes of up to 100 steps (the paper's time limit), and
reports when each first ends and whether the torso was above the healthy range (z > 1.0) or below
it (z < 0.2) then.
"""
import inspect
import sys

import jax
import numpy as np

from mqes_jax.envs import tasks

EPISODES, STEPS = 64, 100
env = tasks.brax_env("ant")
if len(sys.argv) > 1:
  tasks.set_solver(env, int(sys.argv[1]), int(sys.argv[2]))
opt = env.unwrapped.sys.opt
print(f"solver: {int(opt.iterations)} iterations, {int(opt.ls_iterations)} line-search steps; "
      f"timestep {float(opt.timestep):g} s x {round(float(env.unwrapped.dt) / float(opt.timestep))} substeps")
# Our ant builds Brax's Ant with its default healthy range; read it from the public constructor.
low, high = inspect.signature(type(env.unwrapped)).parameters["healthy_z_range"].default


def rollout(key):
  k_reset, k_actions = jax.random.split(key)

  def body(state, k):
    action = jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0)
    state = env.step(state, action)
    return state, (state.done, state.pipeline_state.x.pos[0, 2], state.metrics["x_velocity"])

  _, out = jax.lax.scan(body, env.reset(k_reset), jax.random.split(k_actions, STEPS))
  return out


done, z, vx = map(np.asarray, jax.jit(jax.vmap(rollout))(jax.random.split(jax.random.key(0), EPISODES)))
ended = done.any(axis=1)
first = np.where(ended, done.argmax(axis=1), STEPS)
z_at_end = z[np.arange(EPISODES), np.minimum(first, STEPS - 1)]
print(f"uniform random actions, {EPISODES} episodes of up to {STEPS} steps")
print(f"ended before step {STEPS}: {int(ended.sum())}; median step of the end: {float(np.median(first))}")
print(f"at the end, torso z > {high}: {int((ended & (z_at_end > high)).sum())}; "
      f"z < {low}: {int((ended & (z_at_end < low)).sum())}")
print("torso z over the first 20 steps, 5/50/95%:", np.percentile(z[:, :20], [5, 50, 95]).round(3).tolist())
print("x_velocity over the first 20 steps, 50/90/99%:", np.percentile(vx[:, :20], [50, 90, 99]).round(3).tolist())
