"""A timetable from a running-time margin, the way running-time tools express allowances:
every station of the track between the origin and the destination, each section's
running time its minimum running time (``railmpc runtime``: full traction, full braking)
times ``1 + running_time_margin``, plus the traction delay (the train cannot start before
its first command acts), and a dwell at every intermediate station.

    [schedule.timetable]
    running_time_margin = 0.2   # 20 % over the minimum running time
    dwell_s = 30.0              # at every intermediate station
    arrival_window_s = 30.0     # an arrival may be this much early (default)
    departure_window_s = 5.0    # and a departure this much late (default)

The scenario's ``[schedule]`` may also give ``origin_m`` and ``destination_m`` (default:
the first and the last station); they must be stations. The expansion writes the
journey's timing points, so ``railmpc scenarios --show`` and the written ``scenario.toml``
carry the timetable the run kept.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

from pydantic import Field, ValidationError

from railmpc.scenario.errors import ScenarioError, validation_message
from railmpc.scenario.feasibility import min_running_time
from railmpc.scenario.schema import STATION_TOLERANCE_M, ScenarioSpec
from railmpc.scenario.schema_train import NonNegative, Strict


class TimetableSpec(Strict):
    running_time_margin: NonNegative = Field(description="running time = minimum x (1 + margin)")
    dwell_s: NonNegative = Field(description="the dwell at every intermediate station [s]")
    arrival_window_s: float = Field(30.0, gt=0, description="how early an arrival may be [s]")
    departure_window_s: float = Field(5.0, gt=0, description="how late a departure may be [s]")


def expand_timetable(
    data: dict[str, Any], source: str, validate: Callable[[dict[str, Any]], ScenarioSpec]
) -> dict[str, Any]:
    """``data`` with ``schedule.timetable`` turned into timing points (``data`` itself if it
    has none). ``validate`` validates a scenario dict (its errors name ``source``); the
    train and track are validated, with a provisional schedule, before any running time is
    computed."""
    sched = data.get("schedule")
    if not isinstance(sched, dict) or "timetable" not in sched:
        return data
    rest = dict(sched)
    table = rest.pop("timetable")
    if not isinstance(table, dict):
        raise ScenarioError(f"{source}: schedule.timetable: expected a table, got {table!r}")
    try:
        tt = TimetableSpec.model_validate(table)
    except ValidationError as err:
        raise ScenarioError(validation_message(source, err, "schedule.timetable.")) from None
    unknown = set(rest) - {"origin_m", "destination_m"}
    if unknown:
        raise ScenarioError(f"{source}: schedule.{sorted(unknown)[0]}: not allowed with schedule.timetable")
    track = data.get("track") if isinstance(data.get("track"), dict) else {}
    stops = [float(s) for s in (track or {}).get("stops_m", [])]
    stations = _stations(stops, rest, source)
    provisional = {**data, "schedule": {"origin_m": stations[0], "destination_m": stations[-1], "arrival_max_s": 1e6}}
    spec = validate(provisional)
    return {**data, "schedule": {"timing_points": timing_points(spec, stations, tt, source)}}


def _stations(stops: list[float], rest: dict[str, Any], source: str) -> list[float]:
    if len(stops) < 2:
        raise ScenarioError(f"{source}: schedule.timetable: the track has {len(stops)} station(s) (track.stops_m)")
    ends = []
    for key, default in (("origin_m", stops[0]), ("destination_m", stops[-1])):
        x = rest.get(key, default)
        if not isinstance(x, (int, float)):
            raise ScenarioError(f"{source}: schedule.{key}: expected a number, got {x!r}")
        near = min(stops, key=lambda s: abs(s - x))
        if abs(near - x) > STATION_TOLERANCE_M:
            raise ScenarioError(f"{source}: schedule.{key} = {x:g} m is no station (the nearest is {near:g} m)")
        ends.append(near)
    chosen = [s for s in stops if ends[0] <= s <= ends[1]]
    if len(chosen) < 2:
        raise ScenarioError(f"{source}: schedule.destination_m must be a station beyond origin_m")
    return chosen


def timing_points(spec: ScenarioSpec, stations: list[float], tt: TimetableSpec, source: str) -> list[dict[str, float]]:
    """The journey through ``stations``: a departure at 0 from the first; at each next one an
    arrival window ending at the departure plus its section's running time, and (but at
    the last) a departure window from that end plus the dwell."""
    points = [_stop(stations[0], 0.0, 0.0)]
    depart = 0.0
    for i, (a, b) in enumerate(itertools.pairwise(stations)):
        t_min = min_running_time(spec, a, b)  # (cached: the feasibility check asks again)
        if math.isinf(t_min):
            raise ScenarioError(
                f"{source}: schedule.timetable: full traction cannot move the train from {a:g} to {b:g} m "
                "(railmpc runtime shows where)"
            )
        latest = _tenth_up(depart + t_min * (1.0 + tt.running_time_margin) + spec.train.traction_delay_s)
        earliest = _tenth_up(max(latest - tt.arrival_window_s, depart + t_min))
        points.append(_stop(b, earliest, latest))
        if i < len(stations) - 2:
            depart = latest + tt.dwell_s
            points.append(_stop(b, depart, depart + tt.departure_window_s))
    return points


def _tenth_up(t_s: float) -> float:
    """``t_s`` rounded up to a tenth of a second (a timetable's resolution; never earlier)."""
    return math.ceil(t_s * 10.0 - 1e-9) / 10.0


def _stop(position_m: float, earliest_s: float, latest_s: float) -> dict[str, float]:
    return {
        "position_m": position_m,
        "earliest_s": earliest_s,
        "latest_s": latest_s,
        "min_speed_mps": 0.0,
        "max_speed_mps": 0.0,
    }
