"""Orbax checkpoints of a run: the full training state of every seed, plus the acting params.

Layout: ``RUN_DIR/checkpoints/<epochs done>/{state,params,digest}`` through an orbax
``CheckpointManager``. ``state`` is the vmapped ``SeedState`` (actor, critics, targets, optimiser
states, temperature, replay buffer, environment state, keys, counters); ``params`` holds only
actor and critic parameters, for ``load_params``; ``digest`` a checksum of every array of both.
A finished run keeps one checkpoint, its last epoch's, of params alone (it is not resumed).
Typed PRNG keys are stored as their raw ``key_data`` and re-wrapped on restore.

Damage is survivable: the two newest checkpoints are kept, and orbax writes each to a temporary
directory that it renames when complete, so a kill or a full disk mid-write leaves the previous
ones intact (where the disk could not hold a third, the older is deleted before the write, and the
newest is left); ``remove_unfinished`` removes the temporary when the run restarts. On resume, a
checkpoint that cannot be read, or whose arrays differ from their digest (a flipped byte reads
back without any error from TensorStore), is named in one line and set aside, and the previous
one is used (``restore_newest_readable``). What orbax, asyncio and TensorStore log meanwhile (a
traceback per array that failed to read) goes to ``RUN_DIR/recovery.log``, not the terminal.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import os
import shutil
import sys
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from mqes_jax.errors import UserError, one_line

KEEP = 2
"""Checkpoints kept: the newest, and the one to fall back to when the newest cannot be read."""
UNREADABLE = ".unreadable-checkpoints"
"""Where unreadable checkpoints are set aside (in the run folder): new ones must not rank below
them."""
RECOVERY_LOG = "recovery.log"
"""The run folder's log of what reading or cleaning up its checkpoints went through: the full
errors of an unreadable checkpoint, and what orbax and TensorStore logged meanwhile."""
UNFINISHED_MARK = ocp.path.atomicity_types.TMP_DIR_SUFFIX
"""In the name of the temporary folder of a checkpoint write that has not finished."""
_LIBRARY_LOGGERS = ("absl", "asyncio", "orbax", "tensorstore")
"""Loggers of the libraries under a checkpoint read (orbax logs through absl's)."""
_LOG = logging.getLogger("mqes_jax.checkpoint")
_LATE_ERRORS_FROM = ("asyncio", "orbax", "tensorstore")
"""Packages whose frames mark an unraisable error as left over from a failed checkpoint read."""


def _is_key(x) -> bool:
  return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def keys_to_data(tree) -> dict[str, Any]:
  """The tree as a flat dict {path: array} that orbax can store: typed keys become their raw
  key_data, and zero-size leaves (MJX keeps some) are left out and rebuilt on restore."""
  flat = {}
  for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
    if math.prod(x.shape) == 0:
      continue
    flat[jax.tree_util.keystr(path)] = jax.random.key_data(x) if _is_key(x) else x
  return flat


def data_to_keys(flat: dict[str, Any], like):
  """Inverse of ``keys_to_data``, shaped like ``like``."""
  leaves, treedef = jax.tree_util.tree_flatten_with_path(like)
  out = []
  for path, ref in leaves:
    name = jax.tree_util.keystr(path)
    if name not in flat:
      out.append(jnp.zeros(ref.shape, ref.dtype))
    elif _is_key(ref):
      out.append(jax.random.wrap_key_data(flat[name]))
    else:
      out.append(flat[name])
  return jax.tree_util.tree_unflatten(treedef, out)


def acting_params(states) -> dict[str, Any]:
  return {"actor": states.actor_params, "critic": states.critic_params}


def _manager(run_dir) -> ocp.CheckpointManager:
  return ocp.CheckpointManager(
      Path(run_dir).absolute() / "checkpoints",
      # Temporaries are removed by ``remove_unfinished`` once, before any manager opens: orbax's
      # own clean-up runs in the background of every manager, and two of them removing one
      # temporary at once log each other's missing files as errors.
      options=ocp.CheckpointManagerOptions(max_to_keep=KEEP, create=True,
                                           cleanup_tmp_directories=False),
      item_names=("state", "params", "digest"),
  )


def _words(x) -> jax.Array:
  """The bits of ``x`` as uint32 words (narrower types widened, 8-byte ones split in two)."""
  if x.dtype == jnp.bool_:
    x = x.astype(jnp.uint8)
  size = jnp.dtype(x.dtype).itemsize
  if size == 4:
    return jax.lax.bitcast_convert_type(x, jnp.uint32)
  if size < 4:
    return jax.lax.bitcast_convert_type(x, {1: jnp.uint8, 2: jnp.uint16}[size]).astype(jnp.uint32)
  return jax.lax.bitcast_convert_type(x, jnp.uint32)  # [..., size // 4]


@jax.jit
def _digests(flat: dict[str, jax.Array]) -> dict[str, jax.Array]:
  """A uint32 checksum per array: sum of word_i * (2654435761 i + 1) mod 2^32. The weights are
  odd, so any change of one word changes it; integer sums are exact in any order, so it does not
  depend on the devices or the sharding."""
  def one(x):
    w = _words(x)
    index = jnp.arange(w.size, dtype=jnp.uint32).reshape(w.shape)
    weights = index * jnp.uint32(2654435761) + jnp.uint32(1)
    return jnp.sum(w * weights, dtype=jnp.uint32)

  return {k: one(v) for k, v in flat.items()}


def digest(flat: dict[str, jax.Array]) -> dict[str, int]:
  return {k: int(np.asarray(v.addressable_data(0))) for k, v in _digests(flat).items()}


def save(run_dir, epochs_done: int, states, final: bool = False, make_room: bool = False) -> None:
  """Saves the vmapped states after ``epochs_done`` epochs; blocks until the write is complete.

  final: the run's last epoch; only the acting params are written (a finished run is not resumed,
  so its replay buffer is not kept), for ``restore_acting_params``. make_room: delete the
  checkpoints older than the newest first, so that the disk holds ``KEEP`` at most, the one being
  written included (``short_of_room`` says when; all processes must pass the same).
  """
  params = keys_to_data(acting_params(states))
  items = {"params": ocp.args.StandardSave(params)}
  digests = {"params": digest(params)}
  if not final:
    state = keys_to_data(states)
    items["state"] = ocp.args.StandardSave(state)
    digests["state"] = digest(state)
  with _manager(run_dir) as manager:
    if make_room:
      _delete_all_but_newest(manager, KEEP - 1)
    manager.save(epochs_done, args=ocp.args.Composite(**items, digest=ocp.args.JsonSave(digests)))
    manager.wait_until_finished()


def _free_bytes(path) -> int:
  return shutil.disk_usage(path).free


def short_of_room(run_dir, epochs_done: int) -> bool:
  """Whether the disk could not hold a state checkpoint at ``epochs_done`` beside the ``KEEP``
  kept (with a quarter to spare): a state is mostly its replay buffer, tens of GB for a large
  program, and its size on disk grows with the epochs done as the buffer fills, so the next is
  priced as the newest, scaled by the epochs."""
  epochs = all_epochs(run_dir)
  if len(epochs) < KEEP:
    return False
  newest = Path(run_dir) / "checkpoints" / str(epochs[-1])
  size = sum(f.stat().st_size for f in newest.rglob("*") if f.is_file())
  return _free_bytes(run_dir) < 1.25 * size * epochs_done / max(epochs[-1], 1)


def _delete_all_but_newest(manager, keep: int) -> None:
  steps = sorted(manager.all_steps())
  for old in steps[:max(len(steps) - keep, 0)]:
    manager.delete(old)


def keep_only_newest(run_dir) -> None:
  """Deletes every checkpoint but the newest (a finished run's: its final params)."""
  with _manager(run_dir) as manager:
    _delete_all_but_newest(manager, 1)


def holds_state(run_dir, epoch: int) -> bool:
  """False for a finished run's final checkpoint, which holds only the acting params."""
  return (Path(run_dir) / "checkpoints" / str(epoch) / "state").exists()


def all_epochs(run_dir) -> list[int]:
  """Epochs of the checkpoints kept, oldest first."""
  if not (Path(run_dir) / "checkpoints").exists():
    return []
  with _manager(run_dir) as manager:
    return sorted(manager.all_steps())


def latest_epoch(run_dir) -> int | None:
  epochs = all_epochs(run_dir)
  return epochs[-1] if epochs else None


@contextlib.contextmanager
def _quiet_asyncio():
  """A failed TensorStore read leaves futures whose errors asyncio logs at exit, several lines
  each; the failure itself is reported (and handled) by the caller."""
  logger = logging.getLogger("asyncio")
  level = logger.level
  logger.setLevel(logging.CRITICAL)
  try:
    yield
  finally:
    logger.setLevel(level)


@contextlib.contextmanager
def _logs_to(path: Path):
  """While the block runs, what orbax (through absl), asyncio, TensorStore and this module log
  goes to the file ``path`` (created only if something is logged), not to the terminal: a failed
  read logs a traceback per array, each repeating its TensorStore spec, and the caller has said
  what failed in one line."""
  handler = logging.FileHandler(path, delay=True)
  handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s: %(message)s"))
  loggers = [logging.getLogger(name) for name in (*_LIBRARY_LOGGERS, _LOG.name)]
  propagate = [logger.propagate for logger in loggers]
  for logger in loggers:
    logger.addHandler(handler)
    logger.propagate = False
  try:
    yield
  finally:
    gc.collect()  # the futures of failed reads log their errors when collected: now, not later
    for logger, before in zip(loggers, propagate, strict=True):
      logger.removeHandler(handler)
      logger.propagate = before
    handler.close()


class _LateReadErrors:
  """Sends the errors of a failed read's leftover work to the run's recovery log, one line each.

  When one array of a checkpoint fails to read, orbax closes its event loop while TensorStore
  still reads the others. As each finishes, on TensorStore's threads, at any later moment, it
  fails to hand back its result ("Event loop is closed": printed through ``sys.excepthook``), and
  its unfinished coroutine raises when collected (``sys.unraisablehook``); Python prints each,
  some with a TensorStore spec of ~60 lines, to stderr. Only these are diverted: any other error
  goes to the hook that was there."""

  def __init__(self):
    self.path: Path | None = None
    self._lock = threading.Lock()
    self._hooks = None

  def divert_to(self, path: Path) -> None:
    self.path = path
    if sys.unraisablehook != self._unraisablehook:  # not installed, or replaced since (pytest does)
      self._hooks = sys.excepthook, sys.unraisablehook
      sys.excepthook, sys.unraisablehook = self._excepthook, self._unraisablehook

  def stop(self) -> None:
    if self._hooks is not None:
      sys.excepthook, sys.unraisablehook = self._hooks
      self._hooks = None

  def _excepthook(self, kind, value, tb) -> None:
    frames = traceback.extract_tb(tb)
    closed_loop = (kind is RuntimeError and str(value) == "Event loop is closed" and frames
                   and f"{os.sep}asyncio{os.sep}" in frames[-1].filename)
    if closed_loop:
      self._write(kind, value)
    else:
      self._hooks[0](kind, value, tb)

  def _unraisablehook(self, unraisable) -> None:
    frames = traceback.extract_tb(unraisable.exc_traceback)
    if any(f"{os.sep}{lib}{os.sep}" in f.filename for f in frames for lib in _LATE_ERRORS_FROM):
      self._write(unraisable.exc_type, unraisable.exc_value)
    else:
      self._hooks[1](unraisable)

  def _write(self, kind, value) -> None:
    first = str(value).partition("\n")[0][:300]
    with self._lock, open(self.path, "a", encoding="utf-8") as f:
      f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} left over from a failed read: "
              f"{kind.__name__}: {first}\n")


