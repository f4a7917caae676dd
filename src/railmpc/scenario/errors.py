"""The one error type of bad scenario input."""

from __future__ import annotations


class ScenarioError(ValueError):
    """Bad scenario input; the message is one line naming the file, field and problem."""
