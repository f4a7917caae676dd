"""What every formulation returns, and the protocol a controller holds."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class SolveStatus(StrEnum):
    OPTIMAL = "optimal"
    INACCURATE = "inaccurate"  # solved to reduced accuracy; the plan is used
    INFEASIBLE = "infeasible"
    FAILED = "failed"  # numerical failure, iteration or time limit
    TIMEOUT = "timeout"  # no plan within the re-solve's budget (an injected fault)
    NOTHING_TO_PLAN = "nothing_to_plan"  # the predicted state is at or past the stop


@dataclass(frozen=True)
class Plan:
    """A trajectory over position nodes: the controller interpolates it in time.

    ``force_n[i]`` is the signed force (traction > 0, braking < 0) held over the
    interval ``[s_m[i], s_m[i+1]]``; ``t_s`` and ``v_mps`` are node values. A plan made
    for rate-limited actuators also has ``node_force_n``, the force at each node, linear in
    time between nodes (``force_n`` is then its interval mean), read by :meth:`ramp_force`.
    """

    s_m: FloatArray
    t_s: FloatArray
    v_mps: FloatArray
    force_n: FloatArray
    planned_lateness_s: float = 0.0
    node_force_n: FloatArray | None = None

    @property
    def arrival_s(self) -> float:
        return float(self.t_s[-1])

    def mean_force(self, t0: float, t1: float, after_end_n: float) -> float:
        """Time-mean of the plan's force [N] over ``[t0, t1]``; ``after_end_n`` beyond the plan."""
        t = self.t_s
        impulse = np.concatenate(([0.0], np.cumsum(self.force_n * np.diff(t))))

        def cumulative(x: float) -> float:
            if x <= t[0]:
                return float(self.force_n[0]) * (x - t[0])
            if x >= t[-1]:
                return float(impulse[-1]) + after_end_n * (x - t[-1])
            return float(np.interp(x, t, impulse))

        return (cumulative(t1) - cumulative(t0)) / (t1 - t0)

    def ramp_force(self, t: float, after_end_n: float) -> float:
        """The planned force at time ``t`` [N]: linear between the node forces (a plan
        without them: the interval forces); ``after_end_n`` beyond the plan."""
        if t >= self.t_s[-1]:
            return after_end_n
        if self.node_force_n is None:
            i = int(np.clip(np.searchsorted(self.t_s, t, side="right") - 1, 0, self.force_n.size - 1))
            return float(self.force_n[i])
        return float(np.interp(t, self.t_s, self.node_force_n))


NO_PLAN = (SolveStatus.INFEASIBLE, SolveStatus.FAILED, SolveStatus.TIMEOUT)  # a re-solve that gave nothing


@dataclass(frozen=True)
class SolveResult:
    status: SolveStatus
    plan: Plan | None
    solve_time_s: float  # wall time of the whole re-solve (assembly + solver)
    solver_time_s: float  # time inside the solver
    iterations: int
    objective: float
    relaxation_gap: float  # max |rho * v_bar - 1| over the plan (convex); NaN if n/a

    @property
    def ok(self) -> bool:
        return self.status in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE) and self.plan is not None


class Formulation(Protocol):
    """Plans from a predicted state to the stop."""

    def solve(self, t0: float, s0: float, v0: float, start_force_n: float = 0.0) -> SolveResult: ...

    def set_mass(self, mass_kg: float) -> None: ...
