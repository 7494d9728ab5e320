"""Tests of the MQES exploration step (mqes_jax/exploration/mqes_step.py).

Each property in docs/mqes-spec.md, "What the formulas imply", is its own test. The critics are
closed-form functions of a = tanh(u) (no networks): per critic k and quantile i,
  z_ki(u) = b_k + w_k . a - 0.5 h_k . a^2 + o_ki * exp(p_k . a),
so Q_UB, sigma_epi and sigma_ale all depend on u, and p = 0 makes sigma_ale constant (g_s = 0).
Properties are checked on vmapped batches of random critics, through a few jitted programs.
"""

import ast
import functools
import inspect
import itertools
import math
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqes_jax.exploration import (
    DIAGNOSTIC_KEYS,
    ExplorationSettings,
    critic_statistics,
    critic_stats_and_gradients,
    diagnostics,
    gaussian_log_cdf,
    kl_constrained_shift,
    m_coefficients,
    mqes_shift,
    mqes_terms,
    mqes_terms_from_noise,
    quantile_log_cdf,
    whitened_shift,
    z_star_noise,
)

A, N, B = 3, 5, 32  # action dims, quantiles, batch of random problems
LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)

GAUSS = ExplorationSettings()
QUANT = ExplorationSettings(variant="quantile")
QUANT_HARD = ExplorationSettings(variant="quantile", quantile_cdf="hard")
VARIANT_SETTINGS = {"gaussian": GAUSS, "quantile_smooth": QUANT, "quantile_hard": QUANT_HARD}
K1 = GAUSS.replace(num_samples=1)


# ------------------------------------------------------------------------------------------------
# Analytic critics and jitted runners
# ------------------------------------------------------------------------------------------------


def make_critic_params(rng, batch=(), a=A, n=N, dtype=np.float32):
  """Random analytic-critic parameters. Test data and test-side arithmetic are numpy: on CPU every
  distinct XLA program costs about a second to compile, so only the code under test is jitted."""
  params = {
      "b": rng.normal(size=(*batch, 2)),
      "w": rng.normal(size=(*batch, 2, a)),
      "h": rng.uniform(0.1, 1.0, size=(*batch, 2, a)),
      "o": np.sort(rng.normal(size=(*batch, 2, n)), axis=-1),
      "p": 0.5 * rng.normal(size=(*batch, 2, a)),
  }
  return {k: v.astype(dtype) for k, v in params.items()}


def critic(params, u):
  """[2, N] quantiles of two analytic critics at pre-tanh action u."""
  a = jnp.tanh(u)
  base = params["b"] + params["w"] @ a - 0.5 * params["h"] @ jnp.square(a)
  return base[:, None] + params["o"] * jnp.exp(params["p"] @ a)[:, None]


def make_batch(seed, batch=B, a=A, n=N, log_sigma=(-2.0, 0.5)):
  """A batch of random problems: critic params, mu_T, sigma_T (numpy) and one PRNG key each."""
  rng = np.random.default_rng(seed)
  params = make_critic_params(rng, (batch,), a, n)
  mu_t = rng.normal(size=(batch, a)).astype(np.float32)
  sigma_t = np.exp(rng.uniform(*log_sigma, size=(batch, a))).astype(np.float32)
  return params, mu_t, sigma_t, _split(seed, batch)


@functools.partial(jax.jit, static_argnums=1)
def _split(seed, batch):
  return jax.random.split(jax.random.key(seed), batch)


def tree_np(tree):
  return jax.tree.map(np.asarray, tree)


def numpy_out(fn, **jit_kwargs):
  """Jit fn and hand back numpy arrays."""
  jitted = jax.jit(fn, **jit_kwargs)
  return functools.wraps(fn)(lambda *args: tree_np(jitted(*args)))


def _terms(params, mu_t, sigma_t, key, settings):
  return mqes_terms(functools.partial(critic, params), mu_t, sigma_t, key, settings)


def _terms_noise(params, mu_t, sigma_t, abs_eps, settings):
  return mqes_terms_from_noise(functools.partial(critic, params), mu_t, sigma_t, abs_eps, settings)


def _shift(params, mu_t, sigma_t, key, settings):
  return mqes_shift(functools.partial(critic, params), mu_t, sigma_t, key, settings)


