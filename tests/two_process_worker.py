"""One of two processes of a jax.distributed run on this CPU (gloo collectives), for the tests'
``two_processes`` fixture (conftest.py).

    python two_process_worker.py PROCESS_ID PORT CONFIG_JSON OUT_DIR

Each process has the simulated devices its environment's XLA_FLAGS give it. Their clocks are made
to disagree: process 1's deadline has passed before the first chunk and it would checkpoint after
every chunk, process 0 has no deadline and checkpoints only at the end. Process 0 decides for both.
Each also builds an MJX task, whose model must be on its own devices, and reports how many
members each of its mujoco-backend host calls stepped (none without that backend).
"""
import json
import sys
import time

import jax

pid, port, config_json, out = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=pid,
                           initialization_timeout=120)
assert jax.process_count() == 2 and jax.device_count() == 2 * jax.local_device_count(), (
    jax.process_count(), jax.device_count())

from mqes_jax.config import TrainConfig
from mqes_jax.envs.physics import mujoco_backend
from mqes_jax.runner import agreed, train_run

assert agreed(pid == 0) and not agreed(pid == 1)  # process 0's answer, everywhere

# An MJX task's model must live on this process's devices (MJX's default is process 0's device).
from mqes_jax.envs.tasks import make_task

model = make_task("inverted_pendulum").env.unwrapped.sys
unreadable = [x.shape for x in jax.tree.leaves(model) if isinstance(x, jax.Array) and not x.is_fully_addressable]
assert not unreadable, f"process {pid}: {len(unreadable)} model arrays on another process's device"

members_per_call = set()  # the leading (member) size of every host physics step this process made
host_step = mujoco_backend._HostBatches.step
mujoco_backend._HostBatches.step = lambda self, words, ctrl: (
    members_per_call.add(words.shape[0]), host_step(self, words, ctrl))[1]

config = TrainConfig.from_dict(json.loads(config_json))
result = train_run(config, out, progress=False, stop_at=time.time() + 1e6 if pid == 0 else 0.0,
                   checkpoint_every_s=None if pid == 0 else 0)
assert result.summary is not None, f"process {pid} stopped early"
print(f"process {pid} host calls stepped members: {sorted(members_per_call)}", flush=True)
print(f"process {pid} done", flush=True)
