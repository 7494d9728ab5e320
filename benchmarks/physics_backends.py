r"""Physics backends, measured: the environment step, the host physics alone, and a whole loop
iteration.

    python -m benchmarks.physics_backends env  --tasks gym_hopper,gym_ant --members 1,20,40 \
        --out DIR
    python -m benchmarks.physics_backends loop --tasks gym_hopper,gym_ant --out DIR
    python -m benchmarks.physics_backends agreement --steps 300 --out DIR
    python -m benchmarks.physics_backends behaviour --tasks gym_humanoid,gym_ant --out DIR

``env``: one batched environment step of ``members`` simulations (a jitted scan of 100 steps,
random actions), per backend; for ``mujoco`` also the host's ``Batch.step`` alone, so the
difference is the callback's round trip. ``loop``: the Table 3 program, 4 algorithms x 5 seeds x
the task and its sparse variant (40 members, one environment each), timed per loop iteration of
learning epochs (one environment step and one gradient step per member), with the gradient steps
alone timed beside it. ``agreement``: the first step at which MJX's and MuJoCo C's rollouts of the
same initial state and actions differ by more than 1e-3 and 1e-1 in any observation entry.
``behaviour``: what one MuJoCo C step of a gym task (``--gym-version``, one simulation, one
thread) costs by what the body does: episodes of 100 steps from the initial pose, never reset, with
uniform or saturated (+-1) random controls, timed and counted (contacts, solver iterations) over
the first 20 steps (an untrained policy's episodes end about there) and over the rest (a fallen
body on the floor, or a learned one pressing on it).
Each writes ``<mode>.json`` and ``<mode>.md`` under ``--out`` (with the machine and the date).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

BACKENDS = ("mujoco", "mjx")
ALGOS = ("sac", "dsac", "mqes_g", "mqes_q")


def machine() -> dict:
  device = jax.devices()[0]
  return {"date": datetime.datetime.now().isoformat(timespec="minutes"), "jax": jax.__version__,
          "device": device.device_kind, "platform": device.platform, "host_cpus": os.cpu_count(),
          "processor": platform.processor() or platform.machine()}


def _best_of(fn, repeats: int) -> float:
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    times.append(time.perf_counter() - t0)
  return min(times)


def time_env_step(task_name: str, backend: str, members: int, steps: int = 100, repeats: int = 3,
                  threads: int | None = None, iterations: int | None = None) -> float:
  """Milliseconds per batched step of ``members`` simulations, inside a jitted scan
  (``iterations``: the solver's, None for the model's own)."""
  from mqes_jax.envs import make_task

  task = make_task(task_name, 100, iterations, physics=backend, physics_threads=threads)
  states = jax.jit(jax.vmap(task.env.reset))(jax.random.split(jax.random.key(0), members))

  @jax.jit
  def rollout(states, key):
    def body(s, k):
      action = jax.random.uniform(k, (members, task.action_size), minval=-1.0, maxval=1.0)
      return jax.vmap(task.env.step)(s, action), None
    return jax.lax.scan(body, states, jax.random.split(key, steps))[0]

  jax.block_until_ready(rollout(states, jax.random.key(1)))  # compile
  return 1e3 * _best_of(lambda: rollout(states, jax.random.key(2)), repeats) / steps


def time_host_step(task_name: str, members: int, steps: int = 100,
                   threads: int | None = None) -> tuple[float, float]:
  """Milliseconds per ``Batch.step`` of ``members`` simulations from numpy (no JAX), and of it the
  post-constraint pass (0 for tasks that read no post-constraint field): host physics."""
  from mqes_jax.envs import make_task

  task = make_task(task_name, 100, physics="mujoco", physics_threads=threads)
  host = task.env.unwrapped.physics.host
  words, _, _ = host.reset(np.zeros((members, host.model.nq), np.float32),
                           np.zeros((members, host.model.nv), np.float32))
  rng = np.random.default_rng(0)
  ctrl = rng.uniform(-1, 1, (steps, members, host.model.nu)).astype(np.float32)
  host.step(words, ctrl[0])
  post_before = host.host_seconds["post_constraint"]
  t0 = time.perf_counter()
  for t in range(steps):
    words, _, _, _ = host.step(words, ctrl[t])
  post = host.host_seconds["post_constraint"] - post_before
  return 1e3 * (time.perf_counter() - t0) / steps, 1e3 * post / steps


def run_env(ns) -> list[dict]:
  rows = []
  for task in ns.tasks:
    for backend in ns.backends:
      for members in ns.members:
        try:
          ms = time_env_step(task, backend, members, threads=ns.threads,
                             iterations=ns.physics_iterations)
        except ValueError as e:  # a pairing the backend refuses (e.g. a PGS model on MJX)
          rows.append({"task": task, "backend": backend, "members": members, "ms_per_step": None,
                       "note": str(e)})
          continue
        row = {"task": task, "backend": backend, "members": members,
               "physics_iterations": ns.physics_iterations or "model's", "ms_per_step": round(ms, 4)}
        if backend == "mujoco":
          host_ms, post_ms = time_host_step(task, members, threads=ns.threads)
          row["host_ms_per_step"] = round(host_ms, 4)
          row["host_post_constraint_ms"] = round(post_ms, 4)
        rows.append(row)
        print(json.dumps(row), flush=True)
  return rows


def loop_program(task: str, backend: str, seeds: int = 5, threads: int | None = None):
  """The Table 3 program of ``task`` (4 algorithms x seeds x the task and its sparse variant)."""
  from mqes_jax.config import TrainConfig
  from mqes_jax.envs.sparse import sparse_name
  from mqes_jax.members import grid_members, member_inputs
  from mqes_jax.train import make_trainer

  config = TrainConfig(task=task, algo=ALGOS[0], seeds=seeds, steps=1000, steps_per_epoch=100,
                       warmup_steps=300, eval_every=1000, physics=backend, physics_threads=threads,
                       epochs_per_chunk=3)
  grid = [{"task": t, "algo": a} for t in (task, sparse_name(task)) for a in ALGOS]
  members = grid_members(config, grid)
  trainer = make_trainer(config, behaviour_algos=ALGOS, member_tasks=(task, sparse_name(task)))
  return config, trainer, member_inputs(config, members), len(members)


def time_loop(task: str, backend: str, threads: int | None = None) -> dict:
  """Milliseconds per loop iteration of learning (all members: env step + gradient step), and of
  the members' gradient steps alone."""
  config, trainer, inputs, n = loop_program(task, backend, threads=threads)
  states = jax.jit(jax.vmap(trainer.init))(*inputs)
  chunk = jax.jit(lambda s, first: trainer.run_epochs(s, first + jnp.arange(3, dtype=jnp.int32),
                                                      batched=True))
  t0 = time.perf_counter()
  states, _ = jax.block_until_ready(chunk(states, jnp.int32(0)))  # compile + the 3 warm-up epochs
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  states, _ = jax.block_until_ready(chunk(states, jnp.int32(3)))  # 3 learning epochs
  loop_ms = 1e3 * (time.perf_counter() - t0) / (3 * config.iterations_per_epoch)

  from mqes_jax import replay_buffer

  batch = jax.vmap(lambda b, k: replay_buffer.sample(b, k, config.batch_size))(
      states.buffer, jax.random.split(jax.random.key(0), n))

  @jax.jit
  def updates(states, batch):
    def body(s, k):
      s, _ = jax.vmap(trainer.update)(s, batch, jax.random.split(k, n))
      return s, None
    return jax.lax.scan(body, states, jax.random.split(jax.random.key(1), 100))[0]

  jax.block_until_ready(updates(states, batch))
  update_ms = 1e3 * _best_of(lambda: updates(states, batch), 2) / 100
  return {"task": task, "backend": backend, "members": n,
          "compile_and_warmup_s": round(compile_s, 1), "loop_ms_per_iteration": round(loop_ms, 3),
          "update_ms_per_iteration": round(update_ms, 3)}