terms_one = numpy_out(_terms)
terms_noise_one = numpy_out(_terms_noise)
terms_noise_batch = numpy_out(jax.vmap(_terms_noise, in_axes=(0, 0, 0, 0, None)))
shift_batch = numpy_out(jax.vmap(_shift, in_axes=(0, 0, 0, 0, None)))
diagnostics_one = numpy_out(diagnostics)
diagnostics_batch = numpy_out(jax.vmap(diagnostics))
kl_shift_batch = numpy_out(jax.vmap(kl_constrained_shift, in_axes=(0, 0, None, None)),
                           static_argnums=3)
log_cdf_gaussian = numpy_out(gaussian_log_cdf)


@functools.partial(jax.jit, static_argnums=1)
def _noise_batch(keys, num_samples):
  return jax.vmap(lambda k: z_star_noise(k, ExplorationSettings(num_samples=num_samples)))(keys)


def run(params, mu_t, sigma_t, keys, settings):
  """The batched step of mqes_terms, with the Z* noise drawn by z_star_noise in its own program:
  the RNG is slow to compile, and this way it compiles once per K, not once per settings."""
  k = settings.num_samples if settings.use_z_sampling else 1
  return terms_noise_batch(params, mu_t, sigma_t, _noise_batch(keys, k), settings)


def mahalanobis(shift, sigma_t):
  shift, sigma_t = np.asarray(shift, np.float64), np.asarray(sigma_t, np.float64)
  return np.sqrt(np.sum((shift / sigma_t) ** 2, axis=-1))


def take(tree, j):
  return jax.tree.map(lambda x: x[j], tree)


# ------------------------------------------------------------------------------------------------
# Critic statistics
# ------------------------------------------------------------------------------------------------


