"""``mqes-jax bench``: training throughput against Brax's SAC, and its components, in one run.

Run from the repository root: ``mqes-jax bench`` (ant) or ``mqes-jax bench --quick`` (point_mass,
small sizes: a smoke check); ``python -m benchmarks.bench`` takes the same flags. Writes
``bench-<machine>-<date>.json`` (everything) and ``.csv`` (one row per measurement) under
``--out`` and prints a short table.

Method:

- Every program is lowered and compiled explicitly (compile time reported apart), called once
  untimed, then timed over calls that each end in ``block_until_ready``; medians are reported.
- Training: the package's own chunk function (``runner.make_chunk_fn``) under the paper's protocol
  (one environment per seed, one gradient step per environment step, batch 256, 256x256 networks,
  100-step episodes and epochs). Warm-up epochs are timed as "collect only"; after one untimed
  learning chunk, timed rounds run one learning chunk of every algorithm in turn, so a change in
  the machine's load hits all of them alike. The seeds' ``grad_steps`` confirm one gradient step
  per timed environment step; no evaluation falls in the timed window.
- Brax's anchor: ``brax.training.agents.sac.train`` on the same environment object and settings,
  timed by its own per-epoch ``training/sps`` (evaluation excluded); its first epoch holds the
  compile and is dropped.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import functools
import json
import os
import platform
import re
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

HELP = "benchmark training throughput (ours vs Brax's SAC), compile time and components"

ALGOS = ("sac", "dsac", "mqes_g", "mqes_q")
SECTIONS = ("env", "buffer", "actions", "update", "brax", "train")
BRAX_SAC_HIDDEN_SIZES = (256, 256)  # the paper's networks (Table 1)


def _log(msg: str) -> None:
  print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _now() -> float:
  return time.perf_counter()


def _median_time(fn: Callable[[], Any], min_time: float, min_reps: int = 3, max_reps: int = 50) -> float:
  """Median seconds of ``fn()`` (which must block on its result) after one untimed call."""
  fn()
  times: list[float] = []
  while len(times) < min_reps or (sum(times) < min_time and len(times) < max_reps):
    t = _now()
    fn()
    times.append(_now() - t)
  return statistics.median(times)


def _compile(fn, *args, donate=()):
  """``(compiled, seconds)`` of ``jax.jit(fn).lower(*args).compile()``."""
  import jax

  t = _now()
  compiled = jax.jit(fn, donate_argnums=donate).lower(*args).compile()
  return compiled, _now() - t


def _flops(compiled) -> float | None:
  try:
    ca = compiled.cost_analysis()
  except Exception:  # noqa: BLE001 - not every backend implements it
    return None
  if isinstance(ca, (list, tuple)):
    ca = ca[0] if ca else {}
  return float(ca["flops"]) if ca and "flops" in ca else None


def cpu_model() -> str:
  try:
    return next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name"))
  except (OSError, StopIteration):
    return platform.processor() or "unknown"


def versions(modules: tuple[str, ...]) -> dict:
  """Python's version and each module's (None where it does not import)."""
  out = {"python": platform.python_version()}
  for mod in modules:
    try:
      out[mod] = __import__(mod).__version__
    except Exception:  # noqa: BLE001
      out[mod] = None
  return out


def machine() -> dict:
  import jax

  library_versions = versions(("jax", "jaxlib", "brax", "mujoco", "flax", "optax"))
  dev = jax.devices()[0]
  return {"cpu_model": cpu_model(), "cpu_cores": len(os.sched_getaffinity(0)), "platform": dev.platform,
          "device_kind": dev.device_kind, "device_count": jax.device_count(), "versions": library_versions,
          "xla_flags": os.environ.get("XLA_FLAGS", ""),
          "compilation_cache": jax.config.jax_compilation_cache_dir, "load_average": os.getloadavg()}


def machine_name(info: dict) -> str:
  slug = lambda s: re.sub(r"[^a-z0-9]+", "-", s.lower()).strip("-")[:24].strip("-")
  if info["platform"] == "cpu":
    return f"cpu{info['cpu_cores']}-{slug(info['cpu_model'])}"
  return f"{info['platform']}{info['device_count']}-{slug(info['device_kind'])}"


# -- options -----------------------------------------------------------------------------------------
def _ints(text: str) -> tuple[int, ...]:
  return tuple(int(float(x)) for x in text.split(",") if x.strip())


def _names(text: str) -> tuple[str, ...]:
  return tuple(x.strip() for x in text.split(",") if x.strip())


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--quick", action="store_true", help="smoke check with small sizes (point_mass unless --task)")
  parser.add_argument("--gpu", action="store_true", help="require a GPU (seeds then default to 1,4,16,32,64)")
  parser.add_argument("--task", default=None, help="task (default: ant; --quick: point_mass)")
  parser.add_argument("--algos", default=",".join(ALGOS), help="algorithms trained end to end, comma separated")
  parser.add_argument("--seeds", default=None, help="vmapped seed counts (default CPU 1,4,16; GPU 1,4,16,32,64)")
  parser.add_argument("--capacity", type=lambda s: int(float(s)), default=None,
                      help="replay capacity per seed in the training runs (default 1e5)")
  parser.add_argument("--chunk-epochs", type=int, default=1, help="epochs (of 100 steps) per timed chunk")
  parser.add_argument("--repeats", type=int, default=None, help="minimum timed rounds of training (default 3)")
  parser.add_argument("--min-time", type=float, default=None, help="minimum timed seconds per measurement")
  parser.add_argument("--update-algos", default="sac,dsac", help="algorithms whose update is timed alone")
  parser.add_argument("--env-batches", default=None, help="environment batch sizes (default 1,16,256)")
  parser.add_argument("--buffer-capacities", default=None, help="buffer capacities (default 1e3,1e5,1e6)")
  parser.add_argument("--brax-steps-per-epoch", type=int, default=None, help="env steps per Brax epoch (1000)")
  parser.add_argument("--brax-timed-epochs", type=int, default=None, help="Brax epochs timed after its first (3)")
  parser.add_argument("--only", default="", help=f"run only these sections: {','.join(SECTIONS)}")
  parser.add_argument("--skip", default="", help="sections to skip")
  parser.add_argument("--physics-iterations", type=int, default=None,
                      help="MJX solver iterations of the task's model (default: the task's own; changes the physics)")
  parser.add_argument("--physics-ls-iterations", type=int, default=None,
                      help="MJX line-search steps of the task's model (default: the task's own; changes the physics)")
  parser.add_argument("--tag", default="", help="text appended to the output file names")
  parser.add_argument("--out", default="benchmarks/results", help="output folder")


def options(ns, on_gpu: bool) -> argparse.Namespace:
  """The run's settings with every default filled in; refuses bad values before anything compiles."""
  from mqes_jax.config import TrainConfig

  quick = ns.quick
  o = argparse.Namespace(**vars(ns))
  o.task = ns.task or ("point_mass" if quick else "ant")
  o.seeds = _ints(ns.seeds) if ns.seeds else ((1, 2) if quick else
                                              (1, 4, 16, 32, 64) if on_gpu or ns.gpu else (1, 4, 16))
  o.algos, o.update_algos = _names(ns.algos), _names(ns.update_algos)
  for a in o.algos + o.update_algos:
    if a not in ("sac", "dsac", "oac", "doac", "mqes_g", "mqes_q"):
      raise ValueError(f"unknown algorithm {a!r}")
  o.sections = _names(ns.only) if ns.only else tuple(s for s in SECTIONS if s not in _names(ns.skip))
  for s in o.sections:
    if s not in SECTIONS:
      raise ValueError(f"unknown section {s!r}; valid: {', '.join(SECTIONS)}")
  o.capacity = ns.capacity or (10_000 if quick else 100_000)
  o.warmup_epochs = 3  # 300 transitions > batch 256 before updates start
  o.repeats = ns.repeats or (2 if quick else 3)
  o.min_time = ns.min_time if ns.min_time is not None else (0.3 if quick else 3.0)
  o.env_batches = _ints(ns.env_batches) if ns.env_batches else ((1, 16) if quick else (1, 16, 256))
  o.buffer_capacities = (_ints(ns.buffer_capacities) if ns.buffer_capacities
                         else (1_000, 10_000) if quick else (1_000, 100_000, 1_000_000))
  o.brax_steps_per_epoch = ns.brax_steps_per_epoch or (200 if quick else 1000)
  o.brax_timed_epochs = ns.brax_timed_epochs or (1 if quick else 3)
  TrainConfig(task=o.task, physics_iterations=o.physics_iterations,
              physics_ls_iterations=o.physics_ls_iterations).validate()
  return o


