"""Equalising unequal delays (thesis Sec. 5.3 and 8.2.4-8.2.8).

The shorter-delay channel gets an artificial delay so that both channels act after the
longer delay; the convex controller of Algorithm 1, configured for that common delay,
then applies. This adapter holds the artificial delay line (whole control periods).
"""

from __future__ import annotations

from collections import deque

from railmpc.controllers.algorithm1 import Algorithm1Controller
from railmpc.delays import ChannelName
from railmpc.plant import Command, Measurement
from railmpc.records import SolveRecord


class EqualizingController:
    """Args:
    inner: Algorithm 1, with a model whose two delays both equal the longer delay.
    pad_periods: the artificial delay, in control periods, on the shorter channel.
    padded_channel: the channel that gets the padding (the shorter-delay one).
    """

    def __init__(self, inner: Algorithm1Controller, pad_periods: int, padded_channel: ChannelName) -> None:
        self.inner = inner
        self.padded_channel = padded_channel
        self._line: deque[float] = deque([0.0] * pad_periods)

    @property
    def solves(self) -> list[SolveRecord]:
        return self.inner.solves

    @property
    def budget_exceeded(self) -> int:
        return self.inner.budget_exceeded

    @property
    def estimates(self) -> list[tuple[float, float, float, float]]:
        return self.inner.estimates

    @property
    def creeps(self) -> int:
        return self.inner.creeps

    @property
    def creep_failed(self) -> bool:
        return self.inner.creep_failed

    @property
    def finished(self) -> bool:
        return self.inner.finished

    @property
    def fallback_events(self) -> int:
        return self.inner.fallback_events

    @property
    def in_fallback(self) -> bool:
        return self.inner.in_fallback

    @property
    def measurements_lost(self) -> int:
        return self.inner.measurements_lost

    def applied(self, cmd: Command) -> None:
        """The guard overrode the last command: the inner controller follows ``cmd`` as if it
        had issued it (the padding makes that approximate for the padded channel)."""
        self.inner.applied(cmd)

    def step(self, y: Measurement) -> Command:
        cmd = self.inner.step(y)
        if not self._line:
            return cmd
        if self.padded_channel is ChannelName.TRACTION:
            self._line.append(cmd.traction_n)
            return Command(self._line.popleft(), cmd.braking_n)
        self._line.append(cmd.braking_n)
        return Command(cmd.traction_n, self._line.popleft())
