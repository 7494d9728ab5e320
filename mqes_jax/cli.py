"""``mqes-jax``: command-line entry. Flags are generated from the config dataclasses, so every
default and help text is defined once, in ``mqes_jax/config.py``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import types
import typing
from collections.abc import Sequence
from typing import Any

from mqes_jax.run_folder import CHECKPOINT_EVERY_S, CHECKPOINT_HELP

DEFAULT_OUT = "runs/default"

# Subcommands that live in their own modules: each module defines
# ``add_arguments(parser)`` and ``run(namespace) -> exit code``, and ``HELP`` (one line).
PLUGIN_COMMANDS = {
    "calibrate-sparse": "mqes_jax.envs.calibration",
    "sweep": "mqes_jax.sweep",
    "report": "mqes_jax.report",
    "bench": "benchmarks.bench",
}


def _escape_percent(text: str) -> str:
  """argparse %-formats help strings; docstrings say "99.9%" literally."""
  return text.replace("%", "%%")


def _put_checkout_on_path() -> None:
  """``benchmarks/`` is not installed with the package: in an editable install (a checkout),
  make it importable wherever the console script is called from."""
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  if os.path.isfile(os.path.join(root, "benchmarks", "bench.py")) and root not in sys.path:
    sys.path.append(root)


_UNIONS = (typing.Union, types.UnionType)  # Optional[T] and T | None


def _parse_value(kind, text: str):
  origin = typing.get_origin(kind)
  args = typing.get_args(kind)
  if origin in _UNIONS and type(None) in args:  # T | None
    if text.lower() in ("none", "auto"):
      return None
    return _parse_value(next(a for a in args if a is not type(None)), text)
  if origin is tuple:
    return tuple(int(x) for x in text.replace("x", ",").split(",") if x)
  if kind is bool:
    if text.lower() not in ("true", "false", "1", "0"):
      raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return text.lower() in ("true", "1")
  return kind(text)


def _field_types(cls) -> dict[str, Any]:
  return typing.get_type_hints(cls)


def _parser_of(kind):
  """``text -> value`` for a field of type ``kind``, named after the type, so that argparse's
  message reads "invalid float value: 'abc'"."""
  base = kind
  if typing.get_origin(kind) in _UNIONS:  # T | None: named T
    base = next(a for a in typing.get_args(kind) if a is not type(None))
  parse = lambda text: _parse_value(kind, text)
  parse.__name__ = getattr(typing.get_origin(base) or base, "__name__", "setting")
  return parse


def _add_dataclass_flags(parser, cls, group_name: str | None = None):
  from mqes_jax.config import field_docs
  from mqes_jax.ranges import field_ranges

  docs = field_docs(cls)
  ranges = field_ranges(cls)
  hints = _field_types(cls)
  group = parser.add_argument_group(group_name) if group_name else parser
  for f in dataclasses.fields(cls):
    if dataclasses.is_dataclass(hints[f.name]):
      continue
    kind = hints[f.name]
    default = f.default if f.default is not dataclasses.MISSING else None
    valid = ranges.get(f.name)  # names (tasks, algorithms) are listed by their own commands
    valid = f"valid: {valid.describe()}; " if valid and valid.kind != "named" else ""
    group.add_argument(
        f"--{f.name.replace('_', '-')}", dest=f.name, default=argparse.SUPPRESS, metavar=f.name.upper(),
        type=_parser_of(kind),
        help=_escape_percent(f"{docs.get(f.name, '')} ({valid}default: {default})"))


def _config_from_args(ns: argparse.Namespace):
  from mqes_jax.config import config_from_flat, flat_field_names

  names = flat_field_names()
  return config_from_flat({k: v for k, v in vars(ns).items() if k in names})


class _Parser(argparse.ArgumentParser):
  """Bad arguments are one line (argparse's default prints the whole usage first), exit code 2."""

  def error(self, message):
    self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
  from mqes_jax.config import LearningHyperparams, TrainConfig
  from mqes_jax.exploration import ExplorationSettings

  parser = _Parser(prog="mqes-jax", description=(
      "MQES and its baselines (SAC, DSAC, OAC, DOAC) on the paper's MuJoCo tasks: Gymnasium's v5 "
      "or gym's v2 definitions, on MuJoCo C or MJX, and Brax's MJX versions."))
  sub = parser.add_subparsers(dest="command")

  train = sub.add_parser("train", help="train one configuration over one or more seeds",
                         description="Train; with no arguments runs the default job (a few minutes on a CPU).")
  _add_dataclass_flags(train, TrainConfig)
  _add_dataclass_flags(train, LearningHyperparams, "learning hyperparameters (traced)")
  _add_dataclass_flags(train, ExplorationSettings, "exploration step (oac, doac, mqes_g, mqes_q)")
  train.add_argument("--out", default=None, help=f"output directory (default: {DEFAULT_OUT}/TASK-ALGO)")
  train.add_argument("--overwrite", action="store_true",
                     help="start afresh: move the run --out holds, if any, aside to "
                          "OUT/.replaced/N (without it, a run with other settings is refused)")
  train.add_argument("--no-progress", action="store_true", help="no progress bar")
  train.add_argument("--checkpoint-every", type=float, default=CHECKPOINT_EVERY_S, metavar="SECONDS",
                     help=CHECKPOINT_HELP)

  import importlib

  _put_checkout_on_path()
  for name, module_name in PLUGIN_COMMANDS.items():
    try:
      module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
      if e.name not in (module_name, module_name.rsplit(".", 1)[0]):
        raise
      continue  # e.g. benchmarks/ is not installed with the package
    p = sub.add_parser(name, help=_escape_percent(module.HELP), description=module.HELP)
    module.add_arguments(p)
    p.set_defaults(plugin=module)

  sub.add_parser("tasks", help="list the tasks")
  sub.add_parser("algos", help="list the algorithms")
  return parser


def cmd_train(ns) -> int:
  from mqes_jax.errors import UserError
  from mqes_jax.runner import train_run

  config = _config_from_args(ns).validate()  # a UserError names every bad setting
  every = ns.checkpoint_every
  if not every >= 0:  # NaN too
    raise UserError(f"--checkpoint-every must be a number of seconds >= 0, got {every}")
  out = ns.out or os.path.join(DEFAULT_OUT, f"{config.task}-{config.algo}")
  print(f"training {config.algo} on {config.task}: {config.seeds} seed(s) x {config.steps:,} steps -> {out}",
        file=sys.stderr)
  result = train_run(config, out, progress=not ns.no_progress,
                     log=lambda m: print(m, file=sys.stderr), overwrite=ns.overwrite,
                     checkpoint_every_s=every)
  summary = result.summary
  print(f"results: {out}/metrics.csv (per-epoch metrics), {out}/config.json, {out}/summary.json",
        file=sys.stderr)
  print(json.dumps(summary))
  return 0


def main(argv: Sequence[str] | None = None) -> int:
  """Runs a subcommand. A ``UserError`` (a bad setting, file or folder) is printed as one line,
  with exit code 2 and no traceback; any other exception is a bug and keeps its traceback."""
  from mqes_jax.errors import UserError

  parser = build_parser()
  argv = list(sys.argv[1:] if argv is None else argv)
  if not argv:
    argv = ["train"]
  ns = parser.parse_args(argv)
  try:
    return _dispatch(parser, ns)
  except UserError as e:
    print(f"mqes-jax {ns.command}: error: {' '.join(str(e).split())}", file=sys.stderr)
    return 2


def _dispatch(parser, ns) -> int:
  if ns.command == "train":
    return cmd_train(ns)
  if ns.command == "tasks":
    from mqes_jax.envs import task_descriptions, task_spec

    print(f"{'task':28s} {'source':10s} {'backends':12s} description")
    for name, desc in task_descriptions().items():
      spec = task_spec(name)
      print(f"{name:28s} {spec.source:10s} {','.join(spec.backends) or '-':12s} {desc}")
    return 0
  if ns.command == "algos":
    from mqes_jax.algorithms import ALGORITHMS

    for a in ALGORITHMS.values():
      print(f"{a.name:8s} {a.description}")
    return 0
  if getattr(ns, "plugin", None) is not None:
    return int(ns.plugin.run(ns) or 0)
  parser.print_help()
  return 2


if __name__ == "__main__":
  sys.exit(main())
