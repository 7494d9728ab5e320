"""The one exception class for what the user asked for (a setting, a file, a folder).

``mqes-jax`` prints a ``UserError`` as one line and exits with code 2; any other exception is a
bug and keeps its traceback. It subclasses ``ValueError`` so that callers which caught the
``ValueError`` of a bad setting keep working.
"""


class UserError(ValueError):
  """A request that cannot be carried out as given; the message says what to change."""


def one_line(error: BaseException, limit: int = 300) -> str:
  """``"Type: first line of the message"``, at most ``limit`` characters: enough to say why an
  operation failed in a log line (TensorStore's messages run to a hundred lines)."""
  lines = str(error).strip().splitlines()
  text = f"{type(error).__name__}: {lines[0] if lines else ''}".rstrip(": ")
  return text if len(text) <= limit else text[:limit - 3] + "..."
