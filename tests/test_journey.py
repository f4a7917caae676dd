"""Whole-line journeys: the sections of a TTOBench timetable, and a two-section journey of
the Beijing subway train run in closed loop through the command line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from railmpc.cli import app
from railmpc.planning.sections import scenario_sections
from railmpc.scenario import ScenarioError, load_scenario
from railmpc.scenario.loader import scenario_from_dict

runner = CliRunner()


def test_sections_of_the_beijing_timetable() -> None:
    """CN_Songjiazhuang_Yizhuang_Journey_railmpc_01: 13 sections, 30 s dwells (the departure
    point's earliest time less the arrival point's latest)."""
    secs = scenario_sections(load_scenario("beijing-yizhuang-journey"))
    assert len(secs) == 13
    assert (secs[0].from_m, secs[0].to_m, secs[0].depart_s, secs[0].arrive_min_s, secs[0].arrive_max_s) == (
        0.0,
        2631.0,
        0.0,
        200.0,
        230.0,
    )
    assert (secs[1].depart_s, secs[1].min_dwell_s, secs[1].allowance_s) == (260.0, 30.0, 122.0)
    assert all(s.min_dwell_s == 30.0 for s in secs[1:])
    assert secs[-1].to_m == 22728.0


def _two_sections(tmp_path: Path, margin: float = 0.1) -> Path:
    path = tmp_path / "two.toml"
    path.write_text(
        f"""name = "two-sections"
[train]
ttobench = "CN_Beijing_Subway"
traction_delay_s = 0.7
braking_delay_s = 1.5
[track]
ttobench = "CN_Songjiazhuang_Yizhuang"
[schedule]
timing_points = [
  {{position_m = 8254.0, earliest_s = 0.0, latest_s = 0.0, min_speed_mps = 0.0, max_speed_mps = 0.0}},
  {{position_m = 9274.0, earliest_s = 72.0, latest_s = 102.0, min_speed_mps = 0.0, max_speed_mps = 0.0}},
  {{position_m = 9274.0, earliest_s = 132.0, latest_s = 137.0, min_speed_mps = 0.0, max_speed_mps = 0.0}},
  {{position_m = 10785.0, earliest_s = 243.0, latest_s = 273.0, min_speed_mps = 0.0, max_speed_mps = 0.0}},
]
[controller]
formulation = "nonconvex"
mileposts = 41
w_e = {60.0 / 3.6e6}
energy_at = "pantograph"
arrival_allowance_s = 5.0
speed_margin_mps = {margin}
[simulation]
period_s = 0.1
substeps = 2
"""
    )
    return path


def test_two_section_journey_in_closed_loop(tmp_path: Path) -> None:
    """Unequal delays (0.7 s / 1.5 s), Algorithm 2: both stops within 0.3 m, both arrivals
    in their windows, no speed limit broken; metrics.json lists the sections."""
    out = tmp_path / "out"
    res = runner.invoke(app, ["run", str(_two_sections(tmp_path)), "--json", "--out", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["sections_run"] == 2 and d["status"] == "arrived"
    for s in d["sections"]:
        assert {"from_m", "to_m", "stop_error_m", "arrival_s", "window_s", "max_overspeed_mps", "energy_kwh"} <= set(s)
        assert abs(s["stop_error_m"]) <= 0.3
    # every timing point: two departures and two arrivals, each when the train was there
    points = d["timing_points"]
    assert [p["time_s"] for p in points] == pytest.approx(
        [d["sections"][0]["depart_s"], d["sections"][0]["arrival_s"], d["sections"][1]["depart_s"], d["arrival_s"]]
    )
    assert [p["position_m"] for p in points] == [s for sec in d["sections"] for s in (sec["from_m"], sec["to_m"])]
    assert all(p["ok"] and p["speed_mps"] == 0.0 for p in points) and d["timing_points_kept"] == 4
    for p in points:
        lo, hi = p["window_s"]
        assert (lo is None or lo - 1e-6 <= p["time_s"]) and (hi is None or p["time_s"] <= hi + 1e-6)
        assert s["window_s"][0] <= s["arrival_s"] <= s["window_s"][1]
        assert s["max_overspeed_mps"] <= 0.0
        assert s["energy_kwh"] > 0
    second = d["sections"][1]
    assert second["depart_s"] == 132.0  # the departure point's earliest time (the train was in at 97 s)
    assert second["started_at_m"] == pytest.approx(9274.0, abs=0.3)  # where the first section stopped
    assert json.loads((out / "metrics.json").read_text()) == d
    header = (out / "trajectory.csv").read_text().splitlines()[0]
    assert header.startswith("section,journey_t_s,t_s,s_m,v_mps")
    for fig in ("journey.png", "solve_times.png"):
        assert (out / fig).read_bytes()[:4] == b"\x89PNG"


def test_bad_journeys_are_refused(tmp_path: Path) -> None:
    text = _two_sections(tmp_path).read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("latest_s = 102.0", "latest_s = 62.0"))
    with pytest.raises(
        ScenarioError, match=r"bad.toml: schedule.timing_points.1: latest_s = 62 is before earliest_s = 72"
    ):
        load_scenario(bad)
    bad.write_text(text.replace("[schedule]", "[schedule]\ndestination_m = 9000.0"))
    with pytest.raises(ScenarioError, match=r"destination_m = 9000\.0 disagrees with the timing points"):
        load_scenario(bad)
    res = runner.invoke(app, ["run", str(bad)])
    assert res.exit_code == 2 and "Traceback" not in res.output
    res = runner.invoke(app, ["montecarlo", "beijing-yizhuang-journey", "--seeds", "2"])
    assert res.exit_code == 2 and "journey of several sections" in res.output
    from railmpc.api import run

    with pytest.raises(ScenarioError, match="journey of several sections"):
        run(load_scenario("beijing-yizhuang-journey"))


def test_passing_points_in_closed_loop(tmp_path: Path) -> None:
    """A passing point's time window is kept in closed loop: at 8800 m the train passes at
    53.8 s unscheduled; with a window of [40, 46] s it passes inside it, the stops still
    within 0.3 m, and metrics.json lists the point. A speed bound at a point is also a 1 m
    restriction of the section's track."""
    from railmpc.journey import section_spec

    text = _two_sections(tmp_path).read_text()
    path = tmp_path / "passing.toml"

    def with_point(point: str) -> None:
        path.write_text(
            text.replace(
                "  {position_m = 9274.0, earliest_s = 72.0",
                "  {position_m = 8800.0, " + point + "},\n  {position_m = 9274.0, earliest_s = 72.0",
                1,
            )
        )

    with_point("earliest_s = 40.0, latest_s = 46.0")
    spec = load_scenario(path)
    sub = section_spec(spec, 0, scenario_sections(spec)[0], 8254.0, 0.0)
    assert [(p.position_m, p.earliest_s, p.latest_s) for p in sub.schedule.passing_points] == [(8800.0, 40.0, 46.0)]
    res = runner.invoke(app, ["run", str(path), "--json", "--no-figures", "--out", str(tmp_path / "p")])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    point = next(p for p in d["timing_points"] if p["position_m"] == 8800.0)
    assert point["ok"] and 40.0 <= point["time_s"] <= 46.0, point
    assert d["timing_points_kept"] == len(d["timing_points"]) == 5
    assert d["stops_within_0_3_m"] == 2 and d["max_overspeed_mps"] <= 0.0
    with_point("max_speed_mps = 10.0")
    spec = load_scenario(path)
    sub = section_spec(spec, 0, scenario_sections(spec)[0], 8254.0, 0.0)
    limits = [(s.start_m, s.limit_mps) for s in sub.track.speed_limits]
    assert (8799.5, 10.0) in limits and sum(1 for s, _ in limits if 8799.5 <= s <= 8800.5) == 2


