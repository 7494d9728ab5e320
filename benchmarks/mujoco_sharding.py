r"""The mujoco backend's members on 1 device against the same members sharded over several.

    python -m benchmarks.mujoco_sharding --task gym_hopper --members 4,16 --devices 1,2 \
        --repeats 3 --out DIR

Each (devices, members) point runs in a process of its own, on that many devices (a GPU host's
first ones; on a CPU, as many simulated ones: ``--xla_force_host_platform_device_count``), through the runner's own program
(``runner.member_program``: members sharded over the devices, each device's host physics on
``threads_per_shard`` threads), without evaluations. Each chunk is one epoch; env steps/s are the members' environment
steps of a chunk over its time, the median of the warm-up chunks (acting and physics only) and of
the learning chunks (one gradient step per environment step) apart. Points alternate in order from
one repeat to the next, so that a change in the machine's load falls on each alike. Writes
``sharding.json`` (every chunk's time, the command, the machine, the load) and ``sharding.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.physics_backends import machine


def _child(args) -> dict:
  import jax

  from mqes_jax.config import TrainConfig
  from mqes_jax.members import grid_members, member_inputs
  from mqes_jax.runner import local_shards, member_program

  config = TrainConfig(task=args.task, physics="mujoco", algo=args.algo, seeds=args.members,
                       steps=args.epochs * 100, warmup_steps=args.warmup_epochs * 100,
                       hidden_sizes=tuple(args.hidden_sizes), batch_size=args.batch_size,
                       epochs_per_chunk=1, eval_every=args.epochs + 1)  # no evaluation
  devices = jax.devices()[:int(args.devices)]  # a GPU host's first N; a CPU's simulated N
  program = member_program(config, None, args.members, devices, log=lambda _: None)
  states = program.init(*member_inputs(config, grid_members(config)))
  compiled = program.chunk.lower(states, jax.numpy.int32(0)).compile()
  chunks = []
  for epoch in range(config.num_epochs):
    t0 = time.perf_counter()
    states, metrics = compiled(states, jax.numpy.int32(epoch))
    jax.block_until_ready(metrics)
    chunks.append({"epoch": epoch, "warm_up": epoch < config.warmup_epochs,
                   "s": time.perf_counter() - t0})
  return {"devices": int(program.mesh.devices.size), "members": args.members,
          "physics_threads_per_device": program.trainer.config.physics_threads,
          "local_devices": local_shards(program.mesh), "steps_per_chunk": config.steps_per_epoch,
          "chunks": chunks, "load_average": os.getloadavg()}


def _median(xs):
  xs = sorted(xs)
  return xs[len(xs) // 2] if len(xs) % 2 else 0.5 * (xs[len(xs) // 2 - 1] + xs[len(xs) // 2])


def steps_per_s(point: dict, warm_up: bool) -> float | None:
  """Median env steps/s (all members) of a point's warm-up or learning chunks, the first of each
  kind left out (its first calls fill caches)."""
  times = [c["s"] for c in point["chunks"] if c["warm_up"] == warm_up][1:]
  return point["members"] * point["steps_per_chunk"] / _median(times) if times else None


def _rate(x: float | None) -> str:
  return "-" if x is None else f"{x:,.0f}"


def _table(points: list[dict]) -> str:
  header = ("| members | devices | threads per device | warm-up env steps/s | learning env steps/s "
            "| load average (1 min) |")
  lines = [header, "| --- | --- | --- | --- | --- | --- |"]
  for p in sorted(points, key=lambda p: (p["members"], p["devices"], p["repeat"])):
    warm, learn = steps_per_s(p, True), steps_per_s(p, False)
    lines.append(f"| {p['members']} | {p['devices']} | {p['physics_threads_per_device']} | "
                 f"{_rate(warm)} | {_rate(learn)} | {p['load_average'][0]:.2f} |")
  return "\n".join(lines)


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--task", default="gym_hopper")
  parser.add_argument("--algo", default="sac")
  parser.add_argument("--members", default="4,16")
  parser.add_argument("--devices", default="1,2")
  parser.add_argument("--epochs", type=int, default=6, help="epochs of 100 steps per point")
  parser.add_argument("--warmup-epochs", type=int, default=3)
  parser.add_argument("--hidden-sizes", type=int, nargs="+", default=[256, 256])
  parser.add_argument("--batch-size", type=int, default=256)
  parser.add_argument("--repeats", type=int, default=2)
  parser.add_argument("--out", default=None)
  parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.child:
    args.members = int(args.members)
    print(json.dumps(_child(args)))
    return
  grid = [(m, d) for m in map(int, args.members.split(",")) for d in map(int, args.devices.split(","))]
  points = []
  for repeat in range(args.repeats):
    for members, devices in (grid if repeat % 2 == 0 else grid[::-1]):
      env = dict(os.environ)
      env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}").strip()
      cmd = [sys.executable, "-m", "benchmarks.mujoco_sharding", "--child", "--task", args.task,
             "--devices", str(devices), "--algo", args.algo, "--members", str(members), "--epochs", str(args.epochs),
             "--warmup-epochs", str(args.warmup_epochs), "--batch-size", str(args.batch_size),
             "--hidden-sizes", *map(str, args.hidden_sizes)]
      out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
      point = json.loads(out.strip().splitlines()[-1]) | {"repeat": repeat}
      assert point["devices"] == devices, point
      points.append(point)
      print(f"members {members} devices {devices}: warm-up {_rate(steps_per_s(point, True))}, "
            f"learning {_rate(steps_per_s(point, False))} env steps/s", flush=True)
      if args.out:  # rewritten after every point, so a stopped run keeps what it measured
        _write(Path(args.out), args, argv, points)
  print(_table(points))


def _write(out: Path, args, argv, points: list[dict]) -> None:
  from mqes_jax.atomic_files import atomic_write_text

  command = "python -m benchmarks.mujoco_sharding " + " ".join(sys.argv[1:] if argv is None else argv)
  record = {"command": command, "machine": machine(),
            "settings": {k: v for k, v in vars(args).items() if k != "child"}, "points": points}
  out.mkdir(parents=True, exist_ok=True)
  atomic_write_text(out / "sharding.json", json.dumps(record, indent=2) + "\n")
  atomic_write_text(out / "sharding.md", f"`{command}`, {record['machine']['date']}\n\n{_table(points)}\n")


if __name__ == "__main__":
  main()
