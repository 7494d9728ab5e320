"""Stochastic Ant (paper Sec. 5.4.1): Ant with heteroscedastic Gaussian observation noise.

The paper adds state-dependent ("heterogeneous") noise to Ant-v2's observation without giving its
form; ours is explicit. The agent observes

    obs_t = true_obs_t + std(s_t) * eps_t,    eps_t ~ N(0, I), a fresh draw every reset and step,
    std(s) = base_std + scale * sigmoid(slope * (x(s) - x0)),

where ``x(s)`` is the true torso x position (``pipeline_state.x.pos[0, 0]``, the quantity of Brax's
``metrics['x_position']``; not part of Ant's observation, which excludes x and y). The same std
applies to every observation component. Defaults (constructor arguments of
``HeteroscedasticObsNoise`` / ``make_stochastic_ant``):

    base_std = 0.05, scale = 0.25, slope = 1.0 per metre, x0 = 3.0 metres,

so the std is about 0.05 near the start (an untrained ant stays within about a metre of the
origin: std(0) = 0.062), 0.175 at x = 3 m and approaches 0.30 beyond about 7 m, i.e. the noise
grows as the ant gets where a good policy takes it (a trained Ant runs several metres in its
100-step, 5-second episode). The noise is zero-mean and depends on the state only through ``x``.

Only the observation changes. The physics, reward and termination are the base Ant's, computed
by it from the true state (the base env never reads ``state.obs``); the reset key is passed to the
base env unchanged, so the wrapped and the base env start from the same state for the same key.
The noise key lives in ``state.info['obs_noise_key']`` (raw ``uint32[2]`` key data), derived from
the reset key by ``fold_in`` and split at every step, so everything stays a pure function of the
reset key. ``state.metrics['obs_noise_std']`` records the std used for the current observation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

DEFAULTS = {"base_std": 0.05, "scale": 0.25, "slope": 1.0, "x0": 3.0}
_NOISE_STREAM = 0x5A7  # fold_in constant: the noise stream is independent of the base env's use of the key


def noise_std(pipeline_state, base_std=DEFAULTS["base_std"], scale=DEFAULTS["scale"],
              slope=DEFAULTS["slope"], x0=DEFAULTS["x0"]) -> jax.Array:
  """The documented std: ``base_std + scale * sigmoid(slope * (torso_x - x0))`` (float32 scalar)."""
  x = torso_x(pipeline_state)
  return jnp.asarray(base_std + scale * jax.nn.sigmoid(slope * (x - x0)), jnp.float32)


def torso_x(pipeline_state) -> jax.Array:
  """The torso's x: Brax's first link, or the root joint's x of a Gymnasium task's state."""
  if hasattr(pipeline_state, "readout"):
    return pipeline_state.readout["qpos"][0]
  return pipeline_state.x.pos[0, 0]


def _key_data(key) -> jax.Array:
  return jax.random.key_data(key).astype(jnp.uint32)


def HeteroscedasticObsNoise(env, base_std: float = DEFAULTS["base_std"], scale: float = DEFAULTS["scale"],
                            slope: float = DEFAULTS["slope"], x0: float = DEFAULTS["x0"]):
  """Wraps a Brax Ant-like env (torso = link 0) with the observation noise documented above.

  (A function returning an instance so that Brax is imported only when a task is built.)
  """
  return _noise_class()(env, base_std, scale, slope, x0)


_CLASS = None


def _noise_class():
  global _CLASS
  if _CLASS is not None:
    return _CLASS
  from brax.envs.base import Wrapper

  class HeteroscedasticObsNoiseWrapper(Wrapper):
    def __init__(self, env, base_std, scale, slope, x0):
      super().__init__(env)
      if base_std < 0 or scale < 0:
        raise ValueError(f"base_std and scale must be >= 0, got {base_std}, {scale}")
      self.base_std, self.scale, self.slope, self.x0 = base_std, scale, slope, x0

    def std(self, pipeline_state):
      return noise_std(pipeline_state, self.base_std, self.scale, self.slope, self.x0)

    def _observe(self, state, key_data):
      key, k_noise = jax.random.split(jax.random.wrap_key_data(key_data))
      std = self.std(state.pipeline_state)
      obs = state.obs + std * jax.random.normal(k_noise, state.obs.shape, state.obs.dtype)
      info = {**state.info, "obs_noise_key": _key_data(key)}
      metrics = {**state.metrics, "obs_noise_std": std}
      return state.replace(obs=obs, info=info, metrics=metrics)

    def reset(self, rng):
      state = self.env.reset(rng)
      return self._observe(state, _key_data(jax.random.fold_in(rng, _NOISE_STREAM)))

    def step(self, state, action):
      key_data = state.info["obs_noise_key"]
      # A copy of the metrics: Brax's step updates the dict it is given in place.
      next_state = self.env.step(state.replace(metrics=dict(state.metrics)), action)
      return self._observe(next_state, key_data)

  _CLASS = HeteroscedasticObsNoiseWrapper
  return _CLASS


def make_stochastic_ant(ant_env=None, **noise_kwargs):
  """``ant_env`` (default: Brax's MJX Ant) wrapped with ``HeteroscedasticObsNoise(**noise_kwargs)``."""
  if ant_env is None:
    from mqes_jax.envs.tasks import brax_env

    ant_env = brax_env("ant")
  return HeteroscedasticObsNoise(ant_env, **noise_kwargs)


def register_all(register_task, task_spec) -> None:
  d = DEFAULTS
  for name, base in (("stochastic_ant", "ant"), ("gym_stochastic_ant", "gym_ant")):
    spec = task_spec(base)
    register_task(
        name,
        lambda options, definition, build=spec.build: make_stochastic_ant(build(options, definition)),
        f"Stochastic {base}: heteroscedastic Gaussian observation noise, std = {d['base_std']} + "
        f"{d['scale']} * sigmoid({d['slope']} * (torso_x - {d['x0']})); physics and reward unchanged.",
        source=spec.source, backends=spec.backends,
    )
