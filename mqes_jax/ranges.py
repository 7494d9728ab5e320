"""Valid values of a setting, declared in its field's annotation: one declaration, three readers.

    gamma: Annotated[float, number(0, 1, low_open=True)] = 0.99

``check_fields`` checks a dataclass's fields against them before anything compiles, ``--help``
shows each flag's range (``describe``), and the property-based tests draw valid and invalid
values from them. A new field gets its checks with its one annotated line. Kept free of JAX:
traced values (under ``jit``) are skipped, as only concrete settings can be checked.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from collections.abc import Callable
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class Range:
  """One field's valid values. ``kind``: "integer" or "number" (finite, between ``low`` and
  ``high``, each bound open or closed; None: unbounded), "boolean", "choice" (one of
  ``choices``) or "named" (``check`` raises ValueError for a bad name, e.g. a task). ``optional``:
  None is valid too (it means "the default rule"). ``elements``: the value is a non-empty tuple
  whose every element must be in range (e.g. hidden layer sizes)."""

  kind: str
  low: float | None = None
  high: float | None = None
  low_open: bool = False
  high_open: bool = False
  choices: tuple = ()
  check: Callable[[Any], None] | None = None
  text: str = ""
  optional: bool = False
  elements: bool = False

  def describe(self) -> str:
    """The valid values in words, e.g. "a number in (0, 1]" or "an integer >= 1 or None"."""
    if self.kind == "named":
      text = self.text
    elif self.kind == "boolean":
      text = "true or false"
    elif self.kind == "choice":
      text = "one of " + ", ".join(map(repr, self.choices))
    else:
      noun = "an integer" if self.kind == "integer" else "a finite number"
      if self.low is not None and self.high is not None:
        noun = "an integer" if self.kind == "integer" else "a number"
        text = (f"{noun} in {'(' if self.low_open else '['}{_num(self.low)}, "
                f"{_num(self.high)}{')' if self.high_open else ']'}")
      elif self.low is not None:
        text = f"{noun} {'>' if self.low_open else '>='} {_num(self.low)}"
      elif self.high is not None:
        text = f"{noun} {'<' if self.high_open else '<='} {_num(self.high)}"
      else:
        text = noun
    if self.elements:  # "an integer >= 1" -> "a non-empty list of integers >= 1"
      text = "a non-empty list of " + text.replace("an integer", "integers").replace(
          "a finite number", "finite numbers").replace("a number", "numbers")
    return text + (" or None" if self.optional else "")

  def accepts(self, value) -> bool:
    if value is None:
      return self.optional
    if _traced(value):
      return True
    if self.elements:
      return (isinstance(value, (tuple, list)) and len(value) > 0
              and all(self._accepts_one(v) for v in value))
    return self._accepts_one(value)

  def _accepts_one(self, value) -> bool:
    if self.kind == "named":
      if not isinstance(value, str):
        return False
      try:
        self.check(value)
      except ValueError:
        return False
      return True
    if self.kind == "boolean":
      return isinstance(value, (bool, np.bool_))
    if self.kind == "choice":
      return isinstance(value, str) and value in self.choices
    if isinstance(value, (bool, np.bool_)):
      return False
    if self.kind == "integer" and not isinstance(value, (int, np.integer)):
      return False
    # a number, or an array of them (a grid's stacked values); not a list, text or None
    dtype = np.dtype(float) if isinstance(value, (int, float)) else getattr(value, "dtype", None)
    if dtype is None or np.dtype(dtype).kind not in "iuf":
      return False
    x = np.asarray(value, dtype=np.float64)
    ok = np.isfinite(x)
    if self.low is not None:
      ok &= (x > self.low) if self.low_open else (x >= self.low)
    if self.high is not None:
      ok &= (x < self.high) if self.high_open else (x <= self.high)
    return bool(np.all(ok))

  def problem(self, name: str, value) -> str | None:
    """None if ``value`` is valid, else one line naming the field, its value and the valid ones."""
    if self.accepts(value):
      return None
    if self.kind == "named" and isinstance(value, str):
      try:
        self.check(value)
      except ValueError as e:  # the registry's own message lists the valid names
        return f"{name}: {e}"
    return f"{name} must be {self.describe()}, got {value!r}"


def _num(x: float) -> str:
  return str(int(x)) if float(x).is_integer() else f"{x:g}"


def _traced(value) -> bool:
  if not type(value).__module__.startswith("jax"):
    return False
  import jax

  return isinstance(value, jax.core.Tracer)


def integer(low: int | None = None, high: int | None = None, optional: bool = False,
            elements: bool = False) -> Range:
  return Range("integer", low, high, optional=optional, elements=elements)


def number(low: float | None = None, high: float | None = None, low_open: bool = False,
           high_open: bool = False, optional: bool = False) -> Range:
  """A finite float (inf and NaN are refused) between the bounds."""
  return Range("number", low, high, low_open, high_open, optional=optional)


def positive() -> Range:
  """A finite number > 0 (learning rates, thresholds, scales)."""
  return number(0.0, low_open=True)


def one_of(*choices: str, optional: bool = False) -> Range:
  return Range("choice", choices=tuple(choices), optional=optional)


def named(check: Callable[[Any], None], text: str) -> Range:
  """A name from a registry (tasks, algorithms); ``check`` raises a ValueError listing the valid
  ones."""
  return Range("named", check=check, text=text)


BOOLEAN = Range("boolean")


@functools.cache
def field_ranges(cls) -> dict[str, Range]:
  """The ``Range`` in each field's annotation of dataclass ``cls``, by field name."""
  hints = typing.get_type_hints(cls, include_extras=True)
  out = {}
  for f in dataclasses.fields(cls):
    meta = getattr(hints.get(f.name), "__metadata__", ())
    found = [m for m in meta if isinstance(m, Range)]
    if found:
      out[f.name] = found[0]
  return out


def check_fields(obj) -> list[str]:
  """One line per field of dataclass instance ``obj`` outside its declared range."""
  problems = []
  for name, r in field_ranges(type(obj)).items():
    p = r.problem(name, getattr(obj, name))
    if p:
      problems.append(p)
  return problems
