"""``mqes-jax bench``: training throughput, its components and Brax's SAC anchor, in one run.

Run from the repository root: ``mqes-jax bench`` (full; 10-25 min on a 2-core CPU) or
``mqes-jax bench --quick`` (smoke check, ~2 min); ``python -m benchmarks.bench`` takes the same
flags. Writes ``bench-<machine>-<date>.json`` and ``.md`` under ``--out`` and prints the tables.

Method (also written into every output):

- Compile time is reported apart from steady-state time: each program is lowered and compiled
  explicitly (``jit(...).lower(...).compile()``), then called once untimed (the warm call), then
  timed over several calls, each ending in ``block_until_ready``; the median is reported.
- End to end: the package's own chunk function (``runner.make_chunk_fn``) on the package's
  ``Trainer`` under the paper protocol (one environment per seed, one gradient step per
  environment step, batch 256, 256x256 networks, 100-step episodes and epochs). A chunk is
  ``--chunk-epochs`` epochs. The first ``warm-up`` epochs (no updates) are timed separately as
  "collect only"; then one untimed learning chunk, then timed rounds that run one learning chunk of
  every algorithm in turn (interleaved, so load changes hit all alike); the seeds' ``grad_steps``
  counters confirm that every timed step made one gradient step. ``eval_every`` is set beyond the
  timed window, so no evaluation falls in it; evaluation is timed on its own.
- Contention (a shared machine): every timed window records the CPU cores used by this process and
  by all others; the benchmark waits for quiet before timing and measures contended windows again
  (see ``CONTENTION``).
- Brax's anchor: ``brax.training.agents.sac.train`` on the same environment object, same
  settings, timed by its own per-epoch ``training/sps`` (measured around its pmapped training
  epoch with ``block_until_ready``, evaluation excluded), which reaches us through
  ``progress_fn``; its first training epoch holds its compile and is dropped. The interval
  between ``progress_fn`` calls minus Brax's own evaluation time is recorded as a cross-check.
- Update alone: the package's own ``update`` (``Trainer.update``, the function the loop steps with),
  jitted with its state donated; FLOPs from XLA's cost analysis of that compiled program.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import functools
import gc
import json
import math
import os
import platform
import re
import statistics
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

HELP = "benchmark training throughput (ours vs Brax's SAC), compile time, components and roofline"

ALL_ALGOS = ("sac", "dsac", "mqes_g", "mqes_q")
CPU_SEEDS = (1, 4, 16)
GPU_SEEDS = (1, 4, 16, 32, 64)

# Targets set for this benchmark (issue 6), checked in the summary.
TARGETS = {
    "brax_sac_env_steps_per_s_cpu2": 118.0,
    "sac_update_ms_cpu2": 5.0,
    "sac_update_gflops_cpu2": 120.0,
    "matmul_256_gflops_cpu2": 180.0,
    "single_seed_vs_brax_min": 1.5,
    "mqes_vs_dsac_time_max": 1.15,
    "update_matmul_fraction_min": 0.60,
    "gpu_seeds_vs_brax_min": 20.0,  # on a GPU: sac with this many vmapped seeds, aggregate, vs Brax's single run
    "gpu_seeds": 32,
}


# -- small helpers ---------------------------------------------------------------------------------
def _log(msg: str) -> None:
  sys.stderr.write(f"[bench {time.strftime('%H:%M:%S')} load {os.getloadavg()[0]:.2f}] {msg}\n")
  sys.stderr.flush()


def _loadavg() -> list[float]:
  return [round(x, 2) for x in os.getloadavg()]


def _now() -> float:
  return time.perf_counter()


class CpuMeter:
  """CPU cores busy in this process and in all others over an interval (from /proc/stat and os.times):
  the benchmark's own use and the contention from other work on the machine while it was measured."""

  def __init__(self):
    self.start = self._snap()

  @staticmethod
  def _snap():
    busy = None
    try:
      with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:9]]
      busy = (v[0] + v[1] + v[2] + v[5] + v[6] + v[7]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
      pass
    t = os.times()
    return _now(), busy, t.user + t.system

  def read(self) -> dict:
    (w0, b0, o0), (w1, b1, o1) = self.start, self._snap()
    wall = max(w1 - w0, 1e-9)
    own = (o1 - o0) / wall
    # /proc/stat counts in clock ticks (10 ms): windows shorter than 0.25 s give no usable figure
    others = None if b0 is None or b1 is None or wall < 0.25 else max(0.0, (b1 - b0) / wall - own)
    return {"own_cpu_cores": round(own, 2), "other_processes_cpu_cores": None if others is None else round(others, 2),
            "load_average": _loadavg()}


# Contention handling (the machine may be shared): before each timed window the benchmark waits up to
# wait_s for other processes to use at most `cores` CPU cores; a window during which they used more is
# measured again up to `retries` times; the least contended attempt is kept and every attempt is
# recorded. Set from the command line (--contention-*).
CONTENTION = {"cores": 0.3, "retries": 2, "wait_s": 60.0}


class Times(list):
  """Timed seconds, with the CPU meter of the window that produced them (and of earlier attempts)."""
  cpu: dict | None = None
  attempts: list | None = None


def _contended(cpu: dict | None) -> bool:
  others = (cpu or {}).get("other_processes_cpu_cores")
  return others is not None and others > CONTENTION["cores"]


def _wait_quiet(what: str, max_s: float | None = None) -> bool:
  """Waits (up to ``max_s``, default CONTENTION['wait_s']) until other processes keep at most
  CONTENTION['cores'] cores busy over a 1-second probe; returns whether the machine was quiet."""
  max_s = CONTENTION["wait_s"] if max_s is None else max_s
  t0, said = _now(), False
  while True:
    meter = CpuMeter()
    time.sleep(1.0)
    cpu = meter.read()
    if not _contended(cpu):
      return True
    if _now() - t0 >= max_s:
      _log(f"{what}: machine still busy (other processes {cpu['other_processes_cpu_cores']} cores) after "
           f"{max_s:.0f}s; measuring anyway")
      return False
    if not said:
      _log(f"{what}: other processes use {cpu['other_processes_cpu_cores']} cores; waiting up to {max_s:.0f}s")
      said = True


def _retry_contended(measure: Callable[[], tuple[Any, dict]], what: str):
  """Runs ``measure() -> (result, cpu)`` once the machine is quiet (see _wait_quiet), again while
  contended (see CONTENTION); returns the least contended (result, cpu, attempts) where attempts lists
  every attempt's cpu."""
  tries = []
  for attempt in range(1 + CONTENTION["retries"]):
    _wait_quiet(what)
    result, cpu = measure()
    tries.append((result, cpu))
    if not _contended(cpu):
      break
    _log(f"{what}: other processes used {cpu['other_processes_cpu_cores']} cores while timing"
         + ("; measuring again" if attempt < CONTENTION["retries"] else ""))
  best = min(tries, key=lambda rc: rc[1].get("other_processes_cpu_cores") or 0.0)
  return best[0], best[1], [c for _, c in tries]


def _time_calls(fn: Callable[[], Any], min_time: float, min_reps: int, max_reps: int, warm: int = 1,
                what: str = "measurement") -> Times:
  """Wall seconds of repeated ``fn()`` calls (``fn`` must block on its result), after ``warm`` untimed ones
  (the first calls after a compile run measurably slower: allocation, page faults, thread-pool start)."""
  for _ in range(warm):
    fn()

  def measure():
    times = []
    meter = CpuMeter()
    while len(times) < min_reps or (sum(times) < min_time and len(times) < max_reps):
      t = _now()
      fn()
      times.append(_now() - t)
    return times, meter.read()

  times, cpu, attempts = _retry_contended(measure, what)
  out = Times(times)
  out.cpu, out.attempts = cpu, attempts
  return out


def _stats(times: list[float]) -> dict:
  st = {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "reps": len(times)}
  if getattr(times, "cpu", None) is not None:
    st["cpu"] = times.cpu
    if len(times.attempts or []) > 1:
      st["contended_attempts"] = times.attempts
  return st


def _flops_of(compiled) -> tuple[float | None, float | None]:
  try:
    ca = compiled.cost_analysis()
  except Exception:  # noqa: BLE001 - not every backend implements it
    return None, None
  if isinstance(ca, (list, tuple)):
    ca = ca[0] if ca else {}
  if not ca:
    return None, None
  return (float(ca["flops"]) if "flops" in ca else None,
          float(ca["bytes accessed"]) if "bytes accessed" in ca else None)


def _jsonable(x):
  if isinstance(x, dict):
    return {str(k): _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  if isinstance(x, float):
    return None if not math.isfinite(x) else x
  if hasattr(x, "item") and getattr(x, "shape", None) == ():
    return _jsonable(x.item())
  return x


def _fmt(x, digits=1, unit=""):
  if x is None or (isinstance(x, float) and not math.isfinite(x)):
    return "-"
  if isinstance(x, float):
    if abs(x) >= 100:
      return f"{x:,.0f}{unit}"
    return f"{x:,.{digits}f}{unit}"
  return f"{x}{unit}"


def _slug(text: str) -> str:
  return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


# -- machine ---------------------------------------------------------------------------------------
def machine_info() -> dict:
  import jax

  cpu_model = platform.processor() or "unknown"
  try:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
      if line.startswith("model name"):
        cpu_model = line.split(":", 1)[1].strip()
        break
  except OSError:
    pass
  mem_gib = None
  try:
    for line in Path("/proc/meminfo").read_text().splitlines():
      if line.startswith("MemTotal"):
        mem_gib = round(int(line.split()[1]) / 2**20, 1)
  except OSError:
    pass
  versions = {"python": platform.python_version(), "jax": jax.__version__}
  for mod in ("jaxlib", "brax", "mujoco", "flax", "optax"):
    try:
      versions[mod] = __import__(mod).__version__
    except Exception:  # noqa: BLE001
      versions[mod] = None
  try:
    from importlib.metadata import version

    versions["mujoco-mjx"] = version("mujoco-mjx")
  except Exception:  # noqa: BLE001
    versions["mujoco-mjx"] = None
  dev = jax.devices()[0]
  try:
    affinity = len(os.sched_getaffinity(0))
  except AttributeError:
    affinity = os.cpu_count()
  return {
      "cpu_model": cpu_model,
      "cpu_cores": os.cpu_count(),
      "cpu_cores_usable": affinity,
      "memory_gib": mem_gib,
      "hostname": platform.node(),
      "platform": dev.platform,
      "device_kind": dev.device_kind,
      "device_count": jax.device_count(),
      "versions": versions,
      "xla_flags": os.environ.get("XLA_FLAGS", ""),
      "persistent_compilation_cache": jax.config.jax_compilation_cache_dir,
      "load_average_at_start": _loadavg(),
  }


def machine_name(info: dict) -> str:
  if info["platform"] == "cpu":
    return f"cpu{info['cpu_cores_usable']}-{_slug(info['cpu_model'])[:24].strip('-')}"
  return f"{info['platform']}{info['device_count']}-{_slug(info['device_kind'])[:24].strip('-')}"


# -- options ---------------------------------------------------------------------------------------
@dataclasses.dataclass
class Options:
  task: str
  algos: tuple[str, ...]
  seeds: tuple[int, ...]
  capacity: int
  warmup_epochs: int
  chunk_epochs: int
  repeats: int
  min_time: float
  max_reps: int
  update_algos: tuple[str, ...]
  env_batches: tuple[int, ...]
  buffer_capacities: tuple[int, ...]
  brax_steps_per_epoch: int
  brax_timed_epochs: int
  eval_seeds: tuple[int, ...]
  sections: tuple[str, ...]
  quick: bool
  out: str
  physics_iterations: int | None = None
  physics_ls_iterations: int | None = None

  @property
  def micro_reps(self) -> int:
    """Minimum timed calls of a component measurement (cheap, so more than the end-to-end repeats)."""
    return max(5, self.repeats)


SECTIONS = ("matmul", "env", "buffer", "actions", "update", "eval", "brax", "train")


def _ints(text: str) -> tuple[int, ...]:
  return tuple(int(float(x)) for x in text.split(",") if x.strip())


def _names(text: str) -> tuple[str, ...]:
  return tuple(x.strip() for x in text.split(",") if x.strip())


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--quick", action="store_true",
                      help="smoke check with tiny sizes (point_mass unless --task; ~2 min on 2 CPU cores)")
  parser.add_argument("--gpu", action="store_true",
                      help="require a GPU and use the GPU variant's defaults (seeds 1,4,16,32,64); "
                           "on a GPU these defaults apply anyway")
  parser.add_argument("--task", default=None, help="task (default: ant; --quick: point_mass)")
  parser.add_argument("--algos", default=",".join(ALL_ALGOS), help="algorithms, comma separated")
  parser.add_argument("--seeds", default=None,
                      help="vmapped seed counts, comma separated (default CPU 1,4,16; GPU 1,4,16,32,64)")
  parser.add_argument("--capacity", type=lambda s: int(float(s)), default=None,
                      help="replay capacity per seed in the end-to-end runs (default 1e5; insert and sample "
                           "cost do not depend on it, see the buffer section)")
  parser.add_argument("--chunk-epochs", type=int, default=1, help="epochs (of 100 steps) per timed chunk")
  parser.add_argument("--repeats", type=int, default=None, help="minimum timed calls per measurement")
  parser.add_argument("--min-time", type=float, default=None, help="minimum timed seconds per measurement")
  parser.add_argument("--update-algos", default="sac,dsac", help="algorithms whose update is timed alone")
  parser.add_argument("--env-batches", default=None, help="environment batch sizes (default 1,16,256)")
  parser.add_argument("--buffer-capacities", default=None, help="buffer capacities (default 1e3,1e5,1e6)")
  parser.add_argument("--brax-steps-per-epoch", type=int, default=None,
                      help="env steps per Brax training epoch (default 1000; --quick 200)")
  parser.add_argument("--brax-timed-epochs", type=int, default=None,
                      help="Brax training epochs timed after its first (compiling) one (default 3; --quick 1)")
  parser.add_argument("--skip", default="", help=f"sections to skip, comma separated: {','.join(SECTIONS)}")
  parser.add_argument("--only", default="", help="run only these sections, comma separated")
  parser.add_argument("--max-load", type=float, default=None,
                      help="before starting, wait (up to 10 min) until the 1-minute load average is below this")
  parser.add_argument("--contention-cores", type=float, default=CONTENTION["cores"],
                      help="a timed window during which other processes kept more CPU cores than this busy is "
                           "measured again")
  parser.add_argument("--contention-retries", type=int, default=CONTENTION["retries"],
                      help="how many times a contended window is measured again (the least contended is kept)")
  parser.add_argument("--contention-wait", type=float, default=CONTENTION["wait_s"],
                      help="before each timed window, wait up to this many seconds for other processes to go quiet")
  parser.add_argument("--physics-iterations", type=int, default=None,
                      help="MJX solver iterations of the task's model (default: the task's own; changes the physics)")
  parser.add_argument("--physics-ls-iterations", type=int, default=None,
                      help="MJX line-search steps of the task's model (default: the task's own; changes the physics)")
  parser.add_argument("--tag", default="", help="text appended to the output file names")
  parser.add_argument("--out", default="benchmarks/results", help="output folder for the JSON and markdown")


def options_from_args(ns, platform_name: str) -> Options:
  quick = ns.quick
  on_gpu = platform_name == "gpu"
  task = ns.task or ("point_mass" if quick else "ant")
  if ns.seeds:
    seeds = _ints(ns.seeds)
  else:
    seeds = (1, 2) if quick else (GPU_SEEDS if on_gpu or ns.gpu else CPU_SEEDS)
  algos = _names(ns.algos)
  for a in algos + _names(ns.update_algos):
    if a not in ("sac", "dsac", "oac", "doac", "mqes_g", "mqes_q"):
      raise ValueError(f"unknown algorithm {a!r}")
  if ns.only:
    sections = _names(ns.only)
  else:
    sections = tuple(s for s in SECTIONS if s not in _names(ns.skip))
  for s in sections:
    if s not in SECTIONS:
      raise ValueError(f"unknown section {s!r}; valid: {', '.join(SECTIONS)}")
  from mqes_jax.config import PHYSICS_FIELDS, TrainConfig

  physics = {name: getattr(ns, name) for name in PHYSICS_FIELDS}
  TrainConfig(task=task, **physics).validate()  # the package's own checks of these values, before compiling
  return Options(
      task=task,
      algos=algos,
      seeds=seeds,
      capacity=ns.capacity or (10_000 if quick else 100_000),
      warmup_epochs=3,  # 300 transitions > batch 256 before updates start; 2 of them timed as collect-only
      chunk_epochs=ns.chunk_epochs,
      repeats=ns.repeats or (2 if quick else 3),
      min_time=ns.min_time if ns.min_time is not None else (0.3 if quick else 3.0),
      max_reps=20,
      update_algos=_names(ns.update_algos),
      env_batches=_ints(ns.env_batches) if ns.env_batches else ((1, 16) if quick else (1, 16, 256)),
      buffer_capacities=(_ints(ns.buffer_capacities) if ns.buffer_capacities
                         else ((1_000, 10_000) if quick else (1_000, 100_000, 1_000_000))),
      brax_steps_per_epoch=ns.brax_steps_per_epoch or (200 if quick else 1000),
      brax_timed_epochs=ns.brax_timed_epochs or (1 if quick else 3),
      eval_seeds=tuple(sorted({1, max(seeds)})),
      sections=sections,
      quick=quick,
      out=ns.out,
      **physics,
  )


def _config(opts: Options, algo: str, seeds: int = 1, capacity: int | None = None):
  from mqes_jax.config import TrainConfig

  # steps only sizes num_epochs (unused by a chunk); eval_every lies beyond every timed epoch.
  return TrainConfig(
      task=opts.task, algo=algo, seeds=seeds, steps=100_000_000, steps_per_epoch=100, episode_length=100,
      warmup_steps=100 * opts.warmup_epochs, batch_size=256, hidden_sizes=(256, 256),
      buffer_capacity=capacity or opts.capacity, eval_every=1_000_000_000,
      epochs_per_chunk=opts.chunk_epochs, physics_iterations=opts.physics_iterations,
      physics_ls_iterations=opts.physics_ls_iterations).validate()


# -- the package's update ---------------------------------------------------------------------------
def package_update(trainer) -> Callable:
  """``update(state, batch, key) -> (state, metrics)``: the very function ``run_epoch`` steps with."""
  return trainer.update


def _full_buffer(buffer, key):
  """The same buffer, every row filled with random numbers and marked full."""
  import jax
  import jax.numpy as jnp

  leaves, tree = jax.tree.flatten(buffer.data)
  keys = jax.random.split(key, len(leaves))
  data = jax.tree.unflatten(tree, [jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)])
  return buffer.replace(data=data, size=jnp.asarray(buffer.capacity, jnp.int32),
                        insert_index=jnp.zeros((), jnp.int32))


