"""Whole-line journeys: a TTOBench timetable run section after section in closed loop.

Each section is one closed-loop trip (:func:`railmpc.api.run`) from where the train
actually came to rest to the next stop. It departs at the departure point's earliest time,
or after the least dwell if it arrived late; its arrival window is the arrival point's,
measured from that departure (the thesis's t_min(s) / t_max(s) of Eq. 4.1.2.8 at the stop).
One run of a journey is one train: the journey's seed draws one true mass and one set of
delay errors for every section, and each section draws its noise from streams of its own
(:mod:`railmpc.streams`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from railmpc.api import run
from railmpc.plain import json_text
from railmpc.planning.sections import Section, scenario_sections
from railmpc.plant import Measurement
from railmpc.results import ARRIVAL_TOLERANCE_S, JourneyResult, SectionRun
from railmpc.scenario.loader import ScenarioError, scenario_from_dict
from railmpc.scenario.schema import ScenarioSpec

__all__ = ["ARRIVAL_TOLERANCE_S", "JourneyResult", "SectionRun", "run_journey", "section_spec"]


def section_spec(spec: ScenarioSpec, index: int, sec: Section, start_m: float, depart_s: float) -> ScenarioSpec:
    """The single trip of section ``index``: from ``start_m`` (where the train rests) to the
    section's stop, its arrival window measured from ``depart_s``."""
    data = spec.model_dump(mode="json", exclude_none=True)
    data["name"] = f"{spec.name}-section-{index + 1}"
    latest = sec.arrive_max_s - depart_s if math.isfinite(sec.arrive_max_s) else 1e6
    earliest = max(sec.arrive_min_s - depart_s, 0.0)
    if latest <= earliest:  # departed too late to be on time: the window is lost, arrive soonest
        earliest, latest = 0.0, max(latest, 1.0)
    ctl = data.get("controller", {})
    if ctl.get("formulation", "convex") == "convex" and ctl.get("w_e", 0.0) == 0.0:
        earliest = 0.0  # (the convex controller at minimum time cannot hold back: ScenarioSpec)
    allowance = data.get("controller", {}).get("arrival_allowance_s", 0.0)
    if latest - allowance <= earliest:
        data.setdefault("controller", {})["arrival_allowance_s"] = 0.0
    passing = []
    for pp in sec.passing:
        if pp.max_speed_mps is not None:  # a speed bound at a point: a 1 m restriction around it
            data["track"]["speed_limits"] = _restrict(data["track"]["speed_limits"], pp.position_m, pp.max_speed_mps)
        point = pp.model_dump(exclude_none=True)
        for key in ("earliest_s", "latest_s"):  # in the section's time (it departs at 0)
            if key in point:
                point[key] = max(point[key] - depart_s, 0.0)
        passing.append(point)
    data["schedule"] = {
        "origin_m": start_m,
        "destination_m": sec.to_m,
        "arrival_min_s": earliest,
        "arrival_max_s": latest,
        "passing_points": passing,
    }
    sim = data.setdefault("simulation", {})
    sim["section"] = index  # its own noise streams; the same seed, so the same true train
    sim.pop("timeout_s", None)
    try:
        return scenario_from_dict(data, f"{spec.name} section {index + 1}")
    except ScenarioError as e:
        raise ScenarioError(f"{spec.name}: section {index + 1} ({sec.from_m:g}-{sec.to_m:g} m): {e}") from None


def _restrict(limits: list[dict[str, float]], at_m: float, limit_mps: float) -> list[dict[str, float]]:
    """``limits`` (speed-limit sections) with at most ``limit_mps`` on [at_m - 0.5, at_m + 0.5]."""
    starts = [x["start_m"] for x in limits]
    values = [x["limit_mps"] for x in limits]

    def at(s: float) -> float:
        i = max(i for i, x in enumerate(starts) if x <= s)
        return values[i]

    lo, hi = max(at_m - 0.5, 0.0), at_m + 0.5
    cuts = sorted({*starts, lo, hi})
    out: list[dict[str, float]] = []
    for s in cuts:
        v = min(at(s), limit_mps) if lo <= s < hi else at(s)
        if not out or out[-1]["limit_mps"] != v:
            out.append({"start_m": s, "limit_mps": v})
    return out


