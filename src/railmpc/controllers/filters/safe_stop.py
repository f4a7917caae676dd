"""The safe stop as a command filter: when the re-solves have failed and no valid plan is
left, the safe stopping law (:class:`railmpc.controllers.fallback.SafeStop`) drives the
train instead of the plan, and a re-solve is tried every :data:`RETRY_S`."""

from __future__ import annotations

import math

from railmpc.controllers.fallback import RETRY_S, SafeStop
from railmpc.events import EventKind, Events
from railmpc.plant import Command, Measurement
from railmpc.predictor import Predictor


class SafeStopFilter:
    """Args:
    law: the safe stopping controller.
    """

    def __init__(self, law: SafeStop) -> None:
        self.law = law
        self.fails_in_row = 0  # re-solves that gave no plan since the last that did
        self.active = False  # it drove the last step
        self.next_retry = -math.inf
        self.events = Events()

    def solved(self, ok: bool) -> None:
        """A re-solve gave a plan (``ok``) or none."""
        self.fails_in_row = 0 if ok else self.fails_in_row + 1

    def may_act(self, plan_over: bool, creeping: bool) -> bool:
        """Re-solves have failed, and nothing else holds or drives the train."""
        return not plan_over and self.fails_in_row > 0 and not creeping

    def retry_due(self, t: float) -> bool:
        """While it drives, a re-solve is due every :data:`RETRY_S`."""
        return self.active and t >= self.next_retry - 1e-9

    def retried(self, t: float) -> None:
        self.next_retry = t + RETRY_S

    def idle(self) -> None:
        self.active = False

    def command(self, y: Measurement, predictor: Predictor, horizons: tuple[float, float]) -> Command | None:
        """Its command from the states predicted when a traction and a braking command
        issued now act (``horizons``); None once the train is predicted at the stop (it is
        held there as a plan would hold it)."""
        h_trk, h_brk = horizons
        pred = predictor.predict(y, h_brk)
        at_trk = pred if h_trk == h_brk else predictor.predict(y, h_trk)
        if self.law.stop_m - pred.s < 0.3 and pred.v < 0.3:
            self.active = False
            return None
        if not self.active:
            self.events.add(y.t, EventKind.SAFE_STOP)
            self.next_retry = y.t + RETRY_S
        self.active = True
        return self.law.command(at_trk, pred)