# -- sections --------------------------------------------------------------------------------------
def bench_matmul(opts: Options, shapes: dict) -> dict:
  """f32 matmul throughput: a chain of 256x256 @ 256x256 at batch 256, and the update's MLP shapes."""
  import jax
  import jax.numpy as jnp

  out = {}
  n, layers = 256, 32
  k1, k2 = jax.random.split(jax.random.key(0))
  x = jax.random.normal(k1, (n, n), jnp.float32)
  w = jax.random.normal(k2, (layers, n, n), jnp.float32) / math.sqrt(n)
  chain = jax.jit(lambda x, w: jax.lax.scan(lambda h, wi: (h @ wi, None), x, w)[0])
  compiled = chain.lower(x, w).compile()
  flops = 2.0 * n * n * n * layers
  xla_flops, _ = _flops_of(compiled)
  jax.block_until_ready(compiled(x, w))
  times = _time_calls(lambda: jax.block_until_ready(compiled(x, w)), opts.min_time / 3, 5, 200)
  st = _stats(times)
  out["chain_256"] = {**st, "layers": layers, "flops": flops, "xla_flops": xla_flops,
                      "gflops_per_s": flops / st["median_s"] / 1e9,
                      "what": f"x[256,256] @ W_i[256,256], i=1..{layers}, one jitted scan"}

  # The update's critic MLP at batch 256: [256, in] @ [in, 256] @ [256, 256] @ [256, N].
  din, dout, reps = shapes["obs_size"] + shapes["action_size"], 20, 32
  ka, kb, kc, kx = jax.random.split(jax.random.key(1), 4)
  a = jax.random.normal(ka, (din, n)) / math.sqrt(din)
  b = jax.random.normal(kb, (n, n)) / math.sqrt(n)
  c = jax.random.normal(kc, (n, dout)) / math.sqrt(n)
  xin = jax.random.normal(kx, (n, din))

  def mlp(xin, a, b, c):
    def body(h, _):
      y = ((h @ a) @ b) @ c
      return h + 1e-3 * jnp.mean(y), None
    return jax.lax.scan(body, xin, None, reps)[0]

  compiled = jax.jit(mlp).lower(xin, a, b, c).compile()
  flops = 2.0 * n * (din * n + n * n + n * dout) * reps
  jax.block_until_ready(compiled(xin, a, b, c))
  times = _time_calls(lambda: jax.block_until_ready(compiled(xin, a, b, c)), opts.min_time / 3, 5, 200)
  st = _stats(times)
  out["mlp_shapes"] = {**st, "flops": flops, "gflops_per_s": flops / st["median_s"] / 1e9,
                       "what": f"[256,{din}]@[{din},256]@[256,256]@[256,{dout}] (the critic's layers), "
                               f"{reps}x in one jitted scan"}
  return out