def run_journey(
    spec: ScenarioSpec,
    on_period: Callable[[int, Measurement], None] | None = None,
    on_section: Callable[[SectionRun], None] | None = None,
) -> JourneyResult:
    """Run every section of ``spec``'s journey in closed loop; a section that does not come
    to rest in time ends the journey (the sections run so far are kept)."""
    sections = scenario_sections(spec)
    runs: list[SectionRun] = []
    start_m, arrived_s = sections[0].from_m, 0.0
    for i, sec in enumerate(sections):
        depart = sec.depart_s if i == 0 else max(sec.depart_s, arrived_s + sec.min_dwell_s)
        sub = section_spec(spec, i, sec, start_m, depart)

        def tick(y: Measurement, i: int = i) -> None:
            if on_period is not None:
                on_period(i, y)

        t0 = time.perf_counter()
        res = run(sub, on_period=tick)
        done = SectionRun(i, sec, depart, res, time.perf_counter() - t0)
        runs.append(done)
        if on_section is not None:
            on_section(done)
        if res.metrics.status != "arrived":
            break
        start_m, arrived_s = res.metrics.final_position_m, done.arrival_s
    return JourneyResult(spec, runs)


def journey_trajectory(result: JourneyResult) -> dict[str, np.ndarray]:
    """The whole journey's periods in journey time: section, t, s, v, forces, limit."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("section", "t_s", "s_m", "v_mps", "force_n", "limit")}
    for r in result.sections:
        log = r.result.log
        cols["section"].append(np.full(log.t_s.size, r.index))
        cols["t_s"].append(log.t_s + r.depart_s)
        cols["s_m"].append(log.s_m)
        cols["v_mps"].append(log.v_mps)
        cols["force_n"].append(log.traction_applied_n - log.braking_applied_n)
        cols["limit"].append(log.speed_limit_mps)
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}


def journey_csv(result: JourneyResult) -> str:
    """Every control period of every section: section index, journey time, then the
    section's own trajectory columns (:data:`railmpc.api.TRAJECTORY_COLUMNS`)."""
    from railmpc.api import trajectory_csv

    lines: list[str] = []
    for r in result.sections:
        body = trajectory_csv(r.result.log).splitlines()
        if not lines:
            lines.append("section,journey_t_s," + body[0])
        for row, t in zip(body[1:], r.result.log.t_s, strict=True):
            lines.append(f"{r.index},{t + r.depart_s:.6g},{row}")
    return "\n".join(lines) + "\n"


# every file write_journey_outputs may put in its folder (the CLI checks them before the run)
JOURNEY_FILES = ("metrics.json", "trajectory.csv", "scenario.toml", "journey.png", "solve_times.png")


def write_journey_outputs(result: JourneyResult, out_dir: Any, figures: bool = True) -> list[Any]:
    """metrics.json (the journey's KPIs and a ``sections`` list), trajectory.csv,
    scenario.toml and, with ``figures``, journey.png (speed and time against position) and
    solve_times.png. Each file is written under a temporary name, renamed when complete."""
    from pathlib import Path

    from railmpc.outputs import staged, write_atomic
    from railmpc.scenario import scenario_to_toml

    out = Path(out_dir)
    with staged(out) as (work, names):
        names += [work / "metrics.json", work / "trajectory.csv", work / "scenario.toml"]
        write_atomic(names[0], json_text(result.to_json()))
        write_atomic(names[1], journey_csv(result))
        write_atomic(names[2], scenario_to_toml(result.spec))
        if figures and result.sections:
            from railmpc.report.line import journey_figures

            names += journey_figures(result, work)
    return [out / p.name for p in names]
