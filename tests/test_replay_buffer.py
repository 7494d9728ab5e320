import jax
import jax.numpy as jnp
import numpy as np

from mqes_jax import replay_buffer as rb


def _item(i):
  return {"obs": jnp.full((3,), i, jnp.float32), "r": jnp.asarray(i, jnp.float32)}


def _fill(state, values):
  for v in values:
    state = rb.add(state, _item(v))
  return state


def test_wraps_around_overwriting_oldest():
  state = _fill(rb.init(_item(0), capacity=4), range(1, 7))  # 6 inserts into 4 rows
  np.testing.assert_array_equal(state.data["r"], [5, 6, 3, 4])
  assert int(state.size) == 4 and int(state.insert_index) == 2


def test_add_batch_equals_successive_adds_across_the_wrap():
  # 3 rows at a time into 5 rows: the third batch wraps; each must match adding its rows one by one.
  batched = rb.init(_item(0), capacity=5)
  add_batch = jax.jit(rb.add_batch)
  for t in range(3):
    batched = add_batch(batched, jax.vmap(_item)(jnp.arange(3) + 3.0 * t + 1))
  one_by_one = _fill(rb.init(_item(0), capacity=5), range(1, 10))
  jax.tree.map(np.testing.assert_array_equal, batched, one_by_one)
  np.testing.assert_array_equal(batched.data["r"], [6, 7, 8, 9, 5])
  assert int(batched.size) == 5 and int(batched.insert_index) == 4


def test_samples_only_filled_rows():
  state = _fill(rb.init(_item(0), capacity=100), [7, 8, 9])
  batch = rb.sample(state, jax.random.key(0), 2000)
  assert set(np.unique(batch["r"])) == {7.0, 8.0, 9.0}
  np.testing.assert_array_equal(batch["obs"][:, 0], batch["r"])  # rows stay whole


def test_vmapped_over_seeds_keeps_buffers_apart():
  init = jax.vmap(lambda _: rb.init(_item(0), capacity=5))(jnp.arange(3))
  add = jax.jit(jax.vmap(rb.add))
  state = init
  for t in range(7):
    state = add(state, jax.vmap(_item)(jnp.arange(3) * 100.0 + t))
  expected = np.array([[5, 6, 2, 3, 4]]) + 100 * np.arange(3)[:, None]
  np.testing.assert_array_equal(state.data["r"], expected)
  batch = jax.vmap(rb.sample, in_axes=(0, 0, None))(state, jax.random.split(jax.random.key(1), 3), 64)
  for s in range(3):
    assert set(np.unique(batch["r"][s])) <= set(expected[s].tolist())


def test_insert_is_in_place_under_donation():
  # O(1) insert: the jitted, donated add reuses the storage buffer instead of copying it.
  state = rb.init(_item(0), capacity=1000)
  add = jax.jit(rb.add, donate_argnums=0)
  ptr_before = state.data["obs"].unsafe_buffer_pointer()
  state = add(state, _item(1.0))
  assert state.data["obs"].unsafe_buffer_pointer() == ptr_before


def test_bytes_per_item():
  assert rb.bytes_per_item(_item(0)) == 4 * 4
