"""Table 3's programs on this machine: each compiled as its sweep run compiles it, a few of its
chunks timed, and the minutes the whole program would take.

  python -m benchmarks.table3_projection [--sweep experiments/table3_gym.toml] [--tasks T,T ...]
      [--algo-groups "sac,dsac,mqes_g,mqes_q"] [--seeds 10] [--out DIR] [--gradient-steps]

One row per program (a task, or a task and its sparse variant, with a group of algorithms): its
members, steps, compile seconds, ms per loop iteration in warm-up and in training, seconds per
evaluation, and the projected minutes.
Timed, in chunks of ``--epochs-per-chunk`` epochs (one compile serves them all; the cost of a
loop iteration does not depend on the chunk's length): warm-up chunks and a training chunk with
no evaluation in them, and the run's last chunk, whose epochs are all evaluated under Table 3's
schedule (``eval_final_epochs``). They give the cost of a warm-up epoch, of a training epoch and
of one evaluation; the projection prices the run's epochs and evaluations by them, plus the
compile. For the ``mujoco`` backend, the host's share (``Batch.step`` with the post-constraint
pass, timed inside the host call) is recorded per chunk; ``--gradient-steps`` also times the
members' gradient steps alone (vmapped, 100 in a scan): the rest of a training iteration is the
policies, the buffer, the callback's round trip and the metrics.

Every chunk starts from the members' initial states, with untrained policies; their replay
buffers are counted full, so that minibatches gather from the whole buffer. It is neither bound
of a real run: on an H100, real runs took 1.05-1.75 times the projected rates
(``benchmarks/results/table3-real-rates-h100-20261222/``, buffers then counted empty), and an Ant
run that got faster as it learned 0.70 times its full-buffer projection; the same projection ran
1.65-1.82 times faster on another machine's host
(``benchmarks/results/table3-projection-full-buffer-h100-20261222/``). Plan device time by a real
run's chunk lines on the block's own host (``benchmarks.chunk_lines``), which also give each
chunk's host physics by simulations per call.

Rows are merged into ``DIR/projection.json`` (by program), so the programs can be measured over
several device calls; ``total_device_minutes`` sums the rows there, or with ``--lane`` (programs
timed in processes running at once, one sequence of programs per lane) takes the longest lane.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mqes_jax import replay_buffer
from mqes_jax.atomic_files import atomic_write_text
from mqes_jax.envs.physics import host_batches
from mqes_jax.members import grid_members, member_inputs
from mqes_jax.runner import member_program, to_host
from mqes_jax.sweep import load_sweep, parse_settings
from mqes_jax.train import evaluation_due

DEFAULT_SWEEP = "experiments/table3_gym.toml"


def card_name() -> str:
  """``h100``, ``h200``, ... from the first device's kind (``cpu`` on a CPU)."""
  kind = jax.devices()[0].device_kind.lower()
  for word in kind.replace("-", " ").split():
    if word[:1] in "abhlv" and word[1:].isdigit():
      return word
  return "cpu" if jax.default_backend() == "cpu" else kind.replace(" ", "_")


def _evaluations(config, first_epoch: int = 0, epochs: int | None = None) -> int:
  """Evaluations the schedule makes in ``epochs`` epochs from ``first_epoch`` (None: a chunk's)."""
  epochs = config.chunk_epochs if epochs is None else epochs
  return sum(bool(evaluation_due(config, e)) for e in range(first_epoch, first_epoch + epochs))


def _gradient_step_ms(trainer, states, iterations: int = 100) -> float:
  """ms per loop iteration of the members' gradient steps alone (num_envs each), vmapped."""
  config = trainer.config

  def one(state, key):
    buffer = state.buffer
    carry = state.replace(buffer=None)

    def body(s, k):
      k_sample, k_update = jax.random.split(k)
      batch = replay_buffer.sample(buffer, k_sample, config.batch_size)
      s, _ = trainer.update(s.replace(buffer=buffer), batch, k_update)
      return s.replace(buffer=None), None

    carry, _ = jax.lax.scan(body, carry, jax.random.split(key, iterations * config.num_envs))
    return carry.actor_params

  run = jax.jit(lambda s, k: jax.vmap(one)(s, jax.random.split(k, jax.tree.leaves(s.key)[0].shape[0])))
  compiled = run.lower(states, jax.random.key(0)).compile()
  jax.block_until_ready(compiled(states, jax.random.key(1)))
  t = time.perf_counter()
  jax.block_until_ready(compiled(states, jax.random.key(2)))
  return 1e3 * (time.perf_counter() - t) / iterations


