"""The key performance indicators of a closed-loop run (thesis Chapter 8, and more)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from railmpc.events import EventKind
from railmpc.formulations.base import NO_PLAN, SolveStatus
from railmpc.plain import plain
from railmpc.records import TripLog

FAILED = NO_PLAN

# what went wrong in a run and was caught : faults, safe stops, lost readings, the guard
SAFETY_COUNTS = (
    "injected_faults",
    "fallback_events",
    "fallback_s",
    "measurements_lost",
    "guard_interventions",
    "guard_s",
    "interlock_cuts",
    "deadline_misses",
)


@dataclass(frozen=True)
class Metrics:
    """KPIs in SI. ``stop_error_m`` is final - target (positive = overshoot)."""

    status: str
    final_position_m: float
    target_position_m: float
    stop_error_m: float
    trip_time_s: float
    arrival_window_s: tuple[float, float]
    lateness_s: float
    energy_j: float  # traction work at the wheel
    max_overspeed_mps: float
    both_applied_s: float
    solves: int
    failed_solves: int
    solve_time_median_s: float
    solve_time_p95_s: float
    solve_time_max_s: float
    solve_time_first_s: float  # the departure solve, over the full node grid
    nodes_first: int
    relaxation_gap_max: float  # worst |rho v_bar - 1| over all accepted plans
    budget_exceeded: int = 0  # re-solves stopped by their wall-clock budget
    inaccurate_solves: int = 0  # re-plans the solver met only its reduced tolerances on (their plans used)
    braking_holds: int = 0  # re-plans solved again holding the final braking (convex, rate limits and a reserve)
    deadline_misses: int = 0  # re-solves abandoned past their deadline (simulation.compute_latency = "measured")
    max_overrun_s: float = 0.0  # the longest a re-solve ran past its deadline [s]
    max_traction_cmd_rate_n_per_s: float = 0.0  # max |change of the issued command| / T_S
    max_braking_cmd_rate_n_per_s: float = 0.0
    mass_estimate_kg: float = math.nan  # the estimator's mass at the end (NaN: none)
    mass_estimate_at_braking_kg: float = math.nan  # and when the final braking began
    true_mass_kg: float = math.nan  # the plant's mass (for comparison)
    creeps: int = 0  # creeps on to the stop after stopping short (controllers.creep)
    creep_failed: bool = False  # left short of the stop with no creep to take it there
    first_stop_error_m: float = math.nan  # where the train first came to rest, past half the trip, - target
    energy_kwh: float = math.nan  # at the pantograph: traction / eta_trk - eta_reg * regenerated + auxiliaries
    auxiliary_kwh: float = 0.0  # the auxiliaries' share of energy_kwh (train.auxiliary_power_w * trip time)
    regenerated_j: float = 0.0  # braking work taken by the electric brake, at the wheel
    injected_faults: int = 0  # re-solves made to fail or time out (simulation.solver_fault_rate)
    fallback_events: int = 0  # times the safe stop took over (no valid plan left)
    fallback_s: float = 0.0  # how long it drove [s]
    measurements_lost: int = 0  # NaN or lost readings, bridged by the model
    guard_interventions: int = 0  # times the overspeed guard cut traction and braked
    guard_s: float = 0.0  # how long it overrode the controller [s]
    interlock_cuts: int = 0  # commands the plant's interlock cut (traction and braking would overlap)
    force_reversals: int = 0  # applied traction followed by braking or back (:func:`force_reversals`)

    def to_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["arrival_window_s"] = list(self.arrival_window_s)
        out: dict[str, object] = plain(d, finite=True)
        return out


REVERSAL_SHARE = 0.05  # a channel counts as on above this share of the trip's largest force


def force_reversals(traction_n: np.ndarray, braking_n: np.ndarray) -> int:
    """How often the applied force went from traction to braking or back. A channel is on
    above ``REVERSAL_SHARE`` of the larger of the trip's largest traction and braking, so a
    solver's residue is no force; coasting between two pulls, or two brakings, is no
    reversal."""
    scale = max(float(np.max(traction_n, initial=0.0)), float(np.max(braking_n, initial=0.0)))
    if scale <= 0.0:
        return 0
    on = REVERSAL_SHARE * scale
    sign = (traction_n > on).astype(np.int8) - (braking_n > on).astype(np.int8)
    acting = sign[sign != 0]
    return int(np.count_nonzero(acting[1:] != acting[:-1]))


def _mass_at_braking(log: TripLog) -> float:
    """The mass estimate when the final braking began: the first period of the last run of
    periods with braking applied above 5 % of the trip's largest (NaN without one)."""
    if log.estimate is None or not len(log.estimate) or log.braking_applied_n.size == 0:
        return math.nan
    brk = log.braking_applied_n
    on = brk > 0.05 * max(float(brk.max()), 1e-12)
    if not on.any():
        return math.nan
    off = np.flatnonzero(~on)
    last_off = off[off < np.flatnonzero(on)[-1]]
    start = int(last_off[-1]) + 1 if last_off.size else int(np.flatnonzero(on)[0])
    return float(log.estimate[min(start, len(log.estimate) - 1), 2])


