"""Our SAC beside the SAC that Gymnasium users pick: SBX (JAX) and Stable-Baselines3 (PyTorch).

Needs the ``peers`` extra (``pip install -e '.[peers]'``: sbx-rl, stable-baselines3, torch). Run
from the repository root:

- ``python -m benchmarks.peers speed --out DIR``: env steps/s, evaluation excluded, of our ``sac``
  on gym_hopper and gym_ant at 1 and 16 vmapped seeds and of SBX's and SB3's SAC at 1 seed on
  Gymnasium's Hopper-v5 and Ant-v5, in one process; writes ``DIR/speed.json``.
- ``python -m benchmarks.peers learn --trainer ours|sbx|sb3 --out DIR``: learning curves on
  Hopper-v5 (default 5 seeds, 50k steps, 10 deterministic episodes every 1,000 steps); writes
  ``DIR/learning/<trainer>-seed<k>.csv``, rewritten after every evaluation.
- ``python -m benchmarks.peers report DIR``: final scores (mean of each seed's last 10
  evaluations) with 95% bootstrap intervals over seeds, ``DIR/peers.json`` and
  ``DIR/learning.png``.

All three trainers get the paper's Table 1 settings from ``mqes_jax/config.py`` where they expose
them (``peer_settings``; ``NOT_MATCHED`` lists what they do not). ``--one-thread`` (speed, learn)
limits each library to one thread: XLA's Eigen pool off, ``torch.set_num_threads(1)``, one MuJoCo
thread for our mujoco backend.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import fcntl
import io
import json
import os
import statistics
import sys
import time
from pathlib import Path

HELP = "our SAC beside SBX's and Stable-Baselines3's on Gymnasium's Hopper-v5 and Ant-v5"

TRAINERS = ("ours", "sbx", "sb3")
PEERS = ("sbx", "sb3")
SPEED_TASKS = ("gym_hopper", "gym_ant")
LEARNING_TASK = "gym_hopper"
ONE_THREAD_XLA_FLAG = "--xla_cpu_multi_thread_eigen=false"
FINAL_EVALUATIONS = 10  # the final score: mean of each seed's last 10 evaluations

NOT_MATCHED = {
    "warm-up actions": "SBX and SB3 act uniformly at random for learning_starts steps; ours acts "
                       "with the untrained policy (tanh of a Gaussian around the initial actor's "
                       "mean) for its warm-up epochs",
    "update order": "SB3 steps the temperature first, then the critics (with the new "
                    "temperature), then the actor; SBX and ours step the critics, the actor, then "
                    "the temperature (with the actor's log-probabilities before its step)",
    "initialisation": "SB3: PyTorch's default Linear init (Kaiming-uniform weights, uniform "
                      "biases); SBX and ours: Flax's (LeCun-normal weights, zero biases)",
    "actor's output layer": "SBX and SB3: separate mean and log-std layers on the last hidden "
                            "layer; ours: one layer whose output is split (the same function, and "
                            "under LeCun-normal init the same initial distribution, as SBX's)",
    "observations": "SBX and SB3 see Gymnasium's float64 observations cast to float32 in the "
                    "replay buffer; ours steps the same MuJoCo model in float64 and rounds its "
                    "readouts to float32 once",
    "random streams": "each trainer draws its own: the same seed ids give different "
                      "initialisations and episodes",
    "evaluation": "SBX and SB3 are evaluated with SB3's evaluate_policy on a second Gymnasium "
                  "environment (its own random stream), ours in its compiled loop; both play 10 "
                  "episodes of at most 100 steps with the policy's mean action",
}
"""Settings the trainers do not share (the rest of Table 1 is passed to each: see
``peer_settings``). Matched, for the record: Adam eps 1e-8 (PyTorch's and optax's default),
log-std clipped to [-20, 2], target entropy -|A|, initial temperature 1, one gradient step per
env step from step 10,001, the critic loss (0.5 x the squared error summed over both
critics, averaged over the batch), time-limit truncation bootstrapped through (SB3's replay buffer with
handle_timeout_termination, which SBX uses too; ours stores truncation as non-terminal), the
[-1, 1] action box mapped onto the actuators' range (the identity on Hopper and Ant)."""


