"""The sections of a scenario's schedule: one trip, or a journey's stop-to-stop sections."""

from __future__ import annotations

import math
from dataclasses import dataclass

from railmpc.scenario.schema import ScenarioSpec, TimingPoint


@dataclass(frozen=True)
class Section:
    """One stop-to-stop run. Times are from the start of the journey [s].

    Args:
        from_m, to_m: the two stops [m].
        depart_s: the earliest departure (the departure point's earliest time; 0 for the
            first section or a single trip).
        arrive_min_s, arrive_max_s: the arrival window (inf: no latest arrival).
        min_dwell_s: the least dwell at the stop it starts from: the departure point's
            earliest time less the arrival point's latest (0 for the first section).
        passing: passing points between the stops.
    """

    from_m: float
    to_m: float
    depart_s: float
    arrive_min_s: float
    arrive_max_s: float
    min_dwell_s: float = 0.0
    passing: tuple[TimingPoint, ...] = ()

    @property
    def allowance_s(self) -> float:
        """The scheduled running time: latest arrival less the earliest departure."""
        return self.arrive_max_s - self.depart_s


def scenario_sections(spec: ScenarioSpec) -> list[Section]:
    """The sections of ``spec.schedule``: its journey's, or the one trip."""
    sch = spec.schedule
    if not sch.timing_points:
        return [Section(sch.origin_m, sch.destination_m, 0.0, sch.arrival_min_s, sch.arrival_max_s)]
    out: list[Section] = []
    prev_arrival: TimingPoint | None = None
    for dep, arr, passing in sch.sections():
        depart = dep.earliest_s if dep.earliest_s is not None else 0.0
        dwell = 0.0
        if prev_arrival is not None and prev_arrival.latest_s is not None and dep.earliest_s is not None:
            dwell = max(dep.earliest_s - prev_arrival.latest_s, 0.0)
        out.append(
            Section(
                dep.position_m,
                arr.position_m,
                depart,
                arr.earliest_s if arr.earliest_s is not None else 0.0,
                arr.latest_s if arr.latest_s is not None else math.inf,
                dwell,
                tuple(passing),
            )
        )
        prev_arrival = arr
    return out