def _first_stop(log: TripLog, target_m: float) -> float:
    """Where the train first came to rest past half its trip, less the target (before
    any creep); the final position's error if it never did (NaN for an empty log)."""
    if log.s_m.size == 0:
        return math.nan
    half = 0.5 * (log.s_m[0] + target_m)
    rest = np.flatnonzero((log.s_m > half) & (log.v_mps == 0.0))
    return float(log.s_m[rest[0]] - target_m) if rest.size else log.final_s_m - target_m


def compute_metrics(
    log: TripLog,
    target_m: float,
    window_s: tuple[float, float],
    true_mass_kg: float = math.nan,
) -> Metrics:
    """KPIs of ``log`` for a stop at ``target_m`` [m] in the arrival ``window_s`` [s]."""
    planned = [r for r in log.solves if r.status is not SolveStatus.NOTHING_TO_PLAN]
    real = [r for r in planned if not r.injected]  # an injected fault computed nothing
    times = np.array([r.solve_time_s for r in real]) if real else np.array([np.nan])
    gaps = [r.relaxation_gap for r in planned if r.status not in FAILED and math.isfinite(r.relaxation_gap)]
    trip = log.final_t_s
    period = float(np.median(np.diff(log.t_s))) if log.t_s.size > 1 else 1.0

    def max_rate(cmd: np.ndarray) -> float:
        return float(np.max(np.abs(np.diff(cmd))) / period) if cmd.size > 1 else 0.0

    return Metrics(
        status=log.status.value,
        final_position_m=log.final_s_m,
        target_position_m=target_m,
        stop_error_m=log.final_s_m - target_m,
        trip_time_s=trip,
        arrival_window_s=window_s,
        lateness_s=max(0.0, trip - window_s[1]),
        energy_j=log.energy_j,
        max_overspeed_mps=log.max_overspeed_mps,
        both_applied_s=log.both_applied_s,
        solves=len(planned),
        failed_solves=sum(r.status in FAILED for r in planned),
        solve_time_median_s=float(np.median(times)),
        solve_time_p95_s=float(np.percentile(times, 95)),
        solve_time_max_s=float(np.max(times)),
        solve_time_first_s=float(times[0]),
        nodes_first=real[0].nodes if real else 0,
        relaxation_gap_max=max(gaps) if gaps else math.nan,
        budget_exceeded=log.events.number(EventKind.BUDGET_EXCEEDED),
        inaccurate_solves=sum(r.status is SolveStatus.INACCURATE for r in planned),
        braking_holds=log.events.number(EventKind.BRAKING_HELD),
        deadline_misses=log.events.number(EventKind.DEADLINE_MISS),
        max_overrun_s=max((r.overrun_s for r in log.solves), default=0.0),
        max_traction_cmd_rate_n_per_s=max_rate(log.traction_cmd_n),
        max_braking_cmd_rate_n_per_s=max_rate(log.braking_cmd_n),
        mass_estimate_kg=float(log.estimate[-1, 2]) if log.estimate is not None and len(log.estimate) else math.nan,
        mass_estimate_at_braking_kg=_mass_at_braking(log),
        true_mass_kg=true_mass_kg,
        creeps=log.creeps,
        creep_failed=log.creep_failed,
        first_stop_error_m=_first_stop(log, target_m),
        energy_kwh=log.energy_kwh,
        auxiliary_kwh=log.auxiliary_kwh,
        regenerated_j=log.regenerated_j,
        injected_faults=log.events.number(EventKind.INJECTED_FAULT),
        fallback_events=log.fallback_events,
        fallback_s=float(np.count_nonzero(log.fallback)) * period if log.fallback is not None else 0.0,
        measurements_lost=log.measurements_lost,
        guard_interventions=log.guard_interventions,
        guard_s=float(np.count_nonzero(log.guard)) * period if log.guard is not None else 0.0,
        force_reversals=force_reversals(log.traction_applied_n, log.braking_applied_n),
        interlock_cuts=log.interlock_cuts,
    )
