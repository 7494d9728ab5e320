"""Where one loop iteration of a real Table 3 program spends its time on this machine: a profiler
trace of a training chunk, summarised per iteration.

  python -m benchmarks.program_profile --tasks gym_hopper,gym_sparse_hopper [--algos sac,dsac]
      [--sweep experiments/table3_gym.toml] [--epochs 1] [--out DIR]

The program is built and compiled as ``benchmarks.table3_projection`` builds it (the sweep's own),
run through its warm-up into training, and one chunk of ``--epochs`` training epochs (no
evaluation in them) is traced with ``jax.profiler``. ``DIR/profile-<program>.json`` then holds,
per loop iteration: the chunk's wall time; the host call's time (``Batch.step`` and the reading of
the fields, timed inside the call); and from the trace, for each device (GPU) stream, the kernels
and copies it ran, their count, their summed time, the time the device was busy (the union of their
intervals), and the kernels taking most of it by name; for the host, the events taking most of the
host threads' time. The trace itself is kept gzipped beside it (``jax.profiler.ProfileData`` reads
it back).
"""

from __future__ import annotations

import argparse
import datetime
import gzip
import json
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.table3_projection import DEFAULT_SWEEP, card_name, compile_program
from mqes_jax.atomic_files import atomic_write_text
from mqes_jax.runner import to_host
from mqes_jax.sweep import load_sweep
from mqes_jax.train import evaluation_due


def file_stem(cell) -> str:
  """A program's name as a file name: ``gym_hopper+gym_sparse_hopper/sac+dsac`` ->
  ``gym_hopper_gym_sparse_hopper_sac_dsac``."""
  return cell.name.replace("/", "_").replace("+", "_")


def busy_ns(intervals: list[tuple[float, float]]) -> float:
  """The length of the union of ``[start, end)`` intervals (ns)."""
  total, end = 0.0, -float("inf")
  for s, e in sorted(intervals):
    if e <= end:
      continue
    total += e - max(s, end)
    end = e
  return total


def summarise_trace(path: str, iterations: int, top: int = 25) -> dict:
  """Per loop iteration, from a ``.xplane.pb``: each device line's events (count, summed and busy
  time, the top ``top`` names by time) and the host threads' top events by time."""
  from jax.profiler import ProfileData

  data = ProfileData.from_file(path)
  devices, host = {}, defaultdict(lambda: [0, 0.0])
  per = lambda x: round(x / iterations, 3)
  for plane in data.planes:
    if plane.name.startswith("/device:"):
      for line in plane.lines:
        events = list(line.events)
        if not events:
          continue
        by_name = defaultdict(lambda: [0, 0.0])
        for e in events:
          by_name[e.name][0] += 1
          by_name[e.name][1] += e.duration_ns
        ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
        devices[f"{plane.name} {line.name}"] = {
            "events_per_iteration": per(len(events)),
            "summed_us_per_iteration": per(sum(e.duration_ns for e in events) / 1e3),
            "busy_us_per_iteration": per(busy_ns([(e.start_ns, e.start_ns + e.duration_ns)
                                                  for e in events]) / 1e3),
            "top": [{"name": n[:120], "per_iteration": per(c), "us_per_iteration": per(t / 1e3)}
                    for n, (c, t) in ranked],
        }
    elif plane.name.startswith("/host:CPU"):
      for line in plane.lines:
        for e in line.events:
          host[e.name][0] += 1
          host[e.name][1] += e.duration_ns
  ranked = sorted(host.items(), key=lambda kv: -kv[1][1])[:2 * top]
  return {"device_lines": devices,
          "host_top": [{"name": n[:120], "per_iteration": per(c), "us_per_iteration": per(t / 1e3)}
                       for n, (c, t) in ranked]}


def profile_program(cell, epochs: int, out: Path, python_tracer: bool = False, log=print) -> dict:
  """Compiles ``cell``'s program for chunks of ``epochs`` epochs, runs it into training, and
  traces one chunk with no evaluation in it."""
  config, members, _, states, compiled, host, _ = compile_program(cell, epochs, log)
  iterations = config.chunk_epochs * config.iterations_per_epoch
  first = next(f for f in range(config.warmup_epochs, config.num_epochs, epochs)
               if not any(evaluation_due(config, e) for e in range(f, f + epochs)))
  for start in (0, first):  # warm-up once (compiles nothing new), then the traced chunk's twin
    states, metrics = compiled(states, jnp.int32(start))
    to_host(metrics)
  trace_dir = Path(tempfile.mkdtemp(prefix="profile-"))
  before = dict(host.host_seconds) if host else {}
  t = time.perf_counter()
  options = jax.profiler.ProfileOptions()
  options.python_tracer_level = int(python_tracer)  # off: it slows the host call's Python
  with jax.profiler.trace(str(trace_dir), profiler_options=options):
    states, metrics = compiled(states, jnp.int32(first))
    to_host(metrics)
  seconds = time.perf_counter() - t
  pb = max(trace_dir.rglob("*.xplane.pb"))
  with open(pb, "rb") as src, gzip.open(out / f"trace-{file_stem(cell)}.xplane.pb.gz", "wb") as dst:
    shutil.copyfileobj(src, dst)
  summary = summarise_trace(str(pb), iterations)
  shutil.rmtree(trace_dir, ignore_errors=True)
  row = {"program": cell.name, "members": members, "first_epoch": first, "iterations": iterations,
         "traced_ms_per_iteration": round(1e3 * seconds / iterations, 3),
         "host_ms_per_iteration": ({k: round(1e3 * (host.host_seconds[k] - before[k]) / iterations, 3)
                                    for k in before} if host else None),
         **summary}
  log(f"{cell.name}: {row['traced_ms_per_iteration']} ms per traced iteration, host "
      f"{row['host_ms_per_iteration']}; device lines: "
      + "; ".join(f"{k}: {v['events_per_iteration']} events, busy {v['busy_us_per_iteration']} us"
                  for k, v in row["device_lines"].items()))
  return row


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--sweep", default=DEFAULT_SWEEP)
  parser.add_argument("--tasks", required=True, help="a task set, comma-separated: one program")
  parser.add_argument("--algos", default=None, help="comma-separated (default: the sweep's)")
  parser.add_argument("--seeds", type=int, default=None)
  parser.add_argument("--epochs", type=int, default=1, help="training epochs traced (default 1)")
  parser.add_argument("--python-tracer", action="store_true",
                      help="also trace Python calls (slows the host call; off by default)")
  parser.add_argument("--out", default=None,
                      help="folder (default benchmarks/results/program-profile-<card>-<date>)")
  ns = parser.parse_args(argv)
  today = datetime.date.today()
  out = Path(ns.out or f"benchmarks/results/program-profile-{card_name()}-{today:%Y%m%d}")
  out.mkdir(parents=True, exist_ok=True)
  sweep = load_sweep(ns.sweep, {"tasks": ns.tasks.split(","), "seeds": ns.seeds, "share_programs": True,
                                "algos": ns.algos.split(",") if ns.algos else None})
  for cell in sweep.cells:
    row = profile_program(cell, ns.epochs, out, ns.python_tracer)
    row |= {"card": card_name(), "device_kind": jax.devices()[0].device_kind, "date": today.isoformat(),
            "jax": jax.__version__,
            "command": "python -m benchmarks.program_profile " + " ".join(sys.argv[1:] if argv is None else argv)}
    atomic_write_text(out / f"profile-{file_stem(cell)}.json", json.dumps(row, indent=2) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
