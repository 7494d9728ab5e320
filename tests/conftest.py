import os
import re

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