_LATE_READ_ERRORS = _LateReadErrors()


def _log_path(run_dir) -> Path:
  """``RUN_DIR/recovery.log``; with several processes, one file each."""
  suffix = f".process_{jax.process_index()}" if jax.process_count() > 1 else ""
  return Path(run_dir) / f"{Path(RECOVERY_LOG).stem}{suffix}{Path(RECOVERY_LOG).suffix}"


def remove_unfinished(run_dir, log: Callable[[str], None] = print) -> list[Path]:
  """Removes the temporary folders of checkpoint writes that never finished (a run killed while
  saving leaves one: ``checkpoints/EPOCH.orbax-checkpoint-tmp``), saying so in one line; returns
  them. Their data was never complete, and an earlier checkpoint is intact. Call it where no other
  process writes the run folder, before any checkpoint manager opens it."""
  folder = Path(run_dir) / "checkpoints"
  unfinished = sorted(p for p in folder.glob(f"*{UNFINISHED_MARK}*")) if folder.is_dir() else []
  if not unfinished:
    return []
  with _logs_to(_log_path(run_dir)):
    for p in unfinished:
      _LOG.warning("removing %s: a checkpoint write that did not finish", p)
      if p.is_dir():
        shutil.rmtree(p)
      else:
        p.unlink()
  epochs = ", ".join(p.name.split(UNFINISHED_MARK)[0] for p in unfinished)
  log(f"removed {len(unfinished)} unfinished checkpoint write(s) in {folder} (epoch {epochs}): "
      f"the run stopped while saving; the earlier checkpoints are intact")
  return unfinished


