"""Orbax checkpoints of a run: the full training state of every seed, plus the acting params.

Layout: ``RUN_DIR/checkpoints/<epochs done>/{state,params}`` through an orbax
``CheckpointManager`` (it writes to a temporary directory and renames, so a kill never leaves a
half-written checkpoint; only the newest is kept). ``state`` is the vmapped ``SeedState`` (actor,
critics, targets, optimiser states, temperature, replay buffer, environment state, keys,
counters); ``params`` holds only actor and critic parameters, for ``load_params``.
Typed PRNG keys are stored as their raw ``key_data`` and re-wrapped on restore.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp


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
      options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True, cleanup_tmp_directories=True),
      item_names=("state", "params"),
  )


def save(run_dir, epochs_done: int, states) -> None:
  """Saves the vmapped states after ``epochs_done`` epochs; blocks until the write is complete."""
  with _manager(run_dir) as manager:
    manager.save(
        epochs_done,
        args=ocp.args.Composite(
            state=ocp.args.StandardSave(keys_to_data(states)),
            params=ocp.args.StandardSave(keys_to_data(acting_params(states))),
        ),
    )
    manager.wait_until_finished()


def latest_epoch(run_dir) -> int | None:
  if not (Path(run_dir) / "checkpoints").exists():
    return None
  with _manager(run_dir) as manager:
    return manager.latest_step()


def restore_states(run_dir, like_states, epochs_done: int | None = None):
  """The full vmapped states, shaped like ``like_states`` (arrays or ShapeDtypeStructs)."""
  with _manager(run_dir) as manager:
    step = manager.latest_step() if epochs_done is None else epochs_done
    if step is None:
      raise FileNotFoundError(f"no checkpoint under {run_dir}/checkpoints")
    abstract = jax.eval_shape(keys_to_data, like_states)
    restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
  return data_to_keys(restored["state"], like_states), step


def restore_acting_params(run_dir, like_params) -> dict[str, Any]:
  with _manager(run_dir) as manager:
    step = manager.latest_step()
    if step is None:
      raise FileNotFoundError(f"no checkpoint under {run_dir}/checkpoints")
    abstract = jax.eval_shape(keys_to_data, like_params)
    restored = manager.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore(abstract)))
  return data_to_keys(restored["params"], like_params)
