"""The paper's tasks as Gymnasium defines them (MuJoCo v5), as pure JAX functions of the physics.

A task is a model (loaded from the XML file the ``gymnasium`` package installs) plus pure
``observe``, ``reward``, ``terminated`` and ``reset_offsets`` functions, written from Gymnasium's
``*_v5.py`` with its default constructor arguments. A physics backend (``envs/physics``) steps
the model; ``GymEnv`` joins the two into the Brax-style environment that the episode functions,
the task variants (sparse rewards, observation noise) and the loop use.

Actions: the agent acts in [-1, 1]^nu; ``GymEnv`` maps that box affinely onto the actuators'
``ctrlrange`` (the identity for the walkers; x0.4 for the Humanoids, x2 for Pusher), as the
paper's SAC-family code does with a normalised action space. Gymnasium's step receives the
mapped controls, and its control costs are of those.

Every float the reward reads is taken from the float64 simulation (``physics.Readout``):
velocities are ``displacement / dt`` of float64 positions, rounded once to float32.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import os
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mqes_jax.envs.physics import PhysicsOptions, Readout, displacement, make_physics


def gymnasium_xml(name: str) -> str:
  """Path of a model XML installed by the ``gymnasium`` package (read, never copied)."""
  try:
    root = importlib.resources.files("gymnasium") / "envs" / "mujoco" / "assets"
  except ModuleNotFoundError as e:  # pragma: no cover - gymnasium is a dependency
    raise ValueError("the gym_* tasks need the gymnasium package: pip install gymnasium") from e
  path = str(root / name)
  if not os.path.exists(path):
    raise ValueError(f"gymnasium installs no model {name!r} (looked in {root})")
  return path


def load_model(spec: GymTaskSpec) -> mujoco.MjModel:
  """The task's model: Gymnasium's XML, compiled through ``mujoco.MjSpec`` with
  ``spec.model_edit`` where the task has one."""
  if spec.model_edit is None:
    return mujoco.MjModel.from_xml_path(gymnasium_xml(spec.xml))
  model_spec = mujoco.MjSpec.from_file(gymnasium_xml(spec.xml))
  spec.model_edit(model_spec)
  return model_spec.compile()


@dataclasses.dataclass(frozen=True)
class GymTaskSpec:
  """One Gymnasium v5 task: its model and its pure functions of the physics readouts."""

  name: str
  gym_id: str
  """Gymnasium's id of the same task (the oracle the tests compare with)."""
  xml: str
  frame_skip: int
  readouts: tuple[str, ...]
  """MjData fields the functions read."""
  observe: Callable
  """``observe(r: Readout, m: ModelInfo) -> obs``"""
  reward: Callable
  """``reward(before: Readout, after: Readout, ctrl, m: ModelInfo) -> (reward, metrics)``"""
  terminated: Callable
  """``terminated(r: Readout, m: ModelInfo) -> bool``"""
  reset_offsets: Callable
  """``reset_offsets(key, m: ModelInfo) -> (qpos - qpos0, qvel)`` of a fresh initial state"""
  description: str
  model_edit: Callable | None = None
  """``model_edit(mujoco.MjSpec)``: a change to the XML's model before it is compiled (None: none)"""


@dataclasses.dataclass(frozen=True)
class ModelInfo:
  """What the pure functions need of the model (host constants)."""

  nq: int
  nv: int
  dt: float
  timestep: float
  nbody: int
  body_mass: np.ndarray
  body_ids: dict


def _model_info(model, frame_skip: int) -> ModelInfo:
  ids = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i): i for i in range(model.nbody)}
  return ModelInfo(nq=model.nq, nv=model.nv, dt=float(model.opt.timestep) * frame_skip,
                   timestep=float(model.opt.timestep), nbody=model.nbody,
                   body_mass=np.asarray(model.body_mass, np.float32), body_ids=ids)


def _uniform(key, n, scale):
  return jax.random.uniform(key, (n,), jnp.float32, -scale, scale)


def _uniform_offsets(scale):
  def offsets(key, m):
    kq, kv = jax.random.split(key)
    return _uniform(kq, m.nq, scale), _uniform(kv, m.nv, scale)
  return offsets


def _uniform_normal_offsets(scale):  # qpos uniform, qvel Gaussian (HalfCheetah, Ant)
  def offsets(key, m):
    kq, kv = jax.random.split(key)
    return _uniform(kq, m.nq, scale), scale * jax.random.normal(kv, (m.nv,), jnp.float32)
  return offsets


def _ctrl_cost(weight, ctrl):
  return weight * jnp.sum(jnp.square(ctrl))


