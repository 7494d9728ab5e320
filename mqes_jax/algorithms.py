"""The algorithms: which critic each trains and which behaviour policy it explores with.

One training loop serves all of them. SAC and OAC train scalar twin critics; DSAC, DOAC, MQES_G
and MQES_Q train quantile twin critics with DSAC's losses. The exploring algorithms differ from
their base (SAC or DSAC) only in the behaviour policy.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Algorithm:
  name: str
  critic: str
  """"scalar" (SAC's clipped double-Q) or "quantile" (DSAC's quantile Huber loss)."""
  behaviour: str
  """"policy" (sample the policy), "oac", "doac" or "mqes" (shift the policy's mean first)."""
  mqes_variant: str | None
  """For behaviour "mqes": "gaussian" (MQES_G, Eq. 19) or "quantile" (MQES_Q, Eq. 20)."""
  description: str


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in [
        Algorithm("sac", "scalar", "policy", None, "Soft Actor-Critic, twin scalar critics."),
        Algorithm("dsac", "quantile", "policy", None, "Distributional SAC, twin quantile critics."),
        Algorithm("oac", "scalar", "oac", None, "Optimistic Actor-Critic on SAC (shift along grad Q_UB)."),
        Algorithm("doac", "quantile", "doac", None, "Distributional OAC on DSAC (Eq. 16's Q_UB, m = 1)."),
        Algorithm("mqes_g", "quantile", "mqes", "gaussian", "MQES on DSAC, Gaussian Z^pi_E (Eq. 19)."),
        Algorithm("mqes_q", "quantile", "mqes", "quantile", "MQES on DSAC, quantile Z^pi_E (Eq. 20)."),
    ]
}


def check_algo_name(name: str) -> None:
  if name not in ALGORITHMS:
    raise ValueError(f"unknown algorithm {name!r}; valid algorithms: {', '.join(ALGORITHMS)}")


def get_algorithm(name: str) -> Algorithm:
  check_algo_name(name)
  return ALGORITHMS[name]
