import json
import os
import re
import socket
import subprocess
import sys
import time

# Tests run on the CPU; several tests simulate 4 host devices (sharding tests) and all share the
# persistent compilation cache so that reruns skip XLA compiles. Tests spend most of their time in
# XLA compiles, which LLVM's lowest optimisation level shortens. It also changes
# rounding, so processes that tests start must get the same flags (`subprocess_env`).
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4 --xla_backend_optimization_level=0")

import jax
import pytest

_cache = os.environ.get("MQES_JAX_TEST_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

_DEVICE_COUNT = re.compile(r"--xla_force_host_platform_device_count=\d+")


def make_subprocess_env(devices=None):
  """This process's environment for a child, with ``devices`` simulated CPU devices (None: one).

  Every other XLA flag (the optimisation level above among them) and the compilation cache carry
  over, so a child compiles what this process would and rounds as it does.
  """
  env = dict(os.environ)
  flags = _DEVICE_COUNT.sub("", env.get("XLA_FLAGS", "")).split()
  if devices is not None:
    flags.append(f"--xla_force_host_platform_device_count={devices}")
  env["XLA_FLAGS"] = " ".join(flags)
  if jax.config.jax_compilation_cache_dir:
    env["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir
  return env


@pytest.fixture
def subprocess_env():
  return make_subprocess_env


def run_two_processes(config, out, devices_per_process: int, timeout_s: float = 300) -> list[str]:
  """Runs ``config`` into ``out`` as two jax.distributed processes of this CPU (gloo collectives,
  ``two_process_worker.py``), each with ``devices_per_process`` simulated devices; returns their
  logs. One process failing leaves the other waiting in a collective: both stop at the first
  failure, and the assertion names each one's exit and log."""
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = str(s.getsockname()[1])
  env = make_subprocess_env(devices=devices_per_process)
  worker = os.path.join(os.path.dirname(__file__), "two_process_worker.py")
  cmd = lambda pid: [sys.executable, worker, str(pid), port, json.dumps(config.to_dict()), str(out)]
  logs = [out / f"process{pid}.log" for pid in (0, 1)]
  with open(logs[0], "w") as log0, open(logs[1], "w") as log1:
    procs = [subprocess.Popen(cmd(pid), env=env, stdout=log, stderr=subprocess.STDOUT)
             for pid, log in enumerate((log0, log1))]
    deadline = time.time() + timeout_s
    while time.time() < deadline:
      codes = [p.poll() for p in procs]
      if any(codes) or None not in codes:
        break
      time.sleep(0.5)
    for p in procs:
      p.kill()
      p.wait()
  outs = [log.read_text() for log in logs]
  codes = [p.returncode for p in procs]
  assert all(c == 0 and f"process {pid} done" in o for pid, (c, o) in enumerate(zip(codes, outs))), "\n".join(
      f"process {pid}: exit {c}{' (killed: waiting, e.g. in a collective the other never entered)' if c == -9 else ''}"
      f"\n{o[-2000:]}" for pid, (c, o) in enumerate(zip(codes, outs)))
  return outs


@pytest.fixture
def two_processes():
  return run_two_processes
