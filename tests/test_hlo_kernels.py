"""benchmarks/hlo_kernels.py: kernels per call from optimized HLO text, loops expanded by trip count."""

import jax
import jax.numpy as jnp
import pytest

from benchmarks import hlo_kernels


def _counts(fn, *args, unknown_trips=1):
  text = jax.jit(fn).lower(*args).compile().as_text()
  comps, entry = hlo_kernels.parse(text)
  counter = hlo_kernels.KernelCounter(comps, unknown_trips)
  return counter.kernels(entry), counter.loops


def _body(c):
  return jnp.sin(c) * 2.0 + jnp.cos(c[::-1])  # a reversal keeps XLA from folding iterations


def test_counted_loops_scale_with_their_trip_count():
  def scan(n):
    return lambda c: jax.lax.scan(lambda c, _: (_body(c), None), c, None, length=n)[0]

  x = jnp.arange(16.0)
  k7, loops7 = _counts(scan(7), x)
  k14, loops14 = _counts(scan(14), x)
  assert [l["trips"] for l in loops7] == [7] and [l["trips"] for l in loops14] == [14]
  per_iteration = loops7[0]["kernels_per_iteration"]
  assert per_iteration >= 1
  assert k14 - k7 == pytest.approx(7 * per_iteration)


def test_uncounted_loops_use_the_assumed_trips():
  def loop(c):  # stops on a data-dependent condition: XLA records no trip count
    return jax.lax.while_loop(lambda s: s[0].sum() < 1e6, lambda s: (_body(s[0]) + 3.0, s[1] + 1), (c, 0))[0]

  x = jnp.arange(16.0)
  k1, loops = _counts(loop, x, unknown_trips=1)
  k5, _ = _counts(loop, x, unknown_trips=5)
  assert [l["trips"] for l in loops] == [None]
  assert k5 - k1 == pytest.approx(4 * loops[0]["kernels_per_iteration"])


def test_not_hlo_is_refused():
  with pytest.raises(ValueError, match="no ENTRY computation"):
    hlo_kernels.parse("hello\nworld\n")