def _config(o, algo: str, seeds: int = 1, capacity: int | None = None):
  from mqes_jax.config import TrainConfig

  # steps only sizes num_epochs (unused by a chunk); eval_every lies beyond every timed epoch.
  return TrainConfig(
      task=o.task, algo=algo, seeds=seeds, steps=100_000_000, steps_per_epoch=100, episode_length=100,
      warmup_steps=100 * o.warmup_epochs, batch_size=256, hidden_sizes=(256, 256),
      buffer_capacity=capacity or o.capacity, eval_every=1_000_000_000, epochs_per_chunk=o.chunk_epochs,
      physics_iterations=o.physics_iterations, physics_ls_iterations=o.physics_ls_iterations,
      physics_threads=getattr(o, "physics_threads", None)).validate()


def _full_buffer(buffer, key):
  """The same buffer with every row filled with random numbers and marked full."""
  import jax
  import jax.numpy as jnp

  leaves, tree = jax.tree.flatten(buffer.data)
  keys = jax.random.split(key, len(leaves))
  data = jax.tree.unflatten(tree, [jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)])
  return buffer.replace(data=data, size=jnp.asarray(buffer.capacity, jnp.int32),
                        insert_index=jnp.zeros((), jnp.int32))


# -- components --------------------------------------------------------------------------------------
def bench_env(o, task) -> list[dict]:
  """The task's step with time limit and auto-reset, in a jitted scan of random actions; the call's
  reset states are drawn in one batched call first, as the training loop draws an epoch's."""
  return [_env_row(o, task, batch) for batch in o.env_batches]


