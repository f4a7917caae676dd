"""The scenario schema's track (gradients, speed limits, curves, tunnels, stations) and
schedule (an arrival window, or a journey of timing points)."""

from __future__ import annotations

import itertools
from typing import Any

from pydantic import Field, model_validator

from railmpc.scenario.schema_train import NonNegative, Positive, Strict


class GradientSection(Strict):
    start_m: NonNegative
    gradient_permille: float = Field(ge=-100, le=100, description="positive = uphill")


class SpeedLimitSection(Strict):
    start_m: NonNegative
    limit_mps: Positive


def _check_sections(name: str, starts: list[float], length: float) -> None:
    if not starts or starts[0] != 0.0:
        raise ValueError(f"{name}[0].start_m must be 0 (the profile must cover the whole track)")
    for i, (a, b) in enumerate(itertools.pairwise(starts), start=1):
        if b <= a:
            raise ValueError(f"{name}[{i}].start_m = {b} must be greater than the previous {a}")
    if starts[-1] >= length:
        raise ValueError(f"{name}[{len(starts) - 1}].start_m = {starts[-1]} is not before the track end {length}")


class CurvatureSection(Strict):
    """A curve from ``start_m``: radius (signed: + right, - left; None = straight) at its start
    and end; a change of radius within a section is a clothoid (curvature linear in s)."""

    start_m: NonNegative
    radius_start_m: float | None = None
    radius_end_m: float | None = None

    @model_validator(mode="after")
    def _check(self) -> CurvatureSection:
        for name in ("radius_start_m", "radius_end_m"):
            r = getattr(self, name)
            if r is not None and abs(r) < 50.0:
                raise ValueError(f"{name} = {r:g} m: a radius below 50 m is not a railway curve")
        return self


class TunnelSection(Strict):
    start_m: NonNegative
    length_m: NonNegative
    cross_section_m2: Positive


class TrackSpec(Strict):
    length_m: Positive
    gradients: list[GradientSection] = Field(
        default_factory=lambda: [GradientSection(start_m=0.0, gradient_permille=0.0)]
    )
    speed_limits: list[SpeedLimitSection] = Field(min_length=1)
    curvatures: list[CurvatureSection] = Field(default_factory=list)
    tunnels: list[TunnelSection] = Field(default_factory=list)
    stops_m: list[NonNegative] = Field(default_factory=list, description="station positions (TTOBench stops)")

    @model_validator(mode="after")
    def _check(self) -> TrackSpec:
        _check_sections("gradients", [g.start_m for g in self.gradients], self.length_m)
        _check_sections("speed_limits", [s.start_m for s in self.speed_limits], self.length_m)
        if self.curvatures:
            _check_sections("curvatures", [c.start_m for c in self.curvatures], self.length_m)
        for i, (a, b) in enumerate(itertools.pairwise(self.stops_m), start=1):
            if b <= a:
                raise ValueError(f"stops_m[{i}] = {b} must be greater than the previous {a}")
        if self.stops_m and self.stops_m[-1] > self.length_m:
            raise ValueError(f"stops_m[{len(self.stops_m) - 1}] = {self.stops_m[-1]} is beyond length_m")
        for i, tu in enumerate(self.tunnels):
            if tu.start_m + tu.length_m > self.length_m:
                raise ValueError(f"tunnels[{i}] ends at {tu.start_m + tu.length_m:g} m, beyond length_m")
        return self


class TimingPoint(Strict):
    """A TTOBench timing point: a time window and a speed window at a position (None: not
    set). Both speed bounds 0: a stopping point (a station's arrival or departure)."""

    position_m: NonNegative
    earliest_s: NonNegative | None = None
    latest_s: NonNegative | None = None
    min_speed_mps: NonNegative | None = None
    max_speed_mps: NonNegative | None = None

    @property
    def is_stop(self) -> bool:
        return self.min_speed_mps == 0.0 and self.max_speed_mps == 0.0

    @model_validator(mode="after")
    def _check(self) -> TimingPoint:
        if self.earliest_s is not None and self.latest_s is not None and self.latest_s < self.earliest_s:
            raise ValueError(f"latest_s = {self.latest_s:g} is before earliest_s = {self.earliest_s:g}")
        lo, hi = self.min_speed_mps, self.max_speed_mps
        if lo is not None and hi is not None and hi < lo:
            raise ValueError(f"max_speed_mps = {hi:g} is below min_speed_mps = {lo:g}")
        return self


