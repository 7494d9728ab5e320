"""A functional ring replay buffer: pure ``init / add / sample`` over a pytree state.

Insert writes one row in place (``dynamic_update_slice`` at the write index: O(1), never a roll
or a copy of the storage, provided the caller donates the state under jit); ``add_batch`` scatters
a few rows the same way. Sampling draws
uniformly from the filled rows only. Written for one seed; ``jax.vmap`` gives one buffer per seed.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

import chex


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


def add(state: BufferState, item: Any) -> BufferState:
  """Writes one row at the insert index, overwriting the oldest row once full."""
  chex.assert_trees_all_equal_shapes_and_dtypes(
      jax.tree.map(lambda x: x[0], state.data), item
  )
  index = state.insert_index
  data = jax.tree.map(
      lambda store, x: jax.lax.dynamic_update_index_in_dim(store, x, index, axis=0), state.data, item
  )
  capacity = state.capacity
  return BufferState(
      data=data,
      insert_index=(index + 1) % capacity,
      size=jnp.minimum(state.size + 1, capacity),
  )


def add_batch(state: BufferState, items: Any) -> BufferState:
  """Writes the rows of ``items`` (a leading axis of n <= capacity) as n successive ``add`` calls
  would: rows insert_index, insert_index + 1, ... modulo capacity (a scatter of n rows)."""
  n = jax.tree.leaves(items)[0].shape[0]
  capacity = state.capacity
  if n > capacity:
    raise ValueError(f"add_batch of {n} rows into a buffer of capacity {capacity}")
  chex.assert_trees_all_equal_shapes_and_dtypes(
      jax.tree.map(lambda x: x[0], state.data), jax.tree.map(lambda x: x[0], items)
  )
  rows = (state.insert_index + jnp.arange(n, dtype=jnp.int32)) % capacity
  data = jax.tree.map(lambda store, x: store.at[rows].set(x, unique_indices=True), state.data, items)
  return BufferState(
      data=data,
      insert_index=(state.insert_index + n) % capacity,
      size=jnp.minimum(state.size + n, capacity),
  )


def sample(state: BufferState, key: jax.Array, batch_size: int) -> Any:
  """``batch_size`` rows drawn uniformly with replacement from the filled rows.

  An empty buffer is a caller error; under jit it cannot raise, so it returns row 0 (zeros).
  """
  indices = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
  return jax.tree.map(lambda store: jnp.take(store, indices, axis=0, mode="clip"), state.data)


def bytes_per_item(example_item: Any) -> int:
  return sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(example_item))