def _env_row(o, task, batch: int) -> dict:
  import jax

  steps = 100 if batch <= 16 else 20

  def roll(states, key):
    k_resets, k_steps = jax.random.split(key)
    resets = jax.vmap(jax.vmap(task.reset))(jax.random.split(k_resets, (steps, batch)))

    def body(s, xs):
      k, fresh = xs
      action = jax.random.uniform(k, (batch, task.action_size), minval=-1.0, maxval=1.0)
      s, transition, _ = jax.vmap(task.step_to)(s, action, fresh)
      return s, transition.reward.sum()
    return jax.lax.scan(body, states, (jax.random.split(k_steps, steps), resets))

  states = jax.jit(jax.vmap(task.reset))(jax.random.split(jax.random.key(0), batch))
  compiled, compile_s = _compile(roll, states, jax.random.key(1), donate=(0,))
  box = {"s": states, "i": 0}

  def call():
    box["i"] += 1
    box["s"], r = compiled(box["s"], jax.random.key(box["i"]))
    jax.block_until_ready(r)

  ms = _median_time(call, o.min_time / 2) / steps * 1e3
  _log(f"env step batch {batch}: {ms:.3f} ms per batched step, {batch / ms * 1e3:,.0f} env steps/s "
       f"(compile {compile_s:.1f}s)")
  return {"batch": batch, "ms_per_batched_step": ms, "env_steps_per_s": batch / ms * 1e3,
          "compile_s": compile_s}


def bench_buffer(o, transition_spec) -> list[dict]:
  """Insert (buffer donated: in place) and sample a batch of 256 at full capacity, in a scan."""
  return [_buffer_row(o, transition_spec, cap) for cap in o.buffer_capacities]


