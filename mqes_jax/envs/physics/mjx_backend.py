"""MuJoCo XLA (``physics = "mjx"``): the task's model traced into the program, in float32.

The state is MJX's ``Data``. ``physics_iterations`` and ``physics_ls_iterations`` set the model's
solver before it is put on the device. MJX does not implement every MuJoCo feature; a model that
needs one it lacks (Gymnasium's Humanoids choose the PGS solver) is refused with the reason.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco

from mqes_jax.envs.physics import POST_CONSTRAINT_FIELDS, Readout


def check_mjx_model(model, task: str = "this task") -> None:
  """Raises a ValueError naming what MJX cannot run in ``model``."""
  if model.opt.solver == mujoco.mjtSolver.mjSOL_PGS:
    raise ValueError(f"{task}'s model uses MuJoCo's PGS solver, which MJX does not implement; "
                     "use physics=mujoco")


class MjxPhysics:
  """``reset`` and ``step`` of one simulation, pure and vmappable, on MJX."""

  backend = "mjx"

  def __init__(self, model, readouts: tuple[str, ...], frame_skip: int):
    from mujoco import mjx

    check_mjx_model(model)
    self.mjx = mjx
    self.model = model
    self.readouts = tuple(readouts)
    self.frame_skip = frame_skip
    self.post_constraint = any(n in POST_CONSTRAINT_FIELDS for n in self.readouts)
    self.device_model = mjx.put_model(model)
    self.qpos0 = jnp.asarray(model.qpos0, jnp.float32)

  def _readout(self, data, zero_post: bool) -> Readout:
    hi = {}
    for name in self.readouts:
      value = getattr(data, name)
      hi[name] = jnp.zeros_like(value) if (zero_post and name in POST_CONSTRAINT_FIELDS) else value
    return Readout(hi=hi, lo=jax.tree.map(jnp.zeros_like, hi))

  def reset(self, qpos_offset, qvel_offset):
    data = self.mjx.make_data(self.device_model)
    data = data.replace(qpos=self.qpos0 + qpos_offset, qvel=jnp.asarray(qvel_offset, jnp.float32))
    data = self.mjx.forward(self.device_model, data)
    return data, self._readout(data, zero_post=True)

  def step(self, data, ctrl):
    data = data.replace(ctrl=jnp.asarray(ctrl, jnp.float32))
    data = jax.lax.fori_loop(0, self.frame_skip,
                             lambda _, d: self.mjx.step(self.device_model, d), data)
    if self.post_constraint:
      data = self.mjx.rne_postconstraint(self.device_model, data)
    unstable = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)))
    return data, self._readout(data, zero_post=False), unstable.astype(jnp.float32)
