"""The MQES exploration step (paper Sec. 4.2, Alg. 1, Eqs. 13-20), as pure functions.

Everything is written for ONE observation (rlax style); the caller vmaps over a batch. The step
works in the pre-tanh action space u (actions a = tanh(u)), where the policy is the Gaussian
pi_T = N(mu_T, Sigma_T), Sigma_T = diag(sigma_T^2), and where OAC takes its gradient as well.
The authority for this reading is ``docs/mqes-spec.md``.

What the step computes
----------------------
1. Statistics of the two online quantile critics z_ki = z_k(s, tanh u; tau_i), k = 1, 2, i = 1..N
   (``critic_statistics``): zbar_i = (z_1i + z_2i) / 2, mu_Z = mean_i zbar_i,
   sigma_epi = mean_i |z_1i - z_2i| / 2 (Eq. 15), Q_UB = mu_Z + beta sigma_epi (Eq. 16),
   Q_LB = mu_Z - beta sigma_epi (Eq. 19), sigma_ale = sqrt(var_i zbar_i + eps) (Eq. 17, population
   variance) and the pessimistic quantiles zE_i = min_k z_ki (Eq. 20).
2. One reverse pass at u = mu_T gives g_Q = dQ_UB/du and g_s = dsigma_ale/du, through the tanh
   inside ``quantile_fn``; critic parameters are closed over, so they are constants.
3. Z* (Eq. 18) is N(Q_UB, sigma_ale^2) truncated below at Q_UB, i.e. a half-normal, sampled by
   reparameterisation: z*_k = Q_UB + sigma_ale |eps_k|, eps_k ~ N(0, 1), k = 1..K, so
   dz*_k/du = g_k = g_Q + |eps_k| g_s. The sigma_ale path is what makes the expectation over Z*
   change the direction; without it every sample would give the same g_k = g_Q.
4. Phi_k, the CDF of Z^{pi_E} at z*_k, is a constant of the step (no gradient flows through it):
   - ``variant="gaussian"`` (MQES_G, Eq. 19): Z^{pi_E} = N(Q_LB, sigma_ale^2), so
     Phi_k = ndtr((z*_k - Q_LB) / sigma_ale) = ndtr(2 beta sigma_epi / sigma_ale + |eps_k|);
     the second form avoids cancellation, and ``log_ndtr`` gives log Phi.
   - ``variant="quantile"`` (MQES_Q, Eq. 20): Z^{pi_E} is the uniform distribution over zE_i.
     ``quantile_cdf="smooth"`` (default) uses mean_i ndtr((z*_k - zE_i) / h) with Silverman's
     bandwidth h = quantile_bandwidth * std_i(zE) * N^(-1/5); h scales with the quantiles, so
     scaling or shifting all quantiles changes nothing. ``"hard"`` is the empirical CDF
     mean_i 1[zE_i <= z*_k], a step function.
5. G_k = Phi_k / C (Eq. 11); log G_k = log(clip(Phi_k, tiny, 1)) - log C, and
   m_k,i = log G_k + 1 - log sqrt(2 pi) - log sigma_T,i (Eq. 13's m). ``m_form="one"`` sets m = 1
   (OAC/DOAC, Sec. 5.4.1).
6. v_k = m_k * g_k (elementwise), n_k = ||v_k||_Sigma = sqrt(sum_i sigma_T,i^2 v_k,i^2), and the
   KL-constrained step with exploration ratio r = sqrt(2 kl_radius):
   - ``shift_rule="eq14"`` (default, Alg. 1 line 7): mu_E = mu_T + (r / K) sum_k Sigma_T v_k / n_k;
   - ``shift_rule="eq13"``: vbar = mean_k v_k, mu_E = mu_T + r Sigma_T vbar / ||vbar||_Sigma.
   Every norm is floored at 1e-8, so a zero gradient gives mu_E = mu_T, never NaN.
7. Sigma_E = Sigma_T (Eq. 23): the caller keeps sigma_T; the behaviour action is
   tanh(mu_E + sigma_T xi), xi ~ N(0, I).

Choices this reading made
-------------------------
- The paper's KL radius ``alpha`` clashes with SAC's temperature; we expose
  ``exploration_ratio = sqrt(2 kl_radius)`` (Table 1: 0.8, so kl_radius = 0.32).
- Eq. 18's Z* is sampled as a half-normal and differentiated along the sample (step 3).
- Eq. 20 is garbled in the text; we read it as zE_i = min_k z_ki. The smooth CDF is our default
  because the hard one is a step function of z* (Phi in {0, 1/N, ..., 1}).
- Eq. 13 uses m; Eq. 26 uses m-hat = (phi_k / C) m with a positive per-sample pdf factor phi_k,
  which cancels under Eq. 14's per-sample normalisation and with K = 1. We use m throughout, so
  under ``shift_rule="eq13"`` with K > 1 the samples are weighted equally, not by phi_k / C.
- Eq. 14 (one normalisation per sample, Alg. 1 line 7) is the default; Eq. 13 (normalise the mean)
  is an option. They coincide for K = 1.

What the formulas imply (tests/test_mqes_step.py asserts each)
--------------------------------------------------------------
- With K = 1, or under Eq. 13, the shift's Mahalanobis length is exactly r:
  (mu_E - mu_T)^T Sigma_T^-1 (mu_E - mu_T) = 2 kl_radius, i.e. KL(pi_E || pi_T) = kl_radius.
  Under Eq. 14 it is at most r, with equality when all v_k are parallel.
- Scaling m by c > 0 leaves mu_E unchanged (per sample under Eq. 14 or K = 1); flipping m's sign
  flips the shift. mu_E is unchanged by adding a constant to all quantiles, by scaling all
  quantiles by c > 0 and by swapping the two critics. mean_i zE_i = mu_Z - sigma_epi.
- Gaussian variant: Phi in [0.5, 1) and G in [1, 2] for C = 0.5. Quantile variant: z* >= Q_UB >=
  mean_i zE_i >= min_i zE_i, so Phi >= 1/N (hard) or >= 1/(2N) (smooth); Phi < 0.5 is possible.
- m_i > 0 iff sigma_T,i < G e / sqrt(2 pi). With sigma_T near 1 and G near 1 (MQES_Q early in
  training) m can be negative, and the shift then points downhill on Q_UB in those dimensions;
  ``frac_negative_m`` counts it.
- The paper's Sec. 4.2.2 claim that "larger aleatoric uncertainty leads to smaller action bias"
  holds for G and m (with Q_LB and z* fixed, a larger sigma_ale lowers Phi, G and every m_i), but
  NOT for |mu_E - mu_T| in general: the KL constraint is active, so with K = 1 or Eq. 13 the
  shift always has Mahalanobis length r whatever m is; G and m change only its direction (through
  the per-dimension weights m_i and their signs). Under Eq. 14 with K > 1 the length falls only
  when the samples' v_k disagree. The diagnostics (``shift_sigma_norm``, ``g``, ``phi``,
  ``frac_negative_m``, ``cos_shift_grad``) show what happens during training.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
from jax.scipy.special import log_ndtr, logsumexp

from mqes_jax.config import (  # ExplorationSettings and its defaults live in config.py
  DEFAULT_VARIANCE_EPS,
  ExplorationSettings,
)
from mqes_jax.errors import UserError
from mqes_jax.ranges import field_ranges

Array = jax.Array
QuantileFn = Callable[[Array], Array]


NORM_FLOOR = 1e-8
"""Floor of every norm the shift divides by: a zero gradient gives a zero shift, never NaN."""

DIAGNOSTIC_KEYS = ("shift_sigma_norm", "frac_negative_m", "sigma_epi", "sigma_ale", "phi", "g",
                   "cos_shift_grad")
"""Keys of the diagnostics dict returned by mqes_shift, doac_shift and oac_shift (all scalars)."""

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def _check_choice(name: str, value) -> None:
  """An option passed to a step function directly, checked against its ExplorationSettings field."""
  problem = field_ranges(ExplorationSettings)[name].problem(name, value)
  if problem:
    raise UserError(problem)




# --------------------------------------------------------------------------------------------
# Critic statistics (Eqs. 15-17, 19, 20)
# --------------------------------------------------------------------------------------------


class CriticStats(NamedTuple):
  """Statistics of the two quantile critics at one (s, u); scalars unless noted."""

  z_mean: Array
  """[N] zbar_i = (z_1i + z_2i) / 2."""
  mu_z: Array
  """mu_Z = mean_i zbar_i (Eq. 16)."""
  sigma_epi: Array
  """sigma_epistemic = mean_i |z_1i - z_2i| / 2 (Eq. 15)."""
  q_ub: Array
  """Q_UB = mu_Z + beta sigma_epi (Eq. 16)."""
  q_lb: Array
  """Q_LB = mu_Z - beta sigma_epi (Eq. 19)."""
  sigma_ale: Array
  """sigma_aleatoric = sqrt(var_i zbar_i + eps), population variance (Eq. 17)."""
  z_pessimistic: Array
  """[N] zE_i = min_k z_ki (Eq. 20)."""


def critic_statistics(z: Array, beta, eps: float = DEFAULT_VARIANCE_EPS) -> CriticStats:
  """Eqs. 15-17, 19, 20 for z of shape [2, N] (two critics' quantiles at one (s, u))."""
  chex.assert_rank(z, 2)
  chex.assert_axis_dimension(z, 0, 2)
  z_mean = jnp.mean(z, axis=0)
  mu_z = jnp.mean(z_mean)
  sigma_epi = 0.5 * jnp.mean(jnp.abs(z[0] - z[1]))
  sigma_ale = jnp.sqrt(jnp.mean(jnp.square(z_mean - mu_z)) + eps)
  return CriticStats(z_mean=z_mean, mu_z=mu_z, sigma_epi=sigma_epi,
                     q_ub=mu_z + beta * sigma_epi, q_lb=mu_z - beta * sigma_epi,
                     sigma_ale=sigma_ale, z_pessimistic=jnp.min(z, axis=0))


def critic_stats_and_gradients(quantile_fn: QuantileFn, u: Array, beta, eps: float,
                               with_sigma_grad: bool = True) -> tuple[CriticStats, Array, Array]:
  """Critic statistics at u and, from one reverse pass, g_Q = dQ_UB/du and g_s = dsigma_ale/du.

  ``quantile_fn(u) -> [2, N]`` closes over the observation and the critic parameters, so only u
  is differentiated. With ``with_sigma_grad=False`` only g_Q is pulled back and g_s is zeros.
  """
  chex.assert_rank(u, 1)

  def outputs(u):
    stats = critic_statistics(quantile_fn(u), beta, eps)
    return jnp.stack([stats.q_ub, stats.sigma_ale]), stats

  out, vjp_fn, stats = jax.vjp(outputs, u, has_aux=True)
  basis = jnp.eye(2, dtype=out.dtype)[: 2 if with_sigma_grad else 1]
  (grads,) = jax.vmap(vjp_fn)(basis)  # one forward pass, one pullback per output row
  g_q = grads[0]
  g_s = grads[1] if with_sigma_grad else jnp.zeros_like(g_q)
  return stats, g_q, g_s


# --------------------------------------------------------------------------------------------
# Z* samples and the CDF of Z^{pi_E} (Eqs. 18-20)
# --------------------------------------------------------------------------------------------


def z_star_noise(key: Array | None, settings: ExplorationSettings, dtype=jnp.float32) -> Array:
  """|eps_k|, k = 1..K, of the half-normal Z* samples (Eq. 18). Zeros of shape [1] (z* = Q_UB)
  when ``use_z_sampling`` is False; the key is then unused and may be None."""
  if not settings.use_z_sampling:
    return jnp.zeros((1,), dtype)
  if key is None:
    raise ValueError("mqes_shift needs a PRNG key when use_z_sampling=True")
  return jnp.abs(jax.random.normal(key, (settings.num_samples,), dtype))


def gaussian_log_cdf(excess: Array, sigma_ale: Array) -> Array:
  """log Phi of Z^{pi_E} = N(Q_LB, sigma_ale^2) (Eq. 19) at z*, given excess = z* - Q_LB.

  Pass the excess as 2 beta sigma_epi + sigma_ale |eps| rather than a difference of two large
  values, so that no precision is lost."""
  return log_ndtr(excess / sigma_ale)


def quantile_log_cdf(z_star: Array, z_e: Array, cdf: str = "smooth", bandwidth: float = 1.06,
                     eps: float = DEFAULT_VARIANCE_EPS) -> Array:
  """log Phi of the uniform distribution over zE_i (Eq. 20) at each z*_k; z_star [K], z_e [N].

  "smooth": mean_i ndtr((z*_k - zE_i) / h), h = bandwidth * sqrt(var_i zE + eps) * N^(-1/5);
  "hard": mean_i 1[zE_i <= z*_k] (log 0 = -inf; the caller clips)."""
  chex.assert_rank([z_star, z_e], 1)
  _check_choice("quantile_cdf", cdf)
  n = z_e.shape[0]
  if cdf == "hard":
    frac = jnp.mean((z_e[None, :] <= z_star[:, None]).astype(z_star.dtype), axis=-1)
    return jnp.log(frac)
  spread = jnp.sqrt(jnp.mean(jnp.square(z_e - jnp.mean(z_e))) + eps)
  h = bandwidth * spread * n ** (-0.2)
  # log-mean-exp of log_ndtr: accurate even when z* lies far below most zE_i.
  return logsumexp(log_ndtr((z_star[:, None] - z_e[None, :]) / h), axis=-1) - math.log(n)


def m_coefficients(log_g: Array, sigma_t: Array, m_form: str = "paper") -> Array:
  """Eq. 13's m_k,i = log G_k + 1 - log sqrt(2 pi) - log sigma_T,i, shape [K, A]; ones for
  ``m_form="one"`` (OAC/DOAC)."""
  chex.assert_rank([log_g, sigma_t], 1)
  _check_choice("m_form", m_form)
  if m_form == "one":
    return jnp.ones((log_g.shape[0], sigma_t.shape[0]), sigma_t.dtype)
  return log_g[:, None] + (1.0 - _LOG_SQRT_2PI) - jnp.log(sigma_t)[None, :]


# --------------------------------------------------------------------------------------------
# The KL-constrained step (Eqs. 13, 14, 23)
# --------------------------------------------------------------------------------------------


def sigma_norm(x: Array, sigma_t: Array) -> Array:
  """||x||_Sigma = sqrt(x^T Sigma_T x) with Sigma_T = diag(sigma_t^2), over the last axis."""
  return jnp.sqrt(jnp.sum(jnp.square(sigma_t * x), axis=-1))


def whitened_shift(v: Array, sigma_t: Array, exploration_ratio, shift_rule: str = "eq14") -> Array:
  """Sigma_T^(-1/2) (mu_E - mu_T) for v = m * g of shape [K, A]; its Euclidean norm is the shift's
  Mahalanobis length (computed in whitened form so a tiny sigma_T cannot underflow it)."""
  chex.assert_rank([v, sigma_t], [2, 1])
  _check_choice("shift_rule", shift_rule)
  if shift_rule == "eq13":
    v = jnp.mean(v, axis=0, keepdims=True)
  w = sigma_t * v  # Sigma^(1/2) v, so that Sigma v / ||v||_Sigma = Sigma^(1/2) w / ||w||
  n = jnp.maximum(jnp.sqrt(jnp.sum(jnp.square(w), axis=-1, keepdims=True)), NORM_FLOOR)
  return exploration_ratio * jnp.mean(w / n, axis=0)


def kl_constrained_shift(v: Array, sigma_t: Array, exploration_ratio,
                         shift_rule: str = "eq14") -> Array:
  """mu_E - mu_T: Eq. 14 (mean of Sigma v_k / ||v_k||_Sigma) or Eq. 13 (Sigma vbar / ||vbar||_Sigma),
  times exploration_ratio = sqrt(2 kl_radius); v has shape [K, A]."""
  return sigma_t * whitened_shift(v, sigma_t, exploration_ratio, shift_rule)


def _cosine(a: Array, b: Array) -> Array:
  """cos(a, b), 0 when either is zero. Each vector is rescaled by its max-abs first, so tiny or
  huge entries neither underflow nor overflow."""
  a = a / jnp.maximum(jnp.max(jnp.abs(a)), jnp.finfo(a.dtype).tiny)
  b = b / jnp.maximum(jnp.max(jnp.abs(b)), jnp.finfo(b.dtype).tiny)
  denom = jnp.linalg.norm(a) * jnp.linalg.norm(b)
  return jnp.where(denom > 0, jnp.dot(a, b) / jnp.where(denom > 0, denom, 1.0), 0.0)


class MQESTerms(NamedTuple):
  """Every intermediate quantity of one exploration step (K samples, A action dims)."""

  stats: CriticStats
  """Critic statistics at u = mu_T."""
  g_q: Array
  """[A] dQ_UB/du at mu_T."""
  g_s: Array
  """[A] dsigma_ale/du at mu_T (zeros without Z* sampling)."""
  abs_eps: Array
  """[K] |eps_k| of the half-normal Z* samples."""
  z_star: Array
  """[K] z*_k = Q_UB + sigma_ale |eps_k| (Eq. 18)."""
  g_k: Array
  """[K, A] dz*_k/du = g_Q + |eps_k| g_s."""
  log_phi: Array
  """[K] log Phi_k, clipped to [log tiny, 0] (a constant of the step)."""
  phi: Array
  """[K] Phi_k, CDF of Z^{pi_E} at z*_k (Eq. 19 or 20)."""
  log_g: Array
  """[K] log G_k = log Phi_k - log C."""
  g: Array
  """[K] G_k = Phi_k / C (Eq. 11)."""
  m: Array
  """[K, A] m_k,i (Eq. 13) or ones."""
  v: Array
  """[K, A] v_k = m_k * g_k."""
  n: Array
  """[K] ||v_k||_Sigma (unfloored)."""
  whitened: Array
  """[A] Sigma_T^(-1/2) (mu_E - mu_T)."""
  shift: Array
  """[A] mu_E - mu_T."""
  mu_e: Array
  """[A] mean of the exploration policy (Eq. 13/14)."""
  sigma_e: Array
  """[A] std of the exploration policy: sigma_T itself (Eq. 23)."""


def mqes_terms_from_noise(quantile_fn: QuantileFn, mu_t: Array, sigma_t: Array, abs_eps: Array,
                          settings: ExplorationSettings) -> MQESTerms:
  """The MQES step with given half-normal noise |eps_k| ([K]); see the module docstring.

  ``settings`` static fields are checked here (at trace time). Without Z* sampling abs_eps is
  replaced by zeros (z* = Q_UB)."""
  settings.validate()
  chex.assert_rank([mu_t, sigma_t, abs_eps], [1, 1, 1])
  chex.assert_equal_shape([mu_t, sigma_t])
  if not settings.use_z_sampling:
    abs_eps = jnp.zeros_like(abs_eps)
  abs_eps = abs_eps.astype(mu_t.dtype)

  stats, g_q, g_s = critic_stats_and_gradients(quantile_fn, mu_t, settings.beta,
                                               settings.variance_eps, settings.use_z_sampling)
  chex.assert_equal_shape([g_q, mu_t])
  z_star = stats.q_ub + stats.sigma_ale * abs_eps
  g_k = g_q[None, :] + abs_eps[:, None] * g_s[None, :]

  if settings.variant == "gaussian":
    excess = 2.0 * settings.beta * stats.sigma_epi + stats.sigma_ale * abs_eps  # z* - Q_LB
    log_phi = gaussian_log_cdf(excess, stats.sigma_ale)
  else:
    log_phi = quantile_log_cdf(z_star, stats.z_pessimistic, settings.quantile_cdf,
                               settings.quantile_bandwidth, settings.variance_eps)
  # Phi is a constant of the step (the linearisation of Eq. 24 is in z* only).
  log_phi = jax.lax.stop_gradient(
      jnp.clip(log_phi, math.log(jnp.finfo(log_phi.dtype).tiny), 0.0))
  log_g = log_phi - jnp.log(settings.normaliser_c)

  m = m_coefficients(log_g, sigma_t, settings.m_form)
  v = m * g_k
  whitened = whitened_shift(v, sigma_t, settings.exploration_ratio, settings.shift_rule)
  shift = sigma_t * whitened
  return MQESTerms(stats=stats, g_q=g_q, g_s=g_s, abs_eps=abs_eps, z_star=z_star, g_k=g_k,
                   log_phi=log_phi, phi=jnp.exp(log_phi), log_g=log_g, g=jnp.exp(log_g), m=m, v=v,
                   n=sigma_norm(v, sigma_t), whitened=whitened, shift=shift, mu_e=mu_t + shift,
                   sigma_e=sigma_t)


def mqes_terms(quantile_fn: QuantileFn, mu_t: Array, sigma_t: Array, key: Array | None,
               settings: ExplorationSettings) -> MQESTerms:
  """The MQES step for one observation, with every intermediate quantity (``MQESTerms``).

  quantile_fn(u: [A]) -> [2, N]: the two online quantile critics at pre-tanh action u (tanh is
  inside it). mu_t, sigma_t: [A] pre-tanh mean and std (> 0) of pi_T. key draws the K Z* samples
  (unused, may be None, when ``use_z_sampling`` is False)."""
  return mqes_terms_from_noise(quantile_fn, mu_t, sigma_t,
                               z_star_noise(key, settings, mu_t.dtype), settings)


def diagnostics(terms: MQESTerms) -> dict[str, Array]:
  """Scalar diagnostics of one step (keys ``DIAGNOSTIC_KEYS``); all finite, never NaN.

  shift_sigma_norm: |mu_E - mu_T| in the Sigma-norm; frac_negative_m: fraction of the K x A
  entries of m below 0; sigma_epi, sigma_ale: at mu_T; phi, g: means of Phi_k and G_k over K;
  cos_shift_grad: cosine between mu_E - mu_T and g_Q (0 when either is zero)."""
  return {
      "shift_sigma_norm": jnp.linalg.norm(terms.whitened),
      "frac_negative_m": jnp.mean((terms.m < 0).astype(terms.mu_e.dtype)),
      "sigma_epi": terms.stats.sigma_epi,
      "sigma_ale": terms.stats.sigma_ale,
      "phi": jnp.mean(terms.phi),
      "g": jnp.mean(terms.g),
      "cos_shift_grad": _cosine(terms.shift, terms.g_q),
  }


def mqes_shift(quantile_fn: QuantileFn, mu_t: Array, sigma_t: Array, key: Array | None,
               settings: ExplorationSettings) -> tuple[Array, dict[str, Array]]:
  """MQES exploration mean mu_E [A] and the scalar diagnostics dict for one observation.

  The exploration policy is N(mu_E, diag(sigma_t^2)) in pre-tanh space (Sigma_E = Sigma_T); see
  ``mqes_terms`` for the arguments."""
  terms = mqes_terms(quantile_fn, mu_t, sigma_t, key, settings)
  return terms.mu_e, diagnostics(terms)
