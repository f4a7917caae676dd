"""The actuation delays as a controller sees them, derived once.

A train has a traction delay, a braking delay and, with mode-dependent delays, a longer
braking delay when braking follows traction. :class:`DelaySplit` is what every part of
railmpc needs from them for one control period: which channel is slower, the difference
in whole control periods (the nonconvex problem's time region, the equalising padding),
and whether that difference is a whole number of periods at all (a closed-loop run needs
it to be). The scenario's validation, the builder, the controllers and the guard all read
it from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from railmpc.train import Train

WHOLE_PERIOD_TOL = 1e-6  # a delay difference within this many periods of a whole number is whole


class DelayMode(StrEnum):
    COMPENSATE = "compensate"
    IGNORE = "ignore"
    EQUALIZE = "equalize"  # pad the shorter delay, then compensate (convex controller)


class ChannelName(StrEnum):
    TRACTION = "traction"
    BRAKING = "braking"


def whole_periods(span_s: float, period_s: float) -> int | None:
    """``span_s`` in control periods, if it is a whole number of them (None otherwise)."""
    steps = span_s / period_s
    return round(steps) if abs(steps - round(steps)) <= WHOLE_PERIOD_TOL else None


@dataclass(frozen=True)
class DelaySplit:
    """The delays of one train at one control period.

    ``traction_s``, ``braking_s``: the delays [s]; ``braking_from_traction_s``: the braking
    delay when braking follows traction (mode-dependent delays), None if there is one
    braking delay.
    """

    traction_s: float
    braking_s: float
    period_s: float
    braking_from_traction_s: float | None = None

    @classmethod
    def of(cls, train: Train, period_s: float) -> DelaySplit:
        return cls(train.traction_delay_s, train.braking_delay_s, period_s, train.braking_delay_from_traction_s)

    @property
    def equal(self) -> bool:
        return abs(self.traction_s - self.braking_s) <= 1e-9

    @property
    def shorter_s(self) -> float:
        return min(self.traction_s, self.braking_s)

    @property
    def longer_s(self) -> float:
        return max(self.traction_s, self.braking_s)

    @property
    def longest_s(self) -> float:
        """The longest delay in any mode."""
        return max(self.longer_s, self.braking_from_traction_s or 0.0)

    @property
    def shorter(self) -> ChannelName:
        """The channel with the shorter delay (traction when they are equal): the one a
        nonconvex plan may still choose over the time region, and the one the equalising
        padding delays."""
        return ChannelName.TRACTION if self.traction_s <= self.braking_s else ChannelName.BRAKING

    @property
    def difference_whole(self) -> bool:
        """The delays differ by a whole number of control periods."""
        return whole_periods(abs(self.traction_s - self.braking_s), self.period_s) is not None

    @property
    def difference_periods(self) -> int:
        """The longer delay less the shorter, in control periods (the nonconvex problem's
        time region, the equalising padding)."""
        return round(abs(self.traction_s - self.braking_s) / self.period_s)

    @property
    def mode_dependent(self) -> bool:
        """Braking from traction takes longer than braking from coasting."""
        long = self.braking_from_traction_s
        return long is not None and long > self.braking_s

    @property
    def from_traction_whole(self) -> bool:
        """Braking from traction exceeds the traction delay by a whole number of periods."""
        long = self.braking_from_traction_s
        if long is None:
            return True
        return long >= self.traction_s and whole_periods(long - self.traction_s, self.period_s) is not None

    @property
    def from_traction_periods(self) -> int:
        """The time region of a plan that brakes from traction, in control periods."""
        long = self.braking_from_traction_s
        assert long is not None
        return round((long - self.traction_s) / self.period_s)

    def blind(self) -> DelaySplit:
        """What a controller that ignores the delays assumes: none."""
        return DelaySplit(0.0, 0.0, self.period_s)
