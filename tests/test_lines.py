"""The lines campaign: the shipped campaign file covers every TTOBench track x train x
controller, and a small campaign of the same kind (two Beijing sections to a timetable,
thesis noise) writes the line fields of every run and its summary."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import pytest
from typer.testing import CliRunner

import railmpc.sweep as sweep_module
from railmpc.cli import app
from railmpc.lines import LINE_FIELDS
from railmpc.scenario import load_scenario, ttobench
from railmpc.sweep import SweepRun, expand, load_sweep, read_results

runner = CliRunner()
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _lines_campaign_runs() -> list[SweepRun]:
    sweep, base = load_sweep(EXAMPLES / "sweep-ttobench-lines.toml")
    runs = expand(sweep, base, "sweep-ttobench-lines.toml")
    assert sweep.plan_energy
    return runs


def _assert_every_track_train_and_controller(runs: list[SweepRun]) -> None:
    combos = {
        (r.data["track"]["ttobench"], r.data["train"]["ttobench"], r.data["controller"]["formulation"]) for r in runs
    }
    tracks, trains = ttobench.shipped("tracks"), ttobench.shipped("trains")
    assert combos == {(t, tr, c) for t in tracks for tr in trains for c in ("convex", "nonconvex")}
    assert len(runs) == len(combos) == 90


def test_the_campaign_covers_every_track_train_and_controller(monkeypatch: pytest.MonkeyPatch) -> None:
    """The grid's combinations, without validating each run (each validation makes the
    run's timetable from a minimum-time integration: about 100 s for the 90 runs; the slow
    test below does it)."""
    unchecked = SimpleNamespace(simulation=SimpleNamespace(random_sources=()))
    monkeypatch.setattr(sweep_module, "scenario_from_dict", lambda data, source: unchecked)
    _assert_every_track_train_and_controller(_lines_campaign_runs())


@pytest.mark.slow
def test_every_run_of_the_campaign_is_a_valid_scenario() -> None:
    """Each of the 90 combinations validates (its timetable made), as ``railmpc sweep``
    checks before any run starts."""
    _assert_every_track_train_and_controller(_lines_campaign_runs())


def test_a_small_lines_campaign_writes_every_line_field(tmp_path: Path) -> None:
    """CN_Beijing_Subway over the first two Beijing sections (0-2631-3906 m), both
    controllers, to a 20 % timetable: every run's row carries the line fields, with the
    stops, timing points and the open-loop plan's energy; lines.md has a row per controller."""
    base = (EXAMPLES / "lines-base.toml").read_text()
    base = base.replace('ttobench = "CH_Stadler_FLIRT_TPF"', 'ttobench = "CN_Beijing_Subway"')
    base = base.replace('ttobench = "CH_Fribourg_Bern"', 'ttobench = "CN_Songjiazhuang_Yizhuang"')
    base = base.replace(
        "[schedule.timetable]", "[schedule]\norigin_m = 0.0\ndestination_m = 3906.0\n[schedule.timetable]"
    )
    base = base.replace("mileposts = 61", "mileposts = 21")
    (tmp_path / "base.toml").write_text(base)
    campaign = (EXAMPLES / "sweep-ttobench-lines.toml").read_text()
    head, cases = campaign.split("[grid]")[0], "[[cases]]" + campaign.split("[[cases]]", 1)[1]
    head = head.replace('base = "lines-base.toml"', 'base = "base.toml"')
    (tmp_path / "lines.toml").write_text(head + cases.replace("nodes = 401", "nodes = 101"))
    res = runner.invoke(app, ["sweep", str(tmp_path / "lines.toml"), "--out", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    rows = read_results(tmp_path / "out")
    assert len(rows) == 2 and {r["controller_id"] for r in rows} == {"nonconvex-compensate", "convex-equalize"}
    for r in rows:
        assert set(LINE_FIELDS) <= set(r)
        assert r["status"] == "arrived" and r["track_id"] == "CN_Songjiazhuang_Yizhuang"
        assert r["train_id"] == "CN_Beijing_Subway" and r["stops"] == 2 and r["timing_points"] == 4
        assert r["stops_within_0_3_m"] == 2 and r["worst_stop_error_m"] <= 0.3
        assert r["timing_points_kept"] == 4 and r["max_overspeed_mps"] <= 0.0 and r["both_applied_s"] == 0.0
        assert math.isfinite(r["plan_energy_kwh"]) and r["plan_energy_kwh"] > 0 and r["energy_kwh"] > 0
        assert r["plan_error"] == ""
    text = (tmp_path / "out" / "lines.md").read_text()
    assert text.count("| CN_Songjiazhuang_Yizhuang | CN_Beijing_Subway |") == 2
    assert (tmp_path / "out" / "lines.png").read_bytes()[:4] == b"\x89PNG"


def test_a_long_section_gets_its_mileposts_by_spacing() -> None:
    """Fribourg-Bern (31.2 km, one section) in the campaign's base: 61 mileposts would be
    512 m apart; at most 250 m makes 126."""
    from railmpc.scenario import load_scenario
    from railmpc.scenario.build import build

    spec = load_scenario(EXAMPLES / "lines-base.toml")
    assert build(spec).nodes_m.size == math.ceil((31240.7 - 0.2) / 250.0) + 1 == 126
    loose = spec.model_copy(update={"controller": spec.controller.model_copy(update={"max_milepost_spacing_m": None})})
    assert build(loose).nodes_m.size == 61


def test_the_plan_energy_is_the_run_trains() -> None:
    """plan_energy_kwh plans for the train the run drives: 5 % heavier, its plan needs more
    energy, and at most 5 % more (the running resistance does not grow with the mass)."""
    from railmpc.lines import plan_energy_kwh
    from railmpc.scenario.loader import read_toml, scenario_from_dict

    data = read_toml(EXAMPLES / "lines-base.toml")
    data["train"]["ttobench"] = "CN_Beijing_Subway"
    data["track"] = {"ttobench": "CN_Songjiazhuang_Yizhuang"}
    data["schedule"] = {"origin_m": 0.0, "destination_m": 2631.0, "timetable": data["schedule"]["timetable"]}
    data["simulation"]["mass_error_spread"] = 0.0
    nominal = plan_energy_kwh(scenario_from_dict(data, "nominal"))
    data["simulation"]["mass_error"] = 0.05
    heavy = plan_energy_kwh(scenario_from_dict(data, "heavy"))
    assert nominal < heavy <= 1.05 * nominal


def test_a_plan_that_fails_is_reported_not_left_blank(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the open-loop planner fails, the row says why (``plan_error``) and lines.md
    lists it under the table, instead of a bare dash in the energy columns."""
    import railmpc.planning.api as planning_api
    from railmpc.campaigns.columns import Columns
    from railmpc.lines import plan_energies
    from railmpc.planning.planner import PlanError
    from railmpc.report.lines_summary import lines_markdown

    def fails(*args: object, **kwargs: object) -> None:
        raise PlanError("the convex planner failed on 0-20000 m: Clarabel InsufficientProgress")

    monkeypatch.setattr(planning_api, "plan_scenario", fails)
    out = plan_energies(load_scenario(str(EXAMPLES / "lines-base.toml")))
    assert math.isnan(out["plan_energy_kwh"]) and math.isnan(out["plan_energy_aimed_kwh"])
    assert "plan: the convex planner failed on 0-20000 m: Clarabel InsufficientProgress" in out["plan_error"]
    row = {"track_id": "T", "train_id": "R", "controller_id": "C", "seed": 0, "status": "arrived", **out}
    text = lines_markdown(Columns.of_rows([row]), "test")
    assert "- T, R, C, seed 0: plan: the convex planner failed" in text
