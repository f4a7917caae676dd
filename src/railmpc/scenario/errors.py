"""The one error type of bad scenario input, and the one line a validation error becomes."""

from __future__ import annotations

from pydantic import ValidationError


class ScenarioError(ValueError):
    """Bad scenario input; the message is one line naming the file, field and problem."""


def validation_message(source: str, err: ValidationError, prefix: str = "") -> str:
    """The one line of a pydantic error: ``source``, the field (after ``prefix``, the path
    of the table that was validated) and the problem, and how many more there are."""
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"] if not (isinstance(p, str) and p.startswith("function-")))
    # discriminated unions put the tag in the path (traction.quadratic.coefficients): keep it readable
    msg = first["msg"].removeprefix("Value error, ")
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    elif first["type"] == "missing":
        msg = "required field is missing"
    more = err.error_count() - 1
    tail = f" (and {more} more error{'s' if more > 1 else ''})" if more else ""
    field = f"{prefix}{loc}: " if loc else ""
    return f"{source}: {field}{msg}{tail}"
