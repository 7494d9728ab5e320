"""mqes-jax: Max-Q Entropy Search and its baselines as one compiled, seed-vmapped JAX/Brax trainer."""

from mqes_jax import acting
from mqes_jax.acting import (
    ActingParams,
    behaviour_action,
    deterministic_action,
    load_params,
    mqes_action,
    policy_action,
)
from mqes_jax.algorithms import ALGORITHMS
from mqes_jax.config import LearningHyperparams, TrainConfig
from mqes_jax.exploration import ExplorationSettings, mqes_shift
from mqes_jax.train import make_train, make_trainer

__all__ = [
    "ALGORITHMS",
    "ActingParams",
    "ExplorationSettings",
    "LearningHyperparams",
    "TrainConfig",
    "acting",
    "behaviour_action",
    "deterministic_action",
    "load_params",
    "make_train",
    "make_trainer",
    "mqes_action",
    "mqes_shift",
    "policy_action",
]