def epoch_costs(warm: dict, train: dict, last: dict, epochs_per_chunk: int):
  """(s per warm-up epoch, s per training epoch, s per evaluation) from three timed chunks of
  ``epochs_per_chunk`` epochs: a warm-up one, a training one and the run's last, each
  {"seconds", "evaluations"}. An evaluation's cost is the last chunk's excess over the training
  chunk per extra evaluation; None when both hold as many (every epoch evaluated: the epochs'
  costs include it)."""
  extra = last["evaluations"] - train["evaluations"]
  eval_s = (last["seconds"] - train["seconds"]) / extra if extra else None
  per_eval = eval_s or 0.0
  return ((warm["seconds"] - warm["evaluations"] * per_eval) / epochs_per_chunk,
          (train["seconds"] - train["evaluations"] * per_eval) / epochs_per_chunk, eval_s)


def run_seconds(config, warm_epoch_s: float, train_epoch_s: float, eval_s: float | None) -> float:
  """The whole run's seconds, compile aside: each epoch at its kind's cost, plus each evaluation
  its schedule makes (none apart when ``eval_s`` is None: they are in the epochs' costs)."""
  evaluations = _evaluations(config, 0, config.num_epochs)
  return (config.warmup_epochs * warm_epoch_s
          + (config.num_epochs - config.warmup_epochs) * train_epoch_s
          + (evaluations * eval_s if eval_s is not None else 0.0))


class CompiledProgram(NamedTuple):
  config: Any
  """The cell's config, for chunks of the epochs asked for."""
  members: int
  trainer: Any
  states: Any
  """The members' initial states."""
  compiled: Any
  """``compiled(states, first_epoch) -> (states, metrics)``: one chunk."""
  host: Any
  """The ``mujoco`` backend's host side (its timers), or None."""
  compile_s: float


def _as_if_filled(states, capacity: int):
  """The states with every replay buffer counted full (its rows still zeros), so that a gradient
  step's minibatch gathers rows spread over the whole buffer, as a real run's does, instead of
  row 0 again and again."""
  buffer = states.buffer
  return states.replace(buffer=buffer.replace(size=jnp.full_like(buffer.size, capacity)))


def compile_program(cell, epochs_per_chunk: int, log=print) -> CompiledProgram:
  """``cell``'s program built as the sweep builds it, but for chunks of ``epochs_per_chunk``,
  with its members' initial states, compiled."""
  config = dataclasses.replace(cell.config, epochs_per_chunk=epochs_per_chunk)
  members = grid_members(config, cell.grid)
  t0 = time.perf_counter()
  program = member_program(config, cell.grid, len(members), log=log)
  states = _as_if_filled(program.init(*member_inputs(config, members)), config.capacity)
  compiled = program.chunk.lower(states, jnp.int32(0)).compile()
  return CompiledProgram(config, len(members), program.trainer, states, compiled,
                         host_batches(program.trainer.task.env), time.perf_counter() - t0)