def bench_env(opts: Options, task) -> dict:
  """The task's episode step (Brax MJX step + time limit + auto-reset) alone, in a jitted scan. As in
  the training loop, the call's reset states are drawn in one batched call before its steps (one
  fresh state per step and environment, taken where an episode ends), not one reset per step."""
  import jax

  rows = []
  for batch in opts.env_batches:
    steps = 100 if batch <= 16 else 20

    def roll(states, key, batch=batch, steps=steps):
      k_resets, k_steps = jax.random.split(key)
      resets = jax.vmap(jax.vmap(task.reset))(jax.random.split(k_resets, (steps, batch)))

      def body(s, xs):
        k, fresh = xs
        action = jax.random.uniform(k, (batch, task.action_size), minval=-1.0, maxval=1.0)
        s, transition, _ = jax.vmap(task.step_to)(s, action, fresh)
        return s, transition.reward.sum()
      return jax.lax.scan(body, states, (jax.random.split(k_steps, steps), resets))

    states = jax.jit(jax.vmap(task.reset))(jax.random.split(jax.random.key(0), batch))
    t = _now()
    compiled = jax.jit(roll, donate_argnums=0).lower(states, jax.random.key(1)).compile()
    compile_s = _now() - t
    box = {"s": states, "i": 0}

    def call():
      box["i"] += 1
      box["s"], r = compiled(box["s"], jax.random.key(box["i"]))
      jax.block_until_ready(r)

    call()  # warm
    st = _stats(_time_calls(call, opts.min_time / 2, opts.micro_reps, opts.max_reps))
    rows.append({"batch": batch, "steps_per_call": steps, "compile_s": compile_s, **st,
                 "ms_per_batched_step": st["median_s"] / steps * 1e3,
                 "env_steps_per_s": batch * steps / st["median_s"], "load_average": _loadavg()})
    _log(f"env step batch {batch}: {rows[-1]['ms_per_batched_step']:.3f} ms per batched step, "
         f"{rows[-1]['env_steps_per_s']:,.0f} env steps/s (compile {compile_s:.1f}s)")
    box = states = compiled = None  # frees this size's buffers
  return {"rows": rows, "what": "jit(scan(vmap(task.step_to))) with uniform random actions; includes the time "
                                "limit and auto-reset the training loop uses, with the call's reset states drawn "
                                "in one batched call first (as the loop draws an epoch's); until 2026-12-14 17:10 "
                                "this section computed a reset on every step"}


def bench_buffer(opts: Options, transition_spec) -> dict:
  """Insert (donated: in place) and sample at full capacity, per call and inside a scan."""
  import jax
  import jax.numpy as jnp

  from mqes_jax import replay_buffer

  item_bytes = replay_buffer.bytes_per_item(transition_spec)
  key = jax.random.key(0)
  item = jax.tree.map(lambda s: jnp.ones(s.shape, s.dtype), transition_spec)
  rows = []
  inner = 100
  for cap in opts.buffer_capacities:
    buf = _full_buffer(replay_buffer.init(transition_spec, cap), key)
    jax.block_until_ready(buf)
    row = {"capacity": cap, "buffer_mib": cap * item_bytes / 2**20}

    # per call, donated (how the training state is carried between chunks)
    insert = jax.jit(replay_buffer.add, donate_argnums=0).lower(buf, item).compile()
    leaf0 = jax.tree.leaves(buf.data)[0]
    try:
      ptr_before = leaf0.unsafe_buffer_pointer()
    except Exception:  # noqa: BLE001
      ptr_before = None
    box = {"b": buf}
    box["b"] = insert(box["b"], item)
    jax.block_until_ready(box["b"])
    try:
      row["insert_in_place"] = (ptr_before is not None and
                                jax.tree.leaves(box["b"].data)[0].unsafe_buffer_pointer() == ptr_before)
    except Exception:  # noqa: BLE001
      row["insert_in_place"] = None

    def call_insert():
      for _ in range(inner):
        box["b"] = insert(box["b"], item)
      jax.block_until_ready(box["b"])

    st = _stats(_time_calls(call_insert, opts.min_time / 6, opts.micro_reps, opts.max_reps))
    row["insert_call_us"] = st["median_s"] / inner * 1e6

    # inside a scan (how the training loop inserts)
    def scan_insert(b, x):
      return jax.lax.scan(lambda b, _: (replay_buffer.add(b, x), None), b, None, inner)[0]

    scan_ins = jax.jit(scan_insert, donate_argnums=0).lower(box["b"], item).compile()
    box["b"] = scan_ins(box["b"], item)
    jax.block_until_ready(box["b"])

    def call_scan_insert():
      box["b"] = scan_ins(box["b"], item)
      jax.block_until_ready(box["b"])

    st = _stats(_time_calls(call_scan_insert, opts.min_time / 6, opts.micro_reps, opts.max_reps))
    row["insert_in_scan_us"] = st["median_s"] / inner * 1e6

    # sample a batch of 256, per call and inside a scan
    sample = jax.jit(functools.partial(replay_buffer.sample, batch_size=256)).lower(box["b"], key).compile()
    keys = jax.random.split(key, inner)
    jax.block_until_ready(sample(box["b"], keys[0]))

    def call_sample():
      out = [sample(box["b"], k) for k in keys]
      jax.block_until_ready(out)

    st = _stats(_time_calls(call_sample, opts.min_time / 6, opts.micro_reps, opts.max_reps))
    row["sample_call_us"] = st["median_s"] / inner * 1e6

    def scan_sample(b, keys):
      def body(acc, k):
        batch = replay_buffer.sample(b, k, 256)
        return acc + batch.reward.sum() + batch.obs.sum(), None
      return jax.lax.scan(body, jnp.zeros(()), keys)[0]

    scan_s = jax.jit(scan_sample).lower(box["b"], keys).compile()
    jax.block_until_ready(scan_s(box["b"], keys))
    st = _stats(_time_calls(lambda: jax.block_until_ready(scan_s(box["b"], keys)),
                            opts.min_time / 6, opts.micro_reps, opts.max_reps))
    row["sample_in_scan_us"] = st["median_s"] / inner * 1e6

    # contrast: the same insert without donation copies the whole buffer
    insert_copy = jax.jit(replay_buffer.add).lower(box["b"], item).compile()
    reps = 3 if cap >= 500_000 else 10

    def call_copy():
      b = box["b"]
      for _ in range(reps):
        b = insert_copy(b, item)
      jax.block_until_ready(b)

    call_copy()
    st = _stats(_time_calls(call_copy, 0.0, 2, 2))
    row["insert_not_donated_us"] = st["median_s"] / reps * 1e6
    row["load_average"] = _loadavg()
    rows.append(row)
    _log(f"buffer {cap:,}: insert {row['insert_call_us']:.1f} us/call ({row['insert_in_scan_us']:.2f} in scan; "
         f"in place: {row['insert_in_place']}), sample {row['sample_call_us']:.1f} us/call "
         f"({row['sample_in_scan_us']:.2f} in scan); not donated {row['insert_not_donated_us']:.0f} us")
    box = buf = insert = scan_ins = sample = scan_s = insert_copy = None  # frees this capacity's buffers
    gc.collect()
  return {"rows": rows, "item_bytes": item_bytes,
          "what": "buffer full (size = capacity); insert jitted with the buffer donated; per call = dispatch "
                  f"included ({inner} calls chained), in scan = {inner} ops in one program; batch 256 for "
                  "sampling; 'not donated' (a copy of the buffer per insert) is shown only as a contrast"}


