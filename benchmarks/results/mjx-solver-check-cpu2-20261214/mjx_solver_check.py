"""Do other MJX solver settings change a task's physics? Rollouts compared with the task's own.

    python benchmarks/results/mjx-solver-check-cpu2-20261214/mjx_solver_check.py --tasks hopper,walker2d --settings ls=20,ls=10,ls=6,it=1:ls=4

For each task, ``--envs`` environments from their own reset keys take the same uniform random actions
for ``--steps`` steps (vmapped, as in training), once with the task's own solver settings and once per
setting; the table gives the first step whose observation differs at all, and the largest absolute
difference over envs and observation entries at a few steps. MuJoCo's line search stops when it has
converged, so a lower cap than it ever needs leaves every step bit for bit the same.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import time
from pathlib import Path


def parse_setting(text: str) -> dict:
  """``"it=1:ls=4"`` -> ``{"physics_iterations": 1, "physics_ls_iterations": 4}``."""
  names = {"it": "physics_iterations", "ls": "physics_ls_iterations"}
  out = {}
  for part in text.split(":"):
    key, _, value = part.partition("=")
    if key not in names or not value.isdigit() or int(value) < 1:
      raise ValueError(f"bad setting {text!r}: expected it=N and/or ls=N (N >= 1) joined by ':', e.g. it=1:ls=4")
    out[names[key]] = int(value)
  return out


def rollouts(task_name: str, steps: int, envs: int, **solver):
  import jax
  import numpy as np

  from mqes_jax.envs import make_task

  env = make_task(task_name, 1000, **solver).env

  def roll(key):
    actions = jax.random.uniform(jax.random.fold_in(key, 1), (steps, env.action_size), minval=-1, maxval=1)

    def body(state, action):
      state = env.step(state, action)
      return state, state.obs

    return jax.lax.scan(body, env.reset(key), actions)[1]

  return np.asarray(jax.jit(jax.vmap(roll))(jax.random.split(jax.random.key(0), envs)))


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python benchmarks/results/mjx-solver-check-cpu2-20261214/mjx_solver_check.py", description=__doc__.split("\n")[0])
  parser.add_argument("--tasks", default="hopper,walker2d,halfcheetah")
  parser.add_argument("--settings", default="ls=20,ls=10,ls=6,it=1:ls=4")
  parser.add_argument("--steps", type=int, default=100)
  parser.add_argument("--envs", type=int, default=8)
  parser.add_argument("--out", default=None, help="write the table (.md) and rows (.json) under this stem")
  ns = parser.parse_args(argv)
  try:
    settings = [parse_setting(s) for s in ns.settings.split(",") if s]
    tasks = [t for t in ns.tasks.split(",") if t]
    from mqes_jax.envs import check_physics_task

    for t in tasks:
      check_physics_task(t)
  except ValueError as e:
    parser.error(str(e))
  import numpy as np

  marks = sorted({min(s, ns.steps) for s in (10, ns.steps // 2, ns.steps)})
  rows = []
  for task in tasks:
    t0 = time.time()
    ref = rollouts(task, ns.steps, ns.envs)
    for setting in settings:
      diff = np.abs(rollouts(task, ns.steps, ns.envs, **setting) - ref).max(axis=(0, 2))
      first = int(np.argmax(diff > 0)) + 1 if (diff > 0).any() else None
      rows.append({"task": task, **setting, "first_differing_step": first,
                   **{f"max_abs_diff_step_{m}": float(diff[m - 1]) for m in marks}})
      print(json.dumps(rows[-1]), flush=True)
    print(f"{task}: {time.time() - t0:.0f}s", flush=True)
  head = ["task", "iterations", "line-search steps", "first step that differs"] + [f"max abs diff, step {m}" for m in marks]
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  for r in rows:
    lines.append("| " + " | ".join([r["task"], str(r.get("physics_iterations", "own")), str(r.get("physics_ls_iterations", "own")),
                                    str(r["first_differing_step"] or "none")]
                                   + [f"{r[f'max_abs_diff_step_{m}']:.2e}" for m in marks]) + " |")
  table = "\n".join(lines)
  print(table)
  if ns.out:
    stem = Path(ns.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    import jax

    meta = {"command": "python benchmarks/results/mjx-solver-check-cpu2-20261214/mjx_solver_check.py " + " ".join(sys.argv[1:] if argv is None else argv),
            "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"), "backend": jax.default_backend(),
            "steps": ns.steps, "envs": ns.envs, "actions": "uniform random in [-1, 1], the same for every setting"}
    stem.with_suffix(".json").write_text(json.dumps({**meta, "rows": rows}, indent=1) + "\n")
    stem.with_suffix(".md").write_text(f"# MJX solver settings against each task's own\n\n- command: `{meta['command']}`\n"
                                       f"- date: {meta['date']}; backend {meta['backend']}; {ns.envs} envs x {ns.steps} "
                                       f"steps, {meta['actions']}\n\n{table}\n")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