@pytest.mark.slow
def test_beijing_journey_meets_the_issue_figures(tmp_path: Path) -> None:
    """Issue 6's figures on the built-in (about 90 s, so it runs with ``-m slow``): every
    stop within 0.3 m, every arrival in its window, no speed-limit breach."""
    res = runner.invoke(app, ["run", "beijing-yizhuang-journey", "--json", "--out", str(tmp_path / "bj")])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["sections_run"] == 13 and d["status"] == "arrived"
    assert d["stops_within_0_3_m"] == 13 and d["arrivals_on_time"] == 13
    assert d["max_overspeed_mps"] <= 0.0


def test_convex_min_time_refuses_an_earliest_arrival(tmp_path: Path) -> None:
    """The convex controller at minimum time cannot wait for an earliest arrival: refused
    with the reason. In a journey its sections drop the earliest arrival instead."""
    from railmpc.journey import section_spec

    text = (
        _two_sections(tmp_path)
        .read_text()
        .replace('formulation = "nonconvex"', 'formulation = "convex"\ndelay_mode = "equalize"')
    )
    text = "\n".join(line for line in text.splitlines() if not line.startswith(("w_e =", "energy_at ="))) + "\n"
    head, tail = text.split("[schedule]")
    single = tmp_path / "single.toml"
    single.write_text(
        head
        + "[schedule]\norigin_m = 8254.0\ndestination_m = 9274.0\narrival_min_s = 72.0\narrival_max_s = 102.0\n"
        + "[controller]"
        + tail.split("[controller]")[1]
    )
    with pytest.raises(ScenarioError, match="cannot hold back to an earliest arrival"):
        load_scenario(single)
    journey = tmp_path / "convex-journey.toml"
    journey.write_text(text)
    spec = load_scenario(journey)
    sub = section_spec(spec, 0, scenario_sections(spec)[0], 8254.0, 0.0)
    assert sub.schedule.arrival_min_s == 0.0 and sub.schedule.arrival_max_s == 102.0


