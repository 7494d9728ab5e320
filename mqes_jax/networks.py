"""Actor and critic networks, and the pure functions that apply them.

- Actor: a tanh-squashed Gaussian. It outputs the pre-tanh mean ``mu`` and std ``sigma``; actions
  are ``tanh(mu + sigma * xi)``. The exploration steps work in this pre-tanh space.
- Critics: two members of one vmapped ensemble, each an MLP of (obs, action) to ``N`` outputs:
  ``N`` quantiles at the fixed midpoints ``tau_i = (2i - 1) / 2N`` for distributional critics, or
  ``N = 1`` for scalar (SAC/OAC) critics. Outputs have shape ``[..., 2, N]``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # as in the SAC and DSAC reference implementations


class MLP(nn.Module):
  hidden_sizes: Sequence[int]
  out_size: int

  @nn.compact
  def __call__(self, x):
    for h in self.hidden_sizes:
      x = nn.relu(nn.Dense(h)(x))
    return nn.Dense(self.out_size)(x)


class GaussianActor(nn.Module):
  hidden_sizes: Sequence[int]
  action_size: int

  @nn.compact
  def __call__(self, obs):
    out = MLP(self.hidden_sizes, 2 * self.action_size)(obs)
    mu, log_std = jnp.split(out, 2, axis=-1)
    return mu, jnp.exp(jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX))


class TwinCritic(nn.Module):
  hidden_sizes: Sequence[int]
  num_outputs: int

  @nn.compact
  def __call__(self, obs, action):
    ensemble = nn.vmap(
        MLP,
        variable_axes={"params": 0},
        split_rngs={"params": True},
        in_axes=None,
        out_axes=-2,
        axis_size=2,
    )
    return ensemble(self.hidden_sizes, self.num_outputs)(jnp.concatenate([obs, action], axis=-1))


class Networks(NamedTuple):
  """Pure functions of parameters; nothing stateful."""

  actor_init: Callable
  actor_apply: Callable  # (params, obs) -> (mu, sigma), pre-tanh
  critic_init: Callable
  critic_apply: Callable  # (params, obs, action) -> [..., 2, N]
  num_outputs: int
  action_size: int


def make_networks(obs_size: int, action_size: int, hidden_sizes: Sequence[int], num_outputs: int) -> Networks:
  actor = GaussianActor(tuple(hidden_sizes), action_size)
  critic = TwinCritic(tuple(hidden_sizes), num_outputs)
  obs0, act0 = jnp.zeros((obs_size,)), jnp.zeros((action_size,))
  return Networks(
      actor_init=lambda key: actor.init(key, obs0),
      actor_apply=actor.apply,
      critic_init=lambda key: critic.init(key, obs0, act0),
      critic_apply=critic.apply,
      num_outputs=num_outputs,
      action_size=action_size,
  )


def pad_outputs(params, like):
  """Scalar-critic parameters zero-padded to the shapes of ``like`` (a critic with more outputs):
  output 0 of the padded critic is the scalar critic's value, and the zero columns get no gradient
  where only output 0 is used, so they stay zero (a scalar member of a quantile program)."""
  return jax.tree.map(lambda s, q: jnp.pad(s, [(0, b - a) for a, b in zip(s.shape, q.shape)]), params, like)


def slice_outputs(params, like):
  """The inverse of ``pad_outputs``: the leading part of each leaf, in the shapes of ``like``."""
  return jax.tree.map(lambda q, s: q[tuple(slice(0, d) for d in s.shape)], params, like)


def quantile_midpoints(n: int) -> jax.Array:
  return (2 * jnp.arange(n, dtype=jnp.float32) + 1) / (2 * n)


def tanh_log_det_jacobian(u: jax.Array) -> jax.Array:
  """log |d tanh(u) / du| summed over the action, in the overflow-free form log(1 - tanh^2)."""
  return jnp.sum(2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def gaussian_log_prob(u: jax.Array, mu: jax.Array, sigma: jax.Array) -> jax.Array:
  z = (u - mu) / sigma
  return jnp.sum(-0.5 * z**2 - jnp.log(sigma) - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def squashed_sample(mu, sigma, key):
  """The behaviour action tanh(mu + sigma * xi), xi ~ N(0, I), at a (possibly shifted) mean."""
  return jnp.tanh(mu + sigma * jax.random.normal(key, mu.shape, mu.dtype))


def sample_tanh_gaussian(key, mu, sigma):
  """Reparameterised sample: returns (action, log_prob) with the tanh change of variables."""
  u = mu + sigma * jax.random.normal(key, mu.shape, mu.dtype)
  return jnp.tanh(u), gaussian_log_prob(u, mu, sigma) - tanh_log_det_jacobian(u)