def run_loop(ns) -> list[dict]:
  rows = []
  for task in ns.tasks:
    for backend in ns.backends:
      try:
        row = time_loop(task, backend, ns.threads)
      except ValueError as e:
        row = {"task": task, "backend": backend, "note": str(e)}
      rows.append(row)
      print(json.dumps(row), flush=True)
  return rows


def first_divergence(task_name: str, steps: int, seed: int = 0) -> dict:
  """Steps at which MJX's rollout first differs from MuJoCo C's by more than 1e-3 and 1e-1."""
  from mqes_jax.envs import make_task

  tasks = {b: make_task(task_name, steps, physics=b, physics_threads=1) for b in BACKENDS}
  action_size = tasks["mujoco"].action_size
  actions = jnp.asarray(
      np.random.default_rng(seed).uniform(-1, 1, (steps, action_size)).astype(np.float32))
  obs = {}
  for b, task in tasks.items():
    state = jax.jit(task.env.reset)(jax.random.key(seed))
    step = lambda s, a, task=task: (task.env.step(s, a),) * 2
    _, states = jax.jit(lambda s, step=step: jax.lax.scan(step, s, actions))(state)
    obs[b] = np.asarray(states.obs)
  gap = np.max(np.abs(obs["mjx"] - obs["mujoco"]), axis=1)
  first = lambda tol: int(np.argmax(gap > tol)) + 1 if np.any(gap > tol) else None
  return {"task": task_name, "steps": steps, "first_step_over_1e-3": first(1e-3),
          "first_step_over_1e-1": first(1e-1), "max_gap_first_10_steps": float(gap[:10].max())}