def _recorded_digest(manager, step: int) -> dict | None:
  """Checkpoint ``step``'s digest, {item: {array name: checksum}} (None: written without one)."""
  if not (Path(manager.directory) / str(step) / "digest").exists():
    return None
  return manager.restore(step, args=ocp.args.Composite(digest=ocp.args.JsonRestore()))["digest"]


def _restore_item(run_dir, item: str, like, step: int | None):
  """Item ``item`` of checkpoint ``step`` (None: the newest), shaped like ``like``, checked
  against its digest where the checkpoint has one; (tree, step). Arrays that ``like`` has and the
  checkpoint's digest does not list (a state field added since it was written, whose initial
  value is zero) are zeros."""
  with _manager(run_dir) as manager, _quiet_asyncio():
    step = manager.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint under {run_dir}/checkpoints")
    abstract = jax.eval_shape(keys_to_data, like)
    recorded = _recorded_digest(manager, step)
    if recorded is not None:
      abstract = {k: v for k, v in abstract.items() if k in recorded[item]}
    restored = manager.restore(step, args=ocp.args.Composite(
        **{item: ocp.args.StandardRestore(abstract)}))[item]
  if recorded is not None:
    expected, found = recorded[item], digest(restored)
    bad = [k for k in found if expected.get(k) != found[k]]
    if bad or set(expected) != set(found):
      example = (bad or ["a missing one"])[0]
      raise ValueError(f"{len(bad)} array(s) differ from their checksum, e.g. {example}")
  return data_to_keys(restored, like), step