def bench_actions(opts: Options) -> dict:
  """mqes_action vs policy_action, jitted, batch 1: per call (latency) and in a scan (throughput)."""
  import jax
  import jax.numpy as jnp

  from mqes_jax.acting import acting_params_from_state, mqes_action, policy_action
  from mqes_jax.train import make_trainer

  rows = []
  inner = 200
  params_by = {}
  for algo in ("mqes_g", "mqes_q"):
    cfg = _config(opts, algo, capacity=1000)
    trainer = make_trainer(cfg)
    state = jax.jit(trainer.init)(jax.random.key(0))
    params_by[algo] = acting_params_from_state(cfg, trainer.task.obs_size, trainer.task.action_size,
                                               state.actor_params, state.critic_params)
    obs = jax.jit(trainer.task.reset)(jax.random.key(1)).obs
  cases = [("policy_action", policy_action, params_by["mqes_g"]),
           ("mqes_action (mqes_g)", mqes_action, params_by["mqes_g"]),
           ("mqes_action (mqes_q)", mqes_action, params_by["mqes_q"])]
  for name, fn, params in cases:
    t = _now()
    one = jax.jit(fn).lower(params, obs, jax.random.key(0)).compile()
    compile_s = _now() - t
    keys = jax.random.split(jax.random.key(2), inner)
    jax.block_until_ready(one(params, obs, keys[0]))

    def call_one():
      for k in keys:
        jax.block_until_ready(one(params, obs, k))

    st_call = _stats(_time_calls(call_one, opts.min_time / 6, opts.micro_reps, opts.max_reps))

    def many(params, obs, keys, fn=fn):
      return jax.lax.scan(lambda acc, k: (acc + fn(params, obs, k).sum(), None), jnp.zeros(()), keys)[0]

    scan_c = jax.jit(many).lower(params, obs, keys).compile()
    jax.block_until_ready(scan_c(params, obs, keys))
    st_scan = _stats(_time_calls(lambda: jax.block_until_ready(scan_c(params, obs, keys)),
                                 opts.min_time / 6, opts.micro_reps, opts.max_reps))
    rows.append({"action": name, "compile_s": compile_s, "call_us": st_call["median_s"] / inner * 1e6,
                 "in_scan_us": st_scan["median_s"] / inner * 1e6, "load_average": _loadavg()})
    _log(f"{name}: {rows[-1]['call_us']:.1f} us per call, {rows[-1]['in_scan_us']:.1f} us in scan")
  base = rows[0]
  for r in rows:
    r["call_vs_policy"] = r["call_us"] / base["call_us"]
    r["in_scan_vs_policy"] = r["in_scan_us"] / base["in_scan_us"]
  return {"rows": rows, "what": "batch 1 (one observation), untrained parameters (the step's cost does not "
                                "depend on their values); per call = jitted call + block_until_ready, "
                                f"in scan = {inner} actions in one program"}


def _critic_loss_ms(opts: Options, algo: str, cfg) -> float:
  """The critic loss alone, value and gradient w.r.t. the critic outputs, at batch 256 (ms): shows what the
  quantile Huber loss (dsac and the mqes_* variants) costs beside the scalar TD loss (sac)."""
  import jax
  import jax.numpy as jnp

  from mqes_jax import losses
  from mqes_jax.algorithms import get_algorithm

  quantile = get_algorithm(algo).critic == "quantile"
  n = cfg.num_quantiles if quantile else 1
  fn = losses.quantile_critic_loss if quantile else losses.scalar_critic_loss
  kv, kt = jax.random.split(jax.random.key(0))
  values = jax.random.normal(kv, (cfg.batch_size, 2, n))
  target = jax.random.normal(kt, (cfg.batch_size, n))
  inner = 50

  def objective(values, target):
    return jnp.mean(jax.vmap(fn, in_axes=(0, 0, None))(values, target, 1.0))

  def many(values, target):
    def body(v, _):
      loss, g = jax.value_and_grad(objective)(v, target)
      return v - 1e-6 * g, loss
    return jax.lax.scan(body, values, None, inner)

  compiled = jax.jit(many).lower(values, target).compile()
  st = _stats(_time_calls(lambda: jax.block_until_ready(compiled(values, target)), opts.min_time / 6,
                          opts.micro_reps, opts.max_reps, what=f"critic loss {algo}"))
  return st["median_s"] / inner * 1e3


def bench_update(opts: Options, matmul: dict | None) -> dict:
  """The package's update alone (sac, dsac): time, XLA FLOPs, fraction of the matmul throughput."""
  import jax

  from mqes_jax import replay_buffer
  from mqes_jax.train import make_trainer

  rows = []
  inner = 20
  for algo in opts.update_algos:
    cfg = _config(opts, algo, capacity=1000)
    trainer = make_trainer(cfg)
    update = package_update(trainer)
    state = jax.jit(trainer.init)(jax.random.key(0))
    state = state.replace(buffer=_full_buffer(state.buffer, jax.random.key(1)))
    batch = jax.jit(functools.partial(replay_buffer.sample, batch_size=cfg.batch_size))(
        state.buffer, jax.random.key(2))
    t = _now()
    lowered = jax.jit(update, donate_argnums=0).lower(state, batch, jax.random.key(3))
    compiled = lowered.compile()
    compile_s = _now() - t
    flops, bytes_accessed = _flops_of(compiled)
    keys = jax.random.split(jax.random.key(4), inner)
    box = {"s": state}
    box["s"], m = compiled(box["s"], batch, keys[0])
    jax.block_until_ready(m)

    def call():
      for k in keys:
        box["s"], m = compiled(box["s"], batch, k)
      jax.block_until_ready((box["s"], m))

    st = _stats(_time_calls(call, opts.min_time, opts.micro_reps, opts.max_reps))
    ms = st["median_s"] / inner * 1e3

    # the same update with its sampling, inner times in one program (as the training loop runs it)
    def many(state, keys):
      def body(s, k):
        k_sample, k_update = jax.random.split(k)
        s, m = update(s, replay_buffer.sample(s.buffer, k_sample, cfg.batch_size), k_update)
        return s, m["critic_loss"]
      return jax.lax.scan(body, state, keys)

    scan_c = jax.jit(many, donate_argnums=0).lower(box["s"], keys).compile()

    def call_scan():
      box["s"], losses = scan_c(box["s"], keys)
      jax.block_until_ready((box["s"], losses))

    st_scan = _stats(_time_calls(call_scan, opts.min_time / 2, opts.micro_reps, opts.max_reps))
    scan_ms = st_scan["median_s"] / inner * 1e3
    gflops = flops / (ms * 1e-3) / 1e9 if flops else None
    ref = (matmul or {}).get("chain_256", {}).get("gflops_per_s")
    ref_mlp = (matmul or {}).get("mlp_shapes", {}).get("gflops_per_s")
    rows.append({"algo": algo, "compile_s": compile_s, "ms": ms, "sample_and_update_in_scan_ms": scan_ms,
                 "sample_and_update_in_scan_cpu": st_scan.get("cpu"),
                 "xla_flops": flops,
                 "xla_bytes_accessed": bytes_accessed, "gflops_per_s": gflops,
                 "fraction_of_matmul_256": gflops / ref if gflops and ref else None,
                 "fraction_of_matmul_mlp_shapes": gflops / ref_mlp if gflops and ref_mlp else None,
                 "critic_loss_grad_ms": _critic_loss_ms(opts, algo, cfg),
                 "reps": st["reps"], "cpu": st.get("cpu"), "load_average": _loadavg()})
    _log(f"update {algo}: {ms:.2f} ms, {flops / 1e6 if flops else float('nan'):.0f} MFLOP, "
         f"{gflops or float('nan'):.1f} GFLOP/s (compile {compile_s:.1f}s); sample+update in scan {scan_ms:.2f} ms")
    box = state = compiled = lowered = scan_c = None  # frees this size's buffers
    gc.collect()
  return {"rows": rows, "what": "the package's update (make_trainer's own function), one seed, batch 256, "
                                f"jitted with the state donated, {inner} chained calls per timing; FLOPs from "
                                f"XLA's cost analysis of that compiled program; also sample + update {inner} times "
                                "in one jitted scan (as in the loop)"}