def run_agreement(ns) -> list[dict]:
  rows = []
  for task in ns.tasks:
    try:
      row = first_divergence(task, ns.steps)
    except ValueError as e:
      row = {"task": task, "note": str(e)}
    rows.append(row)
    print(json.dumps(row), flush=True)
  return rows


def behaviour_cost(task_name: str, controls: str, gym_version: str, episodes: int = 20,
                   length: int = 100, early: int = 20, seed: int = 0) -> dict:
  """us per environment step, contacts and solver iterations per substep, in the first ``early``
  steps of an episode and after them."""
  import mujoco

  from mqes_jax.envs.gym_tasks import gym_spec, load_model

  spec = gym_spec(task_name, gym_version)
  model = load_model(spec)
  data = mujoco.MjData(model)
  rng = np.random.default_rng(seed)
  draw = {"uniform": lambda: rng.uniform(-1, 1, model.nu),
          "saturated": lambda: rng.choice([-1.0, 1.0], model.nu)}[controls]
  totals = {phase: np.zeros(3) for phase in ("early", "late")}  # seconds, contacts, iterations
  for _ in range(episodes):
    mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)
    for t in range(length):
      data.ctrl[:] = draw()
      contacts = iterations = 0
      t0 = time.perf_counter()
      for _ in range(spec.frame_skip):
        mujoco.mj_step(model, data)
        contacts += data.ncon
        iterations += int(data.solver_niter[0])
      totals["early" if t < early else "late"] += (time.perf_counter() - t0, contacts, iterations)
  row = {"task": task_name, "gym_version": gym_version, "controls": controls}
  for phase, steps in (("early", episodes * early), ("late", episodes * (length - early))):
    seconds, contacts, iterations = totals[phase]
    row[f"{phase}_us_per_step"] = round(1e6 * seconds / steps, 1)
    row[f"{phase}_contacts"] = round(contacts / steps / spec.frame_skip, 1)
    row[f"{phase}_solver_iterations"] = round(iterations / steps / spec.frame_skip, 1)
  return row


def run_behaviour(ns) -> list[dict]:
  rows = []
  for task in ns.tasks:
    for controls in ("uniform", "saturated"):
      rows.append(behaviour_cost(task, controls, ns.gym_version))
      print(json.dumps(rows[-1]), flush=True)
  return rows


def write(out: str, mode: str, rows: list[dict], argv: str) -> None:
  os.makedirs(out, exist_ok=True)
  record = {"command": f"python -m benchmarks.physics_backends {argv}", "machine": machine(),
            "rows": rows}
  with open(os.path.join(out, f"{mode}.json"), "w") as f:
    json.dump(record, f, indent=2)
  keys = list(dict.fromkeys(k for r in rows for k in r))
  lines = [(f"`{record['command']}` on {record['machine']['device']} "
            f"({record['machine']['host_cpus']} host CPUs), "
            f"jax {jax.__version__}, {record['machine']['date']}"), "",
           "| " + " | ".join(keys) + " |", "|" + " --- |" * len(keys)]
  lines += ["| " + " | ".join("" if r.get(k) is None else str(r[k]) for k in keys) + " |"
            for r in rows]
  with open(os.path.join(out, f"{mode}.md"), "w") as f:
    f.write("\n".join(lines) + "\n")


def main(argv=None) -> None:
  import sys

  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
  parser.add_argument("mode", choices=("env", "loop", "agreement", "behaviour"))
  parser.add_argument("--tasks",
                      default="gym_hopper,gym_walker2d,gym_halfcheetah,gym_ant,gym_humanoid,"
                              "gym_humanoidstandup,gym_pusher")
  parser.add_argument("--backends", default=",".join(BACKENDS))
  parser.add_argument("--members", default="1,20,40")
  parser.add_argument("--threads", type=int, default=None,
                      help="mujoco backend threads (default: all cores)")
  parser.add_argument("--physics-iterations", type=int, default=None,
                      help="env: solver iterations (default: the model's own)")
  parser.add_argument("--steps", type=int, default=300, help="agreement: rollout length")
  parser.add_argument("--gym-version", default="v2", choices=("v2", "v5"), help="behaviour: the tasks' version")
  parser.add_argument("--out", default=None, help="folder for <mode>.json and <mode>.md")
  args = list(sys.argv[1:] if argv is None else argv)
  ns = parser.parse_args(args)
  ns.tasks = [t for t in ns.tasks.split(",") if t]
  ns.backends = [b for b in ns.backends.split(",") if b]
  ns.members = [int(m) for m in ns.members.split(",") if m]
  rows = {"env": run_env, "loop": run_loop, "agreement": run_agreement,
          "behaviour": run_behaviour}[ns.mode](ns)
  if ns.out:
    write(ns.out, ns.mode, rows, " ".join(args))


if __name__ == "__main__":
  main()
