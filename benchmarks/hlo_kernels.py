"""Kernels per call of a compiled XLA module, from its optimized HLO text (an ``--xla_dump_to`` file).

    python -m benchmarks.hlo_kernels module_0148.jit_roll.sm_90_gpu_after_optimizations.txt

A latency-bound GPU program costs about (kernels launched) x (a few microseconds), so this counts the
instructions that launch work (fusions, custom calls, copies, ...; not parameters, constants, tuples,
bitcasts) in each computation, and multiplies loop bodies by their trip count. XLA records the trip
count of counted loops (``known_trip_count``); a loop without one (a ``while_loop`` that stops on a
condition, such as MJX's solver) is counted at ``--unknown-trips`` iterations and listed, so its
share can be read per iteration. Conditionals count their largest branch. On a GPU every iteration of
an uncounted loop and every conditional also waits for its predicate on the host.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections import Counter
from pathlib import Path

# Instructions that launch no kernel of their own.
FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "partition-id",
        "replica-id", "opt-barrier", "add-dependency"}
CONTROL = {"while", "conditional", "call"}

_COMPUTATION = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?[\w.\-]+\s*=\s*.*?\s([a-z][a-z0-9\-]*)\(")


def parse(text: str) -> tuple[dict[str, list[str]], str]:
  """Computation name -> its instruction lines; and the entry computation's name."""
  comps: dict[str, list[str]] = {}
  entry, current = None, None
  for line in text.splitlines():
    if current is None:
      m = _COMPUTATION.match(line)
      if m and "=" not in line.split("{")[0].split("(")[0]:
        current = m.group(2)
        comps[current] = []
        if m.group(1):
          entry = current
      continue
    if line.strip() == "}":
      current = None
    else:
      comps[current].append(line)
  if entry is None:
    raise ValueError("no ENTRY computation found: is this an HLO text dump?")
  return comps, entry


def _opcode(line: str) -> str | None:
  m = _INSTRUCTION.match(line)
  return m.group(1) if m else None


def _refs(line: str, key: str) -> list[str]:
  m = re.search(key + r"=\{?([^}]*?)\}?(?:,\s*[a-z_]+=|$)", line)
  if not m:
    return []
  return [r.strip().lstrip("%") for r in m.group(1).split(",") if r.strip()]


class KernelCounter:
  def __init__(self, comps: dict[str, list[str]], unknown_trips: int):
    self.comps, self.unknown_trips = comps, unknown_trips
    self.memo: dict[str, float] = {}
    self.loops: list[dict] = []
    self.opcodes: Counter = Counter()

  def kernels(self, name: str, multiplier: float = 1.0) -> float:
    """Kernels launched by one call of computation ``name`` (loops and branches expanded)."""
    total = 0.0
    for line in self.comps.get(name, []):
      op = _opcode(line)
      if op is None or op in FREE:
        continue
      if op == "while":
        body, cond = _refs(line, "body")[0], _refs(line, "condition")[0]
        m = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
        trips = int(m.group(1)) if m else None
        per_iter = self.kernels(body, multiplier * (trips or self.unknown_trips)) + self.kernels(cond, 0)
        self.loops.append({"body": body, "trips": trips, "kernels_per_iteration": per_iter})
        total += per_iter * (trips if trips is not None else self.unknown_trips)
      elif op == "conditional":
        branches = _refs(line, "branch_computations") or (_refs(line, "true_computation")
                                                           + _refs(line, "false_computation"))
        total += 1 + max((self.kernels(b, multiplier) for b in branches), default=0)
      elif op == "call":
        total += sum(self.kernels(c, multiplier) for c in _refs(line, "to_apply"))
      else:
        if multiplier:
          self.opcodes[op] += multiplier
        total += 1
    return total


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m benchmarks.hlo_kernels", description=__doc__.split("\n")[0])
  parser.add_argument("hlo", help="optimized HLO text (*after_optimizations.txt)")
  parser.add_argument("--unknown-trips", type=int, default=1,
                      help="iterations assumed for loops XLA has no trip count for (default 1: per iteration)")
  parser.add_argument("--top", type=int, default=12, help="opcodes to list")
  ns = parser.parse_args(argv)
  path = Path(ns.hlo)
  if not path.is_file():
    parser.error(f"no such file: {path}")
  try:
    comps, entry = parse(path.read_text())
  except ValueError as e:
    parser.error(str(e))
  c = KernelCounter(comps, ns.unknown_trips)
  total = c.kernels(entry)
  print(f"{path.name}: about {total:,.0f} kernel launches per call "
        f"(loops without a trip count at {ns.unknown_trips} iteration(s) each)")
  for loop in c.loops:
    trips = loop["trips"] if loop["trips"] is not None else f"unknown (counted {ns.unknown_trips})"
    print(f"  loop {loop['body']}: {loop['kernels_per_iteration']:,.0f} kernels per iteration, trips {trips}")
  print("  launches by opcode: " + ", ".join(f"{op} {n:,.0f}" for op, n in c.opcodes.most_common(ns.top)))
  return 0


if __name__ == "__main__":
  sys.exit(main())