def bench_eval(opts: Options) -> dict:
  """Trainer.evaluate alone (eval_episodes deterministic episodes of episode_length steps)."""
  import jax

  from mqes_jax.train import make_trainer

  cfg = _config(opts, "sac", capacity=1000)
  trainer = make_trainer(cfg)
  rows = []
  for seeds in opts.eval_seeds:
    states = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.key(0), seeds))
    ev = jax.jit(jax.vmap(trainer.evaluate))
    keys = jax.random.split(jax.random.key(1), seeds)
    t = _now()
    compiled = ev.lower(states.actor_params, keys).compile()
    compile_s = _now() - t
    jax.block_until_ready(compiled(states.actor_params, keys))
    st = _stats(_time_calls(lambda: jax.block_until_ready(compiled(states.actor_params, keys)),
                            opts.min_time / 2, opts.micro_reps, opts.max_reps))
    rows.append({"seeds": seeds, "compile_s": compile_s, "eval_s": st["median_s"],
                 "episodes": cfg.eval_episodes, "episode_length": cfg.episode_length, "reps": st["reps"],
                 "load_average": _loadavg()})
    _log(f"eval {seeds} seed(s): {st['median_s']:.3f} s per evaluation (compile {compile_s:.1f}s)")
    states = compiled = None  # frees this size's buffers
  return {"rows": rows, "what": f"vmap over seeds of Trainer.evaluate: {cfg.eval_episodes} episodes x "
                                f"{cfg.episode_length} steps, deterministic tanh(mu); the paper protocol runs "
                                "it after every 100-step epoch"}


class TrainCase:
  """One (algo, seeds) program: compiled, its warm-up epochs run, its first learning chunk run; then
  ``call()`` runs and times one more learning chunk."""

  def __init__(self, opts: Options, algo: str, seeds: int):
    import jax
    import jax.numpy as jnp

    from mqes_jax import replay_buffer
    from mqes_jax.runner import make_chunk_fn, seed_keys
    from mqes_jax.train import make_trainer

    self.algo, self.seeds = algo, seeds
    cfg = _config(opts, algo, seeds)
    self.ce = ce = opts.chunk_epochs
    self.steps_per_chunk = 100 * ce
    t0 = _now()
    trainer = make_trainer(cfg)
    states = jax.jit(jax.vmap(trainer.init))(seed_keys(cfg))
    jax.block_until_ready(states)
    setup_s = _now() - t0
    chunk = make_chunk_fn(trainer, ce)
    t = _now()
    lowered = chunk.lower(states, jnp.int32(0))
    lower_s = _now() - t
    t = _now()
    self.compiled = lowered.compile()
    compile_s = _now() - t
    del lowered
    self.epoch = 0
    self.states = states
    # warm-up epochs: the untrained plain policy, no gradient steps (collect only)
    first_call_s = self.call()[1]
    collect = []
    while self.epoch + ce <= opts.warmup_epochs:
      collect.append(self.call()[1])
    self.epoch = max(self.epoch, opts.warmup_epochs)
    grad0 = self.grad_steps()
    self.call()  # first learning chunk, untimed
    coll = statistics.median(collect) if collect else None
    self.record = {
        "algo": algo, "seeds": seeds, "steps_per_chunk": self.steps_per_chunk, "capacity": cfg.capacity,
        "buffer_mib_total": seeds * cfg.capacity * replay_buffer.bytes_per_item(trainer.transition_spec) / 2**20,
        "setup_s": setup_s, "lower_s": lower_s, "compile_s": compile_s, "first_call_s": first_call_s,
        "collect_chunk_s": coll,
        "collect_ms_per_step": coll / self.steps_per_chunk * 1e3 if coll else None,
        "collect_env_steps_per_s": seeds * self.steps_per_chunk / coll if coll else None,
        "grad_steps_before_learning": grad0,
    }

  def grad_steps(self) -> int:
    import jax.numpy as jnp

    return int(jnp.sum(self.states.grad_steps))

  def call(self):
    """Runs one chunk; returns (metrics, seconds)."""
    import jax
    import jax.numpy as jnp

    t = _now()
    self.states, m = self.compiled(self.states, jnp.int32(self.epoch))
    jax.block_until_ready((self.states, m))
    dt = _now() - t
    self.epoch += self.ce
    return m, dt

  def close(self):
    del self.states, self.compiled


def _train_rows(opts: Options, cases: dict, rounds: list) -> list[dict]:
  """Per-algo rows from interleaved rounds: the rounds without contention if there are enough of them."""
  import jax.numpy as jnp

  calm = [r for r in rounds if not _contended(r["cpu"])]
  use = calm if len(calm) >= opts.repeats else rounds
  rows = []
  for algo, case in cases.items():
    times = [r["times"][algo] for r in use]
    grads = sum(r["grads"][algo] for r in use)
    expected = len(use) * case.steps_per_chunk * case.seeds
    learn = statistics.median(times)
    coll = case.record["collect_chunk_s"]
    last = rounds[-1]["metrics"][algo]
    rows.append({
        **case.record,
        "chunk_s": learn, "chunk_min_s": min(times), "chunk_max_s": max(times), "reps": len(times),
        "env_steps_per_s": case.seeds * case.steps_per_chunk / learn,
        "grad_steps_per_s": grads / len(times) / learn,  # per chunk over the median chunk time, as env steps
        "env_steps_per_s_per_seed": case.steps_per_chunk / learn,
        "ms_per_step": learn / case.steps_per_chunk * 1e3,
        "learn_minus_collect_ms_per_step": (learn - coll) / case.steps_per_chunk * 1e3 if coll else None,
        "grad_steps_check": {"timed_grad_steps": grads, "expected": expected, "ok": grads == expected},
        "critic_loss_finite": bool(jnp.all(jnp.isfinite(last))),
        "own_cpu_cores": round(statistics.median([r["cpu"]["own_cpu_cores"] for r in use]), 2),
        "other_processes_cpu_cores": round(statistics.median([r["cpu"]["other_processes_cpu_cores"] or 0.0
                                                              for r in use]), 2),
        "load_average": use[-1]["cpu"]["load_average"],
        "rounds_used": len(use), "rounds_total": len(rounds), "contended_rounds": len(rounds) - len(calm),
        "contended": len(calm) < opts.repeats,
    })
  return rows


def bench_train(opts: Options, save: Callable[[], None], results: dict) -> dict:
  section = results.setdefault("train", {"rows": [], "what": (
      "runner.make_chunk_fn (the package's jitted, donated chunk of vmapped Trainer.run_epoch) under the paper "
      f"protocol; {opts.chunk_epochs} epoch(s) of 100 env steps per chunk; compile = chunk.lower().compile(); "
      "first call untimed; collect = warm-up epochs (plain policy, no updates); then one untimed learning chunk "
      "per algorithm, then timed rounds, each running one learning chunk of every algorithm in turn (interleaved, "
      "so slow changes in the machine's load hit all algorithms alike and the ratios stay fair); a round during "
      "which other processes kept more than the contention threshold of CPU cores busy is dropped if enough calm "
      "rounds remain; steady = median over the rounds used; eval_every beyond the timed window (no evaluation "
      f"inside it); replay capacity {opts.capacity:,} per seed (set for the benchmark)")})
  for seeds in opts.seeds:
    cases = {}
    for algo in opts.algos:
      _log(f"train {algo} x {seeds} seed(s): compiling and warming up")
      try:
        cases[algo] = TrainCase(opts, algo, seeds)
        r = cases[algo].record
        _log(f"train {algo} x {seeds}: compile {r['compile_s']:.1f}s, collect only "
             f"{_fmt(r['collect_ms_per_step'], 2)} ms/step")
      except Exception as e:  # noqa: BLE001
        row = {"algo": algo, "seeds": seeds, "error": f"{type(e).__name__}: {e}",
               "traceback": traceback.format_exc(limit=8)}
        _log(f"train {algo} x {seeds}: FAILED {row['error']}")
        section["rows"].append(row)
    if not cases:
      continue
    rounds, extra = [], 0
    while True:
      _wait_quiet(f"train x {seeds} round {len(rounds) + 1}")
      meter = CpuMeter()
      rnd = {"times": {}, "grads": {}, "metrics": {}}
      for algo, case in cases.items():
        g0 = case.grad_steps()
        m, dt = case.call()
        rnd["times"][algo], rnd["grads"][algo] = dt, case.grad_steps() - g0
        rnd["metrics"][algo] = m["critic_loss"]
      rnd["cpu"] = meter.read()
      rounds.append(rnd)
      calm = [r for r in rounds if not _contended(r["cpu"])]
      enough_time = min(sum(r["times"][a] for r in calm) for a in cases) >= opts.min_time if calm else False
      if len(calm) >= opts.repeats and (enough_time or len(calm) >= opts.max_reps):
        break
      if _contended(rnd["cpu"]):
        extra += 1
        if extra > CONTENTION["retries"] and len(rounds) >= opts.repeats:
          _log(f"train x {seeds}: still contended after {extra - 1} extra rounds; keeping all rounds")
          break
        _log(f"train x {seeds}: other processes used {rnd['cpu']['other_processes_cpu_cores']} cores in round "
             f"{len(rounds)}; one more round")
      elif len(rounds) >= opts.max_reps + CONTENTION["retries"]:
        break
    for row in _train_rows(opts, cases, rounds):
      section["rows"].append(row)
      _log(f"train {row['algo']} x {seeds}: {row['env_steps_per_s']:,.1f} env steps/s ({row['ms_per_step']:.2f} "
           f"ms/step) over {row['rounds_used']} of {row['rounds_total']} rounds; grad steps ok: "
           f"{row['grad_steps_check']['ok']}; cores busy: ours {row['own_cpu_cores']}, others "
           f"{row['other_processes_cpu_cores']}")
    section.setdefault("rounds", []).append(
        {"seeds": seeds, "rounds": [{"times": r["times"], "cpu": r["cpu"]} for r in rounds]})
    for case in cases.values():
      case.close()
    del cases
    gc.collect()
    import jax

    jax.clear_caches()
    save()
  return section


