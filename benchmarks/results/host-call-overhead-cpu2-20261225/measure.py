"""The mujoco backend's host call for Humanoid v2, taken apart on this machine.

    python benchmarks/results/host-call-overhead-cpu2-20261225/measure.py [--sims 20] [--threads 2]

Times, median of 200 calls each, from the task's initial pose (every call steps the same states):
``_HostBatches.step`` given numpy arrays and given CPU ``jax.Array``s (what ``jax.pure_callback``
passes a callback), ``Batch.step`` alone on the same Batch, and everything ``step`` does besides
``Batch.step`` (the copies in and out, the instability check, the readouts' float64 split).
Then one simulation stepped by ``mj_step`` on one MjData for reference, per environment step.
Prints one JSON line.
"""

import argparse
import datetime
import json
import os
import platform
import time

import jax
import mujoco
import numpy as np

from mqes_jax.envs import make_task
from mqes_jax.envs.physics import host_batches
from mqes_jax.envs.physics.mujoco_backend import _INSTABILITY_WARNINGS


def median_us(fn, repeats=200):
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t0)
  return round(1e6 * float(np.median(times)), 1)


def main():
  parser = argparse.ArgumentParser()
  parser.add_argument("--sims", type=int, default=20)
  parser.add_argument("--threads", type=int, default=os.cpu_count())
  args = parser.parse_args()
  n = args.sims
  task = make_task("gym_humanoid", physics="mujoco", gym_version="v2", physics_threads=args.threads)
  host = host_batches(task.env)
  words, _, _ = host.reset(np.zeros((n, host.model.nq), np.float32), np.zeros((n, host.model.nv), np.float32))
  ctrl = np.random.default_rng(0).uniform(-0.4, 0.4, (n, host.model.nu)).astype(np.float32)
  cpu = jax.devices("cpu")[0]
  words_jax, ctrl_jax = jax.device_put(words, cpu), jax.device_put(ctrl, cpu)
  out = {"date": datetime.datetime.now(datetime.UTC).isoformat(timespec="minutes"),
         "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
         "mujoco": mujoco.__version__, "jax": jax.__version__, "sims": n, "threads": args.threads,
         "readouts": list(host.readouts)}
  out["host_step_numpy_us"] = median_us(lambda: host.step(words, ctrl))
  out["host_step_jax_arrays_us"] = median_us(lambda: host.step(words_jax, ctrl_jax))
  slot = host._idle[(n, False)][0]
  rows = np.ascontiguousarray(words).view(np.float64)

  def batch_step():
    slot.batch.state[:] = rows
    slot.views["ctrl"][:] = ctrl
    slot.batch.step(nstep=host.frame_skip)

  def all_but_batch_step():
    r = np.ascontiguousarray(words_jax.reshape(-1, words_jax.shape[-1])).view(np.float64)
    c = np.asarray(ctrl_jax, np.float64).reshape(-1, host.model.nu)
    slot.batch.state[:] = r
    slot.views["ctrl"][:] = c
    before = slot.warning[:, _INSTABILITY_WARNINGS, 1]
    np.any(slot.warning[:, _INSTABILITY_WARNINGS, 1] > before, axis=1)
    np.array(slot.batch.state)
    host._read(slot, n, None)

  out["batch_step_alone_us"] = median_us(batch_step)
  out["all_but_batch_step_us"] = median_us(all_but_batch_step, 2000)
  data = mujoco.MjData(host.model)
  mujoco.mj_setState(host.model, data, rows[0], mujoco.mjtState.mjSTATE_INTEGRATION)
  data.ctrl[:] = ctrl[0]
  start = np.array(rows[0])

  def one_simulation():
    mujoco.mj_setState(host.model, data, start, mujoco.mjtState.mjSTATE_INTEGRATION)
    for _ in range(host.frame_skip):
      mujoco.mj_step(host.model, data)

  out["one_simulation_env_step_us"] = median_us(one_simulation)
  print(json.dumps(out))


if __name__ == "__main__":
  main()