SHORT_JOURNEY = Path(__file__).parent / "data" / "short-noisy-journey.toml"


def _section_plants(seed: int) -> list[Any]:
    """The plant of every section of the short noisy journey run with ``seed``."""
    from railmpc.journey import section_spec
    from railmpc.scenario.build import build

    data = load_scenario(SHORT_JOURNEY).model_dump(mode="json", exclude_none=True)
    data["simulation"]["seed"] = seed
    spec = scenario_from_dict(data, "test")
    secs = scenario_sections(spec)
    return [build(section_spec(spec, i, s, s.from_m, s.depart_s)).plant for i, s in enumerate(secs)]


def test_one_run_of_a_journey_is_one_train_with_its_own_noise_per_section() -> None:
    """Every section of a run has the same true mass and delays; no two sections, of this
    seed or the next, draw the same sensor noise (seed + index made seed 1 section 1 the
    same as seed 0 section 2, and the mass changed at every stop)."""
    runs = {seed: _section_plants(seed) for seed in (0, 1)}
    for plants in runs.values():
        assert len({(p.train.mass_kg, p.train.traction_delay_s, p.train.braking_delay_s) for p in plants}) == 1
    assert runs[0][0].train.mass_kg != runs[1][0].train.mass_kg  # a seed is a train
    draws = [tuple(p.measure().s for _ in range(3)) for plants in runs.values() for p in plants]
    assert len(set(draws)) == len(draws) == 4


def test_journey_figures_show_the_guard_and_the_safe_stop(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Periods where the guard or the safe stop drove are shaded along the line and in the
    solve-time figure, as on a single trip's figures."""
    import numpy as np

    import railmpc.report.line as line
    from railmpc.journey import run_journey

    data = load_scenario(SHORT_JOURNEY).model_dump(mode="json", exclude_none=True)
    for key in ("sensor_position_var_m2", "sensor_speed_var_m2ps2", "process_accel_bound_mps2"):
        data["simulation"][key] = 0.0
    result = run_journey(scenario_from_dict(data, "test"))
    for r in result.sections:  # mark a stretch of each section as overridden
        n = r.result.log.t_s.size
        r.result.log.guard = np.arange(n) % 200 < 20
        r.result.log.fallback = (np.arange(n) > n // 2) & (np.arange(n) < n // 2 + 30)
    object.__setattr__(result.sections[0].result.metrics, "guard_interventions", 3)
    figs: dict[str, Any] = {}

    def keep(fig: Any, path: Path) -> Path:
        figs[path.name] = fig
        return path

    monkeypatch.setattr(line, "save_line_figure", keep)
    line.journey_figures(result, tmp_path)
    for name, axes in (
        ("journey.png", figs["journey.png"].axes[:2]),
        ("solve_times.png", figs["solve_times.png"].axes),
    ):
        for ax in axes:
            labels = [str(p.get_label()) for p in ax.patches]
            assert any(lab.startswith("overspeed guard") for lab in labels), (name, labels)
            assert any(lab.startswith("safe stop") for lab in labels), (name, labels)


def test_a_timing_point_is_kept_only_inside_its_window_and_bounds() -> None:
    from railmpc.results import reached
    from railmpc.scenario.schema import TimingPoint

    p = TimingPoint(position_m=100.0, earliest_s=10.0, latest_s=20.0, min_speed_mps=2.0, max_speed_mps=5.0)
    assert reached(p, 15.0, 3.0)["ok"]
    assert not reached(p, 9.0, 3.0)["ok"] and not reached(p, 21.0, 3.0)["ok"]  # early, late
    assert not reached(p, 15.0, 1.0)["ok"] and not reached(p, 15.0, 6.0)["ok"]  # slow, fast
    assert reached(TimingPoint(position_m=100.0), 1e9, 99.0)["ok"]  # no window, no bounds


def test_a_missed_timing_point_is_a_warning(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A timing point the train did not keep is said on stderr, with where, when and its
    window, not left to metrics.json alone."""
    from railmpc.results import JourneyResult

    kept = JourneyResult.timing_points

    def one_missed(self: JourneyResult) -> list[dict[str, Any]]:
        points = kept(self)
        points[1] = {**points[1], "time_s": 9999.0, "ok": False}
        return points

    monkeypatch.setattr(JourneyResult, "timing_points", one_missed)
    res = runner.invoke(app, ["run", str(_two_sections(tmp_path)), "--out", str(tmp_path / "out"), "--no-figures"])
    assert res.exit_code == 0, res.output
    assert "1 of 4 timing points missed" in res.output and "at 9999.0 s" in res.output