BRAX_SAC_HIDDEN_SIZES = (256, 256)  # the paper's networks (Table 1), for Brax's make_sac_networks


def brax_sac_settings(num_timesteps: int, num_evals: int, min_replay_size: int, max_replay_size: int,
                      seed: int = 0) -> dict:
  """``brax.training.agents.sac.train``'s keywords for the paper's protocol (Table 1): one environment,
  100-step episodes, batch 256, learning rate 3e-4, discount 0.99, tau 0.005, one gradient step per
  environment step, deterministic evaluation of 10 episodes (networks: ``BRAX_SAC_HIDDEN_SIZES``)."""
  return dict(
      num_timesteps=num_timesteps, episode_length=100, action_repeat=1, num_envs=1, num_eval_envs=10,
      learning_rate=3e-4, discounting=0.99, seed=seed, batch_size=256, num_evals=num_evals,
      normalize_observations=False, reward_scaling=1.0, tau=0.005, min_replay_size=min_replay_size,
      max_replay_size=max_replay_size, grad_updates_per_step=1, deterministic_eval=True)


def bench_brax(opts: Options, task) -> dict:
  """brax.training.agents.sac.train on the same environment and settings; evaluation excluded."""
  from benchmarks import brax_compat

  shim = brax_compat.install()
  import warnings

  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac_train

  from brax.envs.base import Wrapper

  class KeepMetrics(Wrapper):
    """Keeps metric keys an outer wrapper added (Brax's EvalWrapper adds 'reward' at reset) when the
    environment's step returns a fresh metrics dict (point_mass does); a no-op for Brax's own envs."""

    def step(self, state, action):
      nstate = self.env.step(state, action)
      return nstate.replace(metrics={**state.metrics, **nstate.metrics})

  prefill = 100 * opts.warmup_epochs
  epochs = 1 + opts.brax_timed_epochs
  num_timesteps = prefill + epochs * opts.brax_steps_per_epoch
  settings = brax_sac_settings(num_timesteps, num_evals=epochs + 1, min_replay_size=prefill,
                               max_replay_size=min(opts.capacity, num_timesteps))
  def run_once():
    calls = []

    def progress(step, metrics):
      calls.append({"t": _now(), "snap": CpuMeter._snap(), "step": int(step),
                    **{k: float(v) for k, v in metrics.items()
                       if k in ("training/sps", "training/walltime", "eval/epoch_eval_time", "eval/walltime",
                                "eval/episode_reward")}})
      _log(f"brax progress: step {step}, sps {metrics.get('training/sps', float('nan')):.1f}")

    t0 = _now()
    meter = CpuMeter()
    sac_train.train(environment=KeepMetrics(task.env), progress_fn=progress,
                    network_factory=functools.partial(sac_networks.make_sac_networks,
                                                      hidden_layer_sizes=BRAX_SAC_HIDDEN_SIZES),
                    **settings)
    wall = _now() - t0
    whole = meter.read()
    # Each training epoch's CPU contention: between the progress call before it and its own.
    epochs_ = []
    for prev, cur in zip(calls, calls[1:]):
      if "training/sps" not in cur:
        continue
      (w0, b0, o0), (w1, b1, o1) = prev["snap"], cur["snap"]
      wall_i = max(w1 - w0, 1e-9)
      own = (o1 - o0) / wall_i
      others = None if b0 is None or b1 is None else round(max(0.0, (b1 - b0) / wall_i - own), 2)
      epochs_.append({"sps": cur["training/sps"], "own_cpu_cores": round(own, 2),
                      "other_processes_cpu_cores": others,
                      # cross-check: the interval minus Brax's own evaluation time in it
                      "interval_minus_eval_s": w1 - w0 - cur.get("eval/epoch_eval_time", 0.0)})
    for c in calls:
      c.pop("snap", None)
    steady = epochs_[1:]  # the first training epoch holds the compile
    calm = [e for e in steady if not _contended(e)]
    used = calm or steady
    cpu = {"other_processes_cpu_cores": (statistics.median([e["other_processes_cpu_cores"] or 0.0 for e in used])
                                         if used else None),
           "own_cpu_cores": statistics.median([e["own_cpu_cores"] for e in used]) if used else None,
           "load_average": _loadavg()}
    return {"calls": calls, "epochs": epochs_, "used": used, "wall": wall, "whole": whole,
            "uncontended_epochs": len(calm)}, cpu

  run, cpu, attempts = _retry_contended(run_once, "brax sac")
  epochs_ = run["epochs"]
  sps = [e["sps"] for e in epochs_]
  used = run["used"]
  steady_sps = statistics.median([e["sps"] for e in used]) if used else None
  interval_sps = (opts.brax_steps_per_epoch / statistics.median([e["interval_minus_eval_s"] for e in used])
                  if used else None)
  first_epoch_s = opts.brax_steps_per_epoch / sps[0] if sps else None
  steady_epoch_s = opts.brax_steps_per_epoch / steady_sps if steady_sps else None
  return {
      "settings": {**settings, "hidden_layer_sizes": list(BRAX_SAC_HIDDEN_SIZES),
                   "environment": f"{opts.task}: the Task's own Brax env object (backend mjx for Brax tasks), under "
                                  "a metrics-keeping wrapper (no-op for Brax envs)",
                   "steps_per_training_epoch": opts.brax_steps_per_epoch},
      "env_steps_per_s": steady_sps,
      "grad_steps_per_s": steady_sps,  # grad_updates_per_step=1, num_envs=1
      "ms_per_step": 1e3 / steady_sps if steady_sps else None,
      "epoch_sps": sps,
      "epochs": epochs_,
      "epochs_used": len(used),
      "uncontended_epochs": run["uncontended_epochs"],
      "interval_minus_eval_sps": interval_sps,
      "first_epoch_s": first_epoch_s,
      "compile_s_estimate": (first_epoch_s - steady_epoch_s) if first_epoch_s and steady_epoch_s else None,
      "wall_s": run["wall"],
      "whole_run_cpu": run["whole"],
      "progress_calls": run["calls"],
      **cpu,
      **({"contended_attempts": attempts} if len(attempts) > 1 else {}),
      "device_put_replicated_shim": shim,
      "shim": brax_compat.DESCRIPTION if shim else "not needed (this jax has device_put_replicated)",
      "what": ("Brax's own training/sps of each training epoch (its pmapped epoch timed with block_until_ready; "
               "evaluation excluded), received through progress_fn; the first epoch holds the compile and is "
               "dropped, the median of the rest (those without contention from other processes, if any) is "
               "reported; num_evals = epochs + 1 (an initial evaluation, then one after each epoch, outside the "
               "timing); min_replay_size prefill before timing. Cross-check: interval between progress_fn calls "
               "minus Brax's eval/epoch_eval_time"),
  }


# -- summary ---------------------------------------------------------------------------------------
def _row(rows, **match):
  for r in rows:
    if all(r.get(k) == v for k, v in match.items()) and "error" not in r:
      return r
  return None