def measure_program(cell, epochs_per_chunk: int, gradient_steps: bool = False, log=print) -> dict:
  """Compiles ``cell``'s program as the sweep does (but for chunks of ``epochs_per_chunk``),
  times its chunks and projects its minutes."""
  config, n, trainer, states, compiled, host, compile_s = compile_program(cell, epochs_per_chunk, log)
  iterations = config.chunk_epochs * config.iterations_per_epoch
  timed = []

  def run_chunk(kind, first_epoch):
    nonlocal states
    before = dict(host.host_seconds) if host else {}
    sims = host.simulations_stepped if host else 0
    t = time.perf_counter()
    states, metrics = compiled(states, jnp.int32(first_epoch))
    to_host(metrics)
    seconds = time.perf_counter() - t
    row = {"kind": kind, "first_epoch": first_epoch, "seconds": round(seconds, 3),
           "ms_per_iteration": round(1e3 * seconds / iterations, 3),
           "evaluations": _evaluations(config, first_epoch)}
    if host:
      row["host_ms_per_iteration"] = {k: round(1e3 * (host.host_seconds[k] - before[k]) / iterations, 3)
                                      for k in before}
      row["simulations_per_iteration"] = round((host.simulations_stepped - sims) / iterations, 1)
    log(f"  {kind} chunk at epoch {first_epoch}: {row['ms_per_iteration']} ms per iteration"
        + (f" (host {row['host_ms_per_iteration']['step']} ms)" if host else ""))
    timed.append(row)
    return row

  e = config.chunk_epochs
  starts = range(0, config.num_epochs - e + 1, e)
  fewest = lambda firsts: sorted(firsts, key=lambda f: _evaluations(config, f))
  warm_starts = sorted(fewest([f for f in starts if f + e <= config.warmup_epochs])[:2])
  train_starts = [f for f in starts if config.warmup_epochs <= f < config.num_epochs - e]
  if not warm_starts or not train_starts:
    raise ValueError(f"{cell.name}: needs a warm-up chunk and a training chunk before the last; "
                     "choose a smaller --epochs-per-chunk")
  warm = [run_chunk("warmup", f) for f in warm_starts][-1]  # the first carries one-time costs
  quiet = fewest(train_starts)
  train = run_chunk("training", [f for f in quiet if _evaluations(config, f) == _evaluations(
      config, quiet[0])][len(quiet) // 4])
  last = run_chunk("last", config.num_epochs - e)
  warm_epoch_s, train_epoch_s, eval_s = epoch_costs(warm, train, last, e)
  projected_s = compile_s + run_seconds(config, warm_epoch_s, train_epoch_s, eval_s)
  row = {
      "program": cell.name,
      "members": n,
      "steps": config.steps,
      "warmup_steps": config.warmup_epochs * config.steps_per_epoch,
      "gym_version": config.gym_version,
      "eval_every": config.eval_every,
      "eval_final_epochs": config.eval_final_epochs,
      "evaluations": _evaluations(config, 0, config.num_epochs),
      "compile_s": round(compile_s, 1),
      "warmup_ms_per_iteration": round(1e3 * warm_epoch_s / config.iterations_per_epoch, 3),
      "training_ms_per_iteration": round(1e3 * train_epoch_s / config.iterations_per_epoch, 3),
      "evaluation_s": round(eval_s, 4) if eval_s is not None else None,
      "warmup_epoch_s": round(warm_epoch_s, 4),
      "training_epoch_s": round(train_epoch_s, 4),
      "projected_minutes": round(projected_s / 60, 2),
      "timed_chunks": timed,
  }
  if gradient_steps:
    row["gradient_steps_ms_per_iteration"] = round(_gradient_step_ms(trainer, states), 3)
    log(f"  gradient steps alone: {row['gradient_steps_ms_per_iteration']} ms per iteration")
  log(f"{cell.name} ({n} members): compile {compile_s:.0f}s, warm-up {row['warmup_ms_per_iteration']} "
      f"ms, training {row['training_ms_per_iteration']} ms per iteration -> {row['projected_minutes']} min")
  del states
  return row


def write_projection(out: Path, rows: list[dict], meta: dict) -> dict:
  """Merges ``rows`` and ``meta`` into ``out/projection.json`` (atomically); returns its content."""
  out.mkdir(parents=True, exist_ok=True)
  data = merge_rows(out / "projection.json", rows, meta)
  atomic_write_text(out / "projection.json", json.dumps(data, indent=2) + "\n")
  return data


def lane_minutes(rows: list[dict]) -> float:
  """Device minutes of ``rows``: their programs one after another in each lane (``row["lane"]``,
  default 0), the lanes at once (each row timed while the other lanes ran)."""
  lanes: dict[int, float] = {}
  for r in rows:
    lanes[r.get("lane", 0)] = lanes.get(r.get("lane", 0), 0.0) + r["projected_minutes"]
  return round(max(lanes.values()), 1)


def merge_rows(path: Path, rows: list[dict], meta: dict) -> dict:
  """``path``'s projection with ``rows`` in place of those of the same programs and labels.

  ``total_device_minutes`` and ``longest_program_minutes`` are those of the unlabelled rows (the
  sweep as it is), priced by ``lane_minutes``; labelled rows (e.g. ``before``: other settings, for
  comparison) are totalled apart, per label, in ``minutes_by_label``."""
  data = json.loads(path.read_text()) if path.exists() else {"programs": []}
  key = lambda r: (r["program"], r.get("label", ""))
  keep = [r for r in data["programs"] if key(r) not in {key(x) for x in rows}]
  data["programs"] = keep + rows
  data.update(meta)
  by_label: dict[str, list[dict]] = {}
  for r in data["programs"]:
    by_label.setdefault(r.get("label", ""), []).append(r)
  current = by_label.pop("", [])
  data["total_device_minutes"] = lane_minutes(current) if current else None
  data["longest_program_minutes"] = max(r["projected_minutes"] for r in current) if current else None
  data["minutes_by_label"] = {label: {"total": lane_minutes(rs),
                                      "longest": max(r["projected_minutes"] for r in rs)}
                              for label, rs in sorted(by_label.items())}
  return data


def fastest_label(minutes_by_label: dict[str, dict], baseline: str = "plain", margin: float = 0.1) -> str:
  """The label of ``minutes_by_label`` (a projection.json's) with the fewest projected minutes,
  if it beats ``baseline``'s by at least ``margin`` of them; else ``baseline`` (also when no
  label was measured). A projection of one program varies by about 10% between runs on one
  machine (benchmarks/results/overlap-physics-h200-20261225/), so a smaller lead is noise."""
  measured = {k: v["total"] for k, v in minutes_by_label.items() if v.get("total")}
  if not measured:
    return baseline
  best = min(measured, key=measured.get)
  base = measured.get(baseline)
  return best if base is None or measured[best] <= (1 - margin) * base else baseline


def program_specs(task_sets: list[str] | None, algo_groups: str | None) -> list[tuple[list | None, list | None]]:
  """(tasks, algos) of each program to measure: each task set (comma-separated; ``TASKS:ALGOS``
  gives that set its own comma-separated algorithms, one program) with each of ``algo_groups``
  (space-separated groups; None: the sweep's algorithms in one program)."""
  groups = [g.split(",") for g in algo_groups.split()] if algo_groups else [None]
  specs = []
  for spec in task_sets or [None]:
    if spec is not None and ":" in spec:
      tasks, algos = spec.split(":", 1)
      specs.append((tasks.split(","), algos.split(",")))
    else:
      specs += [(spec.split(",") if spec else None, algos) for algos in groups]
  return specs


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--sweep", default=DEFAULT_SWEEP)
  parser.add_argument("--tasks", nargs="*", default=None,
                      help="task sets, each comma-separated, one program each (default: every task "
                           "of the sweep); TASKS:ALGOS gives a set its own algorithms")
  parser.add_argument("--algo-groups", default=None,
                      help="space-separated groups of comma-separated algorithms, each one program "
                           "(default: all of the sweep's algorithms in one)")
  parser.add_argument("--seeds", type=int, default=None)
  parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                      help="a setting over the sweep's, e.g. eval_every=1 (repeatable)")
  parser.add_argument("--lane", type=int, default=None,
                      help="marks rows timed while other lanes (processes) ran at once: the total "
                           "is then the longest lane's")
  parser.add_argument("--label", default="",
                      help="marks rows measured with other settings (e.g. 'before'): they are "
                           "totalled apart from the sweep's own")
  parser.add_argument("--out", default=None,
                      help="folder of projection.json (default benchmarks/results/table3-projection-<card>-<date>)")
  parser.add_argument("--epochs-per-chunk", type=int, default=5,
                      help="epochs per timed chunk (default 5; the per-iteration cost does not depend on it)")
  parser.add_argument("--merge", nargs="*", default=None, metavar="JSON",
                      help="only merge these projection.json files' rows into --out's, then exit")
  parser.add_argument("--gradient-steps", action="store_true", help="also time the gradient steps alone")
  parser.add_argument("--fastest", default=None, metavar="JSON",
                      help="only print the label of this projection.json that projects fewest minutes, "
                           "if it is --margin ahead of 'plain' (else 'plain'), then exit")
  parser.add_argument("--margin", type=float, default=0.1)
  ns = parser.parse_args(argv)
  if ns.fastest is not None:
    print(fastest_label(json.loads(Path(ns.fastest).read_text())["minutes_by_label"], margin=ns.margin))
    return 0
  today = datetime.date.today()
  out = Path(ns.out or f"benchmarks/results/table3-projection-{card_name()}-{today:%Y%m%d}")
  if ns.merge is not None:
    if not ns.out:
      parser.error("--merge needs --out")
    for path in ns.merge:
      other = json.loads(Path(path).read_text())
      meta = {k: v for k, v in other.items()
              if k not in ("programs", "total_device_minutes", "longest_program_minutes",
                           "minutes_by_label")}
      write_projection(out, other["programs"], meta)
    print(json.dumps({k: v for k, v in json.loads((out / "projection.json").read_text()).items() if k != "programs"}))
    return 0
  rows, data = [], {}
  for tasks, algos in program_specs(ns.tasks, ns.algo_groups):
    sweep = load_sweep(ns.sweep, {"tasks": tasks, "algos": algos, "seeds": ns.seeds,
                                  "share_programs": True, **parse_settings(ns.set)})
    for cell in sweep.cells:
      row = measure_program(cell, ns.epochs_per_chunk, ns.gradient_steps)
      row["label"] = ns.label
      row["settings"] = ns.set
      if ns.lane is not None:
        row["lane"] = ns.lane
      rows.append(row)
      meta = {"card": card_name(), "device_kind": jax.devices()[0].device_kind,
              "host_cores": os.cpu_count(), "date": today.isoformat(), "jax": jax.__version__,
              "python": platform.python_version(), "sweep": ns.sweep,
              "command": "python -m benchmarks.table3_projection " + " ".join(sys.argv[1:] if argv is None else argv)}
      data = write_projection(out, rows, meta)  # after each program: a cut call keeps the rest
  print(json.dumps({k: v for k, v in data.items() if k != "programs"}))
  return 0 if all(math.isfinite(r["projected_minutes"]) for r in rows) else 1


if __name__ == "__main__":
  sys.exit(main())
