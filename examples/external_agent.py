"""Another JAX agent calling ``mqes_jax.mqes_action`` inside its own jitted, vmapped rollout.

    python examples/external_agent.py RUN_DIR [--envs 4] [--steps 100]

RUN_DIR is any run of a quantile-critic algorithm (dsac, doac, mqes_g, mqes_q), e.g. from
``mqes-jax train --task ant --algo mqes_g --seeds 2 --steps 3000 --out runs/ant-mqes_g``.
The rollout uses Brax's environment directly (not the package's loop): the agent's own program.
"""

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp

import mqes_jax
from mqes_jax.envs import make_task


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("run_dir")
  parser.add_argument("--envs", type=int, default=4)
  parser.add_argument("--steps", type=int, default=100)
  args = parser.parse_args()

  params = mqes_jax.load_params(args.run_dir)
  task = json.loads((Path(args.run_dir) / "config.json").read_text())["task"]
  env = make_task(task).env  # the raw Brax env

  def rollout(params, key):
    """One episode with MQES exploration actions; returns (return, mean |shift| proxy)."""
    k_reset, k_act = jax.random.split(key)
    state = env.reset(k_reset)

    def step(state, k):
      action = mqes_jax.mqes_action(params, state.obs, k)  # one observation
      plain = mqes_jax.deterministic_action(params, state.obs)
      state = env.step(state, action)
      return state, (state.reward, jnp.linalg.norm(action - plain))

    _, (rewards, gap) = jax.lax.scan(step, state, jax.random.split(k_act, args.steps))
    return rewards.sum(), gap.mean()

  batched = jax.jit(jax.vmap(rollout, in_axes=(None, 0)))  # vmap over the agent's own envs
  keys = jax.random.split(jax.random.key(0), args.envs)
  t0 = time.perf_counter()
  returns, gaps = jax.block_until_ready(batched(params, keys))
  t1 = time.perf_counter()
  returns2, _ = batched(params, keys)  # same keys: same actions
  assert jnp.array_equal(returns, returns2)
  print(json.dumps({"task": task, "algo": params.algo, "envs": args.envs,
                    "returns": [round(float(r), 2) for r in returns],
                    "mean_action_gap_to_deterministic": round(float(gaps.mean()), 4),
                    "first_call_s": round(t1 - t0, 1)}))


if __name__ == "__main__":
  main()