def restore_states(run_dir, like_states, epochs_done: int | None = None):
  """The full vmapped states, shaped like ``like_states`` (arrays or ShapeDtypeStructs)."""
  return _restore_item(run_dir, "state", like_states, epochs_done)


def restore_newest_readable(run_dir, like_states, log: Callable[[str], None] = print):
  """(states, epoch) of the newest checkpoint that reads back intact. Each one that does not is
  named in one line with the reason (its full error, and what orbax logged, go to
  ``RUN_DIR/recovery.log``), and once an older one has been read, set aside to
  ``RUN_DIR/.unreadable-checkpoints`` (new checkpoints must not rank below a broken one). When none
  can be read, raises ``UserError`` saying how to start afresh."""
  epochs = sorted(all_epochs(run_dir), reverse=True)
  if epochs and not holds_state(run_dir, epochs[0]) and len(epochs) > 1:
    # a final checkpoint whose run stopped before its summary: its last chunk is run again
    log(f"checkpoint {Path(run_dir) / 'checkpoints' / str(epochs[0])} holds only the final "
        f"params (the run stopped before writing its summary); resuming from epoch {epochs[1]}")
    with _manager(run_dir) as manager:
      manager.delete(epochs[0])
    epochs = epochs[1:]
  if not epochs:
    raise FileNotFoundError(f"no checkpoint under {run_dir}/checkpoints")
  details, reasons = _log_path(run_dir), []
  _LATE_READ_ERRORS.divert_to(details)  # kept once a read has failed: its leftovers come late
  for i, epoch in enumerate(epochs):
    path, failure = Path(run_dir) / "checkpoints" / str(epoch), None
    with _logs_to(details):
      try:
        states, _ = restore_states(run_dir, like_states, epoch)
      except Exception as e:  # noqa: BLE001 -- whatever fails to read makes this checkpoint unusable
        _LOG.error("checkpoint %s cannot be read", path, exc_info=e)
        failure = e
    if failure is not None:
      why = one_line(_root_cause(failure))
      reasons.append(f"epoch {epoch}: {why}")
      if i + 1 < len(epochs):
        log(f"checkpoint {path} cannot be read ({why}); trying the previous one (epoch "
            f"{epochs[i + 1]}); details in {details}")
      continue
    if i == 0:
      _LATE_READ_ERRORS.stop()
    for bad in epochs[:i]:
      _set_aside(run_dir, bad)
    return states, epoch
  raise UserError(f"no checkpoint in {Path(run_dir) / 'checkpoints'} can be read "
                  f"({'; '.join(reasons)}; details in {details}); pass --overwrite to move this "
                  f"run aside and start afresh")


def _root_cause(e: BaseException) -> BaseException:
  """TensorStore's own error (e.g. "Truncated Zstd-compressed stream") lies under orbax's."""
  while (e.__cause__ or e.__context__) is not None:
    e = e.__cause__ or e.__context__
  return e


def _set_aside(run_dir, epoch: int) -> None:
  if jax.process_index() == 0:
    target = Path(run_dir) / UNREADABLE / str(epoch)
    n = 1
    while target.exists():
      target, n = Path(run_dir) / UNREADABLE / f"{epoch}-{n}", n + 1
    target.parent.mkdir(parents=True, exist_ok=True)
    (Path(run_dir) / "checkpoints" / str(epoch)).rename(target)
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices(f"checkpoint {epoch} set aside")


def restore_acting_params(run_dir, like_params) -> dict[str, Any]:
  return _restore_item(run_dir, "params", like_params, None)[0]