def _buffer_row(o, transition_spec, cap: int, inner: int = 100) -> dict:
  import jax
  import jax.numpy as jnp

  from mqes_jax import replay_buffer

  item = jax.tree.map(lambda s: jnp.ones(s.shape, s.dtype), transition_spec)
  box = {"b": _full_buffer(replay_buffer.init(transition_spec, cap), jax.random.key(0))}

  def inserts(b, x):
    return jax.lax.scan(lambda b, _: (replay_buffer.add(b, x), None), b, None, inner)[0]

  def samples(b, keys):
    def body(acc, k):
      batch = replay_buffer.sample(b, k, 256)
      return acc + batch.reward.sum() + batch.obs.sum(), None
    return jax.lax.scan(body, jnp.zeros(()), keys)[0]

  ins, _ = _compile(inserts, box["b"], item, donate=(0,))
  keys = jax.random.split(jax.random.key(1), inner)
  smp, _ = _compile(samples, box["b"], keys)

  def call_insert():
    box["b"] = ins(box["b"], item)
    jax.block_until_ready(box["b"])

  insert_us = _median_time(call_insert, o.min_time / 6) / inner * 1e6
  sample_us = _median_time(lambda: jax.block_until_ready(smp(box["b"], keys)), o.min_time / 6) / inner * 1e6
  _log(f"buffer {cap:,}: insert {insert_us:.2f} us, sample of 256 {sample_us:.2f} us (in a scan)")
  return {"capacity": cap, "insert_us": insert_us, "sample_256_us": sample_us,
          "mib": cap * replay_buffer.bytes_per_item(transition_spec) / 2**20}


def bench_actions(o) -> list[dict]:
  """``mqes_action`` against ``policy_action`` at batch 1, as single jitted calls and in a scan."""
  import jax

  from mqes_jax.acting import acting_params_from_state, mqes_action, policy_action
  from mqes_jax.train import make_trainer

  params = {}
  for algo in ("mqes_g", "mqes_q"):
    cfg = _config(o, algo, capacity=1000)
    trainer = make_trainer(cfg)
    state = jax.jit(trainer.init)(jax.random.key(0))
    params[algo] = acting_params_from_state(cfg, trainer.task.obs_size, trainer.task.action_size,
                                            state.actor_params, state.critic_params)
    obs = jax.jit(trainer.task.reset)(jax.random.key(1)).obs
  keys = jax.random.split(jax.random.key(2), 200)
  rows = [_action_row(o, "policy_action", policy_action, params["mqes_g"], obs, keys),
          _action_row(o, "mqes_action (mqes_g)", mqes_action, params["mqes_g"], obs, keys),
          _action_row(o, "mqes_action (mqes_q)", mqes_action, params["mqes_q"], obs, keys)]
  for r in rows:
    r["in_scan_vs_policy"] = r["in_scan_us"] / rows[0]["in_scan_us"]
  return rows


def _action_row(o, name: str, fn, p, obs, keys) -> dict:
  import jax
  import jax.numpy as jnp

  one, _ = _compile(fn, p, obs, keys[0])

  def many(p, obs, keys):
    return jax.lax.scan(lambda acc, k: (acc + fn(p, obs, k).sum(), None), jnp.zeros(()), keys)[0]

  scan, _ = _compile(many, p, obs, keys)
  n = len(keys)
  call_us = _median_time(lambda: [jax.block_until_ready(one(p, obs, k)) for k in keys], o.min_time / 6) / n * 1e6
  scan_us = _median_time(lambda: jax.block_until_ready(scan(p, obs, keys)), o.min_time / 6) / n * 1e6
  _log(f"{name}: {call_us:.1f} us per jitted call, {scan_us:.1f} us in a scan")
  return {"action": name, "call_us": call_us, "in_scan_us": scan_us}


def bench_update(o) -> list[dict]:
  """The package's own update (``Trainer.update``, the loop's function) alone, one seed, batch 256."""
  return [_update_row(o, algo) for algo in o.update_algos]


