"""Tests of the OAC and DOAC exploration steps (mqes_jax/exploration/oac_step.py).

Critics are closed-form functions of a = tanh(u): scalar twins
  Q_k(u) = b_k + w_k . a - 0.5 h_k . a^2,
and quantile twins that add o_ki * exp(p_k . a) per quantile. The OAC reference below is a direct
transcription of microsoft/oac-explore's get_optimistic_exploration_action.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqes_jax.exploration import (
    DIAGNOSTIC_KEYS,
    ExplorationSettings,
    doac_shift,
    doac_terms,
    mqes_shift,
    mqes_terms_from_noise,
    oac_settings,
    oac_shift,
    oac_terms,
)

A, N, B = 3, 5, 32
SETTINGS = ExplorationSettings()


# ------------------------------------------------------------------------------------------------
# Analytic critics (numpy data; only the code under test is jitted: CPU compiles are slow)
# ------------------------------------------------------------------------------------------------


def make_batch(seed, batch=B, log_sigma=(-2.0, 0.5)):
  rng = np.random.default_rng(seed)
  params = {
      "b": rng.normal(size=(batch, 2)),
      "w": rng.normal(size=(batch, 2, A)),
      "h": rng.uniform(0.1, 1.0, size=(batch, 2, A)),
      "o": np.sort(rng.normal(size=(batch, 2, N)), axis=-1),
      "p": 0.5 * rng.normal(size=(batch, 2, A)),
  }
  params = {k: v.astype(np.float32) for k, v in params.items()}
  mu_t = rng.normal(size=(batch, A)).astype(np.float32)
  sigma_t = np.exp(rng.uniform(*log_sigma, size=(batch, A))).astype(np.float32)
  return params, mu_t, sigma_t


def scalar_critic(params, u):
  """[2]: twin scalar critics at pre-tanh action u."""
  a = jnp.tanh(u)
  return params["b"] + params["w"] @ a - 0.5 * params["h"] @ jnp.square(a)


def quantile_critic(params, u):
  """[2, N]: twin quantile critics at pre-tanh action u."""
  a = jnp.tanh(u)
  return scalar_critic(params, u)[:, None] + params["o"] * jnp.exp(params["p"] @ a)[:, None]


def numpy_out(fn):
  jitted = jax.jit(fn)
  return lambda *args: jax.tree.map(np.asarray, jitted(*args))


def batched(fn):
  return numpy_out(jax.vmap(fn, in_axes=(0, 0, 0, None)))


def oac_reference(params, mu_t, sigma_t, beta_ub, delta):
  """microsoft/oac-explore, optimistic_exploration.py, for one observation (torch -> jax)."""
  def q_ub(u):
    q = scalar_critic(params, u)
    mu_q = (q[0] + q[1]) / 2.0
    sigma_q = jnp.abs(q[0] - q[1]) / 2.0
    return mu_q + beta_ub * sigma_q

  grad = jax.grad(q_ub)(mu_t)
  sigma_sq = jnp.square(sigma_t)
  denom = jnp.sqrt(jnp.sum(jnp.square(grad) * sigma_sq)) + 10e-6
  return mu_t + jnp.sqrt(2.0 * delta) * sigma_sq * grad / denom


def doac_reference(params, mu_t, sigma_t, ratio, beta):
  """OAC's shift along Eq. 16's Q_UB (quantile critics), m = 1, written out directly."""
  def q_ub(u):
    z = quantile_critic(params, u)
    return jnp.mean(z) + beta * 0.5 * jnp.mean(jnp.abs(z[0] - z[1]))

  g = jax.grad(q_ub)(mu_t)
  return mu_t + ratio * jnp.square(sigma_t) * g / jnp.sqrt(jnp.sum(jnp.square(sigma_t * g)))


def _oac(params, mu_t, sigma_t, settings):
  return oac_shift(functools.partial(scalar_critic, params), mu_t, sigma_t, settings)


def _doac(params, mu_t, sigma_t, settings):
  return doac_shift(functools.partial(quantile_critic, params), mu_t, sigma_t, settings)


oac_batch = batched(_oac)
doac_batch = batched(_doac)
oac_terms_batch = batched(lambda p, m, s, st: oac_terms(functools.partial(scalar_critic, p), m, s, st))
doac_terms_batch = batched(
    lambda p, m, s, st: doac_terms(functools.partial(quantile_critic, p), m, s, st))
oac_ref_batch = numpy_out(jax.vmap(oac_reference, in_axes=(0, 0, 0, None, None)))
doac_ref_batch = numpy_out(jax.vmap(doac_reference, in_axes=(0, 0, 0, None, None)))


def mahalanobis(shift, sigma_t):
  return np.sqrt(np.sum((np.asarray(shift, np.float64) / sigma_t) ** 2, axis=-1))


def _assert_finite(tree):
  for leaf in jax.tree.leaves(tree):
    assert np.all(np.isfinite(np.asarray(leaf)))


# ------------------------------------------------------------------------------------------------
# OAC
# ------------------------------------------------------------------------------------------------


def test_oac_defaults_are_the_published_setting():
  assert (SETTINGS.oac_beta_ub, SETTINGS.oac_delta) == (4.66, 23.53)
  s = oac_settings(SETTINGS)
  np.testing.assert_allclose(s.exploration_ratio, math.sqrt(2 * 23.53), rtol=1e-6)
  assert s.beta == 4.66
  assert (s.m_form, s.use_z_sampling, s.num_samples, s.variant) == ("one", False, 1, "gaussian")
  params, mu_t, sigma_t = make_batch(0)
  mu_e, d = oac_batch(params, mu_t, sigma_t, SETTINGS)
  np.testing.assert_allclose(mahalanobis(mu_e - mu_t, sigma_t), math.sqrt(2 * 23.53), rtol=1e-5)
  np.testing.assert_allclose(d["shift_sigma_norm"], math.sqrt(2 * 23.53), rtol=1e-5)


@pytest.mark.parametrize("beta_ub,delta", [(4.66, 23.53), (1.0, 0.5)])
def test_oac_matches_microsoft_oac_explore_formula(beta_ub, delta):
  params, mu_t, sigma_t = make_batch(1)
  settings = SETTINGS.replace(oac_beta_ub=beta_ub, oac_delta=delta)
  mu_e, _ = oac_batch(params, mu_t, sigma_t, settings)
  # The reference divides by ||g||_Sigma + 1e-5, we by max(||g||_Sigma, 1e-8): ~1e-5 relative.
  np.testing.assert_allclose(mu_e, oac_ref_batch(params, mu_t, sigma_t, beta_ub, delta),
                             rtol=2e-4, atol=2e-4)


def test_mqes_with_m_one_n1_k1_reduces_to_oac_with_delta_kl_radius():
  params, mu_t, sigma_t = make_batch(2)
  kl_radius, beta = 0.32, 1.6
  mqes = SETTINGS.replace(exploration_ratio=math.sqrt(2 * kl_radius), beta=beta, m_form="one",
                          num_samples=1)  # Z* sampling on: with N = 1, sigma_ale ~ 0 and g_s = 0

  def mqes_n1(p, m, s, key, st):
    return mqes_shift(lambda u: scalar_critic(p, u)[:, None], m, s, key, st)

  keys = jax.random.split(jax.random.key(0), B)
  mu_mqes, d = numpy_out(jax.vmap(mqes_n1, in_axes=(0, 0, 0, 0, None)))(params, mu_t, sigma_t,
                                                                         keys, mqes)
  mu_oac, _ = oac_batch(params, mu_t, sigma_t, SETTINGS.replace(oac_beta_ub=beta,
                                                                oac_delta=kl_radius))
  np.testing.assert_allclose(mu_mqes, mu_oac, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(mu_mqes, oac_ref_batch(params, mu_t, sigma_t, beta, kl_radius),
                             rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(d["sigma_ale"], math.sqrt(SETTINGS.variance_eps), rtol=1e-6)


# ------------------------------------------------------------------------------------------------
# DOAC
# ------------------------------------------------------------------------------------------------


def test_doac_matches_direct_formula_with_mqes_ratio_and_beta():
  params, mu_t, sigma_t = make_batch(3)
  settings = SETTINGS.replace(exploration_ratio=0.6, beta=2.0)
  mu_e, d = doac_batch(params, mu_t, sigma_t, settings)
  np.testing.assert_allclose(mu_e, doac_ref_batch(params, mu_t, sigma_t, 0.6, 2.0), rtol=1e-5,
                             atol=1e-6)
  np.testing.assert_allclose(d["shift_sigma_norm"], 0.6, rtol=1e-5)


def test_doac_is_mqes_with_m_one_and_no_z_sampling():
  params, mu_t, sigma_t = make_batch(4)
  as_mqes = SETTINGS.replace(m_form="one", use_z_sampling=False, num_samples=1)

  def mqes_q(p, m, s, st):
    return mqes_terms_from_noise(functools.partial(quantile_critic, p), m, s, jnp.zeros((1,)), st)

  t_mqes = batched(mqes_q)(params, mu_t, sigma_t, as_mqes)
  t_doac = doac_terms_batch(params, mu_t, sigma_t, SETTINGS)
  for a, b in zip(jax.tree.leaves(t_mqes), jax.tree.leaves(t_doac)):
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
  np.testing.assert_array_equal(t_doac.g_s, 0.0)  # no sigma_ale path
  np.testing.assert_array_equal(t_doac.z_star[:, 0], t_doac.stats.q_ub)  # z* = Q_UB


def test_doac_ignores_z_sampling_options():
  params, mu_t, sigma_t = make_batch(5)
  base, _ = doac_batch(params, mu_t, sigma_t, SETTINGS)
  for other in (SETTINGS.replace(num_samples=3, shift_rule="eq13"),
                SETTINGS.replace(variant="quantile", m_form="paper")):
    np.testing.assert_allclose(doac_batch(params, mu_t, sigma_t, other)[0], base, rtol=1e-6,
                               atol=1e-7)


def test_oac_and_doac_climb_q_ub():
  params, mu_t, sigma_t = make_batch(6)
  for terms in (oac_terms_batch(params, mu_t, sigma_t, SETTINGS),
                doac_terms_batch(params, mu_t, sigma_t, SETTINGS)):
    assert np.all(np.sum(terms.shift * terms.g_q, -1) > 0)


# ------------------------------------------------------------------------------------------------
# Shared behaviour
# ------------------------------------------------------------------------------------------------


def test_diagnostics_have_the_mqes_keys_and_natural_values():
  params, mu_t, sigma_t = make_batch(7)
  keys = jax.random.split(jax.random.key(1), B)
  _, d_mqes = numpy_out(jax.vmap(
      lambda p, m, s, k: mqes_shift(functools.partial(quantile_critic, p), m, s, k, SETTINGS)))(
          params, mu_t, sigma_t, keys)
  _, d_doac = doac_batch(params, mu_t, sigma_t, SETTINGS)
  _, d_oac = oac_batch(params, mu_t, sigma_t, SETTINGS)
  assert set(d_mqes) == set(d_doac) == set(d_oac) == set(DIAGNOSTIC_KEYS)
  for d in (d_doac, d_oac):
    _assert_finite(d)
    np.testing.assert_array_equal(d["frac_negative_m"], 0.0)  # m = 1
    assert np.all(d["cos_shift_grad"] > 0) and np.all(d["cos_shift_grad"] <= 1 + 1e-6)
  # DOAC: Phi at z* = Q_UB of the Gaussian Z^{pi_E}, i.e. ndtr(2 beta sigma_epi / sigma_ale).
  from scipy.special import ndtr
  np.testing.assert_allclose(d_doac["phi"], ndtr(2 * 1.6 * d_doac["sigma_epi"] / d_doac["sigma_ale"]),
                             rtol=1e-5)
  np.testing.assert_allclose(d_doac["g"], d_doac["phi"] / 0.5, rtol=1e-6)
  # OAC: sigma_ale = sqrt(eps) ~ 0, so Phi = 1 and G = 1/C when the critics differ.
  np.testing.assert_allclose(d_oac["phi"], 1.0)
  np.testing.assert_allclose(d_oac["g"], 2.0)
  np.testing.assert_allclose(d_oac["sigma_ale"], 1e-4, rtol=1e-5)


def test_oac_and_doac_no_nan_for_zero_gradient_saturation_and_identical_critics():
  params, mu_t, sigma_t = make_batch(8)
  flat = params | {k: np.zeros_like(params[k]) for k in ("w", "h", "p")}
  sat = (20.0 * np.sign(mu_t)).astype(np.float32)
  same = {k: np.stack([x[:, 0], x[:, 0]], axis=1) for k, x in params.items()}
  for fn in (oac_batch, doac_batch):
    for p, mu, moves in ((flat, mu_t, False), (params, sat, False), (same, mu_t, True)):
      mu_e, d = fn(p, mu, sigma_t, SETTINGS)
      _assert_finite((mu_e, d))
      if not moves:
        np.testing.assert_array_equal(mu_e, mu)
        np.testing.assert_array_equal(d["cos_shift_grad"], 0.0)
  _, d = oac_batch(same, mu_t, sigma_t, SETTINGS)
  np.testing.assert_allclose(d["phi"], 0.5)  # identical critics: Phi = ndtr(0)


def test_oac_and_doac_jit_and_vmap_agree_with_unbatched():
  params, mu_t, sigma_t = make_batch(9, batch=4)
  oac_b, _ = oac_batch(params, mu_t, sigma_t, SETTINGS)
  doac_b, _ = doac_batch(params, mu_t, sigma_t, SETTINGS)
  oac_one, doac_one = numpy_out(_oac), numpy_out(_doac)
  for j in range(4):
    p_j = {k: v[j] for k, v in params.items()}
    np.testing.assert_allclose(oac_one(p_j, mu_t[j], sigma_t[j], SETTINGS)[0], oac_b[j], rtol=1e-5,
                               atol=1e-6)
    np.testing.assert_allclose(doac_one(p_j, mu_t[j], sigma_t[j], SETTINGS)[0], doac_b[j],
                               rtol=1e-5, atol=1e-6)


def test_zero_ratio_or_delta_gives_mu_t_exactly():
  params, mu_t, sigma_t = make_batch(10)
  np.testing.assert_array_equal(oac_batch(params, mu_t, sigma_t, SETTINGS.replace(oac_delta=0.0))[0],
                                mu_t)
  np.testing.assert_array_equal(
      doac_batch(params, mu_t, sigma_t, SETTINGS.replace(exploration_ratio=0.0))[0], mu_t)


def test_oac_checks_critic_shape_and_settings():
  mu, sigma = jnp.zeros(A), jnp.ones(A)
  with pytest.raises(AssertionError):
    oac_shift(lambda u: jnp.stack([u.sum()] * 3), mu, sigma, SETTINGS)
  with pytest.raises(ValueError, match="oac_delta"):
    oac_shift(lambda u: jnp.stack([u.sum()] * 2), mu, sigma, SETTINGS.replace(oac_delta=-1.0))
  with pytest.raises(ValueError, match="bogus"):
    doac_shift(lambda u: jnp.zeros((2, N)) + u.sum(), mu, sigma, SETTINGS.replace(variant="bogus"))
