"""What a run records: each re-plan (:class:`SolveRecord`) and the whole trip
(:class:`TripLog`). Records hold data only; the loop and the controllers fill them."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from railmpc.events import EventKind, Events
from railmpc.formulations.base import SolveStatus

if TYPE_CHECKING:
    from railmpc.dynamics import KinematicState
    from railmpc.plant import Measurement

FloatArray = NDArray[np.float64]


class _Result(Protocol):
    """What a re-solve reports (both formulations' results have these)."""

    @property
    def status(self) -> SolveStatus: ...
    @property
    def solve_time_s(self) -> float: ...
    @property
    def iterations(self) -> int: ...
    @property
    def relaxation_gap(self) -> float: ...


@dataclass(frozen=True)
class SolveRecord:
    """One re-plan: when, from where, how it went."""

    t_s: float  # measurement time
    s_m: float  # measured position
    t_pred_s: float  # predicted start of the plan
    s_pred_m: float
    v_pred_mps: float
    status: SolveStatus
    solve_time_s: float
    iterations: int
    relaxation_gap: float
    nodes: int  # nodes in the re-solved problem (0 if none)
    injected: bool = False  # made to fail by fault injection (controllers.fallback)
    overrun_s: float = 0.0  # how far it ran past its deadline (real-time mode; > 0: abandoned)
    deadline_s: float = math.nan  # the wall time it was allowed (real-time mode; NaN: no deadline)

    @classmethod
    def of(
        cls,
        y: Measurement,
        pred: KinematicState,
        res: _Result,
        nodes: int,
        overrun_s: float = 0.0,
        deadline_s: float | None = None,
    ) -> SolveRecord:
        """The record of re-solve ``res`` made at measurement ``y`` from prediction ``pred``."""
        return cls(
            y.t, y.s, pred.t, pred.s, pred.v, res.status, res.solve_time_s, res.iterations, res.relaxation_gap, nodes,
            overrun_s=overrun_s, deadline_s=math.nan if deadline_s is None else deadline_s,
        )  # fmt: skip


class RunStatus(StrEnum):
    ARRIVED = "arrived"  # came to rest after departing
    TIMEOUT = "timeout"  # still moving (or never left) at the time-out


@dataclass
class TripLog:
    """Everything one closed-loop run produced, one row per control period."""

    t_s: FloatArray
    s_m: FloatArray
    v_mps: FloatArray
    a_mps2: FloatArray
    traction_cmd_n: FloatArray
    braking_cmd_n: FloatArray
    traction_applied_n: FloatArray
    braking_applied_n: FloatArray
    speed_limit_mps: FloatArray
    solves: list[SolveRecord]
    status: RunStatus
    final_t_s: float
    final_s_m: float
    energy_j: float
    both_applied_s: float
    max_overspeed_mps: float
    extras: dict[str, float] = field(default_factory=dict)
    # the controller's estimate at each period (s [m], v [m/s], mass [kg]); None without one
    estimate: FloatArray | None = None
    regenerated_j: float = 0.0  # the electric brake's share of the braking work [J]
    energy_kwh: float = 0.0  # at the pantograph: traction / eta_trk - eta_reg * regenerated + auxiliaries
    auxiliary_kwh: float = 0.0  # the auxiliaries' share of energy_kwh
    fallback: NDArray[np.bool_] | None = None  # per period: the safe stop drove (failed re-solves)
    guard: NDArray[np.bool_] | None = None  # per period: the overspeed guard overrode the command
    events: Events = field(default_factory=Events)  # in time order (:mod:`railmpc.events`)

    @property
    def creeps(self) -> int:
        """Creeps on to the stop after stopping short."""
        return self.events.number(EventKind.CREEP)

    @property
    def creep_failed(self) -> bool:
        """Left short of the stop with no creep to take it there."""
        return self.events.number(EventKind.CREEP_FAILED) > 0

    @property
    def fallback_events(self) -> int:
        """Times the safe stop took over from failed re-solves."""
        return self.events.number(EventKind.SAFE_STOP)

    @property
    def measurements_lost(self) -> int:
        return self.events.number(EventKind.MEASUREMENT_LOST)

    @property
    def guard_interventions(self) -> int:
        return self.events.number(EventKind.GUARD)

    @property
    def interlock_cuts(self) -> int:
        """Commands the plant's interlock cut (traction and braking would overlap)."""
        return self.events.number(EventKind.INTERLOCK_CUT)