def _x_velocity(before, after, m):
  return displacement(before, after, "qpos")[0] / m.dt


# -- Hopper-v5 and Walker2d-v5 ---------------------------------------------------------------------
def _planar_observe(r, m, clip=10.0):
  velocity = jnp.clip(r["qvel"], -clip, clip) if clip else r["qvel"]
  return jnp.concatenate([r["qpos"][1:], velocity])


def _hopper_healthy(r, m):
  z, angle = r["qpos"][1], r["qpos"][2]
  state = jnp.concatenate([r["qpos"], r["qvel"]])[2:]
  return jnp.all((-100.0 < state) & (state < 100.0)) & (0.7 < z) & (-0.2 < angle) & (angle < 0.2)


def _walker_healthy(r, m):
  z, angle = r["qpos"][1], r["qpos"][2]
  return (0.8 < z) & (z < 2.0) & (-1.0 < angle) & (angle < 1.0)


def _alive_bonus(healthy, alive):
  """v5's bonus is paid while healthy; v2 paid ``alive`` on every step, the terminal one too."""
  return healthy.astype(jnp.float32) if alive is None else alive


def _walker_reward(healthy, alive=None):
  def reward(before, after, ctrl, m):
    x_velocity = _x_velocity(before, after, m)
    value = x_velocity + _alive_bonus(healthy(after, m), alive) - _ctrl_cost(1e-3, ctrl)
    return value, {"x_velocity": x_velocity, "x_position": after["qpos"][0]}
  return reward


# -- HalfCheetah-v5 --------------------------------------------------------------------------------
def _cheetah_reward(before, after, ctrl, m):
  x_velocity = _x_velocity(before, after, m)
  return (x_velocity - _ctrl_cost(0.1, ctrl),
          {"x_velocity": x_velocity, "x_position": after["qpos"][0]})


# -- Ant-v5 ----------------------------------------------------------------------------------------
def _contact_forces(r, m):
  """``cfrc_ext``; zero where the task does not read it (v2: mujoco-py 2.x left it zero, since gym's
  v2 environments never called ``mj_rnePostConstraint``)."""
  return r["cfrc_ext"] if "cfrc_ext" in r.hi else jnp.zeros((m.nbody, 6), jnp.float32)


def _ant_contact_forces(r, m):
  return jnp.clip(_contact_forces(r, m), -1.0, 1.0)


def _ant_observe(r, m):
  return jnp.concatenate([r["qpos"][2:], r["qvel"], _ant_contact_forces(r, m)[1:].reshape(-1)])


def _ant_healthy(r, m):
  z = r["qpos"][2]
  finite = jnp.all(jnp.isfinite(r["qpos"])) & jnp.all(jnp.isfinite(r["qvel"]))
  return finite & (0.2 <= z) & (z <= 1.0)


def _ant_reward(before, after, ctrl, m, alive=None):
  x_velocity = displacement(before, after, "xpos")[1, 0] / m.dt  # main_body = 1, the torso
  contact_cost = 5e-4 * jnp.sum(jnp.square(_ant_contact_forces(after, m)))
  value = (x_velocity + _alive_bonus(_ant_healthy(after, m), alive) - _ctrl_cost(0.5, ctrl)
           - contact_cost)
  return value, {"x_velocity": x_velocity, "x_position": after["qpos"][0]}


# -- Humanoid-v5 and HumanoidStandup-v5 ------------------------------------------------------------
def _humanoid_observe(r, m):
  return jnp.concatenate([r["qpos"][2:], r["qvel"], r["cinert"][1:].reshape(-1),
                          r["cvel"][1:].reshape(-1), r["qfrc_actuator"][6:],
                          _contact_forces(r, m)[1:].reshape(-1)])


def _humanoid_healthy(r, m):
  z = r["qpos"][2]
  return (1.0 < z) & (z < 2.0)


def _quadratic_cost(weight, x, upper=10.0):
  return jnp.minimum(weight * jnp.sum(jnp.square(x)), upper)


def _humanoid_reward(before, after, ctrl, m, alive=None):
  # mass_center's x: a mass-weighted mean of the bodies' centres, differenced body by body.
  mass = jnp.asarray(m.body_mass)
  x_velocity = jnp.sum(mass * displacement(before, after, "xipos")[:, 0]) / jnp.sum(mass) / m.dt
  value = (1.25 * x_velocity + 5.0 * _alive_bonus(_humanoid_healthy(after, m), alive)
           - _ctrl_cost(0.1, ctrl)
           - _quadratic_cost(5e-7, _contact_forces(after, m)))
  return value, {"x_velocity": x_velocity, "x_position": after["qpos"][0]}