class ScheduleSpec(Strict):
    """One trip (origin, destination, arrival window, passing points) or a journey:
    TTOBench timing points, run section after section. With timing points the four trip
    fields are the whole journey's (filled in from the points)."""

    origin_m: NonNegative = 0.0
    destination_m: Positive
    arrival_min_s: NonNegative = 0.0
    arrival_max_s: Positive
    timing_points: list[TimingPoint] = Field(default_factory=list)
    passing_points: list[TimingPoint] = Field(
        default_factory=list,
        description="one trip's passing points (times from its departure), kept by the controllers",
    )

    @model_validator(mode="before")
    @classmethod
    def _from_points(cls, data: Any) -> Any:
        if not isinstance(data, dict) or not data.get("timing_points"):
            return data
        points = data["timing_points"]
        if not isinstance(points, list) or len(points) < 2 or not all(isinstance(p, dict) for p in points):
            return data  # the field validation reports it
        first, last = points[0], points[-1]
        derived = {
            "origin_m": first.get("position_m", 0.0),
            "destination_m": last.get("position_m"),
            "arrival_min_s": last.get("earliest_s") or 0.0,
            "arrival_max_s": last.get("latest_s") if last.get("latest_s") is not None else 1e6,
        }
        for key, value in derived.items():  # (a written-out journey repeats them)
            given = data.get(key)
            if given is not None and value is not None and given != value:
                raise ValueError(f"{key} = {given} disagrees with the timing points ({value}); give one or the other")
        return {**data, **derived}

    @model_validator(mode="after")
    def _check(self) -> ScheduleSpec:
        if self.destination_m <= self.origin_m:
            raise ValueError("destination_m must be beyond origin_m")
        if self.arrival_max_s <= self.arrival_min_s:
            raise ValueError("arrival_max_s must be greater than arrival_min_s")
        if self.timing_points:
            _check_journey(self.timing_points)
        if self.passing_points and self.timing_points:
            raise ValueError("passing_points: a journey's passing points are its timing points; give one or the other")
        prev = self.origin_m
        for i, p in enumerate(self.passing_points):
            if p.is_stop:
                raise ValueError(f"passing_points[{i}]: a passing point cannot be a stop (both speed bounds 0)")
            if not prev < p.position_m < self.destination_m:
                raise ValueError(
                    f"passing_points[{i}].position_m = {p.position_m:g} m is not between the previous point "
                    f"({prev:g} m) and destination_m ({self.destination_m:g} m)"
                )
            prev = p.position_m
        return self

    @property
    def is_journey(self) -> bool:
        return len(self.sections()) > 1 or any(not p.is_stop for p in self.timing_points)

    def sections(self) -> list[tuple[TimingPoint, TimingPoint, list[TimingPoint]]]:
        """(departure, arrival, passing points between) of each section of a journey."""
        pts = self.timing_points
        out: list[tuple[TimingPoint, TimingPoint, list[TimingPoint]]] = []
        dep, passing = pts[0] if pts else None, []
        for p in pts[1:]:
            if not p.is_stop:
                passing.append(p)
            elif dep is None:
                dep = p
            else:
                assert dep is not None
                if p.position_m > dep.position_m:
                    out.append((dep, p, passing))
                    dep, passing = None, []
                else:
                    dep = p
        return out


def _check_journey(points: list[TimingPoint]) -> None:
    """TTOBench's timing-point rules (journeys/README.md)."""
    if len(points) < 2:
        raise ValueError("timing_points: a journey needs at least two timing points")
    for name, p in (("first", points[0]), ("last", points[-1])):
        if not p.is_stop:
            raise ValueError(f"timing_points: the {name} point must be a stopping point (both speed bounds 0)")
    for i, (a, b) in enumerate(itertools.pairwise(points), start=1):
        if b.position_m < a.position_m:
            raise ValueError(
                f"timing_points[{i}].position_m = {b.position_m:g} is before the previous {a.position_m:g}"
            )
        if b.position_m == a.position_m and not (a.is_stop and b.is_stop):
            raise ValueError(
                f"timing_points[{i}]: two points at {b.position_m:g} m must both be stopping points "
                "(a station's arrival and departure)"
            )
        if i >= 2 and b.position_m == a.position_m == points[i - 2].position_m:
            raise ValueError(f"timing_points[{i}]: three points at {b.position_m:g} m")
        ta = a.earliest_s if a.earliest_s is not None else a.latest_s
        tb = b.latest_s if b.latest_s is not None else b.earliest_s
        if ta is not None and tb is not None and tb < ta:
            raise ValueError(f"timing_points[{i}]: its window ends at {tb:g} s, before the previous point's {ta:g} s")
    for i, p in enumerate(points[1:-1], start=1):
        prev, nxt = points[i - 1], points[i + 1]
        if p.is_stop and prev.position_m != p.position_m and nxt.position_m != p.position_m:
            raise ValueError(
                f"timing_points[{i}]: a station at {p.position_m:g} m needs an arrival and a departure point"
            )
