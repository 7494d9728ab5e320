"""A functional ring replay buffer: pure ``init / add / sample`` over a pytree state.

Insert writes one row in place (``dynamic_update_slice`` at the write index: O(1), never a roll
or a copy of the storage, provided the caller donates the state under jit); ``add_batch`` scatters
a few rows the same way. Sampling draws
uniformly from the filled rows only. Written for one seed; ``jax.vmap`` gives one buffer per seed.

A row marked not ``valid`` (``all_finite``: a NaN or inf in it) is not stored: one such row would
reach every minibatch that samples it, and its loss would turn the critic non-finite.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import chex
import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class BufferState:
  data: Any
  """Pytree of arrays with leading axis ``capacity``."""
  insert_index: jax.Array
  """Row the next ``add`` writes (int32)."""
  size: jax.Array
  """Number of filled rows, at most ``capacity`` (int32)."""

  @property
  def capacity(self) -> int:
    return jax.tree.leaves(self.data)[0].shape[0]


def init(example_item: Any, capacity: int) -> BufferState:
  """An empty buffer whose rows look like ``example_item`` (arrays or ShapeDtypeStructs)."""
  if capacity < 1:
    raise ValueError(f"buffer capacity must be >= 1, got {capacity}")
  data = jax.tree.map(lambda x: jnp.zeros((capacity,) + tuple(x.shape), x.dtype), example_item)
  return BufferState(data=data, insert_index=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def all_finite(item: Any, batched: bool = False) -> jax.Array:
  """Whether every floating-point entry of a row is finite: a bool (``batched``: one per row of
  a leading axis)."""
  def finite(x):
    x = jnp.asarray(x)
    ok = jnp.isfinite(x) if jnp.issubdtype(x.dtype, jnp.inexact) else jnp.ones(x.shape, bool)
    return jnp.all(ok.reshape((x.shape[0], -1) if batched else (-1,)), axis=-1)

  return functools.reduce(jnp.logical_and, [finite(x) for x in jax.tree.leaves(item)])


def add(state: BufferState, item: Any, valid=True) -> BufferState:
  """Writes one row at the insert index, overwriting the oldest row once full. ``valid`` (a bool,
  traced or not): if false, the buffer is left as it was (the row is rewritten with its own
  contents: O(1), no select over the whole storage)."""
  chex.assert_trees_all_equal_shapes_and_dtypes(
      jax.tree.map(lambda x: x[0], state.data), item
  )
  index = state.insert_index
  added = 1
  if valid is not True:
    current = jax.tree.map(lambda store: jax.lax.dynamic_index_in_dim(store, index, keepdims=False),
                           state.data)
    item = jax.tree.map(lambda x, old: jnp.where(valid, x, old), item, current)
    added = jnp.asarray(valid).astype(jnp.int32)
  data = jax.tree.map(
      lambda store, x: jax.lax.dynamic_update_index_in_dim(store, x, index, axis=0), state.data, item
  )
  capacity = state.capacity
  return BufferState(
      data=data,
      insert_index=(index + added) % capacity,
      size=jnp.minimum(state.size + added, capacity),
  )


def add_batch(state: BufferState, items: Any, valid=True) -> BufferState:
  """Writes the rows of ``items`` (a leading axis of n <= capacity) as n successive ``add`` calls
  would: rows insert_index, insert_index + 1, ... modulo capacity (a scatter of n rows).
  ``valid`` ([n] bools, or True): rows marked false are left out, the others stay consecutive."""
  n = jax.tree.leaves(items)[0].shape[0]
  capacity = state.capacity
  if n > capacity:
    raise ValueError(f"add_batch of {n} rows into a buffer of capacity {capacity}")
  chex.assert_trees_all_equal_shapes_and_dtypes(
      jax.tree.map(lambda x: x[0], state.data), jax.tree.map(lambda x: x[0], items)
  )
  offsets = jnp.arange(n, dtype=jnp.int32)
  added = n
  if valid is not True:
    valid = jnp.asarray(valid, bool)
    kept = jnp.cumsum(valid.astype(jnp.int32))
    # a left-out row goes to an index past the end, distinct for each, which the scatter drops
    offsets = jnp.where(valid, kept - 1, capacity + offsets)
    added = kept[-1]
  rows = jnp.where(offsets < capacity, (state.insert_index + offsets) % capacity, offsets)
  data = jax.tree.map(lambda store, x: store.at[rows].set(x, unique_indices=True, mode="drop"),
                      state.data, items)
  return BufferState(
      data=data,
      insert_index=(state.insert_index + added) % capacity,
      size=jnp.minimum(state.size + added, capacity),
  )


def sample(state: BufferState, key: jax.Array, batch_size: int) -> Any:
  """``batch_size`` rows drawn uniformly with replacement from the filled rows.

  An empty buffer is a caller error; under jit it cannot raise, so it returns row 0 (zeros).
  """
  return gather(state, sample_indices(key, state.size, batch_size))


def sample_indices(key: jax.Array, size, batch_size: int) -> jax.Array:
  """The rows ``sample`` draws from a buffer of ``size`` filled rows (int32[batch_size]): a
  caller may draw them before the buffer has that size (``size_after_add``)."""
  return jax.random.randint(key, (batch_size,), 0, jnp.maximum(size, 1))


def gather(state: BufferState, indices: jax.Array) -> Any:
  """The rows at ``indices``."""
  return jax.tree.map(lambda store: jnp.take(store, indices, axis=0, mode="clip"), state.data)


def size_after_add(state: BufferState) -> jax.Array:
  """The buffer's size once ``add`` has stored one more (valid) row."""
  return jnp.minimum(state.size + 1, state.capacity)


def bytes_per_item(example_item: Any) -> int:
  return sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(example_item))