def _standup_reward(before, after, ctrl, m):
  uph = after["qpos"][2] / m.timestep  # Gymnasium divides the height by the timestep, not dt
  value = uph - _ctrl_cost(0.1, ctrl) - _quadratic_cost(0.5e-6, _contact_forces(after, m)) + 1.0
  z_velocity = displacement(before, after, "qpos")[2] / m.dt
  return value, {"z_velocity": z_velocity, "x_position": after["qpos"][0]}


# -- Pusher-v5 -------------------------------------------------------------------------------------
def _body(r, m, name):
  return r["xpos"][m.body_ids[name]]


def _pusher_observe(r, m):
  return jnp.concatenate([r["qpos"][:7], r["qvel"][:7], _body(r, m, "tips_arm"),
                          _body(r, m, "object"), _body(r, m, "goal")])


def _body_gap(r, m, a, b):
  ia, ib = m.body_ids[a], m.body_ids[b]
  return (r.hi["xpos"][ia] - r.hi["xpos"][ib]) + (r.lo["xpos"][ia] - r.lo["xpos"][ib])


def _pusher_reward(before, after, ctrl, m):
  reward_near = -jnp.linalg.norm(_body_gap(after, m, "object", "tips_arm")) * 0.5
  reward_dist = -jnp.linalg.norm(_body_gap(after, m, "object", "goal"))
  reward_ctrl = -jnp.sum(jnp.square(ctrl)) * 0.1
  return reward_dist + reward_ctrl + reward_near, {"reward_dist": reward_dist}


def _pusher_v2_reward(before, after, ctrl, m):
  """v2 measured the distances before the physics step (``do_simulation`` came after them)."""
  value, _ = _pusher_reward(before, before, ctrl, m)
  _, metrics = _pusher_reward(before, after, ctrl, m)
  return value, metrics


PUSHER_V2_OBJECT_DENSITY = 1.0
"""The density given to the cylinder of v2's Pusher object (the XML's is 1e-5)."""


def _pusher_v2_object(model_spec) -> None:
  """v2's Pusher object, made heavy enough for MuJoCo >= 3 to push it as MuJoCo 2 did.

  The XML's object weighs 1.3e-8 kg. Under MuJoCo 2 the arm pushed it, and its path hardly depended
  on its mass up to a density of about 1 (the damping of its slide joints dominates); under
  MuJoCo >= 3 the arm passes through it (Gymnasium refuses Pusher-v4 there, and v5 raised its
  mass 600-fold). At density 1 MuJoCo 4 replays MuJoCo 2.3.7's recorded pushes
  (``tests/reference/pusher_mujoco2.py``; the figures: ``docs/gym_tasks.md``). The invisible
  sphere geom, which collides with nothing, is left as it is."""
  for geom in model_spec.body("object").geoms:
    if geom.type == mujoco.mjtGeom.mjGEOM_CYLINDER:
      geom.density = PUSHER_V2_OBJECT_DENSITY


def _pusher_offsets(key, m):
  """The object uniform in [-0.3, 0] x [-0.2, 0.2] at least 0.17 from the goal (rejection
  sampling, as Gymnasium's loop), the goal at the origin, arm velocities uniform +-0.005."""
  k_cylinder, k_vel = jax.random.split(key)

  def draw(carry):
    key, _ = carry
    key, kx, ky = jax.random.split(key, 3)
    return key, jnp.stack([jax.random.uniform(kx, (), jnp.float32, -0.3, 0.0),
                           jax.random.uniform(ky, (), jnp.float32, -0.2, 0.2)])

  _, cylinder = jax.lax.while_loop(lambda c: jnp.linalg.norm(c[1]) <= 0.17, draw,
                                   draw((k_cylinder, jnp.zeros(2, jnp.float32))))
  qpos = jnp.zeros(m.nq, jnp.float32).at[-4:-2].set(cylinder)  # the goal's qpos0 is the origin
  qvel = _uniform(k_vel, m.nv, 0.005).at[-4:].set(0.0)
  return qpos, qvel


def _never(r, m):
  return jnp.zeros((), bool)


def _not(healthy):
  return lambda r, m: ~healthy(r, m)


