"""Pushes of gym v2's Pusher object under MuJoCo 2.x, the engine the paper's agents ran on.

Under MuJoCo >= 3 the object of v2's ``pusher.xml`` (1.3e-8 kg) is no longer pushed by the arm,
which passes through it; this records how it moved under MuJoCo 2.3.7, the last 2.x release, for
``tests/test_gym_v2.py`` to replay on the engine we run. Run it in an environment of its own (it
imports neither jax nor this package):

    python3 -m venv /tmp/mj2 && /tmp/mj2/bin/pip install mujoco==2.3.7 numpy
    /tmp/mj2/bin/python tests/reference/pusher_mujoco2.py --xml "$(python -c 'import gymnasium, os; print(os.path.dirname(gymnasium.__file__))')/envs/mujoco/assets/pusher.xml"

Each episode starts the object where Gymnasium's reset may put it (uniform in [-0.3, 0] x
[-0.2, 0.2], at least 0.17 from the goal) and steps a noisy scripted push toward the goal: the
arm's tip is driven behind the object, then through it. Written: the controls (float32 values, so
that the file's 9 digits are exact) and the object's x, y at the start and after each of the 100
steps of 5 physics steps.
"""

from __future__ import annotations

import argparse
import json

import mujoco
import numpy as np

EPISODES, STEPS, FRAME_SKIP = 10, 100, 5


def scripted_push(model, start, rng):
  """One episode's controls and the object's x, y at its start and after each step."""
  data = mujoco.MjData(model)
  obj, tip, goal = (model.body(n).id for n in ("object", "tips_arm", "goal"))
  mujoco.mj_resetData(model, data)
  data.qpos[-4:-2] = start
  mujoco.mj_forward(model, data)
  jac = np.zeros((3, model.nv))
  controls, path = [], [[round(float(v), 7) for v in data.xpos[obj][:2]]]
  for t in range(STEPS):
    toward = data.xpos[goal] - data.xpos[obj]
    toward[2] = 0.0
    toward /= np.linalg.norm(toward) + 1e-9
    target = data.xpos[obj] + (-0.06 if t < 40 else 0.03) * toward
    mujoco.mj_jacBody(model, data, jac, None, tip)
    torque = jac[:, :7].T @ (20.0 * (target - data.xpos[tip])) - 0.5 * data.qvel[:7]
    ctrl = np.clip(torque + rng.normal(0.0, 0.3, 7), -2.0, 2.0).astype(np.float32)
    data.ctrl[:] = ctrl
    for _ in range(FRAME_SKIP):
      mujoco.mj_step(model, data)
    controls.append([float(f"{c:.9g}") for c in ctrl])
    path.append([round(float(v), 7) for v in data.xpos[obj][:2]])
  return controls, path


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--xml", required=True, help="gym v2's pusher.xml (Gymnasium's assets)")
  p.add_argument("--out", default="tests/reference/pusher_mujoco2.json")
  args = p.parse_args()
  model = mujoco.MjModel.from_xml_path(args.xml)
  rng = np.random.default_rng(0)
  episodes = []
  while len(episodes) < EPISODES:
    start = np.array([rng.uniform(-0.3, 0.0), rng.uniform(-0.2, 0.2)])
    if np.linalg.norm(start) <= 0.17:
      continue
    controls, path = scripted_push(model, start, rng)
    episodes.append({"start": start.tolist(), "controls": controls, "object_xy": path})
  record = {"mujoco": mujoco.__version__, "frame_skip": FRAME_SKIP, "episodes": episodes,
            "command": "python tests/reference/pusher_mujoco2.py --xml .../pusher.xml"}
  with open(args.out, "w") as f:
    json.dump(record, f, separators=(",", ":"))
    f.write("\n")
  moved = [np.linalg.norm(np.subtract(e["object_xy"][-1], e["object_xy"][0])) for e in episodes]
  print(f"mujoco {mujoco.__version__}: {len(episodes)} episodes, object moved "
        + ", ".join(f"{m:.3f}" for m in moved) + " m")


if __name__ == "__main__":
  main()
