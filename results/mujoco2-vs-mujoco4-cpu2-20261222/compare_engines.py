"""gym v2's models stepped by MuJoCo 2.3.7 (the last 2.x release) and by the MuJoCo we run.

    /tmp/mj2/bin/python compare_engines.py record --assets ASSETS --out mujoco2.json   # mujoco==2.3.7
    python compare_engines.py compare --assets ASSETS --reference mujoco2.json --out comparison.json

ASSETS: Gymnasium's ``envs/mujoco/assets`` (the v2 XMLs). Imports only mujoco and numpy. Per task,
with the same initial states and uniformly random controls in each engine:

- ``divergence``: the largest |qpos| difference between the engines after steps 1, 10 and 50,
  beside how far this engine's own rollout moves when its initial qvel is shifted by 1e-10 (the
  growth of a rounding-sized difference): a gap far above that one is a change in the dynamics,
  not chaos amplifying round-off;
- ``statistics``: over 50 random-control episodes of 100 steps, the mean and standard error of the
  root's x displacement (Pusher: the object's displacement), and the share of episodes that leave
  v2's healthy range.
"""

from __future__ import annotations

import argparse
import json
import os

import mujoco
import numpy as np

TASKS = {  # xml, frame_skip, healthy(qpos) or None
    "hopper": ("hopper.xml", 4, lambda q: q[1] > 0.7 and abs(q[2]) < 0.2),
    "walker2d": ("walker2d.xml", 4, lambda q: 0.8 < q[1] < 2.0 and abs(q[2]) < 1.0),
    "halfcheetah": ("half_cheetah.xml", 5, None),
    "ant": ("ant.xml", 5, lambda q: 0.2 <= q[2] <= 1.0),
    "humanoid": ("humanoid.xml", 5, lambda q: 1.0 < q[2] < 2.0),
    "humanoidstandup": ("humanoidstandup.xml", 5, None),
    "pusher": ("pusher.xml", 5, None),
}
CHECK_STEPS = (1, 10, 50)
EPISODES, STEPS = 50, 100


def initial_states(model, rng, n):
  return [(model.qpos0 + rng.uniform(-0.005, 0.005, model.nq), rng.uniform(-0.005, 0.005, model.nv))
          for _ in range(n)]


def controls(model, rng, steps):
  lo, hi = model.actuator_ctrlrange.T
  return rng.uniform(lo, hi, (steps, model.nu))


def rollout(model, frame_skip, qpos, qvel, ctrls, obj=None):
  """qpos after each step; with ``obj`` (a body id), also how far that body moved in x, y."""
  data = mujoco.MjData(model)
  data.qpos[:], data.qvel[:] = qpos, qvel
  mujoco.mj_forward(model, data)
  path = []
  start = data.xpos[obj][:2].copy() if obj is not None else None
  for ctrl in ctrls:
    data.ctrl[:] = ctrl
    for _ in range(frame_skip):
      mujoco.mj_step(model, data)
    path.append(data.qpos.copy())
  moved = float(np.linalg.norm(data.xpos[obj][:2] - start)) if obj is not None else None
  return np.array(path), moved


def run(assets):
  out = {"mujoco": mujoco.__version__, "tasks": {}}
  for name, (xml, frame_skip, healthy) in TASKS.items():
    model = mujoco.MjModel.from_xml_path(os.path.join(assets, xml))
    rng = np.random.default_rng(0)
    starts, ctrls = initial_states(model, rng, EPISODES), [controls(model, rng, STEPS) for _ in range(EPISODES)]
    obj = model.body("object").id if name == "pusher" else None
    paths, x, left, own = [], [], [], []
    for (qpos, qvel), c in zip(starts, ctrls):
      path, moved = rollout(model, frame_skip, qpos, qvel, c, obj)
      shifted, _ = rollout(model, frame_skip, qpos, qvel + 1e-10, c)
      paths.append(path)
      own.append(np.abs(path - shifted).max(axis=1))
      x.append(moved if moved is not None else float(path[-1, 0] - qpos[0]))
      left.append(healthy is not None and not all(healthy(q) for q in path))
    out["tasks"][name] = {"paths": np.array(paths)[:, [s - 1 for s in CHECK_STEPS]].tolist(),
                          "own_growth": np.max(own, axis=0)[[s - 1 for s in CHECK_STEPS]].tolist(),
                          "x": x, "left_healthy": left}
  return out


def compare(ours, ref):
  rows = {}
  for name in TASKS:
    a, b = ours["tasks"][name], ref["tasks"][name]
    gap = np.abs(np.array(a["paths"]) - np.array(b["paths"])).max(axis=(0, 2))
    stats = {}
    for label, r in (("ours", a), ("reference", b)):
      x = np.array(r["x"])
      stats[label] = {"x_mean": float(x.mean()), "x_se": float(x.std(ddof=1) / np.sqrt(len(x))),
                      "left_healthy": float(np.mean(r["left_healthy"]))}
    rows[name] = {"gap": dict(zip(map(str, CHECK_STEPS), gap.tolist())),
                  "own_growth": dict(zip(map(str, CHECK_STEPS), a["own_growth"])), **stats}
  return rows


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("mode", choices=("record", "compare"))
  p.add_argument("--assets", required=True)
  p.add_argument("--reference")
  p.add_argument("--out", required=True)
  args = p.parse_args()
  result = run(args.assets)
  if args.mode == "compare":
    with open(args.reference) as f:
      ref = json.load(f)
    result = {"mujoco": mujoco.__version__, "reference_mujoco": ref["mujoco"], "tasks": compare(result, ref)}
    for name, r in result["tasks"].items():
      print(f"{name:16s} gap at steps {CHECK_STEPS}: " + ", ".join(f"{v:.1e}" for v in r["gap"].values())
            + "  own growth: " + ", ".join(f"{v:.1e}" for v in r["own_growth"].values())
            + f"  x {r['ours']['x_mean']:.3f}±{r['ours']['x_se']:.3f} vs {r['reference']['x_mean']:.3f}±{r['reference']['x_se']:.3f}"
            + f"  left healthy {r['ours']['left_healthy']:.2f} vs {r['reference']['left_healthy']:.2f}")
  with open(args.out, "w") as f:
    json.dump(result, f, indent=1 if args.mode == "compare" else None)
    f.write("\n")


if __name__ == "__main__":
  main()
