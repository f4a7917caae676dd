"""Typed events: what happened in a run beside the plan, and when.

The command filters, the guard, the plant's interlock, fault injection and the
re-solves each append an :class:`Event` to their own list as it happens; the loop
merges them into the trip log in time order, and the metrics count them by kind. A new
feature that reports something is one new :class:`EventKind`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum


class EventKind(StrEnum):
    SOLVE_FAILED = "solve_failed"  # a re-solve gave no plan (the solver failed or found none)
    BRAKING_HELD = "braking_held"  # a re-plan that released the final braking was solved again holding it
    INJECTED_FAULT = "injected_fault"  # fault injection made a re-solve fail or time out
    BUDGET_EXCEEDED = "budget_exceeded"  # a re-solve was stopped by its wall-clock budget
    DEADLINE_MISS = "deadline_miss"  # a re-solve passed its deadline and was abandoned (real-time mode)
    SAFE_STOP = "safe_stop"  # the safe stop took over from failed re-solves
    MEASUREMENT_LOST = "measurement_lost"  # a NaN or missing reading, bridged by the model
    CREEP = "creep"  # a creep on to the stop after stopping short
    CREEP_FAILED = "creep_failed"  # left short of the stop with no creep to take it there
    GUARD = "guard"  # the overspeed guard overrode the command
    INTERLOCK_CUT = "interlock_cut"  # the plant's interlock cut a command (the channels would overlap)


@dataclass(frozen=True)
class Event:
    t_s: float
    kind: EventKind


class Events(list[Event]):
    """A time-ordered list of events, counted by kind."""

    def add(self, t_s: float, kind: EventKind) -> None:
        self.append(Event(t_s, kind))

    def number(self, kind: EventKind) -> int:
        return sum(1 for e in self if e.kind is kind)


def merged(*sources: Iterable[Event]) -> Events:
    """The events of several sources in time order (a stable sort: events of one time keep
    the order of the sources)."""
    out = Events(e for src in sources for e in src)
    out.sort(key=lambda e: e.t_s)
    return out
