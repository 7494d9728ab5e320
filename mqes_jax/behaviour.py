"""Behaviour policies: how each algorithm picks the action it explores with.

All take ``(actor_params, critic_params, obs, key, exploration_settings)`` for ONE observation
and return ``(action in [-1, 1], diagnostics)``. The policy's pre-tanh mean may be shifted first
(OAC, DOAC, MQES); the std is never changed (Sigma_E = Sigma_T) and the action is
``tanh(mu_E + sigma_T * xi)``. Evaluation never uses these: it acts with ``tanh(mu_T)``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from mqes_jax.algorithms import Algorithm
from mqes_jax.exploration import doac_shift, mqes_shift, oac_shift
from mqes_jax.networks import Networks, squashed_sample


def make_mean_shift(algo: Algorithm, nets: Networks, static_settings) -> Callable | None:
  """``shift(actor_params, critic_params, obs, key, settings) -> (mu_E, sigma_T, diagnostics)``.

  ``static_settings`` carries the static options (variant, K, ...); the traced floats come in
  ``settings`` at call time, so a grid over them shares the compiled program.
  """
  if algo.behaviour == "policy":
    return None

  def shift(actor_params, critic_params, obs, key, settings):
    settings = _with_static(static_settings, settings, algo)
    mu, sigma = nets.actor_apply(actor_params, obs)

    def critics_at(u):  # the two online critics at pre-tanh action u; params are closed over
      return nets.critic_apply(jax.lax.stop_gradient(critic_params), obs, jnp.tanh(u))

    if algo.behaviour == "mqes":
      mu_e, diag = mqes_shift(critics_at, mu, sigma, key, settings)
    elif algo.behaviour == "doac":
      mu_e, diag = doac_shift(critics_at, mu, sigma, settings)
    elif algo.behaviour == "oac":
      mu_e, diag = oac_shift(lambda u: critics_at(u)[:, 0], mu, sigma, settings)
    else:
      raise ValueError(f"unknown behaviour {algo.behaviour!r}; valid: policy, oac, doac, mqes")
    return mu_e, sigma, diag

  return shift


def _with_static(static_settings, traced_settings, algo: Algorithm):
  """The traced floats of ``traced_settings`` with the static options of ``static_settings``."""
  static = static_settings
  if algo.behaviour == "mqes":
    static = static.replace(variant=algo.mqes_variant)
  leaves = jax.tree.leaves(traced_settings)
  return jax.tree.unflatten(jax.tree.structure(static), leaves)


def make_behaviour_policy(algo: Algorithm, nets: Networks, static_settings) -> Callable:
  shift = make_mean_shift(algo, nets, static_settings)

  def behaviour(actor_params, critic_params, obs, key, settings):
    k_shift, k_noise = jax.random.split(key)
    if shift is None:
      mu, sigma = nets.actor_apply(actor_params, obs)
      diagnostics = {}
    else:
      mu, sigma, diagnostics = shift(actor_params, critic_params, obs, k_shift, settings)
    return squashed_sample(mu, sigma, k_noise), diagnostics

  return behaviour
