"""Does Ant plateau near 80 because of Brax's Ant model? Our trainer on an Ant closer to gym's Ant-v2.

  python results/ant-gym-contacts-cpu2-20261216/ant_gym_like_model.py random [EPISODES STEPS]   (C MuJoCo, a minute)
  python results/ant-gym-contacts-cpu2-20261216/ant_gym_like_model.py train ARGS...            (``mqes-jax train`` ARGS; adds the tasks below)
  python results/ant-gym-contacts-cpu2-20261216/ant_gym_like_model.py compare PATH/TO/gym/envs/mujoco/assets/ant.xml   (gym's own file)
  python results/ant-gym-contacts-cpu2-20261216/ant_gym_like_model.py random-file PATH/TO/ant.xml [EPISODES STEPS]   (that file as it
      is, reset as gym resets, under whatever MuJoCo is installed; needs only mujoco and numpy)

The paper's Ant-v2 (gym, mujoco-py) and Brax's MJX Ant (our ``ant``) share the body, the gears,
the reward and the healthy range, but not the model's contacts and integrator: in Brax's model only
four massless foot spheres touch the floor (every other geom has ``contype=0``, so a flipped
torso sinks through the floor), where gym's lets every geom touch it, with a 0.01 contact margin,
and gym integrates with RK4 where Brax's uses Euler. Here Brax's own ``ant.xml`` is edited to
gym's settings (our edit, not gym's file) and registered as two tasks:

- ``ant_gym_contacts``: every geom collides with the floor (no foot spheres), margin 0.01; Euler.
- ``ant_gym_contacts_rk4``: the same, integrated with RK4.

Everything else is our ``ant``: Brax's ``Ant`` environment (reward, observation, reset at z=0.55
with its noise, 5 substeps of 0.01 s) and Brax's MJX solver settings for it (Newton, 1 iteration,
4 line-search steps). ``random`` steps each model in C MuJoCo under uniform random actions and
reports how untrained episodes end (compare ``results/ant-sac-num-envs-1-cpu2-20261215/ant_early_termination.py`` for MJX), also
with gym's solver iterations (MuJoCo's default, 100) and gym's initial pose.
"""
from __future__ import annotations

import os
import sys
import xml.etree.ElementTree as ET

import numpy as np

HEALTHY_Z = (0.2, 1.0)  # Brax's and gym's Ant: an episode ends when the torso leaves this range
SUBSTEPS = 5
MJX_SOLVER_FIELDS = ("solver", "disableflags", "iterations", "ls_iterations")


def ant_xml(gym_contacts: bool, rk4: bool) -> str:
  """Brax's ant.xml, with gym's contact geometry and/or integrator."""
  import brax

  root = ET.parse(os.path.join(os.path.dirname(brax.__file__), "envs", "assets", "ant.xml")).getroot()
  if rk4:
    root.find("option").set("integrator", "RK4")
  if gym_contacts:
    geom_default = root.find("default").find("geom")
    geom_default.set("contype", "1")
    geom_default.set("margin", "0.01")
    for body in root.iter("body"):  # gym's legs end in their capsules
      for geom in list(body.findall("geom")):
        if geom.get("name", "").endswith("foot_geom"):
          body.remove(geom)
  return ET.tostring(root, encoding="unicode")


def make_env(gym_contacts: bool = True, rk4: bool = False):
  """Our ``ant`` (Brax's MJX Ant) stepping the edited model under Brax's MJX solver settings."""
  import mujoco
  from brax.io import mjcf

  from mqes_jax.envs import tasks

  env = tasks.brax_env("ant")
  model = mujoco.MjModel.from_xml_string(ant_xml(gym_contacts, rk4))
  brax_opt = env.unwrapped.sys.opt  # the solver settings brax.envs.ant.Ant sets for MJX, taken over as they are
  env.unwrapped.sys = mjcf.load_model(model).tree_replace(
      {f"opt.{field}": getattr(brax_opt, field) for field in MJX_SOLVER_FIELDS})
  return env


def register():
  from mqes_jax.envs import tasks

  tasks.register_task("ant_gym_contacts", lambda: make_env(True, False),
                      "Ant with gym's contacts (every geom, margin 0.01), Euler (results/ant-gym-contacts-cpu2-20261216/ant_gym_like_model.py)")
  tasks.register_task("ant_gym_contacts_rk4", lambda: make_env(True, True),
                      "Ant with gym's contacts and RK4 (results/ant-gym-contacts-cpu2-20261216/ant_gym_like_model.py)")


def random_episodes(gym_contacts: bool, rk4: bool, episodes: int, steps: int, seed: int = 0,
                    iterations: int | None = None, gym_init: bool = False) -> dict:
  """Uniform random actions in C MuJoCo (the model's own solver settings, or ``iterations`` solver
  iterations: gym's mujoco-py models leave MuJoCo's default, 100); how episodes end."""
  import mujoco

  model = mujoco.MjModel.from_xml_string(ant_xml(gym_contacts, rk4))
  if iterations is not None:
    model.opt.iterations = iterations
  # Brax resets to its init_qpos (z=0.55, ankles bent), gym to the model's qpos0 (z=0.75, every
  # joint at 0); both add the same noise.
  init_q = model.qpos0.copy() if gym_init else model.numeric("init_qpos").data
  return _random_episodes(model, init_q, episodes, steps, seed)