def _update_row(o, algo: str, inner: int = 20) -> dict:
  import jax

  from mqes_jax import replay_buffer
  from mqes_jax.train import make_trainer

  cfg = _config(o, algo, capacity=1000)
  trainer = make_trainer(cfg)
  state = jax.jit(trainer.init)(jax.random.key(0))
  state = state.replace(buffer=_full_buffer(state.buffer, jax.random.key(1)))
  batch = jax.jit(functools.partial(replay_buffer.sample, batch_size=cfg.batch_size))(
      state.buffer, jax.random.key(2))
  compiled, compile_s = _compile(trainer.update, state, batch, jax.random.key(3), donate=(0,))
  keys = jax.random.split(jax.random.key(4), inner)
  box = {"s": state}

  def call():
    for k in keys:
      box["s"], m = compiled(box["s"], batch, k)
    jax.block_until_ready((box["s"], m))

  ms = _median_time(call, o.min_time) / inner * 1e3
  flops = _flops(compiled)
  _log(f"update {algo}: {ms:.2f} ms, {(flops or float('nan')) / 1e6:.0f} MFLOP (compile {compile_s:.1f}s)")
  return {"algo": algo, "ms": ms, "xla_flops": flops, "compile_s": compile_s,
          "gflops_per_s": flops / ms / 1e6 if flops else None}


# -- end to end ------------------------------------------------------------------------------------
class TrainCase:
  """One (algo, seeds) program: compiled, its warm-up epochs run (timed as collect only), one
  learning chunk run untimed; ``call()`` then runs and times one more learning chunk."""

  def __init__(self, o, algo: str, seeds: int):
    import jax
    import jax.numpy as jnp

    from mqes_jax.runner import make_chunk_fn, seed_keys
    from mqes_jax.train import make_trainer

    self.algo, self.seeds, self.ce = algo, seeds, o.chunk_epochs
    self.steps_per_chunk = 100 * o.chunk_epochs
    cfg = _config(o, algo, seeds)
    trainer = make_trainer(cfg)
    self.states = jax.jit(jax.vmap(trainer.init))(seed_keys(cfg))
    chunk = make_chunk_fn(trainer, self.ce)
    t = _now()
    self.compiled = chunk.lower(self.states, jnp.int32(0)).compile()
    self.compile_s = _now() - t
    self.epoch = 0
    self.call()  # warm call
    collect = []
    while self.epoch + self.ce <= o.warmup_epochs:
      collect.append(self.call())
    self.epoch = max(self.epoch, o.warmup_epochs)
    self.call()  # first learning chunk, untimed
    self.collect_ms = statistics.median(collect) / self.steps_per_chunk * 1e3 if collect else None

  def grad_steps(self) -> int:
    return int(self.states.grad_steps.sum())

  def call(self) -> float:
    import jax
    import jax.numpy as jnp

    t = _now()
    self.states, m = self.compiled(self.states, jnp.int32(self.epoch))
    jax.block_until_ready((self.states, m))
    self.epoch += self.ce
    return _now() - t


def bench_train(o, brax_sps: float | None) -> list[dict]:
  import jax

  rows = []
  for seeds in o.seeds:
    cases = {}
    for algo in o.algos:
      _log(f"train {algo} x {seeds} seed(s): compiling and warming up")
      cases[algo] = TrainCase(o, algo, seeds)
    times: dict[str, list[float]] = {a: [] for a in cases}
    ok = {a: True for a in cases}
    while len(times[o.algos[0]]) < o.repeats or min(sum(t) for t in times.values()) < o.min_time:
      for algo, case in cases.items():
        g0 = case.grad_steps()
        times[algo].append(case.call())
        ok[algo] &= case.grad_steps() - g0 == case.steps_per_chunk * seeds
      if len(times[o.algos[0]]) >= 20:
        break
    for algo, case in cases.items():
      chunk_s = statistics.median(times[algo])
      sps = seeds * case.steps_per_chunk / chunk_s
      rows.append({"algo": algo, "seeds": seeds, "compile_s": case.compile_s, "env_steps_per_s": sps,
                   "ms_per_step": chunk_s / case.steps_per_chunk * 1e3, "collect_only_ms_per_step": case.collect_ms,
                   "rounds": len(times[algo]), "one_grad_step_per_env_step": ok[algo],
                   "vs_brax": sps / brax_sps if brax_sps else None})
      _log(f"train {algo} x {seeds}: {sps:,.1f} env steps/s ({rows[-1]['ms_per_step']:.2f} ms per step), "
           f"compile {case.compile_s:.1f}s, grad steps ok: {ok[algo]}")
    dsac = next((r for r in rows if r["algo"] == "dsac" and r["seeds"] == seeds), None)
    for r in rows:
      if dsac and r["seeds"] == seeds and r["algo"].startswith("mqes"):
        r["time_vs_dsac"] = r["ms_per_step"] / dsac["ms_per_step"]
    cases.clear()
    jax.clear_caches()
  return rows


