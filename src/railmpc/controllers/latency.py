"""Computing time inside the loop: the latency a re-plan is charged, and its deadline.

A re-plan started at ``t`` acts from ``t + L``, L a whole number of control periods. The
predictor predicts to ``t + L`` plus the delay, with the commands the controller issues
meanwhile (read from the plan in force); those go out as planned, and the new plan takes
over at ``t + L``. ``none`` charges nothing (L = 0: the plan acts at once, the thesis's
setting); ``budget`` charges L every time (deterministic); ``measured`` charges the same L
and holds it as a deadline: a re-solve whose wall time passes ``L T_S`` is abandoned and
the plan in force goes on (a deadline miss; what a unit with a fixed cycle sees).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from railmpc.formulations.base import SolveResult


class LatencyMode(StrEnum):
    NONE = "none"
    BUDGET = "budget"
    MEASURED = "measured"


@dataclass(frozen=True)
class ComputeLatency:
    """Args:
    mode: how the loop charges computing.
    periods: L, the control periods from a re-plan's start to the period its plan first
        acts in (0 with ``none``).
    period_s: T_S [s].
    """

    mode: LatencyMode
    periods: int
    period_s: float

    @classmethod
    def of(cls, mode: str, periods: int | None, budget_s: float, period_s: float) -> ComputeLatency:
        """The latency of ``mode``: ``periods``, or by default the budget rounded up to whole
        periods (at least one)."""
        m = LatencyMode(mode)
        if m is LatencyMode.NONE:
            return cls(m, 0, period_s)
        n = periods if periods is not None else max(1, math.ceil(budget_s / period_s - 1e-9))
        return cls(m, n, period_s)

    @property
    def deadline_s(self) -> float:
        """The wall time a re-solve may take [s] (``L T_S``)."""
        return self.periods * self.period_s

    @property
    def wall_deadline_s(self) -> float | None:
        """A re-solve's wall-clock limit [s]: the deadline in the real-time mode, None in
        the others (there only iteration limits stop a solve, so that a run does not depend
        on the machine's load)."""
        return self.deadline_s if self.mode is LatencyMode.MEASURED else None

    def overrun_s(self, res: SolveResult) -> float:
        """How far the re-solve ran past its deadline [s] (0 if it met it; 0 unless
        ``measured``: the other modes charge the latency whatever the solve took)."""
        if self.mode is not LatencyMode.MEASURED:
            return 0.0
        return max(res.solve_time_s - self.deadline_s, 0.0)


NO_LATENCY = ComputeLatency(LatencyMode.NONE, 0, 1.0)
