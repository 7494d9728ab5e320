"""Run configuration: one frozen dataclass, the only place defaults live.

``TrainConfig`` holds static choices (sizes, task, algorithm: a change means a new compile).
``LearningHyperparams`` and ``ExplorationSettings``' float fields are traced: they travel inside
the training state as arrays, so one compiled program serves a vmapped grid of them.
Each field's docstring is its documentation and its ``--help`` text (see ``field_docs``); its
annotation's ``Range`` (``mqes_jax/ranges.py``) is its valid values, checked by ``validate`` before
anything compiles and shown by ``--help``.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import itertools
import textwrap
from typing import Annotated, Any

from flax import struct

from mqes_jax.envs.physics import PHYSICS_BACKENDS

# defined by the envs layer, below this one
from mqes_jax.envs.tasks import DEFAULT_EPISODE_LENGTH, GYM_VERSIONS, SPARSE_THRESHOLDS
from mqes_jax.errors import UserError
from mqes_jax.field_names import PHYSICS_FIELDS
from mqes_jax.ranges import BOOLEAN, check_fields, integer, named, number, one_of, positive


def _check_task(name) -> None:
  from mqes_jax.envs import check_task_name  # imports Brax: only when a config is checked

  check_task_name(name)


def _check_algo(name) -> None:
  from mqes_jax.algorithms import check_algo_name

  check_algo_name(name)


TASK_NAME = named(_check_task, "a task name (`mqes-jax tasks` lists them)")
ALGO_NAME = named(_check_algo, "an algorithm name (`mqes-jax algos` lists them)")


VARIANTS = ("gaussian", "quantile")
SHIFT_RULES = ("eq14", "eq13")
QUANTILE_CDFS = ("smooth", "hard")
M_FORMS = ("paper", "one")

DEFAULT_VARIANCE_EPS = 1e-8
"""eps inside sigma_ale = sqrt(var + eps): keeps sigma_ale and its gradient finite when N = 1 or
all quantiles coincide."""


@struct.dataclass
class ExplorationSettings:
  """Settings of the MQES / DOAC / OAC exploration step.

  Float fields are pytree leaves (traced), so a vmapped grid over them compiles once; the other
  fields are static (a change means a new compile). Call ``validate()`` before compiling.
  """

  exploration_ratio: Annotated[float, number(0)] = 0.8
  """sqrt(2 kl_radius): Mahalanobis length of the shift, KL(pi_E||pi_T) <= kl_radius (Eqs. 12-14; Table 1: 0.8). Used by MQES and DOAC."""
  beta: Annotated[float, number(0)] = 1.6
  """Uncertainty ratio beta in Q_UB/Q_LB = mu_Z +- beta sigma_epi (Eqs. 16, 19; Table 1: 1.6). Used by MQES and DOAC."""
  normaliser_c: Annotated[float, positive()] = 0.5
  """Normalisation factor C in G = Phi / C (Eq. 11; Table 1: 0.5)."""
  oac_beta_ub: Annotated[float, number(0)] = 4.66
  """OAC only: beta_UB in Q_UB = mean(Q1, Q2) + beta_UB |Q1 - Q2| / 2 (microsoft/oac-explore's published setting 4.66)."""
  oac_delta: Annotated[float, number(0)] = 23.53
  """OAC only: KL radius delta, shift length sqrt(2 delta) (microsoft/oac-explore's published setting 23.53)."""
  num_samples: Annotated[int, integer(1)] = struct.field(pytree_node=False, default=10)
  """K, samples of Z* in the Monte Carlo estimate of Eq. 14 (not given in the paper)."""
  variant: Annotated[str, one_of(*VARIANTS)] = struct.field(pytree_node=False, default="gaussian")
  """Z^{pi_E}: "gaussian" = N(Q_LB, sigma_ale^2) (MQES_G, Eq. 19) or "quantile" = uniform over min_k z_ki (MQES_Q, Eq. 20)."""
  shift_rule: Annotated[str, one_of(*SHIFT_RULES)] = struct.field(pytree_node=False, default="eq14")
  """"eq14": mean of per-sample normalised shifts (Eq. 14, Alg. 1 line 7) or "eq13": normalise the mean of the v_k (Eq. 13)."""
  quantile_cdf: Annotated[str, one_of(*QUANTILE_CDFS)] = struct.field(pytree_node=False,
                                                                      default="smooth")
  """Quantile variant's CDF of Z^{pi_E}: "smooth" = mean_i ndtr((z - zE_i) / h) or "hard" = empirical CDF (Eq. 20; our choice)."""
  m_form: Annotated[str, one_of(*M_FORMS)] = struct.field(pytree_node=False, default="paper")
  """"paper": m_i = log(G / sqrt(2 pi Sigma_ii)) + 1 (Eq. 13) or "one": m = 1, OAC's direction (Sec. 5.4.1)."""
  use_z_sampling: Annotated[bool, BOOLEAN] = struct.field(pytree_node=False, default=True)
  """True: sample Z* (Eq. 18) and follow g_Q + |eps| g_s; False: no Z* samples (K = 1, z* = Q_UB), gradient of Q_UB only (DOAC)."""
  quantile_bandwidth: Annotated[float, positive()] = struct.field(pytree_node=False, default=1.06)
  """Smooth quantile CDF bandwidth h = quantile_bandwidth * std_i(zE) * N^(-1/5) (Silverman's rule; our choice)."""
  variance_eps: Annotated[float, positive()] = struct.field(pytree_node=False,
                                                            default=DEFAULT_VARIANCE_EPS)
  """eps in sigma_ale = sqrt(var_i zbar_i + eps) (Eq. 17) and in the spread of zE; keeps N = 1 finite."""

  @property
  def kl_radius(self):
    """The paper's alpha (KL radius): exploration_ratio^2 / 2."""
    return 0.5 * self.exploration_ratio**2

  def validate(self) -> ExplorationSettings:
    """Checks every field against its declared range without compiling; raises ``UserError``
    naming each bad value and the valid ones. Traced (float) fields are checked only when
    concrete, so this also runs under jit."""
    problems = check_fields(self)
    if problems:
      raise UserError("; ".join(problems))
    return self


@struct.dataclass
class LearningHyperparams:
  """Traced learning hyperparameters (paper Table 1)."""

  gamma: Annotated[float, number(0, 1, low_open=True)] = 0.99
  """Discount factor."""
  tau: Annotated[float, number(0, 1, low_open=True)] = 5e-3
  """Target-critic Polyak smoothing, applied after every gradient step."""
  learning_rate: Annotated[float, positive()] = 3e-4
  """Adam learning rate for actor, critics and temperature."""
  huber_kappa: Annotated[float, positive()] = 1.0
  """Quantile Huber threshold kappa (DSAC's quantile regression loss)."""
  initial_alpha: Annotated[float, positive()] = 1.0
  """Initial entropy temperature; tuned automatically towards the target entropy -|A|."""




@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """One training run (all its seeds)."""

  # task, algo and steps default to the default job (`mqes-jax train`, a few minutes on a CPU);
  # everything else defaults to the paper's protocol (Table 1, protocol.md).
  task: Annotated[str, TASK_NAME] = "gym_hopper"
  """Task name (`mqes-jax tasks` lists them)."""
  algo: Annotated[str, ALGO_NAME] = "mqes_g"
  """Algorithm: sac, dsac, oac, doac, mqes_g, mqes_q."""
  steps: Annotated[int, integer(1)] = 20_000
  """Environment steps per seed (a multiple of steps_per_epoch)."""
  seeds: Annotated[int, integer(1)] = 1
  """Number of seeds, run as one vmapped program."""
  seed: Annotated[int, integer(0)] = 0
  """First seed id; seed ids are seed, seed+1, ..., each with its own key jax.random.key(id)."""
  episode_length: Annotated[int, integer(1)] = DEFAULT_EPISODE_LENGTH
  """Time limit of an episode (paper: 100). Truncation is bootstrapped through, not terminal."""
  steps_per_epoch: Annotated[int, integer(1)] = 100
  """Environment steps (= gradient steps) between evaluations (paper: 100); counted over all of a seed's num_envs environments."""
  num_envs: Annotated[int, integer(1)] = 1
  """Environments each seed steps at once (paper: 1). Each loop iteration takes one step in every one of them, then num_envs gradient steps, so there is still one gradient step per environment step, but the behaviour policy changes every num_envs steps instead of every step. A deviation from the paper's protocol (`mqes-jax report` names such runs as a task of their own, e.g. `hopper [num_envs=4]`), worth it where a physics call is latency-bound (a GPU): a run takes num_envs times fewer sequential steps. steps_per_epoch must be a multiple of it."""
  warmup_steps: Annotated[int | None, integer(0, optional=True)] = None
  """Steps collected with the untrained, unshifted policy before updates start (rounded up to whole epochs). None: min(10000, steps // 10)."""
  batch_size: Annotated[int, integer(1)] = 256
  """Minibatch size of each gradient step."""
  hidden_sizes: Annotated[tuple[int, ...], integer(1, elements=True)] = (256, 256)
  """Hidden layer sizes of actor and critics."""
  num_quantiles: Annotated[int, integer(1)] = 20
  """Quantiles N of the distributional critics (dsac, doac, mqes_*)."""
  buffer_capacity: Annotated[int | None, integer(1, optional=True)] = None
  """Replay capacity per seed. None: min(1e6, steps)."""
  eval_episodes: Annotated[int, integer(1)] = 10
  """Deterministic evaluation episodes per evaluation."""
  eval_every: Annotated[int, integer(1)] = 1
  """Evaluate every this many epochs (see eval_final_epochs for the epochs evaluated whatever it says)."""
  eval_final_epochs: Annotated[int, integer(0)] = 0
  """The last this many epochs are each evaluated, whatever eval_every says. Table 3's score of a seed is the mean of its last 10 evaluations, so eval_every = 10 with eval_final_epochs = 10 gives the score from exactly the evaluations of a run that evaluates every epoch (same policies, same keys: the schedule changes no number of the run), with a tenth of the evaluation steps before the window; the curves get every eval_every-th epoch. Evaluating never changes training, so either way the training is the same."""
  overlap_evaluation: Annotated[bool, BOOLEAN] = False
  """Step each epoch's evaluation episodes alongside the next epoch's training steps (one env call per step for both) instead of in a loop of their own: the same evaluations (same policy, same keys) and the same training, in about half the sequential steps. Worth it where a step is latency-bound (a GPU); needs episode_length <= steps_per_epoch."""
  overlap_physics: Annotated[bool, BOOLEAN] = False
  """Compute each gradient step while the host steps the physics (the `mujoco` backend, one environment per seed) instead of after it: the same results. The step is computed on the minibatch that sampling will draw once the new transition is stored, and computed again after the store where a minibatch draws that transition's row (for a 256-row batch, 256 / buffer size a member). It can pay only where the gradient step is long beside the extra host call it needs (0.3-0.5 ms on an H200, where Table 3's programs measured no faster); with `mjx` it changes nothing."""
  physics_iterations: Annotated[int | None, integer(1, optional=True)] = None
  """MJX constraint-solver iterations (the model's `opt.iterations`). None keeps the task's own: Brax sets 1 for ant and humanoid on MJX and keeps the XML's value elsewhere (4 for hopper, walker2d and halfcheetah). Fewer iterations make a GPU step much faster, and they change the physics, so report any change (`mqes-jax report` names such runs as a task of their own). Sparse variants keep the thresholds calibrated under the task's own settings."""
  physics_ls_iterations: Annotated[int | None, integer(1, optional=True)] = None
  """MJX line-search steps per solver iteration (the model's `opt.ls_iterations`). None keeps the task's own: 4 for Brax's ant and humanoid, MuJoCo's 50 elsewhere. It changes the physics, like physics_iterations."""
  physics: Annotated[str | None, one_of(*PHYSICS_BACKENDS, optional=True)] = None
  """Physics backend that steps the task's MuJoCo model: `mujoco` (MuJoCo C in float64 on the host's cores, called from inside the compiled loop; equals Gymnasium's own environment) or `mjx` (MuJoCo XLA, float32, on the device). None: the task's default, mujoco for the gym_* tasks and mjx for Brax's (which run on mjx only). `mqes-jax tasks` lists each task's backends."""
  physics_threads: Annotated[int | None, integer(1, optional=True)] = None
  """Host threads of each device's thread pool on the mujoco backend: a run's members shard over the devices, and each device's shard steps its simulations in a host call of its own, on a pool of its own, at the same time as the others. None: the host's cores divided evenly among this host's devices of the run (cores // devices, at least 1; all cores on one device)."""
  gym_version: Annotated[str, one_of(*GYM_VERSIONS)] = "v5"
  """Definition of the gym_* tasks: "v5", Gymnasium's current environments (equal to gymnasium.make("<Task>-v5")), or "v2", gym's v2 environments that the paper ran, as far as Gymnasium's files allow: the alive bonus on every step (the terminal one too), contact forces read as zero in observations and costs (mujoco-py 2.x left cfrc_ext zero; no post-constraint pass), Pusher's distances before the step, and v2's Walker2d and Pusher models (Pusher's object made heavy enough for MuJoCo >= 3 to push it, as MuJoCo 2 did). Observations keep v5's sizes (the entries v5 dropped were always zero). docs/gym_tasks.md lists the differences."""
  sparse_thresholds: Annotated[str | None, one_of(*SPARSE_THRESHOLDS, optional=True)] = None
  """Thresholds of the sparse tasks: "paper" (Table 2's values, on the same per-step quantity) or "calibrated" (the paper's rule re-run on our tasks, envs/sparse_thresholds.json). None: the task's own, paper for gym_sparse_* and calibrated for Brax's sparse tasks."""
  epochs_per_chunk: Annotated[int, integer(1)] = 10
  """Epochs per compiled host call (metrics are written after each); rounded down to a divisor of the epoch count."""
  q_bound_factor: Annotated[float, positive()] = 100.0
  """A member counts as diverged at a gradient step whose |q_mean| passes this many times the largest discounted return its rewards so far allow, (max |r| + alpha |A|) / (1 - gamma): max |r| over the transitions it has stored, alpha |A| the scale of the entropy bonus (alpha the largest temperature so far: values learnt under it linger after it falls). metrics.csv's q_bound is the bound, q_over_bound_updates counts such steps."""
  stop_diverged: Annotated[bool, BOOLEAN] = False
  """Stop a diverged member's learning: from the gradient step at which its loss or Q-value is not finite, or its |Q| passes q_bound, its gradient steps are not applied; it goes on acting and being evaluated with the parameters it had. metrics.csv's skipped_updates and summary.json's learning_stopped_epoch record when. The other members' results are the same either way."""
  learning: LearningHyperparams = LearningHyperparams()
  """Traced learning hyperparameters."""
  exploration: ExplorationSettings = ExplorationSettings()
  """Exploration-step settings (used by oac, doac, mqes_g, mqes_q)."""

  # -- derived sizes -----------------------------------------------------------------------------
  @property
  def num_epochs(self) -> int:
    return self.steps // self.steps_per_epoch

  @property
  def iterations_per_epoch(self) -> int:
    """Sequential loop iterations per epoch (each steps all num_envs environments once)."""
    return self.steps_per_epoch // self.num_envs

  @property
  def warmup_epochs(self) -> int:
    warmup = min(10_000, self.steps // 10) if self.warmup_steps is None else self.warmup_steps
    return -(-warmup // self.steps_per_epoch)

  @property
  def capacity(self) -> int:
    return int(min(1_000_000, self.steps) if self.buffer_capacity is None else self.buffer_capacity)

  @property
  def chunk_epochs(self) -> int:
    """Largest divisor of num_epochs not above epochs_per_chunk: one program serves every chunk."""
    n = max(1, min(self.epochs_per_chunk, self.num_epochs))
    while self.num_epochs % n:
      n -= 1
    return n

  def validate(self) -> TrainConfig:
    """Checks every field against its declared range, then the rules between fields; raises
    ``UserError`` naming each bad value and the valid ones. Compiles nothing."""
    problems = check_fields(self) + check_fields(self.learning) + check_fields(self.exploration)
    if problems:  # the rules between fields assume each field is in range
      raise UserError("; ".join(problems))
    if self.steps % self.steps_per_epoch:
      raise UserError(
          f"steps must be a multiple of steps_per_epoch ({self.steps_per_epoch}), got {self.steps}; "
          f"e.g. {max(1, round(self.steps / self.steps_per_epoch)) * self.steps_per_epoch}")
    if self.steps_per_epoch % self.num_envs:
      raise UserError(
          f"steps_per_epoch must be a multiple of num_envs ({self.num_envs}), got {self.steps_per_epoch}; "
          f"e.g. {max(1, round(self.steps_per_epoch / self.num_envs)) * self.num_envs}")
    if self.overlap_physics and self.num_envs != 1:
      raise UserError(f"overlap_physics needs num_envs = 1 (one environment per seed, the paper's "
                      f"protocol), got num_envs={self.num_envs}")
    if self.overlap_evaluation and self.episode_length > self.iterations_per_epoch:
      raise UserError(
          f"overlap_evaluation needs episode_length <= steps_per_epoch / num_envs (an evaluation must fit in "
          f"one epoch's loop iterations), got episode_length={self.episode_length}, steps_per_epoch="
          f"{self.steps_per_epoch}, num_envs={self.num_envs}; e.g. steps_per_epoch="
          f"{self.episode_length * self.num_envs}")
    if self.warmup_steps is not None and self.warmup_steps > self.steps:
      raise UserError(f"warmup_steps must be in [0, steps={self.steps}], got {self.warmup_steps}")
    if self.gym_version != "v5" and not self.task.startswith("gym_"):
      raise UserError(f"gym_version={self.gym_version!r} applies to the gym_* tasks only, got task "
                      f"{self.task!r}; e.g. gym_{self.task}")
    if any(getattr(self, name) is not None for name in PHYSICS_FIELDS):
      from mqes_jax.envs import check_physics_task

      try:
        check_physics_task(self.task)
      except ValueError as e:
        raise UserError(str(e)) from None
    from mqes_jax.envs import task_backend

    try:
      task_backend(self.task, self.physics)
    except ValueError as e:
      raise UserError(str(e)) from None
    return self

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self) | {
        "learning": dataclasses.asdict(self.learning),
        "exploration": dataclasses.asdict(self.exploration),
    }

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
    d = {k: v for k, v in d.items() if k != "grid"}  # a run record may carry its grid beside the config
    if d.get("gym_model", "v5") != "v5":  # an older setting: the v2-era XML with v5's functions
      raise UserError(f"gym_model={d['gym_model']!r} is no longer a setting; gym_version = \"v2\" "
                      "runs the paper's v2 tasks, models included")
    d.pop("gym_model", None)
    d["learning"] = LearningHyperparams(**d.get("learning", {}))
    d["exploration"] = ExplorationSettings(**d.get("exploration", {}))
    if "hidden_sizes" in d:
      d["hidden_sizes"] = tuple(d["hidden_sizes"])
    return cls(**d)


@functools.cache
def field_docs(cls) -> dict[str, str]:
  """Attribute docstrings (the string literal under each field) of a dataclass, by field name."""
  tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
  body = tree.body[0].body
  docs = {}
  for node, nxt in itertools.pairwise(body):
    if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
        and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
        and isinstance(nxt.value.value, str)):
      docs[node.target.id] = " ".join(nxt.value.value.split())
  return docs


def flat_field_names() -> dict[str, str]:
  """Every settable name, flattened as on the command line, and the group it belongs to."""
  names = {f.name: "run" for f in dataclasses.fields(TrainConfig) if f.name not in ("learning", "exploration")}
  names |= {f.name: "learning" for f in dataclasses.fields(LearningHyperparams)}
  names |= {f.name: "exploration" for f in dataclasses.fields(ExplorationSettings)}
  return names


def config_from_flat(overrides: dict[str, Any], base: TrainConfig | None = None) -> TrainConfig:
  """``base`` with flat overrides (``{"steps": 1000, "beta": 2.0}``); unknown names are refused."""
  base = base or TrainConfig()
  where = flat_field_names()
  unknown = sorted(set(overrides) - set(where))
  if unknown:
    raise ValueError(f"unknown setting(s) {', '.join(map(repr, unknown))}; valid: {', '.join(sorted(where))}")
  pick = lambda group: {k: v for k, v in overrides.items() if where[k] == group}
  run = pick("run")
  if "hidden_sizes" in run:
    run["hidden_sizes"] = tuple(run["hidden_sizes"])
  return dataclasses.replace(base, **run, learning=base.learning.replace(**pick("learning")),
                             exploration=base.exploration.replace(**pick("exploration")))