def random_episodes_of_file(path: str, episodes: int, steps: int, seed: int = 0) -> dict:
  """``random_episodes`` on a model file as it is (its own solver and integrator), reset as gym
  resets: the file's qpos0 plus the noise. Needs only mujoco and numpy, so it runs under any
  MuJoCo release that pip offers for this Python."""
  import mujoco

  model = mujoco.MjModel.from_xml_path(path)
  return _random_episodes(model, model.qpos0.copy(), episodes, steps, seed)


def _random_episodes(model, init_q: np.ndarray, episodes: int, steps: int, seed: int) -> dict:
  import mujoco

  data = mujoco.MjData(model)
  rng = np.random.default_rng(seed)
  ends, above, below = [], 0, 0
  for _ in range(episodes):
    mujoco.mj_resetData(model, data)
    data.qpos[:] = init_q + rng.uniform(-0.1, 0.1, model.nq)
    data.qvel[:] = 0.1 * rng.standard_normal(model.nv)
    end = steps
    for t in range(steps):
      data.ctrl[:] = rng.uniform(-1.0, 1.0, model.nu)
      for _ in range(SUBSTEPS):
        mujoco.mj_step(model, data)
      z = data.qpos[2]
      if not HEALTHY_Z[0] <= z <= HEALTHY_Z[1]:
        end, above, below = t, above + (z > HEALTHY_Z[1]), below + (z < HEALTHY_Z[0])
        break
    ends.append(end)
  return {"ended": int(sum(e < steps for e in ends)), "median_end": float(np.median(ends)), "above": above,
          "below": below}


PHYSICAL_FIELDS = ("geom_contype", "geom_conaffinity", "geom_margin", "geom_size", "geom_friction", "geom_condim",
                   "geom_solref", "geom_solimp", "body_mass", "body_inertia", "body_pos", "dof_armature",
                   "dof_damping", "jnt_range", "actuator_gear", "actuator_ctrlrange", "qpos0")
OPTION_FIELDS = ("timestep", "integrator", "solver", "iterations", "ls_iterations", "cone", "impratio")


def compare(gym_xml_path: str) -> list[str]:
  """Field-by-field differences between gym's own ant.xml (a path to it: gym is not a dependency)
  and ``ant_gym_contacts_rk4``'s model (gym resets to qpos0, Brax to its init_qpos)."""
  import mujoco

  gym = mujoco.MjModel.from_xml_path(gym_xml_path)
  ours = mujoco.MjModel.from_xml_string(ant_xml(True, True))
  lines = []
  for f in PHYSICAL_FIELDS:
    a, b = getattr(gym, f), getattr(ours, f)
    same = a.shape == b.shape and np.allclose(a, b)
    lines.append(f"{f}: {'equal' if same else f'differs (gym {a.tolist()}, ours {b.tolist()})'}")
  for f in OPTION_FIELDS:
    a, b = getattr(gym.opt, f), getattr(ours.opt, f)
    lines.append(f"opt.{f}: {'equal' if a == b else 'differs'} (gym {a}, ours {b})")
  return lines


def main(argv: list[str]) -> int:
  if argv[:1] == ["compare"] and len(argv) == 2:
    print("\n".join(compare(argv[1])))
    return 0
  if argv[:1] == ["random-file"] and len(argv) in (2, 4):
    import mujoco

    episodes, steps = (int(argv[2]), int(argv[3])) if len(argv) == 4 else (64, 100)
    r = random_episodes_of_file(argv[1], episodes, steps)
    print(f"| {os.path.basename(argv[1])} | MuJoCo {mujoco.__version__} | {episodes} episodes of up to {steps} "
          f"steps | ended early {r['ended']}/{episodes} | median step of the end {r['median_end']:g} | "
          f"torso z > 1.0: {r['above']} | z < 0.2: {r['below']} |")
    return 0
  if argv[:1] == ["random"]:
    episodes, steps = (int(argv[1]), int(argv[2])) if len(argv) > 2 else (64, 100)
    print(f"uniform random actions, {episodes} episodes of up to {steps} steps, C MuJoCo")
    print("| model | integrator | solver iterations | initial pose | ended early | median step of the end | torso z > 1.0 | z < 0.2 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, gym_contacts, rk4 in (("Brax's (our ant)", False, False), ("Brax's", False, True),
                                    ("gym's contacts", True, False), ("gym's contacts", True, True)):
      for iterations in (None, 100):
        for gym_init in (False, True):
          r = random_episodes(gym_contacts, rk4, episodes, steps, iterations=iterations, gym_init=gym_init)
          print(f"| {name} | {'RK4' if rk4 else 'Euler'} | {iterations or 'xml: 4'} | "
                f"{'gym (z=0.75, joints 0)' if gym_init else 'Brax (z=0.55)'} | {r['ended']}/{episodes} | "
                f"{r['median_end']:g} | {r['above']} | {r['below']} |")
    return 0
  if argv[:1] == ["train"]:
    from mqes_jax import cli

    register()
    return cli.main(argv)
  print(__doc__, file=sys.stderr)
  return 2


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