def summarise(results: dict, opts: Options) -> dict:
  s: dict[str, Any] = {"checks": [], "where_time_goes": []}
  train = results.get("train", {}).get("rows", [])
  brax = results.get("brax", {})
  upd = results.get("update", {}).get("rows", [])
  mm = results.get("matmul", {})
  env = results.get("env", {}).get("rows", [])
  act = results.get("actions", {}).get("rows", [])
  buf = results.get("buffer", {}).get("rows", [])
  ev = results.get("eval", {}).get("rows", [])
  on_cpu = results["machine"]["platform"] == "cpu"
  brax_sps = brax.get("env_steps_per_s")

  def check(name, value, target, op, note=""):
    ok = None if value is None else (value >= target if op == ">=" else value <= target)
    s["checks"].append({"check": name, "value": value, "target": f"{op} {target}", "pass": ok, "note": note})

  for algo in opts.algos:
    r = _row(train, algo=algo, seeds=1)
    if r and brax_sps:
      r["vs_brax"] = r["env_steps_per_s"] / brax_sps
      check(f"{algo}, 1 seed: env steps/s vs Brax SAC", r["vs_brax"], TARGETS["single_seed_vs_brax_min"], ">=",
            "like for like for sac; the others for reference" if algo != "sac" else "like for like")
  for r in train:
    if "error" not in r and brax_sps:
      r["vs_brax"] = r["env_steps_per_s"] / brax_sps
  r = _row(train, algo="sac", seeds=TARGETS["gpu_seeds"])
  if not on_cpu and r and brax_sps:
    check(f"sac, {TARGETS['gpu_seeds']} seeds (aggregate) vs Brax SAC's single run", r["vs_brax"],
          TARGETS["gpu_seeds_vs_brax_min"], ">=", "GPU target: vmapped seeds nearly free")
  for seeds in opts.seeds:
    d = _row(train, algo="dsac", seeds=seeds)
    for algo in ("mqes_g", "mqes_q"):
      r = _row(train, algo=algo, seeds=seeds)
      if r and d:
        r["time_vs_dsac"] = r["chunk_s"] / d["chunk_s"]
        check(f"{algo}, {seeds} seed(s): time per chunk vs dsac", r["time_vs_dsac"], TARGETS["mqes_vs_dsac_time_max"],
              "<=")
  for r in upd:
    if r.get("fraction_of_matmul_256") is not None:
      check(f"update {r['algo']}: GFLOP/s vs f32 256^3 matmul chain", r["fraction_of_matmul_256"],
            TARGETS["update_matmul_fraction_min"], ">=",
            f"{_fmt(r['gflops_per_s'])} of {_fmt(mm.get('chain_256', {}).get('gflops_per_s'))} GFLOP/s")
  if on_cpu:
    s["reference_numbers_2core_cpu"] = {
        "brax_sac_env_steps_per_s": {"measured": brax_sps, "reference": TARGETS["brax_sac_env_steps_per_s_cpu2"]},
        "sac_update_ms": {"measured": (_row(upd, algo="sac") or {}).get("ms"),
                          "reference": TARGETS["sac_update_ms_cpu2"]},
        "sac_update_gflops_per_s": {"measured": (_row(upd, algo="sac") or {}).get("gflops_per_s"),
                                    "reference": TARGETS["sac_update_gflops_cpu2"]},
        "matmul_256_gflops_per_s": {"measured": mm.get("chain_256", {}).get("gflops_per_s"),
                                    "reference": TARGETS["matmul_256_gflops_cpu2"]},
    }

  # where the time goes, per env step at one seed: components against the measured loop
  env1 = next((r for r in env if r["batch"] == 1), None)
  buf_row = min(buf, key=lambda r: abs(math.log(r["capacity"]) - math.log(opts.capacity))) if buf else None
  ev1 = next((r for r in ev if r["seeds"] == 1), None)
  acts = {r["action"]: r for r in act}
  for algo in opts.algos:
    r = _row(train, algo=algo, seeds=1)
    if not r:
      continue
    base = "sac" if algo in ("sac", "oac") else "dsac"
    u = _row(upd, algo=base)
    action = acts.get("mqes_action (mqes_g)" if algo == "mqes_g" else "mqes_action (mqes_q)" if algo == "mqes_q"
                      else "policy_action")
    parts = {
        "env_step_ms": env1["ms_per_batched_step"] if env1 else None,
        "action_ms": action["in_scan_us"] / 1e3 if action else None,
        "buffer_insert_ms": buf_row["insert_in_scan_us"] / 1e3 if buf_row else None,
        "sample_update_ms": u.get("sample_and_update_in_scan_ms") if u else None,
    }
    known = [v for v in parts.values() if v is not None]
    total = sum(known) if len(known) == len(parts) else None
    w = {"algo": algo, **parts, "sum_of_components_ms": total, "measured_loop_ms": r["ms_per_step"],
         "loop_overhead_ms": (r["ms_per_step"] - total) if total is not None else None,
         "collect_only_loop_ms": r.get("collect_ms_per_step"),
         "learn_minus_collect_ms": r.get("learn_minus_collect_ms_per_step"),
         "eval_ms_per_step_if_every_epoch": ev1["eval_s"] / 100 * 1e3 if ev1 else None}
    if total:
      w["update_share"] = (parts["sample_update_ms"] or 0) / r["ms_per_step"]
    s["where_time_goes"].append(w)
  return s


# -- output ----------------------------------------------------------------------------------------
def _table(headers: list[str], rows: list[list]) -> str:
  lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
  lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
  return "\n".join(lines)


