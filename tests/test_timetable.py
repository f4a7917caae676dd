"""A timetable from a running-time margin (``[schedule.timetable]``): its running times
against the physics of a train that can be solved by hand, its dwells and windows, its
one-line errors, and every shipped TTOBench track with every shipped train."""

from __future__ import annotations

import math
from typing import Any

import pytest

from railmpc.scenario import ScenarioError, ttobench
from railmpc.scenario.loader import scenario_from_dict

MASS, FORCE, BRAKE, VMAX = 1.0e5, 1.0e5, 1.0e5, 20.0  # 1 m/s^2 both ways, 20 m/s
STOPS = [0.0, 1000.0, 3000.0]


def _minimum_time(d: float) -> float:
    """Full traction to the limit, cruise, full braking (no resistance, a flat track)."""
    a = FORCE / MASS
    if d <= VMAX**2 / a:  # a triangle
        return 2.0 * math.sqrt(d / a)
    return 2.0 * VMAX / a + (d - VMAX**2 / a) / VMAX


def _scenario(**timetable: Any) -> dict[str, Any]:
    return {
        "name": "timetable",
        "train": {
            "mass_kg": MASS,
            "davis_a_n": 0.0,
            "davis_b_n_per_mps": 0.0,
            "davis_c_n_per_mps2": 0.0,
            "traction": {"kind": "constant", "max_force_n": FORCE},
            "max_braking_force_n": BRAKE,
            "traction_delay_s": 0.7,
            "braking_delay_s": 0.7,
        },
        "track": {
            "length_m": 3000.0,
            "stops_m": STOPS,
            "gradients": [{"start_m": 0.0, "gradient_permille": 0.0}],
            "speed_limits": [{"start_m": 0.0, "limit_mps": VMAX}],
        },
        "schedule": {"timetable": {"running_time_margin": 0.2, "dwell_s": 30.0, **timetable}},
        "simulation": {"period_s": 0.1},
    }


def test_the_running_times_are_the_minimum_ones_with_the_margin_and_the_delay() -> None:
    """Each section's scheduled time (latest arrival less the departure) is its minimum
    running time (by hand: accelerate, cruise, brake) x 1.2 plus the 0.7 s traction delay,
    rounded up to 0.1 s (the max-effort integration on a 2 m grid adds up to a few
    tenths); the dwells are 30 s, the departure windows 5 s and the arrival windows 30 s,
    or what is left of the margin when that is less."""
    spec = scenario_from_dict(_scenario(), "test")
    pts = spec.schedule.timing_points
    assert [p.position_m for p in pts] == [0.0, 1000.0, 1000.0, 3000.0]
    assert (pts[0].earliest_s, pts[0].latest_s) == (0.0, 0.0)
    for (dep, arr), (a, b) in zip(((pts[0], pts[1]), (pts[2], pts[3])), ((0.0, 1000.0), (1000.0, 3000.0)), strict=True):
        assert dep.earliest_s is not None and arr.latest_s is not None and arr.earliest_s is not None
        scheduled, t_min = arr.latest_s - dep.earliest_s, _minimum_time(b - a)
        assert scheduled == pytest.approx(t_min * 1.2 + 0.7, abs=0.3)
        # 30 s early at most, and never before the train can be there
        assert arr.latest_s - arr.earliest_s == pytest.approx(min(30.0, scheduled - t_min), abs=0.3)
    assert pts[1].latest_s is not None and pts[2].earliest_s is not None and pts[2].latest_s is not None
    assert pts[2].earliest_s - pts[1].latest_s == pytest.approx(30.0)
    assert pts[2].latest_s - pts[2].earliest_s == pytest.approx(5.0)


def test_a_margin_of_zero_is_still_a_schedule_the_train_can_keep() -> None:
    spec = scenario_from_dict(_scenario(running_time_margin=0.0), "test")
    assert spec.schedule.is_journey


def test_origin_and_destination_pick_the_stations_between() -> None:
    d = _scenario()
    d["schedule"].update(origin_m=1000.0, destination_m=3000.0)
    pts = scenario_from_dict(d, "test").schedule.timing_points
    assert [p.position_m for p in pts] == [1000.0, 3000.0]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"timetable": {"running_time_margin": -0.1, "dwell_s": 30.0}}, "schedule.timetable.running_time_margin"),
        ({"timetable": {"running_time_margin": 0.2, "dwell_s": 30.0, "dwell": 3}}, "timetable.dwell: unknown key"),
        ({"timetable": {"running_time_margin": 0.2}}, "schedule.timetable.dwell_s"),
        ({"timetable": 0.2}, "schedule.timetable: expected a table"),
        ({"origin_m": 500.0}, "schedule.origin_m = 500 m is no station"),
        ({"arrival_max_s": 900.0}, "schedule.arrival_max_s: not allowed with schedule.timetable"),
    ],
)
def test_a_bad_timetable_is_one_line_naming_the_field(edit: dict[str, Any], message: str) -> None:
    d = _scenario()
    d["schedule"].update(edit)
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(d, "my.toml")
    assert str(err.value).startswith("my.toml: ") and message in str(err.value)
    assert "\n" not in str(err.value)


def test_a_track_without_stations_has_no_timetable() -> None:
    d = _scenario()
    d["track"]["stops_m"] = []
    with pytest.raises(ScenarioError, match="the track has 0 station"):
        scenario_from_dict(d, "test")


@pytest.mark.parametrize("track", ttobench.shipped("tracks"))
def test_every_shipped_track_becomes_a_journey_for_every_shipped_train(track: str) -> None:
    """All of TTOBench's tracks and trains ship with railmpc, and each pair gets a timetable
    its train can keep (the loader's own feasibility check passes on it)."""
    trains = ttobench.shipped("trains")
    assert len(trains) == 3 and len(ttobench.shipped("tracks")) == 15
    for train in trains:
        d = {
            "name": f"{track}-{train}",
            "train": {"ttobench": train},
            "track": {"ttobench": track},
            "schedule": {"timetable": {"running_time_margin": 0.2, "dwell_s": 30.0}},
        }
        spec = scenario_from_dict(d, d["name"], closed_loop=False)
        assert len(spec.schedule.sections()) == len(spec.track.stops_m) - 1
