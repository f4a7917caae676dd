"""Passing points kept in closed loop by both controllers: a time window that moves the
passage, a minimum speed, and the layouts that carry them (the convex grid through the
points, the nonconvex problem's phases)."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import pytest

from railmpc.api import run
from railmpc.formulations.base import PassingPoint
from railmpc.formulations.convex.template import grid_through
from railmpc.formulations.nonconvex.formulation import _phases
from railmpc.scenario import ScenarioError
from railmpc.scenario.builtins import BUILTINS
from railmpc.scenario.loader import scenario_from_dict

POINT_M = 1000.0  # on the short line's climb, inside its 50 km/h restriction


def _short(formulation: str, **point: float) -> dict[str, Any]:
    """The short 2 km line without noise, with a passing point at 1000 m."""
    d = BUILTINS[f"short-2km-{formulation}"]()
    for key in ("sensor_position_var_m2", "sensor_speed_var_m2ps2", "process_accel_bound_mps2"):
        d["simulation"][key] = 0.0
    if point:
        d["schedule"]["passing_points"] = [{"position_m": POINT_M, **point}]
    return d


def _passage(d: dict[str, Any]) -> tuple[float, float, float]:
    """(time, speed) when the head reaches 1000 m, and the stop error."""
    res = run(scenario_from_dict(d, "test"))
    log = res.log
    t = float(np.interp(POINT_M, log.s_m, log.t_s))
    v = float(np.interp(POINT_M, log.s_m, log.v_mps))
    return t, v, res.metrics.stop_error_m


@functools.cache
def _unscheduled(formulation: str) -> tuple[float, float, float]:
    """:func:`_passage` without a passing point (made once per worker: the tests of one
    formulation share a worker)."""
    return _passage(_short(formulation))


NONCONVEX = pytest.mark.xdist_group("passing-points-nonconvex")


@pytest.mark.parametrize(
    ("formulation", "window"),
    [
        ("convex", (74.0, 76.0)),
        pytest.param("nonconvex", (67.0, 69.0), marks=NONCONVEX),
        pytest.param("nonconvex", (74.0, 76.0), marks=NONCONVEX),
    ],
)
def test_a_passing_window_moves_the_passage_into_it(formulation: str, window: tuple[float, float]) -> None:
    """Unscheduled, the train passes 1000 m at 70.7 s (nonconvex) or 72.2 s (convex), out
    of the window; with the window it passes inside it and still stops within 0.3 m."""
    t_free, _, _ = _unscheduled(formulation)
    assert not window[0] <= t_free <= window[1]
    t, _, err = _passage(_short(formulation, earliest_s=window[0], latest_s=window[1]))
    assert window[0] <= t <= window[1], t
    assert abs(err) <= 0.3


@NONCONVEX
def test_a_maximum_speed_at_a_passing_point_is_kept() -> None:
    """The nonconvex controller's min-energy plan crosses 1000 m at 13.5 m/s; asked for at
    most 12 m/s (below the line's limit there) it passes at most that fast, still on the stop."""
    _, v_free, _ = _unscheduled("nonconvex")
    assert v_free > 12.5
    _, v, err = _passage(_short("nonconvex", max_speed_mps=12.0))
    assert v <= 12.0 + 0.05 and abs(err) <= 0.3


def test_the_convex_grid_runs_through_every_passing_point() -> None:
    nodes = np.linspace(0.0, 1000.0, 11)
    out = grid_through(nodes, [333.0, 340.0, 990.0])
    assert out.size == 12 and {333.0, 340.0, 990.0} <= set(out.tolist())
    assert np.all(np.diff(out) > 0) and out[0] == 0.0 and out[-1] == 1000.0


def test_the_nonconvex_phases_split_the_tau_intervals_by_distance() -> None:
    """Each phase's shares sum to one; the collapsed spare intervals belong to none."""
    ahead = [PassingPoint(300.0), PassingPoint(800.0)]
    ph = _phases(40, 30, 0.0, 1000.0, ahead)
    assert np.allclose(ph.sum(axis=0), 1.0) and not ph[:10].any()
    counts = (ph > 0).sum(axis=0)
    assert counts.sum() == 30 and list(counts) == [9, 15, 6]


@pytest.mark.parametrize(
    ("point", "message"),
    [
        ({"position_m": 2500.0}, "passing_points[0].position_m = 2500 m is not between"),
        ({"position_m": 900.0, "min_speed_mps": 0.0, "max_speed_mps": 0.0}, "cannot be a stop"),
    ],
)
def test_a_bad_passing_point_is_one_line_naming_it(point: dict[str, float], message: str) -> None:
    d = _short("convex")
    d["schedule"]["passing_points"] = [point]
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(d, "my.toml")
    assert str(err.value).startswith("my.toml: ") and message in str(err.value) and "\n" not in str(err.value)


def test_a_passing_window_the_arrival_cannot_follow_is_dropped() -> None:
    """TTOBench's St Gallen-Wil journey: at full effort from 20 km at its 90 km/h limit the
    FLIRT needs 356 s to Wil, and the window opens at 400 s of the section's 600-650 s: its
    earliest time goes (the arrival wins). The 12.5 km window of the first section stays."""
    from railmpc.journey import section_spec
    from railmpc.planning.sections import scenario_sections
    from railmpc.scenario import load_scenario
    from railmpc.scenario.build import passing_conflicts, passing_points

    spec = load_scenario("ttobench-stgallen-wil-journey")
    first, second = (section_spec(spec, i, s, s.from_m, s.depart_s) for i, s in enumerate(scenario_sections(spec)))
    assert passing_conflicts(first) == {} and passing_points(first)[0].earliest_s == 480.0
    late = passing_conflicts(second)
    assert list(late) == [20000.0] and late[20000.0] > 650.0 - 5.0
    assert passing_points(second)[0].earliest_s is None and passing_points(second)[0].latest_s == 445.0


def test_the_command_line_says_which_passing_window_it_cannot_keep() -> None:
    from typer.testing import CliRunner

    from railmpc.cli import app

    res = CliRunner().invoke(app, ["run", "ttobench-stgallen-wil-journey", "--check"])
    assert res.exit_code == 0, res.output
    assert "the passing point at 20000 m cannot keep its earliest time" in res.output
    assert "12500 m" not in res.output