def test_critic_statistics_match_numpy():
  rng = np.random.default_rng(0)
  z = rng.normal(size=(2, 7)).astype(np.float32)
  beta, eps = 1.6, 1e-8
  s = numpy_out(critic_statistics)(z, beta, eps)
  zbar = z.mean(0)
  sigma_epi = 0.5 * np.abs(z[0] - z[1]).mean()
  np.testing.assert_allclose(s.z_mean, zbar, rtol=1e-6)
  np.testing.assert_allclose(s.mu_z, zbar.mean(), rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(s.sigma_epi, sigma_epi, rtol=1e-6)
  np.testing.assert_allclose(s.q_ub, zbar.mean() + beta * sigma_epi, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(s.q_lb, zbar.mean() - beta * sigma_epi, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(s.sigma_ale, np.sqrt(np.var(zbar) + eps), rtol=1e-6)  # population var
  np.testing.assert_array_equal(s.z_pessimistic, z.min(0))


def test_mean_of_pessimistic_quantiles_is_mu_z_minus_sigma_epi():
  z = (3.0 * np.random.default_rng(1).normal(size=(64, 2, N))).astype(np.float32)
  s = numpy_out(jax.vmap(lambda z: critic_statistics(z, 1.6)))(z)
  np.testing.assert_allclose(np.mean(s.z_pessimistic, -1), s.mu_z - s.sigma_epi, rtol=1e-5,
                             atol=1e-5)


def test_gradients_match_finite_differences_float64():
  @jax.jit
  def grads(params, u):
    return critic_stats_and_gradients(functools.partial(critic, params), u, 1.6, 1e-8)

  @jax.jit
  def values(params, u):
    s = critic_statistics(critic(params, u), 1.6, 1e-8)
    return jnp.stack([s.q_ub, s.sigma_ale])

  with jax.enable_x64(True):
    for seed in range(4):
      rng = np.random.default_rng(seed)
      params = make_critic_params(rng, dtype=np.float64)
      u = rng.normal(size=(A,))
      _, g_q, g_s = grads(params, u)
      assert g_q.dtype == jnp.float64

      def f(u, params=params):
        return np.asarray(values(params, u))

      h = 1e-6
      fd = np.stack([(f(u + h * e) - f(u - h * e)) / (2 * h) for e in np.eye(A)], axis=1)
      np.testing.assert_allclose(g_q, fd[0], rtol=1e-6, atol=1e-8)
      np.testing.assert_allclose(g_s, fd[1], rtol=1e-6, atol=1e-8)
  assert jnp.asarray(1.0).dtype == jnp.float32  # x64 did not leak


# ------------------------------------------------------------------------------------------------
# The KL constraint
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(VARIANT_SETTINGS))
def test_k1_shift_has_mahalanobis_length_sqrt_2_kl_radius(name):
  settings = VARIANT_SETTINGS[name].replace(num_samples=1)
  params, mu_t, sigma_t, keys = make_batch(2)
  t = run(params, mu_t, sigma_t, keys, settings)
  np.testing.assert_allclose(mahalanobis(t.shift, sigma_t), 0.8, rtol=1e-5)
  np.testing.assert_allclose(mahalanobis(t.shift, sigma_t) ** 2 / 2, 0.32, rtol=1e-5)  # kl_radius


def test_eq13_shift_has_mahalanobis_length_sqrt_2_kl_radius():
  params, mu_t, sigma_t, keys = make_batch(3)
  t = run(params, mu_t, sigma_t, keys, GAUSS.replace(shift_rule="eq13"))
  assert t.v.shape == (B, 10, A)
  np.testing.assert_allclose(mahalanobis(t.shift, sigma_t), 0.8, rtol=1e-5)


def test_eq14_shift_length_at_most_ratio_equal_when_parallel():
  params, mu_t, sigma_t, keys = make_batch(4)
  t = run(params, mu_t, sigma_t, keys, GAUSS)
  length = mahalanobis(t.shift, sigma_t)
  assert np.all(length <= 0.8 * (1 + 1e-5))
  assert np.min(length) < 0.8 - 1e-3  # the samples' v_k disagree, so some shifts are shorter

  # Parallel v_k (positive multiples of one vector): exactly the full length.
  v = np.array([0.3, -1.2, 0.7], np.float32)
  c = np.array([0.1, 1.0, 7.0, 30.0], np.float32)[None, :, None]
  sigma = np.array([[0.3, 1.0, 2.0]], np.float32)
  np.testing.assert_allclose(mahalanobis(kl_shift_batch(c * v, sigma, 0.8, "eq14"), sigma), 0.8,
                             rtol=1e-6)
  # In the full step: m = 1 and g_s = 0 (p = 0) make every g_k = g_Q.
  params["p"] = np.zeros_like(params["p"])
  t = run(params, mu_t, sigma_t, keys, GAUSS.replace(m_form="one"))
  np.testing.assert_allclose(mahalanobis(t.shift, sigma_t), 0.8, rtol=1e-5)


def test_sigma_e_equals_sigma_t_and_kl_equals_kl_radius():
  params, mu_t, sigma_t, keys = make_batch(6)
  t = run(params, mu_t, sigma_t, keys, K1)
  np.testing.assert_array_equal(t.sigma_e, sigma_t)

  def kl(mu_e, s_e, mu_t, s_t):  # KL(N(mu_e, s_e^2) || N(mu_t, s_t^2)), diagonal, float64
    mu_e, s_e, mu_t, s_t = (np.asarray(x, np.float64) for x in (mu_e, s_e, mu_t, s_t))
    return 0.5 * np.sum(s_e**2 / s_t**2 + (mu_e - mu_t) ** 2 / s_t**2 - 1 + 2 * np.log(s_t / s_e),
                        axis=-1)

  np.testing.assert_allclose(kl(t.mu_e, t.sigma_e, mu_t, sigma_t), GAUSS.kl_radius, rtol=1e-5)
  # Eq. 22-23: Sigma_T minimises the KL over Sigma_E; any other Sigma_E costs more.
  for factor in (0.9, 1.1):
    assert np.all(kl(t.mu_e, factor * sigma_t, mu_t, sigma_t) > GAUSS.kl_radius + 1e-4)


# ------------------------------------------------------------------------------------------------
# Direction and m
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["gaussian", "quantile_smooth"])
@pytest.mark.parametrize("rule", ["eq14", "eq13"])
def test_positive_m_and_zero_g_s_climbs_q_ub(name, rule):
  # Small sigma_T makes every m_i > 0 (sigma_T < G e / sqrt(2 pi), G >= 1/(2NC) here).
  params, mu_t, sigma_t, keys = make_batch(7, log_sigma=(-4.0, -2.5))
  params["p"] = np.zeros_like(params["p"])  # sigma_ale constant in u: g_s = 0
  t = run(params, mu_t, sigma_t, keys, VARIANT_SETTINGS[name].replace(shift_rule=rule))
  assert np.max(np.abs(t.g_s)) < 1e-5
  assert np.all(t.m > 0)
  assert np.all(np.sum(t.shift * t.g_q, -1) > 0)


def test_scaling_m_by_positive_constant_leaves_shift_unchanged():
  params, mu_t, sigma_t, keys = make_batch(8)
  t = run(params, mu_t, sigma_t, keys, GAUSS)
  c = np.random.default_rng(9).uniform(0.01, 100.0, size=(B, 10, 1)).astype(np.float32)
  shift = kl_shift_batch
  # Eq. 14: each sample is normalised alone, so even a per-sample c_k > 0 cancels.
  np.testing.assert_allclose(shift(c * t.m * t.g_k, sigma_t, 0.8, "eq14"), t.shift, rtol=1e-4,
                             atol=1e-6)
  # K = 1: Eqs. 13 and 14 coincide, and c cancels.
  for rule in ("eq14", "eq13"):
    v1 = (t.m * t.g_k)[:, :1]
    np.testing.assert_allclose(shift(c[:, :1] * v1, sigma_t, 0.8, rule),
                               shift(v1, sigma_t, 0.8, rule), rtol=1e-4, atol=1e-6)
  # Eq. 13 with K > 1: only a common c cancels (a per-sample c re-weights the mean).
  v = t.m * t.g_k
  np.testing.assert_allclose(shift(c[:, :1] * v, sigma_t, 0.8, "eq13"),
                             shift(v, sigma_t, 0.8, "eq13"), rtol=1e-4, atol=1e-6)


def test_flipping_m_sign_flips_shift():
  params, mu_t, sigma_t, keys = make_batch(10)
  t = run(params, mu_t, sigma_t, keys, GAUSS)
  shift = kl_shift_batch
  for rule in ("eq14", "eq13"):
    np.testing.assert_allclose(shift(-t.m * t.g_k, sigma_t, 0.8, rule),
                               -shift(t.m * t.g_k, sigma_t, 0.8, rule), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", ["gaussian", "quantile_smooth"])
def test_m_positive_iff_sigma_below_g_e_over_sqrt_2pi(name):
  params, mu_t, sigma_t, keys = make_batch(11, log_sigma=(-2.0, 1.5))
  t = run(params, mu_t, sigma_t, keys, VARIANT_SETTINGS[name])
  threshold = t.g[:, :, None] * math.e / math.sqrt(2 * math.pi)  # [B, K, 1]
  below = np.asarray(sigma_t[:, None, :] < threshold)
  clear = np.abs(np.asarray(t.m)) > 1e-5  # skip entries on the boundary
  assert 0.05 < below.mean() < 0.95  # both signs occur
  np.testing.assert_array_equal((np.asarray(t.m) > 0)[clear], below[clear])


def test_m_matches_closed_form():
  g = np.array([0.2, 1.0, 2.0], np.float32)
  sigma = np.array([0.1, 1.0, 3.0], np.float32)
  m = numpy_out(m_coefficients)(np.log(g), sigma)
  np.testing.assert_allclose(m, np.log(g[:, None] / np.sqrt(2 * np.pi * sigma**2)) + 1, rtol=1e-5,
                             atol=1e-6)
  np.testing.assert_array_equal(m_coefficients(np.log(g), sigma, "one"), np.ones((3, 3)))


# ------------------------------------------------------------------------------------------------
# Invariances
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(VARIANT_SETTINGS))
def test_adding_constant_to_all_quantiles_leaves_mu_e_unchanged(name):
  params, mu_t, sigma_t, keys = make_batch(12)
  settings = VARIANT_SETTINGS[name]
  base = run(params, mu_t, sigma_t, keys, settings)
  moved = run(params | {"b": params["b"] + 3.7}, mu_t, sigma_t, keys, settings)
  np.testing.assert_allclose(moved.mu_e, base.mu_e, rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(moved.phi, base.phi, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", list(VARIANT_SETTINGS))
@pytest.mark.parametrize("c", [0.1, 7.0])
def test_scaling_all_quantiles_leaves_mu_e_unchanged(name, c):
  params, mu_t, sigma_t, keys = make_batch(13)
  settings = VARIANT_SETTINGS[name]
  base = run(params, mu_t, sigma_t, keys, settings)
  scaled = params | {k: c * params[k] for k in ("b", "w", "h", "o")}
  scaled = run(scaled, mu_t, sigma_t, keys, settings)
  np.testing.assert_allclose(scaled.mu_e, base.mu_e, rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(scaled.phi, base.phi, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", list(VARIANT_SETTINGS))
def test_swapping_critics_leaves_mu_e_unchanged(name):
  params, mu_t, sigma_t, keys = make_batch(14)
  settings = VARIANT_SETTINGS[name]
  base = run(params, mu_t, sigma_t, keys, settings)
  swapped = run(jax.tree.map(lambda x: x[:, ::-1], params), mu_t, sigma_t, keys, settings)
  np.testing.assert_allclose(swapped.mu_e, base.mu_e, rtol=1e-6, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# Phi, G and the aleatoric claim
# ------------------------------------------------------------------------------------------------


def test_gaussian_phi_in_half_to_one_and_g_in_one_to_two():
  params, mu_t, sigma_t, keys = make_batch(15)
  t = run(params, mu_t, sigma_t, keys, GAUSS)
  phi, g = np.asarray(t.phi), np.asarray(t.g)
  assert np.all(phi >= 0.5) and np.all(phi <= 1.0)
  assert np.all(g >= 1.0) and np.all(g <= 2.0)
  # Phi < 1 strictly: float32 rounds Phi to 1 beyond x ~ 5.4, but log Phi stays < 0 up to x ~ 13.
  x = 2 * 1.6 * t.stats.sigma_epi[:, None] / t.stats.sigma_ale[:, None] + t.abs_eps
  moderate = np.asarray(x) < 10.0
  assert moderate.mean() > 0.9 and np.all(np.asarray(t.log_phi)[moderate] < 0)
  # The closed form over a range of z* - Q_LB >= 0 (all that Eq. 19 with z* >= Q_UB allows).
  phi = np.exp(log_cdf_gaussian(np.linspace(0.0, 5.0, 101, dtype=np.float32), 1.0))
  assert phi[0] == 0.5 and np.all(phi >= 0.5) and np.all(phi < 1.0)


def test_identical_critics_and_zero_noise_give_phi_half_and_closed_form_m():
  params, mu_t, sigma_t, _ = make_batch(16)
  params = {k: np.stack([x[:, 0], x[:, 0]], axis=1) for k, x in params.items()}
  t = terms_noise_batch(params, mu_t, sigma_t, np.zeros((B, 1), np.float32), K1)
  np.testing.assert_array_equal(t.stats.sigma_epi, 0.0)
  np.testing.assert_allclose(t.phi, 0.5, rtol=1e-7)
  np.testing.assert_allclose(t.g, 1.0, rtol=1e-6)
  expected = 1 - 0.5 * np.log(2 * np.pi * np.asarray(sigma_t, np.float64) ** 2)
  np.testing.assert_allclose(t.m[:, 0], expected, rtol=1e-5, atol=1e-6)


def _spread_family(spreads, d=0.4):
  """Critics z_1i = zbar_i + d, z_2i = zbar_i - d, zbar_i = base(u) + s o_i (o zero-mean, p = 0):
  mu_Z, sigma_epi = d, Q_LB and (with eps = 0) z* = Q_UB do not depend on s; sigma_ale = s std(o)."""
  o = np.linspace(-1.0, 1.0, N)
  s = np.asarray(spreads)[:, None, None]
  params = {"b": [0.3 + d, 0.3 - d], "w": [[1.0, -0.5, 2.0]] * 2, "h": np.full((2, A), 0.3),
            "o": s * np.stack([o, o]), "p": np.zeros((2, A))}
  return {k: np.broadcast_to(np.asarray(v, np.float32), (len(spreads), *np.shape(v)[-2:]))
          if k != "b" else np.tile(np.float32(v), (len(spreads), 1)) for k, v in params.items()}


def test_larger_sigma_ale_lowers_phi_g_m_but_not_k1_shift_length():
  spreads = [0.25, 0.5, 1.0, 2.0, 4.0]
  params = _spread_family(spreads)
  k = len(spreads)
  mu_t = np.tile(np.float32([0.2, -0.1, 0.4]), (k, 1))
  sigma_t = np.tile(np.float32([0.3, 0.8, 1.5]), (k, 1))
  t = terms_noise_batch(params, mu_t, sigma_t, np.zeros((k, 1), np.float32), K1)
  sigma_ale, phi, g, m = t.stats.sigma_ale, t.phi[:, 0], t.g[:, 0], t.m[:, 0]
  assert np.all(np.diff(sigma_ale) > 0)
  np.testing.assert_allclose(t.stats.q_lb, t.stats.q_lb[0], rtol=1e-6)  # Q_LB fixed
  np.testing.assert_allclose(t.z_star[:, 0], t.z_star[0, 0], rtol=1e-6)  # z* fixed
  assert np.all(np.diff(phi) < 0) and np.all(np.diff(g) < 0)
  assert np.all(np.diff(m, axis=0) < 0)
  np.testing.assert_allclose(mahalanobis(t.shift, sigma_t), 0.8, rtol=1e-5)  # length unchanged
  # The closed form: Phi falls in sigma_ale for fixed z* - Q_LB > 0.
  assert np.all(np.diff(log_cdf_gaussian(1.0, np.linspace(0.1, 10.0, 50, dtype=np.float32))) < 0)


def test_paper_claim_does_not_hold_for_euclidean_shift():
  # With a wide dimension (sigma_T = 7 > G e / sqrt(2 pi), so m < 0 there), a lower G makes that
  # m more negative and the Euclidean |mu_E - mu_T| grows as sigma_ale grows.
  params = _spread_family([0.25, 4.0])
  mu_t = np.zeros((2, A), np.float32)
  sigma_t = np.tile(np.float32([0.2, 7.0, 7.0]), (2, 1))
  t = terms_noise_batch(params, mu_t, sigma_t, np.zeros((2, 1), np.float32), K1)
  assert t.g[1, 0] < t.g[0, 0]
  euclid = np.linalg.norm(np.asarray(t.shift, np.float64), axis=-1)
  assert euclid[1] > euclid[0] * (1 + 1e-4)


# ------------------------------------------------------------------------------------------------
# The quantile CDF
# ------------------------------------------------------------------------------------------------


def test_quantile_cdfs():
  z_e = np.float32([-1.0, 0.0, 0.5, 2.0])
  z_star = np.float32([-2.0, 0.25, 0.5, 3.0])
  hard = np.exp(numpy_out(functools.partial(quantile_log_cdf, cdf="hard"))(z_star, z_e))
  smooth = np.exp(numpy_out(functools.partial(quantile_log_cdf, cdf="smooth"))(z_star, z_e))
  np.testing.assert_allclose(hard, [0.0, 0.5, 0.75, 1.0])
  assert np.all(np.diff(smooth) > 0) and np.all((smooth > 0) & (smooth < 1))
  # In the step, z* >= Q_UB >= mean_i zE_i: Phi >= 1/N (hard), > 1/(2N) (smooth).
  params, mu_t, sigma_t, keys = make_batch(17)
  assert np.all(run(params, mu_t, sigma_t, keys, QUANT_HARD).phi >= 1.0 / N)
  assert np.all(run(params, mu_t, sigma_t, keys, QUANT).phi > 0.5 / N)


# ------------------------------------------------------------------------------------------------
# Transformations, degenerate inputs, randomness
# ------------------------------------------------------------------------------------------------


def test_jit_and_vmap_agree_with_unbatched():
  params, mu_t, sigma_t, keys = make_batch(18)
  # The key path: vmapped mqes_shift against unbatched jitted mqes_terms, element by element.
  mu_b, diag_b = shift_batch(params, mu_t, sigma_t, keys, GAUSS)
  for j in range(3):
    t = terms_one(take(params, j), mu_t[j], sigma_t[j], keys[j], GAUSS)
    np.testing.assert_allclose(mu_b[j], t.mu_e, rtol=1e-5, atol=1e-6)
    d = diagnostics_one(t)
    for key in DIAGNOSTIC_KEYS:
      np.testing.assert_allclose(diag_b[key][j], d[key], rtol=1e-5, atol=1e-6)
  # The same noise drawn outside (z_star_noise), vmapped and not.
  t_b = run(params, mu_t, sigma_t, keys, QUANT)
  for j in range(3):
    t = terms_noise_one(take(params, j), mu_t[j], sigma_t[j], t_b.abs_eps[j], QUANT)
    np.testing.assert_allclose(t_b.mu_e[j], t.mu_e, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(run(params, mu_t, sigma_t, keys, GAUSS).mu_e, mu_b, rtol=1e-5,
                             atol=1e-6)


def test_traced_settings_grid_matches_separate_runs():
  params, mu_t, sigma_t, keys = make_batch(19)
  p0, mu0, s0 = take((params, mu_t, sigma_t), 0)
  noise = np.asarray(_noise_batch(keys, 10)[0])
  grid = [QUANT.replace(exploration_ratio=r, beta=b, normaliser_c=c)
          for r, b, c in ((0.4, 1.0, 0.5), (0.8, 1.6, 0.3), (1.2, 2.0, 0.9))]
  stacked = jax.tree.map(lambda *x: np.stack(x).astype(np.float32), *grid)
  out = numpy_out(jax.vmap(_terms_noise, in_axes=(None, None, None, None, 0)))(p0, mu0, s0, noise,
                                                                              stacked)
  for j, s in enumerate(grid):  # one compiled program serves every traced value
    np.testing.assert_allclose(out.mu_e[j], terms_noise_one(p0, mu0, s0, noise, s).mu_e,
                               rtol=1e-5, atol=1e-6)


def _assert_finite(tree):
  for leaf in jax.tree.leaves(tree):
    assert np.all(np.isfinite(np.asarray(leaf)))


@pytest.mark.parametrize("settings", [GAUSS, QUANT, QUANT_HARD, GAUSS.replace(shift_rule="eq13")],
                         ids=["gaussian", "quantile", "quantile_hard", "eq13"])
def test_zero_gradient_gives_mu_t_without_nan(settings):
  params, mu_t, sigma_t, keys = make_batch(20)
  params = params | {k: np.zeros_like(params[k]) for k in ("w", "h", "p")}  # constant critics
  t = run(params, mu_t, sigma_t, keys, settings)
  _assert_finite(t)
  np.testing.assert_array_equal(t.g_q, 0.0)
  np.testing.assert_array_equal(t.mu_e, mu_t)
  d = diagnostics_batch(t)
  _assert_finite(d)
  np.testing.assert_array_equal(d["cos_shift_grad"], 0.0)
  np.testing.assert_array_equal(d["shift_sigma_norm"], 0.0)



@pytest.mark.parametrize("settings", [GAUSS, QUANT], ids=["gaussian", "quantile"])
def test_saturated_tanh_gives_no_nan(settings):
  params, mu_t, sigma_t, keys = make_batch(21)
  # All dims saturated: tanh' = 0 in float32, so no shift at all.
  sat = 20.0 * np.sign(mu_t)
  t = run(params, sat, sigma_t, keys, settings)
  _assert_finite(t)
  _assert_finite(diagnostics_batch(t))
  np.testing.assert_array_equal(t.mu_e, sat)
  # One dim saturated: it stays put, the others still move the full length.
  mixed = mu_t.copy()
  mixed[:, 0] = -20.0
  t = run(params, mixed, sigma_t, keys, settings.replace(num_samples=1))
  _assert_finite(t)
  np.testing.assert_array_equal(t.mu_e[:, 0], -20.0)
  np.testing.assert_allclose(mahalanobis(t.shift, sigma_t), 0.8, rtol=1e-5)


@pytest.mark.parametrize("name", list(VARIANT_SETTINGS))
def test_identical_critics_give_no_nan(name):
  params, mu_t, sigma_t, keys = make_batch(22)
  same = {k: np.stack([x[:, 0], x[:, 0]], axis=1) for k, x in params.items()}
  flat = same | {"o": np.zeros_like(same["o"])}  # identical quantiles too: sigma_ale = sqrt(eps)
  for p in (same, flat):
    t = run(p, mu_t, sigma_t, keys, VARIANT_SETTINGS[name])
    _assert_finite(t)
    _assert_finite(diagnostics_batch(t))
    np.testing.assert_array_equal(t.stats.sigma_epi, 0.0)


@pytest.mark.parametrize("name", list(VARIANT_SETTINGS))
def test_zero_exploration_ratio_gives_mu_t_exactly(name):
  params, mu_t, sigma_t, keys = make_batch(23)
  t = run(params, mu_t, sigma_t, keys, VARIANT_SETTINGS[name].replace(exploration_ratio=0.0))
  np.testing.assert_array_equal(t.mu_e, mu_t)


def test_deterministic_given_key_and_different_across_keys():
  params, mu_t, sigma_t, keys = make_batch(24)
  a, _ = shift_batch(params, mu_t, sigma_t, keys, GAUSS)
  b, _ = shift_batch(params, mu_t, sigma_t, keys, GAUSS)
  np.testing.assert_array_equal(a, b)
  other = _split(1000 + 24, B)
  c, diag = shift_batch(params, mu_t, sigma_t, other, GAUSS)
  assert np.all(diag["sigma_ale"] > 0.01)  # sigma_ale > 0 and K = 10
  assert np.all(np.max(np.abs(a - c), axis=-1) > 1e-5)
  # Without Z* sampling, the key does not matter (and may be None).
  no_z = GAUSS.replace(use_z_sampling=False)
  d = run(params, mu_t, sigma_t, keys, no_z)
  e = run(params, mu_t, sigma_t, other, no_z)
  np.testing.assert_array_equal(d.mu_e, e.mu_e)
  assert d.abs_eps.shape == (B, 1)
  np.testing.assert_allclose(terms_one(take(params, 0), mu_t[0], sigma_t[0], None, no_z).mu_e,
                             d.mu_e[0], rtol=1e-6)


# ------------------------------------------------------------------------------------------------
# Settings
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("field,valid", [("variant", ("gaussian", "quantile")),
                                         ("shift_rule", ("eq14", "eq13")),
                                         ("quantile_cdf", ("smooth", "hard")),
                                         ("m_form", ("paper", "one"))])
def test_bad_option_strings_raise_value_error_naming_valid_values(field, valid):
  bad = ExplorationSettings().replace(**{field: "bogus"})
  with pytest.raises(ValueError) as err:
    bad.validate()
  msg = str(err.value)
  assert "bogus" in msg and field in msg and all(repr(v) in msg for v in valid)
  # The step checks too, at trace time, before anything runs.
  params, mu_t, sigma_t, keys = make_batch(25)
  with pytest.raises(ValueError, match="bogus"):
    shift_batch(params, mu_t, sigma_t, keys, bad)


@pytest.mark.parametrize("change", [{"num_samples": 0}, {"num_samples": 2.5}, {"normaliser_c": 0.0},
                                    {"exploration_ratio": -0.1}, {"beta": float("nan")},
                                    {"use_z_sampling": "yes"}, {"quantile_bandwidth": 0.0}])
def test_bad_numeric_settings_raise_value_error(change):
  with pytest.raises(ValueError, match=next(iter(change))):
    ExplorationSettings(**change).validate()


def test_defaults_follow_paper_table_1_and_every_field_is_documented():
  s = ExplorationSettings()
  assert s.validate() is s
  assert (s.exploration_ratio, s.beta, s.normaliser_c) == (0.8, 1.6, 0.5)
  assert math.isclose(s.kl_radius, 0.32)
  assert (s.num_samples, s.variant, s.shift_rule, s.quantile_cdf, s.m_form, s.use_z_sampling) == (
      10, "gaussian", "eq14", "smooth", "paper", True)
  # Float fields are traced leaves; option fields are static.
  assert len(jax.tree.leaves(s)) == 5
  body = ast.parse(textwrap.dedent(inspect.getsource(ExplorationSettings))).body[0].body
  documented = {a.target.id for a, b in itertools.pairwise(body)
                if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr)
                and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)}
  assert documented == {f.name for f in ExplorationSettings.__dataclass_fields__.values()}


def test_diagnostics_have_documented_values():
  params, mu_t, sigma_t, keys = make_batch(26, log_sigma=(-2.0, 1.5))
  t = run(params, mu_t, sigma_t, keys, GAUSS)
  mu_e, d = shift_batch(params, mu_t, sigma_t, keys, GAUSS)
  assert set(d) == set(DIAGNOSTIC_KEYS)
  np.testing.assert_allclose(mu_e, t.mu_e, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(d["shift_sigma_norm"], mahalanobis(t.shift, sigma_t), rtol=1e-5)
  np.testing.assert_allclose(d["frac_negative_m"], np.mean(np.asarray(t.m) < 0, axis=(1, 2)))
  np.testing.assert_allclose(d["phi"], np.mean(t.phi, -1), rtol=1e-6)
  np.testing.assert_allclose(d["g"], np.mean(t.phi, -1) / 0.5, rtol=1e-5)
  np.testing.assert_allclose(d["sigma_epi"], t.stats.sigma_epi)
  np.testing.assert_allclose(d["sigma_ale"], t.stats.sigma_ale)
  s, g = np.asarray(t.shift, np.float64), np.asarray(t.g_q, np.float64)
  cos = np.sum(s * g, -1) / (np.linalg.norm(s, axis=-1) * np.linalg.norm(g, axis=-1))
  np.testing.assert_allclose(d["cos_shift_grad"], cos, rtol=1e-4, atol=1e-6)
  assert 0 < np.mean(d["frac_negative_m"]) < 1  # sigma up to e^1.5: some m < 0
  # whitened_shift is the shift in Sigma_T^(-1/2) units.
  np.testing.assert_allclose(t.whitened * sigma_t, t.shift, rtol=1e-6)
  whitened = numpy_out(jax.vmap(whitened_shift, in_axes=(0, 0, None)))(t.v, sigma_t, 0.8)
  np.testing.assert_allclose(whitened, t.whitened, rtol=1e-6)
