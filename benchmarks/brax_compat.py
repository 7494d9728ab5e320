"""The one compatibility function Brax 0.14.2's trainers need on current JAX.

Brax 0.14.2 (``training/agents/sac/train.py``, ``training/pmap.py``) calls
``jax.device_put_replicated(tree, jax.local_devices()[:n])`` to give every leaf a leading device
axis for ``jax.pmap``; JAX removed that function. This supplies it the way its successors do:
stack n copies of each leaf along a new leading axis and place the result with a
``NamedSharding`` that splits that axis over the devices (each device holds one full copy, so
Brax's ``_unpmap`` (``addressable_shards[0].data.squeeze(0)``) works unchanged).
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

DESCRIPTION = (
    "jax.device_put_replicated (removed from JAX, still called by Brax 0.14.2's SAC trainer) supplied by "
    "benchmarks/brax_compat.py as jax.device_put(jax.tree.map(lambda x: jnp.stack([x] * n), tree), "
    "NamedSharding(Mesh(devices, ('i',)), PartitionSpec('i')))")


def device_put_replicated(tree: Any, devices: Sequence[jax.Device]) -> Any:
  devices = list(devices)
  n = len(devices)
  sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("i",)),
                                        jax.sharding.PartitionSpec("i"))
  return jax.device_put(jax.tree.map(lambda x: jnp.stack([jnp.asarray(x)] * n), tree), sharding)


def install() -> bool:
  """Adds ``jax.device_put_replicated`` if this JAX lacks it; returns whether it was added."""
  if hasattr(jax, "device_put_replicated"):
    return False
  jax.device_put_replicated = device_put_replicated
  return True
