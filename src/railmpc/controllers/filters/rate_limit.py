"""The rate limit: each channel's issued command moves at most the actuators' rate per
period (a safety net: the plans respect the limits already)."""

from __future__ import annotations

from dataclasses import dataclass

from railmpc.plant import Command


@dataclass(frozen=True)
class RateLimit:
    """Args:
    rate_n_per_s: the actuators' command rate limit [N/s].
    period_s: T_S [s].
    exclusive: with equal delays, commands issued together act together: a channel
        engages only once the other is released (:meth:`Command.slewed`). With unequal
        delays both may be non-zero (the plant's interlock keeps the outputs apart).
    """

    rate_n_per_s: float
    period_s: float
    exclusive: bool

    def apply(self, cmd: Command, last: Command) -> Command:
        return cmd.slewed(last, self.rate_n_per_s * self.period_s, exclusive=self.exclusive)