def install_brax_shim() -> bool:
  """Brax 0.14.2's trainers call ``jax.device_put_replicated``, which JAX removed: supply it as its
  successors do (n stacked copies, split over the devices along the new axis, so Brax's
  ``_unpmap`` works unchanged). Returns whether it was added."""
  import jax
  import jax.numpy as jnp
  import numpy as np

  if hasattr(jax, "device_put_replicated"):
    return False

  def device_put_replicated(tree, devices):
    devices = list(devices)
    sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("i",)),
                                          jax.sharding.PartitionSpec("i"))
    return jax.device_put(jax.tree.map(lambda x: jnp.stack([jnp.asarray(x)] * len(devices)), tree), sharding)

  jax.device_put_replicated = device_put_replicated
  return True


def brax_sac_settings(num_timesteps: int, num_evals: int, min_replay_size: int, max_replay_size: int,
                      seed: int = 0) -> dict:
  """``brax.training.agents.sac.train``'s keywords for the paper's protocol (Table 1): one environment,
  100-step episodes, batch 256, learning rate 3e-4, discount 0.99, tau 0.005, one gradient step per
  environment step, deterministic evaluation of 10 episodes."""
  return {
      "num_timesteps": num_timesteps, "episode_length": 100, "action_repeat": 1, "num_envs": 1,
      "num_eval_envs": 10, "learning_rate": 3e-4, "discounting": 0.99, "seed": seed, "batch_size": 256,
      "num_evals": num_evals, "normalize_observations": False, "reward_scaling": 1.0, "tau": 0.005,
      "min_replay_size": min_replay_size, "max_replay_size": max_replay_size, "grad_updates_per_step": 1,
      "deterministic_eval": True}


def bench_brax(o, task) -> dict:
  """Brax's SAC on the same environment object and settings; evaluation excluded."""
  import warnings

  install_brax_shim()
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from brax.envs.base import Wrapper
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac_train

  class KeepMetrics(Wrapper):
    """Keeps metric keys an outer wrapper added at reset when a step returns a fresh metrics dict
    (point_mass does; Brax's own environments do not)."""

    def step(self, state, action):
      nstate = self.env.step(state, action)
      return nstate.replace(metrics={**state.metrics, **nstate.metrics})

  prefill = 100 * o.warmup_epochs
  epochs = 1 + o.brax_timed_epochs
  steps = prefill + epochs * o.brax_steps_per_epoch
  settings = brax_sac_settings(steps, num_evals=epochs + 1, min_replay_size=prefill,
                               max_replay_size=min(o.capacity, steps))
  sps: list[float] = []

  def progress(step, metrics):
    if "training/sps" in metrics:
      sps.append(float(metrics["training/sps"]))
      _log(f"brax sac: step {step}, {sps[-1]:.1f} env steps/s")

  t = _now()
  sac_train.train(environment=KeepMetrics(task.env), progress_fn=progress,
                  network_factory=functools.partial(sac_networks.make_sac_networks,
                                                    hidden_layer_sizes=BRAX_SAC_HIDDEN_SIZES), **settings)
  steady = statistics.median(sps[1:]) if len(sps) > 1 else None
  return {"env_steps_per_s": steady, "epoch_sps": sps, "wall_s": _now() - t,
          "settings": {**settings, "hidden_layer_sizes": list(BRAX_SAC_HIDDEN_SIZES)}}