SPECS: dict[str, GymTaskSpec] = {s.name: s for s in [
    GymTaskSpec("gym_hopper", "Hopper-v5", "hopper.xml", 4, ("qpos", "qvel"), _planar_observe,
                _walker_reward(_hopper_healthy), _not(_hopper_healthy), _uniform_offsets(5e-3),
                "Hopper-v5 (Gymnasium): 3-dim action, 11-dim observation; terminates when "
                "unhealthy."),
    GymTaskSpec("gym_walker2d", "Walker2d-v5", "walker2d_v5.xml", 4, ("qpos", "qvel"),
                _planar_observe, _walker_reward(_walker_healthy), _not(_walker_healthy),
                _uniform_offsets(5e-3),
                "Walker2d-v5 (Gymnasium): 6-dim action, 17-dim observation; terminates when "
                "unhealthy."),
    GymTaskSpec("gym_halfcheetah", "HalfCheetah-v5", "half_cheetah.xml", 5, ("qpos", "qvel"),
                lambda r, m: _planar_observe(r, m, clip=None), _cheetah_reward, _never,
                _uniform_normal_offsets(0.1),
                "HalfCheetah-v5 (Gymnasium): 6-dim action, 17-dim observation; never terminates."),
    GymTaskSpec("gym_ant", "Ant-v5", "ant.xml", 5, ("qpos", "qvel", "xpos", "cfrc_ext"),
                _ant_observe, _ant_reward, _not(_ant_healthy), _uniform_normal_offsets(0.1),
                "Ant-v5 (Gymnasium): 8-dim action, 105-dim observation (contact forces included); "
                "terminates when unhealthy."),
    GymTaskSpec("gym_humanoid", "Humanoid-v5", "humanoid.xml", 5,
                ("qpos", "qvel", "xipos", "cinert", "cvel", "qfrc_actuator", "cfrc_ext"),
                _humanoid_observe, _humanoid_reward, _not(_humanoid_healthy),
                _uniform_offsets(1e-2),
                "Humanoid-v5 (Gymnasium): 17-dim action, 348-dim observation; terminates when it "
                "falls."),
    GymTaskSpec("gym_humanoidstandup", "HumanoidStandup-v5", "humanoidstandup.xml", 5,
                ("qpos", "qvel", "cinert", "cvel", "qfrc_actuator", "cfrc_ext"), _humanoid_observe,
                _standup_reward, _never, _uniform_offsets(1e-2),
                "HumanoidStandup-v5 (Gymnasium): 17-dim action, 348-dim observation; rewarded for "
                "height."),
    GymTaskSpec("gym_pusher", "Pusher-v5", "pusher_v5.xml", 5, ("qpos", "qvel", "xpos"),
                _pusher_observe, _pusher_reward, _never, _pusher_offsets,
                "Pusher-v5 (Gymnasium): 7-dim arm pushing an object to a goal, 23-dim observation."),
]}

PGS_TASKS = frozenset({"gym_humanoid", "gym_humanoidstandup"})
"""Tasks whose XML chooses MuJoCo's PGS solver, which MJX does not implement."""

def _without(names, drop):
  return tuple(n for n in names if n != drop)


def _v2_spec(spec: GymTaskSpec) -> GymTaskSpec:
  """gym's v2 version of a v5 task, as far as Gymnasium's files allow (``docs/gym_tasks.md``): the
  alive bonus on every step, the terminal one included; contact forces read as zero (mujoco-py
  2.x computed ``cfrc_ext`` only in ``mj_rnePostConstraint``, which v2 never called), so they are
  not read at all; Pusher's distances before the step; v2's models where v5 changed them, Pusher's
  object heavy enough to be pushed on MuJoCo >= 3 (``_pusher_v2_object``). The
  observation keeps v5's size: the entries v5 dropped were zero in v2 too."""
  name, readouts = spec.name, _without(spec.readouts, "cfrc_ext")
  changes = {
      "gym_hopper": {"reward": _walker_reward(_hopper_healthy, alive=1.0)},
      "gym_walker2d": {"reward": _walker_reward(_walker_healthy, alive=1.0), "xml": "walker2d.xml"},
      "gym_halfcheetah": {},
      "gym_ant": {"reward": lambda b, a, c, m: _ant_reward(b, a, c, m, alive=1.0)},
      "gym_humanoid": {"reward": lambda b, a, c, m: _humanoid_reward(b, a, c, m, alive=1.0)},
      "gym_humanoidstandup": {},
      "gym_pusher": {"reward": _pusher_v2_reward, "xml": "pusher.xml", "model_edit": _pusher_v2_object},
  }[name]
  return dataclasses.replace(spec, readouts=readouts, gym_id=spec.gym_id.replace("-v5", "-v2"),
                             description=spec.description.replace("-v5", "-v2") + " (gym v2)",
                             **changes)


GYM_VERSIONS = ("v5", "v2")


