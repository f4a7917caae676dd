"""The one command history of a run: what the controller asked for and what reached the
plant's delay lines (after the guard and the interlock), period by period. The loop owns
it and appends to it; the controller's predictor and estimator and the guard's mirror
follow it, each from where it last read."""

from __future__ import annotations

from dataclasses import dataclass

from railmpc.plant import Command


@dataclass(frozen=True)
class Sent:
    t_s: float  # when the command went out
    asked: Command  # what the controller asked for
    sent: Command  # what reached the delay lines

    @property
    def overridden(self) -> bool:
        """The guard or the interlock changed the command."""
        return self.sent != self.asked


class CommandHistory:
    def __init__(self) -> None:
        self._rows: list[Sent] = []

    def append(self, t_s: float, asked: Command, sent: Command) -> None:
        self._rows.append(Sent(t_s, asked, sent))

    def __len__(self) -> int:
        return len(self._rows)

    def since(self, index: int) -> list[Sent]:
        """The entries from ``index`` on (a reader keeps how many it has read)."""
        return self._rows[index:]
