"""OAC and DOAC exploration steps, on the MQES machinery of ``mqes_step``.

- DOAC (the paper's ablation, Sec. 5.4.1): the two quantile critics, Eq. 16's
  Q_UB = mu_Z + beta sigma_epi, m = 1 and no Z* sampling, with MQES's exploration ratio and beta:
  mu_E = mu_T + r Sigma_T g_Q / ||g_Q||_Sigma, g_Q = dQ_UB/du at mu_T. It is exactly
  ``mqes_terms`` with m_form="one", use_z_sampling=False, K = 1.
- OAC (Ciosek et al. 2019, microsoft/oac-explore): scalar twin critics Q1, Q2 and
  Q_UB = mean(Q1, Q2) + beta_UB |Q1 - Q2| / 2, shift sqrt(2 delta) Sigma_T g / ||g||_Sigma. A
  scalar critic is a quantile critic with N = 1 (then mu_Z = mean(Q1, Q2), sigma_epi = |Q1 - Q2| / 2
  and sigma_ale = sqrt(eps)), so OAC is DOAC with beta = oac_beta_ub and r = sqrt(2 oac_delta).
  Defaults: microsoft/oac-explore's published setting beta_UB = 4.66, delta = 23.53.
  One difference from that code: it divides by ||g||_Sigma + 1e-5, we by max(||g||_Sigma, 1e-8)
  (``NORM_FLOOR``), so the length is exactly sqrt(2 delta) for any non-negligible gradient.

Diagnostics have the same keys as MQES's (``DIAGNOSTIC_KEYS``), with the natural values:
frac_negative_m = 0 (m = 1); phi and g are the Phi and G = Phi / C that the settings' variant gives
at z* = Q_UB (eps = 0). They do not enter the shift; for DOAC they show what MQES's G would be, for
OAC (sigma_ale = sqrt(eps), Gaussian variant) phi = 1 and g = 1 / C whenever the critics differ
(phi = 0.5 for identical critics).
"""

from __future__ import annotations

from collections.abc import Callable

import chex
import jax.numpy as jnp

from mqes_jax.config import ExplorationSettings
from mqes_jax.exploration.mqes_step import (
    Array,
    MQESTerms,
    QuantileFn,
    diagnostics,
    mqes_terms_from_noise,
)

ScalarCriticFn = Callable[[Array], Array]


def doac_settings(settings: ExplorationSettings) -> ExplorationSettings:
  """MQES settings that make the step DOAC: m = 1, no Z* sampling, K = 1 (ratio, beta, C kept)."""
  return settings.replace(m_form="one", use_z_sampling=False, num_samples=1)


def oac_settings(settings: ExplorationSettings) -> ExplorationSettings:
  """MQES settings that make the step OAC on N = 1 'quantile' critics: beta = oac_beta_ub,
  exploration ratio sqrt(2 oac_delta), Gaussian variant (used only by the phi/g diagnostics)."""
  settings.validate()
  return doac_settings(settings).replace(
      exploration_ratio=jnp.sqrt(2.0 * jnp.asarray(settings.oac_delta)),
      beta=settings.oac_beta_ub, variant="gaussian", shift_rule="eq14")


def _no_noise(mu_t: Array) -> Array:
  return jnp.zeros((1,), mu_t.dtype)


def doac_terms(quantile_fn: QuantileFn, mu_t: Array, sigma_t: Array,
               settings: ExplorationSettings = ExplorationSettings()) -> MQESTerms:
  """All intermediate quantities of the DOAC step (quantile_fn(u) -> [2, N], as for MQES)."""
  return mqes_terms_from_noise(quantile_fn, mu_t, sigma_t, _no_noise(mu_t),
                               doac_settings(settings))


def doac_shift(quantile_fn: QuantileFn, mu_t: Array, sigma_t: Array,
               settings: ExplorationSettings = ExplorationSettings()
               ) -> tuple[Array, dict[str, Array]]:
  """DOAC exploration mean mu_E [A] and diagnostics: OAC's shift along Eq. 16's Q_UB, using
  settings.exploration_ratio and settings.beta (the MQES values). No key: nothing is sampled."""
  terms = doac_terms(quantile_fn, mu_t, sigma_t, settings)
  return terms.mu_e, diagnostics(terms)


def oac_terms(q_fn: ScalarCriticFn, mu_t: Array, sigma_t: Array,
              settings: ExplorationSettings = ExplorationSettings()) -> MQESTerms:
  """All intermediate quantities of the OAC step; q_fn(u) -> [2] (the twin scalar critics at
  pre-tanh action u, tanh inside)."""

  def quantile_fn(u):
    q = q_fn(u)
    chex.assert_shape(q, (2,))
    return q[:, None]  # a scalar critic is an N = 1 quantile critic

  return mqes_terms_from_noise(quantile_fn, mu_t, sigma_t, _no_noise(mu_t),
                               oac_settings(settings))


def oac_shift(q_fn: ScalarCriticFn, mu_t: Array, sigma_t: Array,
              settings: ExplorationSettings = ExplorationSettings()
              ) -> tuple[Array, dict[str, Array]]:
  """OAC exploration mean mu_E [A] and diagnostics (microsoft/oac-explore's formula):
  Q_UB = mean(Q1, Q2) + oac_beta_ub |Q1 - Q2| / 2, mu_E = mu_T + sqrt(2 oac_delta) Sigma g / ||g||_Sigma.
  Uses only settings.oac_beta_ub, settings.oac_delta (and C for the g diagnostic)."""
  terms = oac_terms(q_fn, mu_t, sigma_t, settings)
  return terms.mu_e, diagnostics(terms)
