"""One closed-loop run of a whole line (a journey, or a single trip) as one row of a lines
campaign: where it stopped, which timing points it kept, what it spent, against the
open-loop plan of the same timetable.

The row's fields (:data:`LINE_FIELDS`) are the same for a trip and a journey, so a sweep
over tracks with and without intermediate stations makes one table.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from railmpc.plain import plain
from railmpc.results import JourneyResult, RunResult, passed, reached
from railmpc.scenario.schema import TimingPoint

# the safe stop counts as driving the departure while the train is this close to the
# stop it leaves
DEPARTURE_ZONE_M = 100.0

LINE_FIELDS = (
    "track_id",
    "train_id",
    "controller_id",
    "stops",
    "worst_stop_error_m",
    "stops_within_0_3_m",
    "timing_points",
    "timing_points_kept",
    "worst_lateness_s",
    "worst_earliness_s",
    "max_overspeed_mps",
    "both_applied_s",
    "solves",
    "failed_solves",
    "fallback_s",
    "departure_fallback_s",
    "guard_interventions",
    "energy_kwh",
    "plan_energy_kwh",
    "plan_energy_aimed_kwh",
    "plan_error",
    "solve_time_median_s",
    "solve_time_p99_s",
    "solve_time_max_s",
)


def _runs(result: RunResult | JourneyResult) -> list[RunResult]:
    return [s.result for s in result.sections] if isinstance(result, JourneyResult) else [result]


def departure_fallback_s(run: RunResult) -> float:
    """Seconds the safe stop drove while the train was within ``DEPARTURE_ZONE_M`` of where
    the run began."""
    log = run.log
    if log.fallback is None or log.t_s.size < 2:
        return 0.0
    dt = float(np.median(np.diff(log.t_s)))
    near = (log.s_m - log.s_m[0]) < DEPARTURE_ZONE_M
    return float(np.count_nonzero(log.fallback & near)) * dt


def _window_misses(result: RunResult | JourneyResult) -> tuple[float, float]:
    """The worst arrival after its window's end and before its start [s] (0: none)."""
    if isinstance(result, JourneyResult):
        arrivals = [(r.arrival_s, r.section.arrive_min_s, r.section.arrive_max_s) for r in result.sections]
    else:
        sch = result.spec.schedule
        arrivals = [(result.metrics.trip_time_s, sch.arrival_min_s, sch.arrival_max_s)]
    late = max((t - hi for t, _, hi in arrivals), default=0.0)
    early = max((lo - t for t, lo, _ in arrivals), default=0.0)
    return max(late, 0.0), max(early, 0.0)


def line_row(result: RunResult | JourneyResult) -> dict[str, Any]:
    """The campaign row of one run (``track_id`` / ``train_id`` and ``plan_energy_kwh`` are
    filled in by the caller, who knows the scenario file and the plan)."""
    runs = _runs(result)
    errors = [abs(r.metrics.stop_error_m) for r in runs if r.metrics.status == "arrived"]
    if isinstance(result, JourneyResult):
        kept = sum(p["ok"] for p in result.timing_points())
        n_points = len(result.spec.schedule.timing_points)  # (those not reached are not kept)
    else:  # the departure, the passing points reached, the arrival in its window
        m, sch = result.metrics, result.spec.schedule
        arrival = TimingPoint(position_m=sch.destination_m, earliest_s=sch.arrival_min_s, latest_s=sch.arrival_max_s)
        points = passed(result.log, sch.passing_points)
        if m.status == "arrived":
            points.append(reached(arrival, m.trip_time_s, 0.0))
        kept = 1 + sum(p["ok"] for p in points)
        n_points = 2 + len(sch.passing_points)
    late, early = _window_misses(result)
    times = np.array([s.solve_time_s for r in runs for s in r.log.solves])
    row: dict[str, Any] = plain(
        {
            "stops": len(runs),
            "worst_stop_error_m": max(errors) if len(errors) == len(runs) else math.inf,
            "stops_within_0_3_m": sum(e <= 0.3 for e in errors),
            "timing_points": n_points,
            "timing_points_kept": kept,
            "worst_lateness_s": late,
            "worst_earliness_s": early,
            "max_overspeed_mps": max(r.metrics.max_overspeed_mps for r in runs),
            "both_applied_s": sum(r.metrics.both_applied_s for r in runs),
            "solves": sum(r.metrics.solves for r in runs),
            "failed_solves": sum(r.metrics.failed_solves for r in runs),
            "fallback_s": sum(r.metrics.fallback_s for r in runs),
            "departure_fallback_s": sum(departure_fallback_s(r) for r in runs),
            "guard_interventions": sum(r.metrics.guard_interventions for r in runs),
            "energy_kwh": sum(r.metrics.energy_kwh for r in runs),
            "solve_time_median_s": float(np.median(times)) if times.size else math.nan,
            "solve_time_p99_s": float(np.percentile(times, 99)) if times.size else math.nan,
            "solve_time_max_s": float(times.max()) if times.size else math.nan,
        }
    )  # (Python numbers: NumPy's would be stored as text)
    return row


def plan_energy_kwh(spec: Any, aimed: bool = False) -> float:
    """The pantograph energy of the open-loop minimum-energy plan of ``spec``'s timetable
    (``railmpc plan --objective min-energy``: the convex planner, each section in its
    scheduled running time; ``aimed``: in the running time the controller aims at, its
    ``arrival_allowance_s`` inside the window) for the train the run drives: the model with
    the run's drawn mass and Davis errors (``scenario.build.true_train_of``), which its
    Kalman filter learns. Raises the planner's error if it fails."""
    from railmpc.planning.api import plan_scenario
    from railmpc.planning.planner import Objective
    from railmpc.scenario.build import make_train, true_train_of

    earlier = spec.controller.arrival_allowance_s if aimed else 0.0
    train = true_train_of(spec, make_train(spec.train))
    report = plan_scenario(spec, "convex", Objective.MIN_ENERGY, train=train, earlier_s=earlier, replay=False)
    return float(report.energy_kwh)


def plan_energies(spec: Any) -> dict[str, Any]:
    """A campaign row's plan fields: ``plan_energy_kwh`` and ``plan_energy_aimed_kwh``
    (:func:`plan_energy_kwh`; NaN where the planner fails) and ``plan_error`` (what the
    planner said where it failed, else empty)."""
    from railmpc.planning.planner import PlanError

    out: dict[str, Any] = {}
    errors = []
    for key, aimed in (("plan_energy_kwh", False), ("plan_energy_aimed_kwh", True)):
        try:
            out[key] = plan_energy_kwh(spec, aimed)
        except (PlanError, ValueError) as e:
            out[key] = math.nan
            errors.append(f"{'aimed plan' if aimed else 'plan'}: {e}")
    out["plan_error"] = "; ".join(errors)
    return out
