"""Loss functions of SAC and DSAC, each for one example; callers vmap over the batch.

Critic outputs have shape [2, N] (two critics, N quantiles; N = 1 for scalar critics).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def huber(x: jax.Array, kappa: jax.Array) -> jax.Array:
  abs_x = jnp.abs(x)
  return jnp.where(abs_x <= kappa, 0.5 * x**2, kappa * (abs_x - 0.5 * kappa))


def quantile_huber_loss(pred: jax.Array, target: jax.Array, taus: jax.Array, kappa) -> jax.Array:
  """Quantile regression loss of QR-DQN/DSAC for one critic and one example.

  pred: [N] quantiles at ``taus``; target: [M] target samples (no gradient flows into them).
  Loss = sum_i mean_j |tau_i - 1{target_j < pred_i}| * huber_kappa(target_j - pred_i) / kappa.
  """
  chex.assert_rank([pred, target, taus], 1)
  chex.assert_equal_shape([pred, taus])
  diff = jax.lax.stop_gradient(target)[None, :] - pred[:, None]  # [N, M]
  weight = jnp.abs(taus[:, None] - (diff < 0).astype(pred.dtype))
  return jnp.sum(jnp.mean(weight * huber(diff, kappa) / kappa, axis=1))


def soft_target(next_values: jax.Array, next_log_prob, reward, terminated, gamma, alpha) -> jax.Array:
  """Soft Bellman target per output: r + gamma (1 - terminal) (min_k z'_k - alpha log pi(a'|s')).

  next_values: [2, N] target critics at (s', a'); the min over the two critics is taken per
  quantile (DSAC, Eqs. 4-5; for N = 1 this is SAC's clipped double-Q). Only true terminal states
  stop the bootstrap; a time-limit truncation is stored with terminated = 0.
  """
  chex.assert_rank(next_values, 2)
  soft_value = jnp.min(next_values, axis=0) - alpha * next_log_prob
  return jax.lax.stop_gradient(reward + gamma * (1.0 - terminated) * soft_value)


def scalar_critic_loss(values: jax.Array, target: jax.Array, kappa=None) -> jax.Array:
  """SAC: 0.5 * squared TD error, summed over the two critics. values [2, 1], target [1]."""
  del kappa
  return 0.5 * jnp.sum((values[:, 0] - target[0]) ** 2)


def quantile_critic_loss(values: jax.Array, target: jax.Array, kappa) -> jax.Array:
  """DSAC: quantile Huber loss of each of the two critics against the shared target. values [2, N]."""
  taus = (2 * jnp.arange(values.shape[-1], dtype=values.dtype) + 1) / (2 * values.shape[-1])
  return jnp.sum(jax.vmap(quantile_huber_loss, in_axes=(0, None, None, None))(values, target, taus, kappa))


def actor_loss(values: jax.Array, log_prob: jax.Array, alpha) -> jax.Array:
  """alpha log pi(a|s) - min_k mean_i z_k,i(s, a), with a reparameterised a ~ pi."""
  return alpha * log_prob - jnp.min(jnp.mean(values, axis=-1), axis=0)


def temperature_loss(log_alpha: jax.Array, log_prob: jax.Array, target_entropy) -> jax.Array:
  """SAC's automatic temperature: drives the policy entropy towards target_entropy."""
  return -log_alpha * jax.lax.stop_gradient(log_prob + target_entropy)
