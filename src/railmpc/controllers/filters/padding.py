"""Equalising unequal delays (thesis Sec. 5.3 and 8.2.4-8.2.8).

The shorter-delay channel gets an artificial delay of whole control periods, so that both
channels act after the longer delay; the convex controller, configured for that common
delay, then applies. The padding is part of the equalised actuator the controller's model
describes: its predictor sees each command before the padding.
"""

from __future__ import annotations

from collections import deque

from railmpc.delays import ChannelName
from railmpc.plant import Command


class Padding:
    """Args:
    periods: the artificial delay, in control periods.
    channel: the channel that gets it (the shorter-delay one).
    """

    def __init__(self, periods: int, channel: ChannelName) -> None:
        self.channel = channel
        self._line: deque[float] = deque([0.0] * periods)

    def apply(self, cmd: Command) -> Command:
        if not self._line:
            return cmd
        if self.channel is ChannelName.TRACTION:
            self._line.append(cmd.traction_n)
            return Command(self._line.popleft(), cmd.braking_n)
        self._line.append(cmd.braking_n)
        return Command(cmd.traction_n, self._line.popleft())