def render_markdown(results: dict) -> str:
  m = results["machine"]
  o = results["options"]
  out = [f"# mqes-jax benchmark: {results['machine_name']}, {results['date']}", ""]
  out.append(f"- command: `{results['command']}`")
  out.append(f"- machine: {m['cpu_model']}, {m['cpu_cores']} cores ({m['cpu_cores_usable']} usable), "
             f"{m['memory_gib']} GiB; device: {m['platform']} / {m['device_kind']} x {m['device_count']}")
  out.append("- versions: " + ", ".join(f"{k} {v}" for k, v in m["versions"].items()))
  out.append(f"- load average (1, 5, 15 min): start {m['load_average_at_start']}, end {results.get('load_average_at_end')}"
             f"; persistent compilation cache: {m['persistent_compilation_cache'] or 'off'}")
  out.append(f"- task {o['task']}; protocol: 1 env per seed, 1 gradient step per env step, batch 256, 256x256, "
             f"episodes and epochs of 100 steps; replay capacity {o['capacity']:,} per seed (benchmark setting); "
             f"total wall {_fmt(results.get('wall_s'))} s")
  from mqes_jax.config import PHYSICS_FIELDS

  solver = {k: o.get(k) for k in PHYSICS_FIELDS if o.get(k) is not None}
  if solver:
    out.append("- MJX solver changed from the task's own (changes the physics): "
               + ", ".join(f"{k} {v}" for k, v in solver.items()))
  if m.get("xla_flags"):
    out.append(f"- XLA_FLAGS: `{m['xla_flags']}`")
  out.append("")
  s = results.get("summary", {})
  tr = results.get("train", {}).get("rows", [])
  brax = results.get("brax", {})
  if tr or brax:
    out += ["## End-to-end training throughput (steady state, evaluation excluded)", ""]
    rows = []
    for r in tr:
      if "error" in r:
        rows.append([r["algo"], r["seeds"], "error: " + r["error"][:80]] + [""] * 11)
        continue
      rows.append([r["algo"], r["seeds"], _fmt(r["compile_s"]), _fmt(r["first_call_s"], 2),
                   _fmt(r["env_steps_per_s"]), _fmt(r["grad_steps_per_s"]), _fmt(r["env_steps_per_s_per_seed"]),
                   _fmt(r["ms_per_step"], 2), _fmt(r.get("collect_ms_per_step"), 2),
                   _fmt(r.get("vs_brax"), 2), _fmt(r.get("time_vs_dsac"), 2),
                   "ok" if r["grad_steps_check"]["ok"] else "MISMATCH",
                   f"{_fmt(r.get('own_cpu_cores'), 2)} / {_fmt(r.get('other_processes_cpu_cores'), 2)}",
                   _fmt(r["load_average"][0], 2) + (" (contended)" if r.get("contended") else "")])
    if brax.get("env_steps_per_s"):
      rows.append(["**brax sac**", 1, _fmt(brax.get("compile_s_estimate")) + " (est.)", "-",
                   _fmt(brax["env_steps_per_s"]), _fmt(brax["grad_steps_per_s"]), _fmt(brax["env_steps_per_s"]),
                   _fmt(brax["ms_per_step"], 2), "-", "1.00", "-", "-",
                   f"{_fmt(brax.get('own_cpu_cores'), 2)} / {_fmt(brax.get('other_processes_cpu_cores'), 2)}",
                   _fmt(brax["load_average"][0], 2)])
    out.append(_table(["algo", "seeds", "compile s", "first call s", "env steps/s", "grad steps/s",
                       "env steps/s per seed", "ms per step", "collect-only ms per step", "vs Brax", "time vs dsac",
                       "1 grad step per env step", "cores busy: ours / others", "load 1 min"], rows))
    out.append("")
    out.append("env/grad steps/s are totals over the vmapped seeds; 'ms per step' is the wall time of one "
               "vmapped step (all seeds); 'collect-only' is the same program in its warm-up epochs (plain policy, "
               "env step, buffer insert; no update). 'cores busy' is CPU cores used by this benchmark and by all "
               "other processes during the timed window (/proc/stat): others > 0 means the numbers are contended.")
    out.append("")
  if s.get("checks"):
    out += ["## Targets", ""]
    out.append(_table(["check", "measured", "target", "result", "note"],
                      [[c["check"], _fmt(c["value"], 2), c["target"],
                        "-" if c["pass"] is None else ("PASS" if c["pass"] else "MISS"), c["note"]]
                       for c in s["checks"]]))
    out.append("")
    ref = s.get("reference_numbers_2core_cpu")
    if ref:
      out.append("Reference numbers given for this 2-core CPU: " + "; ".join(
          f"{k}: measured {_fmt(v['measured'], 2)} (reference {v['reference']})" for k, v in ref.items()))
      out.append("")
  if s.get("where_time_goes"):
    out += ["## Where the time goes (one seed, ms per env step)", ""]
    out.append(_table(["algo", "env step", "action", "buffer insert", "sample + update", "sum", "measured loop",
                       "loop - sum", "collect-only loop", "learn - collect", "eval per step if every epoch"],
                      [[w["algo"], _fmt(w["env_step_ms"], 3), _fmt(w["action_ms"], 3),
                        _fmt(w["buffer_insert_ms"], 3), _fmt(w["sample_update_ms"], 3),
                        _fmt(w["sum_of_components_ms"], 3), _fmt(w["measured_loop_ms"], 3),
                        _fmt(w["loop_overhead_ms"], 3), _fmt(w["collect_only_loop_ms"], 3),
                        _fmt(w["learn_minus_collect_ms"], 3), _fmt(w["eval_ms_per_step_if_every_epoch"], 3)]
                       for w in s["where_time_goes"]]))
    out.append("")
    out.append("Components are measured alone, each in a jitted scan at batch 1 (one seed): env step, behaviour "
               "action (policy sample for sac/dsac, mqes_action for mqes_*), buffer insert at the nearest benchmarked "
               "capacity, sample + update (mqes_* use the dsac update). 'learn - collect' is the in-loop cost of the update plus (for mqes_*) the extra cost of the "
               "MQES action over the plain policy.")
    out.append("")
  comp = []
  mm = results.get("matmul")
  if mm:
    comp.append(_table(["matmul", "GFLOP/s", "median s", "what"],
                       [[k, _fmt(v["gflops_per_s"]), f"{v['median_s']:.5f}", v["what"]] for k, v in mm.items() if isinstance(v, dict) and "gflops_per_s" in v]))
  up = results.get("update", {}).get("rows")
  if up:
    comp.append(_table(["update", "ms", "sample+update in scan ms", "critic loss value+grad alone ms", "XLA MFLOP",
                        "GFLOP/s", "of 256^3 matmul", "of MLP-shape matmul", "compile s"],
                       [[r["algo"], _fmt(r["ms"], 2), _fmt(r.get("sample_and_update_in_scan_ms"), 2),
                         _fmt(r.get("critic_loss_grad_ms"), 3),
                         _fmt((r["xla_flops"] or 0) / 1e6), _fmt(r["gflops_per_s"]),
                         _fmt(r["fraction_of_matmul_256"], 2), _fmt(r["fraction_of_matmul_mlp_shapes"], 2),
                         _fmt(r["compile_s"])] for r in up]))
  en = results.get("env", {}).get("rows")
  if en:
    comp.append(_table(["env step batch", "ms per batched step", "env steps/s", "compile s"],
                       [[r["batch"], _fmt(r["ms_per_batched_step"], 3), _fmt(r["env_steps_per_s"]),
                         _fmt(r["compile_s"])] for r in en]))
  ac = results.get("actions", {}).get("rows")
  if ac:
    comp.append(_table(["action (batch 1)", "us per jitted call", "us in scan", "call vs policy", "scan vs policy"],
                       [[r["action"], _fmt(r["call_us"]), _fmt(r["in_scan_us"]), _fmt(r["call_vs_policy"], 2),
                         _fmt(r["in_scan_vs_policy"], 2)] for r in ac]))
  bu = results.get("buffer", {}).get("rows")
  if bu:
    comp.append(_table(["buffer capacity", "MiB", "insert us/call (donated)", "insert us in scan", "in place",
                        "sample-256 us/call", "sample-256 us in scan", "insert not donated us (contrast)"],
                       [[f"{r['capacity']:,}", _fmt(r["buffer_mib"]), _fmt(r["insert_call_us"], 2),
                         _fmt(r["insert_in_scan_us"], 2), r["insert_in_place"], _fmt(r["sample_call_us"], 2),
                         _fmt(r["sample_in_scan_us"], 2), _fmt(r["insert_not_donated_us"])] for r in bu]))
  ev = results.get("eval", {}).get("rows")
  if ev:
    comp.append(_table(["evaluation, seeds", "s per evaluation", "compile s"],
                       [[r["seeds"], _fmt(r["eval_s"], 3), _fmt(r["compile_s"])] for r in ev]))
  if comp:
    out += ["## Components", ""]
    for t in comp:
      out += [t, ""]
  if brax:
    out += ["## Brax SAC anchor", ""]
    out.append(f"- {brax.get('shim')}")
    out.append(f"- settings: {json.dumps(brax.get('settings'))}")
    out.append(f"- per-epoch training/sps: {[round(x, 1) for x in brax.get('epoch_sps', [])]} (first dropped: "
               f"compile); cross-check (progress interval minus eval): {_fmt(brax.get('interval_minus_eval_sps'))} "
               f"env steps/s; wall {_fmt(brax.get('wall_s'))} s")
    out.append("")
  errors = {k: v["error"] for k, v in results.items() if isinstance(v, dict) and "error" in v}
  if errors:
    out += ["## Errors", ""] + [f"- {k}: {v}" for k, v in errors.items()] + [""]
  out += ["## Method", ""]
  for k in ("train", "brax", "update", "env", "actions", "buffer", "eval"):
    what = results.get(k, {}).get("what") if isinstance(results.get(k), dict) else None
    if what:
      out.append(f"- {k}: {what}")
  out.append("")
  return "\n".join(out)


# -- driver ----------------------------------------------------------------------------------------
def run(ns) -> int:
  import jax

  if ns.gpu and jax.devices()[0].platform != "gpu":
    print(f"mqes-jax bench: error: --gpu given but jax's device is {jax.devices()[0]}", file=sys.stderr)
    return 2
  try:
    opts = options_from_args(ns, jax.devices()[0].platform)
  except ValueError as e:
    print(f"mqes-jax bench: error: {e}", file=sys.stderr)
    return 2
  CONTENTION.update(cores=ns.contention_cores, retries=ns.contention_retries, wait_s=ns.contention_wait)
  if ns.max_load is not None:
    deadline = _now() + 600
    while os.getloadavg()[0] >= ns.max_load and _now() < deadline:
      _log(f"waiting for the 1-minute load average to drop below {ns.max_load}")
      time.sleep(15)

  t_start = _now()
  info = machine_info()
  date = _dt.datetime.now().astimezone()
  name = machine_name(info)
  out_dir = Path(opts.out)
  out_dir.mkdir(parents=True, exist_ok=True)
  stem = (f"bench-{name}-{date.strftime('%Y%m%d-%H%M')}" + ("-quick" if opts.quick else "")
          + (f"-{_slug(ns.tag)}" if ns.tag else ""))
  results: dict[str, Any] = {
      "machine_name": name, "date": date.isoformat(timespec="seconds"),
      "command": "mqes-jax bench " + " ".join(sys.argv[2:] if len(sys.argv) > 1 and sys.argv[1] == "bench"
                                              else sys.argv[1:]),
      "machine": info, "options": dataclasses.asdict(opts), "targets": TARGETS, "contention": dict(CONTENTION),
  }

  def save():
    results["wall_s"] = _now() - t_start
    results["load_average_at_end"] = _loadavg()
    results["summary"] = summarise(results, opts)
    (out_dir / f"{stem}.json").write_text(json.dumps(_jsonable(results), indent=1) + "\n")
    (out_dir / f"{stem}.md").write_text(render_markdown(results))

  _log(f"{name}: {info['cpu_model']}, {info['device_kind']}; task {opts.task}; algos {opts.algos}; "
       f"seeds {opts.seeds}; sections {opts.sections}; writing {out_dir / stem}.json/.md")
  from mqes_jax.envs import make_task
  from mqes_jax.train import make_trainer

  task = make_task(opts.task, 100, opts.physics_iterations, opts.physics_ls_iterations)
  shapes = {"obs_size": task.obs_size, "action_size": task.action_size}
  results["task_shapes"] = shapes

  def section(key, fn):
    if key not in opts.sections:
      return
    _log(f"section {key}")
    t = _now()
    meter = CpuMeter()
    try:
      results[key] = fn()
    except Exception as e:  # noqa: BLE001 - one failing section must not lose the others
      results[key] = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=12)}
      _log(f"section {key} FAILED: {results[key]['error']}")
    if isinstance(results[key], dict):
      results[key]["section_wall_s"] = _now() - t
      results[key]["section_cpu"] = meter.read()
    save()

  section("matmul", lambda: bench_matmul(opts, shapes))
  section("env", lambda: bench_env(opts, task))
  section("buffer", lambda: bench_buffer(opts, make_trainer(_config(opts, "sac", capacity=1000)).transition_spec))
  section("actions", lambda: bench_actions(opts))
  section("update", lambda: bench_update(opts, results.get("matmul")))
  section("eval", lambda: bench_eval(opts))
  section("brax", lambda: bench_brax(opts, task))
  section("train", lambda: bench_train(opts, save, results))
  save()
  md = render_markdown(results)
  print(md)
  _log(f"wrote {out_dir / stem}.json and {out_dir / stem}.md in {_now() - t_start:.0f}s")
  return 0


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m benchmarks.bench", description=HELP)
  add_arguments(parser)
  return run(parser.parse_args(argv))


if __name__ == "__main__":
  sys.exit(main())
