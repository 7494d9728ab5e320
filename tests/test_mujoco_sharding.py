"""The mujoco backend's members sharded over devices and processes: each device's shard steps its
own members in a host call of its own, at the same time as the others; results, checkpoints and
resume as on one device."""

import csv
import json
import signal
import subprocess
import sys
import threading
import time

import jax
import numpy as np
import pytest

from mqes_jax import checkpoint
from mqes_jax.config import TrainConfig
from mqes_jax.envs import make_task
from mqes_jax.envs.physics import threads_per_shard
from mqes_jax.runner import SEEDS, over_devices, seed_mesh, train_run

# 2 warm-up epochs (no gradient step) then 2 learning epochs; 4 members, 2 per device
CFG = TrainConfig(task="gym_hopper", physics="mujoco", algo="mqes_g", steps=400, warmup_steps=200,
                  hidden_sizes=(16, 16), batch_size=32, epochs_per_chunk=1, seeds=4, seed=3,
                  eval_episodes=2)


def _rows(folder):
  return list(csv.DictReader((folder / "metrics.csv").read_text().splitlines()))


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
  out = tmp_path_factory.mktemp("two_devices")
  logs = []
  result = train_run(CFG, out, progress=False, devices=jax.devices()[:2], log=logs.append)
  return out, result, logs


def test_threads_per_shard_divides_the_cores_among_a_hosts_shards(monkeypatch):
  import os

  monkeypatch.setattr(os, "cpu_count", lambda: 16)
  assert [threads_per_shard(None, k) for k in (1, 2, 3, 8, 32)] == [16, 8, 5, 2, 1]
  assert threads_per_shard(3, 8) == 3  # given: each shard's


def test_each_device_steps_its_members_in_a_host_call_of_its_own_at_the_same_time():
  # Each host call waits at a barrier for a second one: had the devices' calls run one after
  # another (or one call for all members), the first would wait alone and time out.
  task = make_task("gym_hopper", 100, physics="mujoco", physics_threads=1)
  host = task.env.physics.host
  barrier = threading.Barrier(2, timeout=60)
  calls = []
  step = host.step

  def meeting_step(words, ctrl):
    barrier.wait()
    calls.append((threading.get_ident(), words.shape[0]))
    return step(words, ctrl)

  states = jax.jit(jax.vmap(task.env.reset))(jax.random.split(jax.random.key(0), 4))
  actions = jax.random.uniform(jax.random.key(1), (4, task.action_size), minval=-1, maxval=1)
  mesh = seed_mesh(4, jax.devices()[:2])
  host.step = meeting_step
  sharded = jax.jit(over_devices(jax.vmap(task.env.step), mesh, SEEDS, SEEDS))(states, actions)
  jax.block_until_ready(sharded)
  host.step = step
  assert sorted(n for _, n in calls) == [2, 2] and len({t for t, _ in calls}) == 2, calls
  # the same simulations, stepped by one call on one device: bit for bit (MuJoCo C steps each
  # simulation alone, whatever batch or thread it is in)
  whole = jax.jit(jax.vmap(task.env.step))(states, actions)
  for a, b in zip(jax.tree.leaves(sharded), jax.tree.leaves(whole)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_sharded_run_equals_the_one_device_run(two_devices, tmp_path):
  out, result, logs = two_devices
  assert result.summary["devices"] == 2 and result.summary["physics"] == "mujoco"
  assert any("each of 2 local device(s)" in line for line in logs), logs
  one = train_run(CFG, tmp_path, progress=False, devices=jax.devices()[:1])
  assert one.summary["devices"] == 1
  a, b = _rows(out), _rows(tmp_path)
  assert [(r["seed"], r["epoch"]) for r in a] == [(r["seed"], r["epoch"]) for r in b]
  warm_up = CFG.warmup_epochs
  for ra, rb in zip(a, b):
    if int(ra["epoch"]) <= warm_up:
      # no gradient step yet: the physics, the random actions and the evaluations, bit for bit
      assert ra == rb, (ra, rb)
    else:
      # XLA vectorises the members' gradient reductions (a bias gradient sums over the batch)
      # by the shape of the batch of members, so 2 members per device sum in another order than
      # 4 on one device (one device with 2 members differs from one with 4 alike): float32
      # rounding, which each later gradient step carries on.
      assert ra["physics_unstable"] == rb["physics_unstable"]
      for k in ("eval_return", "train_return", "critic_loss", "actor_loss", "q_mean", "entropy"):
        np.testing.assert_allclose(float(ra[k]), float(rb[k]), rtol=1e-4,
                                   err_msg=f"{k}, seed {ra['seed']} epoch {ra['epoch']}")


@pytest.mark.slow
def test_a_sharded_run_with_the_physics_overlapped_equals_it_without(two_devices, tmp_path):
  """Each device's shard starts and ends its own host steps, at the same time as the other's:
  the tickets keep them apart, and every number is the run's without the overlap."""
  import dataclasses

  out, _, _ = two_devices
  train_run(dataclasses.replace(CFG, overlap_physics=True), tmp_path, progress=False,
            devices=jax.devices()[:2])
  assert _rows(out) == _rows(tmp_path)


@pytest.mark.slow
def test_a_killed_sharded_run_resumes_to_the_unbroken_ones_results(two_devices, tmp_path,
                                                                   subprocess_env):
  out, _, _ = two_devices
  script = ("import json, sys; from mqes_jax.config import TrainConfig; "
            "from mqes_jax.runner import train_run; "
            "train_run(TrainConfig.from_dict(json.loads(sys.argv[1])), sys.argv[2], progress=False, "
            "checkpoint_every_s=0)")
  cmd = [sys.executable, "-c", script, json.dumps(CFG.to_dict()), str(tmp_path)]
  proc = subprocess.Popen(cmd, env=subprocess_env(devices=2), stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE)
  # a finished checkpoint's folder is its epoch (orbax writes under a temporary name, then
  # renames); watched on disk, since a CheckpointManager opened here would clean up that name
  saved = lambda: (tmp_path / "checkpoints").is_dir() and any(
      p.name.isdigit() for p in (tmp_path / "checkpoints").iterdir())
  deadline = time.time() + 300
  while time.time() < deadline and proc.poll() is None and not saved():
    time.sleep(0.05)
  assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
  proc.send_signal(signal.SIGKILL)  # no chance to clean up; maybe inside a checkpoint's write
  proc.wait()
  assert not (tmp_path / "summary.json").exists()
  logs = []
  train_run(CFG, tmp_path, progress=False, devices=jax.devices()[:2], log=logs.append)
  assert any(line.startswith(f"resuming {tmp_path}") for line in logs), logs
  assert (tmp_path / "metrics.csv").read_text() == (out / "metrics.csv").read_text()


@pytest.mark.slow
def test_two_processes_each_step_their_own_members(two_devices, tmp_path, two_processes):
  # One simulated device per process: the mesh of the two, as the one-process run's two devices.
  out, _, _ = two_devices
  logs = two_processes(CFG, tmp_path, devices_per_process=1)
  for pid, log in enumerate(logs):  # 2 of the 4 members in every host call: its own
    assert f"process {pid} host calls stepped members: [2]" in log, log[-2000:]
  assert (tmp_path / "metrics.csv").read_text() == (out / "metrics.csv").read_text()
  assert checkpoint.latest_epoch(tmp_path) == CFG.num_epochs
  summary = json.loads((tmp_path / "summary.json").read_text())
  assert summary["devices"] == 2 and summary["physics"] == "mujoco"