# -- output ----------------------------------------------------------------------------------------
def csv_rows(results: dict) -> list[dict]:
  """One row per measurement: its section, then that section's fields."""
  rows = [{"section": name, **r} for name in SECTIONS if name != "brax" for r in results.get(name, [])]
  if results.get("brax", {}).get("env_steps_per_s"):
    rows.append({"section": "brax", "algo": "brax sac", "seeds": 1,
                 "env_steps_per_s": results["brax"]["env_steps_per_s"]})
  return rows


def markdown(results: dict) -> str:
  lines = [f"{results['command']} ({results['machine_name']}, {results['date']})", "",
           "| algo | seeds | env steps/s | ms per step | vs Brax SAC | time vs dsac |", "| --- | --- | --- | --- | --- | --- |"]
  brax = results.get("brax", {}).get("env_steps_per_s")
  if brax:
    lines.append(f"| brax sac | 1 | {brax:,.1f} | {1e3 / brax:.2f} | 1.00 | |")
  fmt = lambda x: "" if x is None else f"{x:.2f}"
  for r in results.get("train", []):
    lines.append(f"| {r['algo']} | {r['seeds']} | {r['env_steps_per_s']:,.1f} | {r['ms_per_step']:.2f} | "
                 f"{fmt(r.get('vs_brax'))} | {fmt(r.get('time_vs_dsac'))} |")
  return "\n".join(lines)


def run(ns) -> int:
  import jax

  platform_name = jax.devices()[0].platform
  if ns.gpu and platform_name != "gpu":
    print(f"mqes-jax bench: error: --gpu given but jax's device is {jax.devices()[0]}", file=sys.stderr)
    return 2
  try:
    o = options(ns, platform_name == "gpu")
  except ValueError as e:
    print(f"mqes-jax bench: error: {e}", file=sys.stderr)
    return 2
  from mqes_jax.envs import make_task
  from mqes_jax.train import make_trainer

  info = machine()
  date = _dt.datetime.now().astimezone()
  out_dir = Path(o.out)
  out_dir.mkdir(parents=True, exist_ok=True)
  stem = out_dir / (f"bench-{machine_name(info)}-{date:%Y%m%d-%H%M}" + ("-quick" if o.quick else "")
                    + (f"-{re.sub(r'[^a-z0-9]+', '-', o.tag.lower())}" if o.tag else ""))
  argv = sys.argv[2:] if len(sys.argv) > 1 and sys.argv[1] == "bench" else sys.argv[1:]
  results: dict[str, Any] = {"command": "mqes-jax bench " + " ".join(argv), "machine_name": machine_name(info),
                             "date": date.isoformat(timespec="seconds"), "machine": info,
                             "options": {k: v for k, v in vars(o).items() if k not in ("sections", "plugin")},
                             "sections": list(o.sections)}
  task = make_task(o.task, 100, o.physics_iterations, o.physics_ls_iterations)

  def save():  # after every section, so a crash keeps what was measured
    stem.with_suffix(".json").write_text(json.dumps(results, indent=1, default=str) + "\n")
    rows = csv_rows(results)
    with open(stem.with_suffix(".csv"), "w", newline="") as f:
      writer = csv.DictWriter(f, list(dict.fromkeys(k for r in rows for k in r)))
      writer.writeheader()
      writer.writerows(rows)

  _log(f"{results['machine_name']}: task {o.task}, algos {o.algos}, seeds {o.seeds}, sections {o.sections}")
  steps = {
      "env": lambda: bench_env(o, task),
      "buffer": lambda: bench_buffer(o, make_trainer(_config(o, "sac", capacity=1000)).transition_spec),
      "actions": lambda: bench_actions(o),
      "update": lambda: bench_update(o),
      "brax": lambda: bench_brax(o, task),
      "train": lambda: bench_train(o, results.get("brax", {}).get("env_steps_per_s")),
  }
  for name in SECTIONS:
    if name in o.sections:
      _log(f"section {name}")
      results[name] = steps[name]()
      save()
  print(markdown(results))
  _log(f"wrote {stem}.json and {stem}.csv")
  return 0


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m benchmarks.bench", description=HELP)
  add_arguments(parser)
  return run(parser.parse_args(argv))


if __name__ == "__main__":
  sys.exit(main())
