"""The one interface of the formulations: what a controller asks (:class:`PlanRequest`),
what a formulation returns (:class:`SolveResult`), and the protocol it meets
(:class:`Formulation`). Each formulation derives its own layout of variables and
parameters from the request; nothing of it leaks out."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from railmpc.delays import ChannelName
from railmpc.plant import Command

if TYPE_CHECKING:
    from railmpc.dynamics import Actuators

FloatArray = NDArray[np.float64]


class SolveStatus(StrEnum):
    OPTIMAL = "optimal"
    INACCURATE = "inaccurate"  # solved to reduced accuracy; the plan is used
    INFEASIBLE = "infeasible"
    FAILED = "failed"  # numerical failure, iteration or time limit
    TIMEOUT = "timeout"  # no plan by the re-solve's deadline (or an injected time-out)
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

    @property
    def end_s(self) -> float:
        """When the plan's forces end."""
        return float(self.t_s[-1])

    @property
    def last_force_n(self) -> float:
        """The force of the plan's last moment [N]: its last node force, or without those
        its last interval's."""
        return float(self.node_force_n[-1] if self.node_force_n is not None else self.force_n[-1])

    @property
    def nodes(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The state nodes (t [s], s [m], v [m/s])."""
        return self.t_s, self.s_m, self.v_mps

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


@dataclass(frozen=True)
class TimePlan:
    """A plan in time: traction and braking [N] as piecewise-linear functions of time.

    ``knots_t`` may repeat a time (a jump, e.g. between zero-order-hold steps).
    """

    knots_t: FloatArray
    traction_n: FloatArray
    braking_n: FloatArray
    t_nodes: FloatArray  # state nodes
    s_m: FloatArray
    v_mps: FloatArray
    planned_lateness_s: float = 0.0

    @property
    def arrival_s(self) -> float:
        return float(self.t_nodes[-1])

    @property
    def end_s(self) -> float:
        """When the plan's forces end."""
        return float(self.knots_t[-1])

    @property
    def nodes(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The state nodes (t [s], s [m], v [m/s])."""
        return self.t_nodes, self.s_m, self.v_mps

    def sample(self, t: float, channel: ChannelName) -> float:
        """The channel's force at time ``t`` (right-continuous at jumps; 0 past the end for
        traction, the final braking past the end for braking)."""
        vals = self.traction_n if channel == ChannelName.TRACTION else self.braking_n
        if t >= self.knots_t[-1]:
            return float(vals[-1])
        if t <= self.knots_t[0]:
            return float(vals[0])
        i = int(np.searchsorted(self.knots_t, t, side="right")) - 1
        t0, t1 = self.knots_t[i], self.knots_t[i + 1]
        if t1 <= t0:
            return float(vals[i + 1])
        w = (t - t0) / (t1 - t0)
        return float((1 - w) * vals[i] + w * vals[i + 1])


# a passing point's speed outside its bounds costs this many lateness weights per m/s (a
# schedule's bound, soft; the track's speed limits stay hard)
PASSING_SPEED_WEIGHT = 10.0
# a second outside a passing point's window costs this many lateness weights: where a
# passing window and the arrival's cannot both hold, the arrival wins
PASSING_TIME_WEIGHT = 0.5


@dataclass(frozen=True)
class PassingPoint:
    """A timing point the train passes: a time window [s from the trip's departure] and
    speed bounds [m/s] at a position [m] (None: not set)."""

    position_m: float
    earliest_s: float | None = None
    latest_s: float | None = None
    min_speed_mps: float | None = None
    max_speed_mps: float | None = None


NO_PLAN = (SolveStatus.INFEASIBLE, SolveStatus.FAILED, SolveStatus.TIMEOUT)  # a re-solve that gave nothing
SOLVED = (SolveStatus.OPTIMAL, SolveStatus.INACCURATE)  # a re-solve that gave a solution (maybe near its tolerances)


@dataclass(frozen=True)
class PlanRequest:
    """A re-plan from a predicted state.

    ``t_s``, ``s_m``, ``v_mps``: the state the predictor expects when a command issued now
    first acts. ``traction_applied_n``, ``braking_applied_n``: the actuator outputs then
    (a rate-limited plan starts from them). ``last_command``: the last command issued (the
    rate limits start from it). ``committed``: the delay lines as issued, whose commands
    still to act are fixed over the nonconvex problem's time region (None: nothing is on
    its way). ``intervals_ahead``: the nodes or mileposts still ahead of the train (the
    nonconvex problem's tau intervals, above a floor). ``braking_delay_s``: the delay a
    braking command issued now would have (with mode-dependent delays, it chooses the
    problem). ``deadline_s``: the wall time the re-solve may take [s], counted from the
    call (the real-time mode's deadline); past it the solver stops and the re-solve is a
    time-out. None: no wall clock limits it, only its iteration limits.
    ``actuators_at_start``: the actuators as predicted at ``t_s`` (outputs and delay lines;
    None: not known), from which a formulation may roll the model on.
    """

    t_s: float
    s_m: float
    v_mps: float
    traction_applied_n: float = 0.0
    braking_applied_n: float = 0.0
    last_command: Command = field(default_factory=lambda: Command(0.0, 0.0))
    committed: Actuators | None = None
    intervals_ahead: int = 0
    braking_delay_s: float = 0.0
    deadline_s: float | None = None
    actuators_at_start: Actuators | None = None


@dataclass(frozen=True)
class SolveResult:
    status: SolveStatus
    plan: Plan | TimePlan | None
    solve_time_s: float  # wall time of the whole re-solve (assembly + solver)
    solver_time_s: float  # time inside the solver
    iterations: int
    objective: float
    relaxation_gap: float = float("nan")  # max |rho * v_bar - 1| over the plan (convex); NaN if n/a
    budget_exceeded: bool = False  # the solver was stopped by its wall-clock budget
    braking_held: bool = False  # the plan was solved again holding the braking at its start (convex)

    @property
    def ok(self) -> bool:
        return self.status in SOLVED and self.plan is not None


class Formulation(Protocol):
    """Plans from a predicted state to the stop."""

    def solve(self, request: PlanRequest) -> SolveResult: ...

    def set_mass(self, mass_kg: float) -> None: ...

    def prepare_run(self, request: PlanRequest) -> None:
        """Before the departure plan ``request`` in the real-time mode: build whatever the
        run's re-solves would otherwise build against their deadlines."""
        ...

    def warm_state(self) -> object:
        """What the next re-solve starts from (the last plan's warm start), as a copy that
        can cross to another process."""
        ...

    def restore_warm_state(self, state: object) -> None:
        """Start the next re-solve from ``state`` (from :meth:`warm_state`)."""
        ...