def gym_spec(name: str, gym_version: str = "v5") -> GymTaskSpec:
  """The task ``name`` as Gymnasium's v5 defines it, or as gym's v2 did."""
  if gym_version not in GYM_VERSIONS:
    raise ValueError(f"unknown gym_version {gym_version!r}; valid: {', '.join(GYM_VERSIONS)}")
  return SPECS[name] if gym_version == "v5" else _v2_spec(SPECS[name])


@struct.dataclass
class GymPipelineState:
  physics: Any
  """The backend's state: MuJoCo C's float64 state words, or MJX's Data."""
  readout: Readout
  """The fields the task read after the last call (the next step's "before")."""


@struct.dataclass
class GymState:
  """A Brax-style environment state (the fields the episode functions and wrappers use)."""

  pipeline_state: GymPipelineState
  obs: jax.Array
  reward: jax.Array
  done: jax.Array
  metrics: dict
  info: dict = struct.field(default_factory=dict)


class GymEnv:
  """A Gymnasium task stepped by a physics backend, with Brax's ``reset(key)`` /
  ``step(state, a)``."""

  def __init__(self, spec: GymTaskSpec, options: PhysicsOptions):
    self.spec = spec
    self.model = load_model(spec)
    if options.backend == "mjx":
      from mqes_jax.envs.physics.mjx_backend import check_mjx_model

      check_mjx_model(self.model, spec.name)
    self.physics = make_physics(self.model, spec.readouts, spec.frame_skip, options)
    self.info = _model_info(self.model, spec.frame_skip)
    low, high = self.model.actuator_ctrlrange.T.astype(np.float32)
    self._ctrl_center = jnp.asarray((low + high) / 2)
    self._ctrl_half = jnp.asarray((high - low) / 2)
    self.dt = self.info.dt

  # The Brax Env interface the wrappers and episode functions use.
  @property
  def unwrapped(self):
    return self

  @property
  def action_size(self) -> int:
    return int(self.model.nu)

  @property
  def observation_size(self) -> int:
    return int(jax.eval_shape(self.reset, jax.random.key(0)).obs.shape[-1])

  @property
  def backend(self) -> str:
    return self.physics.backend

  def ctrl(self, action):
    """The controls of an action in [-1, 1]^nu: the actuators' ctrlrange, affinely."""
    return self._ctrl_center + self._ctrl_half * action

  def _metrics_like(self, readout):
    _, metrics = jax.eval_shape(lambda r, c: self.spec.reward(r, r, c, self.info), readout,
                                self._ctrl_center)
    return {k: jnp.zeros(v.shape, v.dtype) for k, v in metrics.items()}

  def reset(self, rng) -> GymState:
    qpos_offset, qvel_offset = self.spec.reset_offsets(rng, self.info)
    physics, readout = self.physics.reset(qpos_offset, qvel_offset)
    metrics = {**self._metrics_like(readout), "physics_unstable": jnp.zeros((), jnp.float32)}
    return GymState(pipeline_state=GymPipelineState(physics, readout),
                    obs=self.spec.observe(readout, self.info), reward=jnp.zeros((), jnp.float32),
                    done=jnp.zeros((), jnp.float32), metrics=metrics)

  def step(self, state: GymState, action) -> GymState:
    ctrl = self.ctrl(action)
    physics, readout, unstable = self.physics.step(state.pipeline_state.physics, ctrl)
    reward, metrics = self.spec.reward(state.pipeline_state.readout, readout, ctrl, self.info)
    obs = self.spec.observe(readout, self.info)
    terminated = self.spec.terminated(readout, self.info)
    # An unstable simulation (or a non-finite value) ends the episode without reaching the buffer:
    # the step's observation stays the last finite one and its reward is 0.
    bad = (unstable > 0) | ~jnp.all(jnp.isfinite(obs)) | ~jnp.isfinite(reward)
    obs = jnp.where(bad, state.obs, obs)
    reward = jnp.where(bad, 0.0, reward).astype(jnp.float32)
    metrics = {k: jnp.where(bad, 0.0, v).astype(jnp.float32) for k, v in metrics.items()}
    done = (terminated | bad).astype(jnp.float32)
    return GymState(pipeline_state=GymPipelineState(physics, readout), obs=obs, reward=reward,
                    done=done, metrics={**metrics, "physics_unstable": bad.astype(jnp.float32)},
                    info=state.info)


def make_gym_env(name: str, options: PhysicsOptions, gym_version: str = "v5") -> GymEnv:
  return GymEnv(gym_spec(name, gym_version), options)
