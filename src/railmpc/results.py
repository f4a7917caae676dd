"""The results of runs: one trip (:class:`RunResult`) and a journey of sections
(:class:`SectionRun`, :class:`JourneyResult`). They hold data and say it as plain dicts;
the runners (:mod:`railmpc.api`, :mod:`railmpc.journey`) make them."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from railmpc.metrics import SAFETY_COUNTS, Metrics
from railmpc.plain import plain
from railmpc.planning.sections import Section, scenario_sections
from railmpc.records import TripLog
from railmpc.scenario.schema import ScenarioSpec, TimingPoint


@dataclass(frozen=True)
class RunResult:
    spec: ScenarioSpec
    log: TripLog
    metrics: Metrics


ARRIVAL_TOLERANCE_S = 1e-6


@dataclass(frozen=True)
class SectionRun:
    """One section of a journey: its schedule, when it left, and its closed-loop run (in
    the section's own time, 0 at departure)."""

    index: int
    section: Section
    depart_s: float  # from the journey's start
    result: RunResult
    wall_s: float

    @property
    def arrival_s(self) -> float:
        return self.depart_s + self.result.metrics.trip_time_s

    @property
    def on_time(self) -> bool:
        sec = self.section
        return sec.arrive_min_s - ARRIVAL_TOLERANCE_S <= self.arrival_s <= sec.arrive_max_s + ARRIVAL_TOLERANCE_S

    def to_dict(self) -> dict[str, Any]:
        m = self.result.metrics
        sec = self.section
        d = {
            "index": self.index,
            "from_m": sec.from_m,
            "to_m": sec.to_m,
            "started_at_m": self.result.log.s_m[0] if self.result.log.s_m.size else sec.from_m,
            "depart_s": self.depart_s,
            "arrival_s": self.arrival_s,
            "window_s": [sec.arrive_min_s, sec.arrive_max_s if math.isfinite(sec.arrive_max_s) else None],
            "on_time": self.on_time,
            "running_time_s": m.trip_time_s,
            "stop_error_m": m.stop_error_m,
            "max_overspeed_mps": m.max_overspeed_mps,
            "energy_j": m.energy_j,
            "energy_kwh": m.energy_kwh,
            "auxiliary_kwh": m.auxiliary_kwh,
            "status": m.status,
            "solves": m.solves,
            "failed_solves": m.failed_solves,
            "inaccurate_solves": m.inaccurate_solves,
            "budget_exceeded": m.budget_exceeded,
            "braking_holds": m.braking_holds,
            "solve_time_median_s": m.solve_time_median_s,
            "solve_time_max_s": m.solve_time_max_s,
            "creeps": m.creeps,
            "both_applied_s": m.both_applied_s,
            "force_reversals": m.force_reversals,
            **{k: getattr(m, k) for k in SAFETY_COUNTS},
            "max_overrun_s": m.max_overrun_s,
            "wall_s": self.wall_s,
        }
        out: dict[str, Any] = plain(d)
        return out


@dataclass(frozen=True)
class JourneyResult:
    spec: ScenarioSpec
    sections: list[SectionRun]

    @property
    def arrived(self) -> bool:
        return all(s.result.metrics.status == "arrived" for s in self.sections) and len(self.sections) == len(
            scenario_sections(self.spec)
        )

    def to_json(self) -> dict[str, Any]:
        """:meth:`to_dict` with every non-finite number as None (JSON has no NaN); the
        contents of metrics.json."""
        clean: dict[str, Any] = plain(self.to_dict(), finite=True)
        return clean

    def timing_points(self) -> list[dict[str, Any]]:
        """Every timing point the journey reached: when the train was there and how fast,
        beside the point's time window and speed bounds (``ok``: both kept). A section's
        departure is when its run began, its arrival when the train came to rest."""
        points = self.spec.schedule.sections()
        out = []
        for r in self.sections:
            dep, arr, passing = points[r.index]
            out.append(reached(dep, r.depart_s, 0.0))
            out += passed(r.result.log, passing, r.depart_s)
            if r.result.metrics.status == "arrived":
                out.append(reached(arr, r.arrival_s, 0.0))
        return out

    def to_dict(self) -> dict[str, Any]:
        secs = [s.to_dict() for s in self.sections]
        errors = [abs(s["stop_error_m"]) for s in secs]
        points = self.timing_points()
        d = {
            "scenario": self.spec.name,
            "status": "arrived" if self.arrived else "timeout",
            "sections_run": len(secs),
            "final_position_m": self.sections[-1].result.metrics.final_position_m if secs else math.nan,
            "arrival_s": self.sections[-1].arrival_s if secs else math.nan,
            "max_abs_stop_error_m": max(errors) if errors else math.nan,
            "stops_within_0_3_m": sum(e <= 0.3 for e in errors),
            "arrivals_on_time": sum(s["on_time"] for s in secs),
            "max_overspeed_mps": max(s["max_overspeed_mps"] for s in secs) if secs else math.nan,
            "energy_j": sum(s["energy_j"] for s in secs),
            "energy_kwh": sum(s["energy_kwh"] for s in secs),
            "auxiliary_kwh": sum(s["auxiliary_kwh"] for s in secs),
            "solves": sum(s["solves"] for s in secs),
            "failed_solves": sum(s["failed_solves"] for s in secs),
            "inaccurate_solves": sum(s["inaccurate_solves"] for s in secs),
            "force_reversals": sum(s["force_reversals"] for s in secs),
            "solve_time_max_s": max(s["solve_time_max_s"] for s in secs) if secs else math.nan,
            **{k: sum(s[k] for s in secs) for k in SAFETY_COUNTS},
            "max_overrun_s": max((s["max_overrun_s"] for s in secs), default=0.0),
            "wall_s": sum(s["wall_s"] for s in secs),
            "timing_points_kept": sum(p["ok"] for p in points),
            "timing_points": points,
            "sections": secs,
        }
        out: dict[str, Any] = plain(d)
        return out


def passed(log: TripLog, passing: list[TimingPoint], depart_s: float = 0.0) -> list[dict[str, Any]]:
    """The passing points the run reached (:func:`reached`), each when the head first got
    there (interpolated between periods), in the time of ``depart_s`` + the run's."""
    s = np.maximum.accumulate(log.s_m)  # (the true position: it never goes back)
    out = []
    for p in passing:
        k = int(np.searchsorted(s, p.position_m))
        if 0 < k < s.size:
            w = (p.position_m - s[k - 1]) / max(s[k] - s[k - 1], 1e-12)
            t_s = log.t_s[k - 1] + w * (log.t_s[k] - log.t_s[k - 1])
            v = log.v_mps[k - 1] + w * (log.v_mps[k] - log.v_mps[k - 1])
            out.append(reached(p, depart_s + float(t_s), float(v)))
    return out


def reached(point: TimingPoint, t_s: float, v_mps: float) -> dict[str, Any]:
    """A timing point reached at ``t_s`` with speed ``v_mps``, against its window and bounds."""
    lo_t, hi_t = point.earliest_s, point.latest_s
    lo_v, hi_v = point.min_speed_mps, point.max_speed_mps
    ok = (
        (lo_t is None or t_s >= lo_t - ARRIVAL_TOLERANCE_S)
        and (hi_t is None or t_s <= hi_t + ARRIVAL_TOLERANCE_S)
        and (lo_v is None or v_mps >= lo_v - 1e-9)
        and (hi_v is None or v_mps <= hi_v + 1e-9)
    )
    return {
        "position_m": point.position_m,
        "time_s": t_s,
        "window_s": [lo_t, hi_t],
        "speed_mps": v_mps,
        "speed_bounds_mps": [lo_v, hi_v],
        "ok": bool(ok),
    }