def _log(msg: str) -> None:
  print(f"[peers {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def limit_threads() -> None:
  """One thread per library; must run before jax (or torch) is first imported."""
  flags = os.environ.get("XLA_FLAGS", "")
  if ONE_THREAD_XLA_FLAG not in flags:
    os.environ["XLA_FLAGS"] = f"{flags} {ONE_THREAD_XLA_FLAG}".strip()
  os.environ.setdefault("OMP_NUM_THREADS", "1")


def _torch_one_thread() -> None:
  import torch

  torch.set_num_threads(1)


# -- settings ----------------------------------------------------------------------------------------
def paper_warmup_steps() -> int:
  """Table 1's random warm-up: config's rule for a run of the paper's length (1e6 steps)."""
  from mqes_jax.config import TrainConfig

  paper = TrainConfig(steps=1_000_000)
  return paper.warmup_epochs * paper.steps_per_epoch


def gym_id(task: str) -> str:
  from mqes_jax.envs.gym_tasks import SPECS

  if task not in SPECS:
    raise ValueError(f"unknown gym task {task!r}; valid: {', '.join(SPECS)}")
  return SPECS[task].gym_id


def make_gym_env(task: str):
  """Gymnasium's own environment of ``task`` with the paper's time limit (config's episode length)."""
  import gymnasium as gym

  from mqes_jax.config import TrainConfig

  return gym.make(gym_id(task), max_episode_steps=TrainConfig().episode_length)


def peer_settings(steps: int, warmup: int) -> dict:
  """The keywords SBX's and SB3's ``SAC`` share, from our defaults (Table 1)."""
  from mqes_jax.config import TrainConfig

  c = TrainConfig()
  h = c.learning
  return {"learning_rate": h.learning_rate, "buffer_size": max(steps, 1), "learning_starts": warmup,
          "batch_size": c.batch_size, "tau": h.tau, "gamma": h.gamma, "train_freq": 1,
          "gradient_steps": 1, "ent_coef": f"auto_{h.initial_alpha}", "target_entropy": "auto",
          "policy_kwargs": {"net_arch": list(c.hidden_sizes)}}


def make_peer(trainer: str, env, seed: int, steps: int, warmup: int, sb3_device: str = "cpu"):
  """SBX's or SB3's SAC on ``env`` with ``peer_settings``; SB3's networks on PyTorch's
  ``sb3_device`` (SBX's on JAX's default device)."""
  if trainer == "sbx":
    from sbx import SAC

    return SAC("MlpPolicy", env, seed=seed, verbose=0, **peer_settings(steps, warmup))
  if trainer == "sb3":
    from stable_baselines3 import SAC

    _torch_one_thread_if_limited()
    return SAC("MlpPolicy", env, seed=seed, verbose=0, device=sb3_device,
               **peer_settings(steps, warmup))
  raise ValueError(f"unknown peer {trainer!r}; valid: {', '.join(PEERS)}")


def _torch_one_thread_if_limited() -> None:
  if ONE_THREAD_XLA_FLAG in os.environ.get("XLA_FLAGS", ""):
    _torch_one_thread()


def our_config(task: str, seeds: int, steps: int, warmup: int, one_thread: bool, **overrides):
  from mqes_jax.config import TrainConfig

  return TrainConfig(task=task, algo="sac", seeds=seeds, steps=steps, warmup_steps=warmup,
                     physics_threads=1 if one_thread else None, **overrides).validate()


# -- speed -------------------------------------------------------------------------------------------
class PeerCase:
  """One peer seed past its random warm-up and ``untimed_steps`` learning steps (SBX compiles in
  them); ``call()`` runs and times ``chunk_steps`` more learning steps (SB3's ``learn`` continued,
  no evaluation)."""

  def __init__(self, trainer: str, task: str, chunk_steps: int, untimed_steps: int,
               sb3_device: str = "cpu"):
    self.trainer, self.task, self.seeds, self.steps_per_chunk = trainer, task, 1, chunk_steps
    warmup = paper_warmup_steps()
    self.model = make_peer(trainer, make_gym_env(task), seed=0, steps=1_000_000, warmup=warmup,
                           sb3_device=sb3_device)
    t = time.perf_counter()
    self.model.learn(total_timesteps=warmup)
    self.random_sps = warmup / (time.perf_counter() - t)
    self.model.learn(total_timesteps=untimed_steps, reset_num_timesteps=False)
    self.compile_s = None

  def grad_steps(self) -> int:
    return self.model._n_updates

  def call(self) -> float:
    t = time.perf_counter()
    self.model.learn(total_timesteps=self.steps_per_chunk, reset_num_timesteps=False)
    return time.perf_counter() - t


class OurCase:
  """Our sac at ``seeds`` vmapped seeds, timed as ``benchmarks.bench`` times it (compiled, warm-up
  epochs and one learning chunk run untimed); ``call()`` runs and times one chunk of epochs."""

  def __init__(self, task: str, seeds: int, chunk_epochs: int, one_thread: bool):
    from benchmarks.bench import TrainCase

    o = argparse.Namespace(task=task, chunk_epochs=chunk_epochs, warmup_epochs=3, capacity=100_000,
                           physics_iterations=None, physics_ls_iterations=None,
                           physics_threads=1 if one_thread else None)
    self.trainer, self.task, self.seeds = "ours", task, seeds
    self.case = TrainCase(o, "sac", seeds)
    self.steps_per_chunk, self.compile_s = self.case.steps_per_chunk, self.case.compile_s
    self.random_sps = None

  def grad_steps(self) -> int:
    return self.case.grad_steps()

  def call(self) -> float:
    return self.case.call()


def speed_rows(cases: list, timed_steps: int) -> list[dict]:
  """Rounds of one timed chunk of every case in turn (a change in the machine's load hits all of
  them alike), at least 3, until every case has run ``timed_steps`` env steps (summed over its
  seeds); the median chunk gives each case's env steps/s."""
  times = {id(c): [] for c in cases}
  ok = {id(c): True for c in cases}
  done = lambda c: len(times[id(c)]) >= 3 and len(times[id(c)]) * c.steps_per_chunk * c.seeds >= timed_steps
  while not all(done(c) for c in cases):
    for c in cases:
      if done(c):
        continue
      g0 = c.grad_steps()
      times[id(c)].append(c.call())
      ok[id(c)] &= c.grad_steps() - g0 == c.steps_per_chunk * c.seeds
  rows = []
  for c in cases:
    sps = c.seeds * c.steps_per_chunk / statistics.median(times[id(c)])
    rows.append({"trainer": c.trainer, "task": c.task, "seeds": c.seeds, "env_steps_per_s": sps,
                 "ms_per_step": 1e3 * c.seeds / sps, "chunk_steps_per_seed": c.steps_per_chunk,
                 "chunk_s": times[id(c)], "one_grad_step_per_env_step": ok[id(c)],
                 "compile_s": c.compile_s, "random_warmup_env_steps_per_s": c.random_sps})
    _log(f"{c.trainer} {c.task} x {c.seeds}: {sps:,.1f} env steps/s ({rows[-1]['ms_per_step']:.2f} "
         f"ms per loop step), grad steps ok: {ok[id(c)]}")
  return rows


def speed_ratios(rows: list[dict]) -> dict:
  """ours / peer per task: at 1 seed, and at 16 seeds both summed over seeds (aggregate) and per
  seed (our aggregate / 16), against the peer's 1 seed."""
  sps = {(r["trainer"], r["task"], r["seeds"]): r["env_steps_per_s"] for r in rows}
  out = {}
  for peer in PEERS:
    one, many = {}, {}
    for task in sorted({r["task"] for r in rows}):
      base = sps.get((peer, task, 1))
      if base is None:
        continue
      if ("ours", task, 1) in sps:
        one[task] = sps[("ours", task, 1)] / base
      n = max((s for (t, k, s) in sps if t == "ours" and k == task), default=1)
      if n > 1:
        many[task] = {"seeds": n, "aggregate": sps[("ours", task, n)] / base,
                      "per_seed": sps[("ours", task, n)] / n / base}
    out[f"ratio_vs_{peer}_1_seed"] = one
    out[f"ratio_vs_{peer}_16_seeds"] = many
  return out


def machine_info() -> dict:
  import jax

  from benchmarks.bench import cpu_model, versions

  return {"cpu_model": cpu_model(), "cpu_cores": len(os.sched_getaffinity(0)),
          "jax_devices": [str(d) for d in jax.devices()],
          "versions": versions(("jax", "jaxlib", "flax", "optax", "mujoco", "gymnasium", "sbx",
                                "stable_baselines3", "torch")),
          "xla_flags": os.environ.get("XLA_FLAGS", ""), "load_average": os.getloadavg()}


def run_speed(ns) -> int:
  from mqes_jax.atomic_files import atomic_write_text

  out = Path(ns.out)
  out.mkdir(parents=True, exist_ok=True)
  result = {"command": "python -m benchmarks.peers " + " ".join(sys.argv[1:]),
            "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
            "one_thread": ns.one_thread, "sb3_device": ns.sb3_device, "machine": machine_info(),
            "rows": []}

  def save():  # after every row, so a crash keeps what was measured
    result["machine"]["load_average_now"] = os.getloadavg()
    result.update(speed_ratios(result["rows"]))
    atomic_write_text(out / "speed.json", json.dumps(result, indent=1) + "\n")

  for task in ns.tasks:
    _log(f"{task}: building, compiling and warming up every case")
    cases = [OurCase(task, n, max(1, ns.chunk_steps // (100 * n)), ns.one_thread) for n in ns.seeds]
    cases += [PeerCase(peer, task, ns.chunk_steps, ns.untimed_steps, ns.sb3_device)
              for peer in ns.peers]
    result["rows"] += speed_rows(cases, ns.timed_steps)
    save()
    del cases
  _log(f"wrote {out / 'speed.json'}")
  return 0


# -- learning ----------------------------------------------------------------------------------------
LEARNING_COLUMNS = ("trainer", "seed", "env_steps", "eval_return", "wall_s")


def learning_csv(rows: list[dict]) -> str:
  text = io.StringIO()
  writer = csv.DictWriter(text, fieldnames=LEARNING_COLUMNS, lineterminator="\n")
  writer.writeheader()
  writer.writerows(rows)
  return text.getvalue()


def _evaluator(trainer: str, seed: int, path: Path, every: int, episodes: int, task: str):
  """An SB3 callback: every ``every`` env steps, ``episodes`` deterministic episodes on a second
  environment; the curve so far is rewritten to ``path`` after each."""
  from stable_baselines3.common.callbacks import BaseCallback
  from stable_baselines3.common.evaluation import evaluate_policy
  from stable_baselines3.common.monitor import Monitor

  from mqes_jax.atomic_files import atomic_write_text

  class Evaluate(BaseCallback):
    def __init__(self):
      super().__init__()
      self.env = Monitor(make_gym_env(task))
      self.env.reset(seed=1_000_000 + seed)  # its own stream, apart from the training env's
      self.rows: list[dict] = []
      self.t0 = time.perf_counter()

    def _on_step(self) -> bool:
      if self.num_timesteps % every == 0:
        mean, _ = evaluate_policy(self.model, self.env, n_eval_episodes=episodes, deterministic=True)
        self.rows.append({"trainer": trainer, "seed": seed, "env_steps": self.num_timesteps,
                          "eval_return": float(mean), "wall_s": round(time.perf_counter() - self.t0, 2)})
        atomic_write_text(path, learning_csv(self.rows))
      return True

  return Evaluate()


def learn_peer(trainer: str, seed: int, ns, out: Path) -> None:
  """One peer seed's curve into ``out/<trainer>-seed<k>.csv``; skipped where that is complete, or
  is being learned by another process (several ``learn`` processes can share a seed list)."""
  path = out / f"{trainer}-seed{seed}.csv"
  if path.exists() and _last_steps(path) >= ns.steps:
    _log(f"{path} is complete; skipping")
    return
  lock_path = out / f".{path.stem}.lock"
  with open(lock_path, "w") as lock:
    try:
      fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released when this process ends
    except BlockingIOError:
      _log(f"{path} is being learned by another process; skipping")
      return
    try:
      if path.exists() and _last_steps(path) >= ns.steps:  # finished while we looked
        return
      model = make_peer(trainer, make_gym_env(ns.task), seed=seed, steps=ns.steps,
                        warmup=ns.warmup)
      t = time.perf_counter()
      model.learn(total_timesteps=ns.steps,
                  callback=_evaluator(trainer, seed, path, ns.eval_every, ns.eval_episodes, ns.task))
      _log(f"{trainer} seed {seed}: {ns.steps} steps in {time.perf_counter() - t:.0f}s")
    finally:  # a process that opened it meanwhile locks it next, and finds the CSV complete
      lock_path.unlink(missing_ok=True)


def _last_steps(path: Path) -> int:
  with open(path) as f:
    return max((int(r["env_steps"]) for r in csv.DictReader(f)), default=0)


def learn_ours(ns, out: Path) -> None:
  """All seeds as one vmapped program (how ours runs seeds); its run folder goes under --work."""
  from mqes_jax.atomic_files import atomic_write_text
  from mqes_jax.config import TrainConfig
  from mqes_jax.runner import train_run

  epoch_steps = TrainConfig().steps_per_epoch
  if ns.eval_every % epoch_steps:
    raise ValueError(f"--eval-every must be a multiple of our epoch ({epoch_steps} steps), "
                     f"got {ns.eval_every}")
  config = our_config(ns.task, len(ns.seed_ids), ns.steps, ns.warmup, ns.one_thread,
                      seed=ns.seed_ids[0], eval_every=ns.eval_every // epoch_steps,
                      eval_episodes=ns.eval_episodes)
  if ns.seed_ids != list(range(ns.seed_ids[0], ns.seed_ids[0] + len(ns.seed_ids))):
    raise ValueError(f"ours runs consecutive seed ids; got {ns.seed_ids}")
  t = time.perf_counter()
  result = train_run(config, Path(ns.work) / f"ours-{ns.task}", progress=False, log=_log,
                     checkpoint_every_s=300.0)
  wall = round(time.perf_counter() - t, 2)
  for seed in ns.seed_ids:
    rows = [{"trainer": "ours", "seed": seed, "env_steps": r["env_steps"],
             "eval_return": r["eval_return"], "wall_s": wall}
            for r in result.rows if r["seed"] == seed and r["eval_return"] == r["eval_return"]]
    atomic_write_text(out / f"ours-seed{seed}.csv", learning_csv(rows))


def _seed_ids(text: str) -> list[int]:
  if "-" in text:
    lo, hi = (int(x) for x in text.split("-"))
    return list(range(lo, hi + 1))
  return [int(x) for x in text.split(",") if x.strip()]


def run_learn(ns) -> int:
  out = Path(ns.out) / "learning"
  out.mkdir(parents=True, exist_ok=True)
  ns.seed_ids = _seed_ids(ns.seeds)
  if ns.trainer == "ours":
    learn_ours(ns, out)
  else:
    for seed in ns.seed_ids:
      learn_peer(ns.trainer, seed, ns, out)
  return 0


# -- report ------------------------------------------------------------------------------------------
def read_curves(folder: Path) -> dict[str, dict[int, tuple[list[int], list[float]]]]:
  """{trainer: {seed: (env steps, eval returns)}} from ``folder/learning/*.csv``."""
  curves: dict[str, dict[int, tuple[list[int], list[float]]]] = {}
  for path in sorted((folder / "learning").glob("*-seed*.csv")):
    with open(path) as f:
      rows = sorted(csv.DictReader(f), key=lambda r: int(r["env_steps"]))
    if rows:
      steps = [int(r["env_steps"]) for r in rows]
      returns = [float(r["eval_return"]) for r in rows]
      curves.setdefault(rows[0]["trainer"], {})[int(rows[0]["seed"])] = (steps, returns)
  return curves


def complete_curves(curves: dict) -> tuple[dict, dict[str, list[int]]]:
  """The seeds whose curve reaches the longest curve's last step, and the others (runs cut short or
  still running), by trainer."""
  end = max(st[-1] for seeds in curves.values() for st, _ in seeds.values())
  kept = {t: {s: c for s, c in seeds.items() if c[0][-1] == end} for t, seeds in curves.items()}
  cut = {t: sorted(s for s, c in seeds.items() if c[0][-1] != end) for t, seeds in curves.items()}
  return {t: seeds for t, seeds in kept.items() if seeds}, {t: s for t, s in cut.items() if s}


def final_scores(curves: dict, last: int = FINAL_EVALUATIONS) -> dict:
  """Per trainer: each seed's mean of its last ``last`` evaluations, their mean over seeds and its
  95% percentile-bootstrap interval (seeds resampled with replacement)."""
  import numpy as np

  from mqes_jax.report.stats import bootstrap_ci

  out = {}
  for trainer, seeds in curves.items():
    per_seed = {s: float(np.mean(r[-last:])) for s, (_, r) in sorted(seeds.items())}
    point, lo, hi = bootstrap_ci([list(per_seed.values())], statistic=np.mean)
    out[trainer] = {"final_score": point, "ci95": [lo, hi], "per_seed": per_seed,
                    "steps": max(st[-1] for st, _ in seeds.values()),
                    "evaluations_per_seed": min(len(st) for st, _ in seeds.values())}
  return out


def plot_curves(curves: dict, scores: dict, path: Path, task: str) -> None:
  """Mean eval return over seeds with its 95% bootstrap band, one line per trainer."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  import numpy as np

  from mqes_jax.atomic_files import atomic_path
  from mqes_jax.report.stats import bootstrap_ci

  labels = {"ours": "ours (mqes-jax sac)", "sbx": "SBX SAC", "sb3": "Stable-Baselines3 SAC"}
  fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=120)
  for trainer in [t for t in TRAINERS if t in curves]:
    seeds = curves[trainer]
    n = min(len(st) for st, _ in seeds.values())
    steps = np.asarray(next(iter(seeds.values()))[0][:n])
    table = np.asarray([r[:n] for _, r in seeds.values()])
    bands = np.asarray([bootstrap_ci([table[:, j]], statistic=np.mean, reps=1000)[1:] for j in range(n)])
    s = scores[trainer]
    ax.plot(steps, table.mean(axis=0), label=f"{labels[trainer]}: {s['final_score']:.0f} "
            f"[{s['ci95'][0]:.0f}, {s['ci95'][1]:.0f}], {len(seeds)} seed(s)")
    ax.fill_between(steps, bands[:, 0], bands[:, 1], alpha=0.2)
  ax.set_xlabel("env steps")
  ax.set_ylabel("eval return (10 deterministic episodes, 100 steps)")
  ax.set_title(f"SAC on {gym_id(task)}, 100-step episodes: mean over seeds, 95% bootstrap band")
  ax.legend(loc="upper left", fontsize=8)
  ax.grid(alpha=0.3)
  fig.tight_layout()
  with atomic_path(path) as tmp:
    fig.savefig(tmp, format="png")
  plt.close(fig)


def run_report(ns) -> int:
  from mqes_jax.atomic_files import atomic_write_text

  folder = Path(ns.folder)
  curves = read_curves(folder)
  if not curves:
    print(f"peers report: error: no learning curves in {folder / 'learning'}", file=sys.stderr)
    return 2
  speed_path = Path(ns.speed_from or folder) / "speed.json"
  if ns.speed_from and not speed_path.exists():
    print(f"peers report: error: --speed-from {ns.speed_from}: no speed.json there", file=sys.stderr)
    return 2
  speed = json.loads(speed_path.read_text()) if speed_path.exists() else {}
  curves, incomplete = complete_curves(curves)
  scores = final_scores(curves)
  result = {k: speed.get(k) for k in ("ratio_vs_sbx_1_seed", "ratio_vs_sbx_16_seeds",
                                      "ratio_vs_sb3_1_seed", "ratio_vs_sb3_16_seeds")}
  result |= {"speed_from": str(speed_path) if speed else None,
             "speed_rows": speed.get("rows", []), "learning_task": ns.task,
             "final_score": scores, "final_score_rule":
             f"mean over seeds of each seed's mean of its last {FINAL_EVALUATIONS} evaluations; "
             "95% percentile bootstrap over seeds (2000 resamples)",
             "incomplete_seeds_left_out": incomplete,
             "not_matched": NOT_MATCHED}
  atomic_write_text(folder / "peers.json", json.dumps(result, indent=1) + "\n")
  plot_curves(curves, scores, folder / "learning.png", ns.task)
  for trainer, s in scores.items():
    print(f"{trainer}: {s['final_score']:.1f} [{s['ci95'][0]:.1f}, {s['ci95'][1]:.1f}] "
          f"({len(s['per_seed'])} seed(s), {s['steps']} steps)")
  for trainer, seeds in incomplete.items():
    print(f"{trainer}: left out, short of the longest curve: seed(s) {seeds}")
  return 0


# -- command line ------------------------------------------------------------------------------------
def _ints(text: str) -> tuple[int, ...]:
  return tuple(int(x) for x in text.split(",") if x.strip())


def _names(valid: tuple[str, ...]):
  def parse(text: str) -> tuple[str, ...]:
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [n for n in names if n not in valid]
    if bad:
      raise argparse.ArgumentTypeError(f"unknown {', '.join(map(repr, bad))}; valid: {', '.join(valid)}")
    return names
  return parse


def parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog="python -m benchmarks.peers", description=HELP)
  sub = p.add_subparsers(dest="command", required=True)
  speed = sub.add_parser("speed", help="env steps/s of ours, SBX and SB3 (evaluation excluded)")
  speed.add_argument("--tasks", type=_names(SPEED_TASKS), default=SPEED_TASKS)
  speed.add_argument("--seeds", type=_ints, default=(1, 16), help="our vmapped seed counts")
  speed.add_argument("--peers", type=_names(PEERS), default=PEERS)
  speed.add_argument("--timed-steps", type=int, default=3000,
                     help="learning env steps timed per row, at least (after warm-up and compile)")
  speed.add_argument("--chunk-steps", type=int, default=1000,
                     help="env steps per timed chunk, summed over seeds (ours: whole epochs, >= 1)")
  speed.add_argument("--untimed-steps", type=int, default=500,
                     help="a peer's learning steps run untimed first (SBX compiles in them)")
  speed.add_argument("--sb3-device", choices=("cpu", "cuda"), default="cpu",
                     help="PyTorch device of SB3's networks (SBX's and ours: JAX's default device)")
  learn = sub.add_parser("learn", help="learning curves on Hopper-v5")
  learn.add_argument("--trainer", choices=TRAINERS, required=True)
  learn.add_argument("--task", default=LEARNING_TASK, help="gym task (default gym_hopper)")
  learn.add_argument("--seeds", default="0-4", help="seed ids: 0-4 or 0,1,2")
  learn.add_argument("--steps", type=int, default=50_000)
  learn.add_argument("--warmup", type=int, default=None, help="random warm-up steps (Table 1: 10,000)")
  learn.add_argument("--eval-every", type=int, default=1000, help="env steps between evaluations")
  learn.add_argument("--eval-episodes", type=int, default=10)
  learn.add_argument("--work", default="runs/peers", help="our run folder's parent (checkpoints)")
  for s in (speed, learn):
    s.add_argument("--one-thread", action="store_true", help="one thread per library")
    s.add_argument("--out", required=True, help="results folder")
  report = sub.add_parser("report", help="final scores, peers.json and learning.png")
  report.add_argument("folder")
  report.add_argument("--task", default=LEARNING_TASK)
  report.add_argument("--speed-from", default=None, metavar="FOLDER",
                      help="take the speed rows from FOLDER/speed.json (default: the folder's own)")
  return p


def main(argv=None) -> int:
  ns = parser().parse_args(argv)
  if getattr(ns, "one_thread", False):
    limit_threads()
  if ns.command == "speed":
    return run_speed(ns)
  if ns.command == "learn":
    ns.warmup = paper_warmup_steps() if ns.warmup is None else ns.warmup
    if not 0 <= ns.warmup <= ns.steps:
      print(f"peers learn: error: --warmup must be in [0, --steps={ns.steps}], got {ns.warmup}",
            file=sys.stderr)
      return 2
    return run_learn(ns)
  return run_report(ns)


if __name__ == "__main__":
  sys.exit(main())
