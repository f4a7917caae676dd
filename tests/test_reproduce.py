"""``railmpc reproduce thesis``: the case selection, the row checks, a whole output folder,
and the regression against our own committed KPIs."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

import railmpc.report.reproduce as rp
import railmpc.reproduction as reproduction
from railmpc.cli import app
from railmpc.outputs import MANIFEST
from railmpc.scenario import load_scenario

DATA = Path(__file__).parent / "data"

# The regression reference: tests/data/thesis-kpis.json is the kpis.json of a full
# `railmpc reproduce thesis` on this machine (that of `pytest -m slow`, 2026-12-22, 43 cases;
# its solve times are a loaded machine's and are not compared), reviewed against the thesis
# in docs/reproduction.md. The tolerances are what may move between machines, not what
# makes a test pass: the runs are deterministic (noise-free, or seeded; no wall clock limits a
# re-solve), but the solvers' floating point and iteration counts may differ with the BLAS and the CPU.
STOP_TOL_M = 0.02  # the final approach re-plans on 1 cm / 1 cm/s of difference
TRIP_TOL_S = 0.1  # a period is 0.07 s: one period more or less
ENERGY_TOL_REL = 2e-3  # 0.2 %: a period's traction at cruise is ~0.1 % of the trip's energy
FAILED_SOLVES_TOL = 1  # a nonconvex re-solve near IPOPT's iteration limit may end either way on another CPU
# the regression subset CI re-runs: one convex row (Algorithm 1) and one nonconvex row
# (Algorithm 2 at minimum time: 200 re-solves at about 0.09 s against the minimum-energy
# rows' 0.3 s)
FAST_CASES = ("thesis-tp1-min-time-2.8", "thesis-tp2-min-time-long")


def _matches_the_regression(out: Path, cases: tuple[str, ...] | list[str]) -> None:
    """Every row of the reproduction in ``out`` against tests/data/thesis-kpis.json."""
    ours = json.loads((out / "kpis.json").read_text())["cases"]
    reference = json.loads((DATA / "thesis-kpis.json").read_text())["cases"]
    assert set(cases) <= set(reference)
    for case in cases:
        got, want = ours[case], reference[case]
        assert got["status"] == want["status"], case
        assert got["stop_error_m"] == pytest.approx(want["stop_error_m"], abs=STOP_TOL_M), case
        assert got["trip_time_s"] == pytest.approx(want["trip_time_s"], abs=TRIP_TOL_S), case
        assert got["energy_j"] == pytest.approx(want["energy_j"], rel=ENERGY_TOL_REL), case
        assert abs(got["failed_solves"] - want["failed_solves"]) <= FAILED_SOLVES_TOL, case
        assert got["both_applied_s"] == 0.0, case


@pytest.mark.slow
def test_the_whole_reproduction_meets_its_figures_and_matches_the_regression(tmp_path: Path) -> None:
    """All 43 cases (about 10 minutes on 2 cores; ``pytest -m slow``): every row within the
    tolerances of its reference, never traction and braking together, and every row that
    has figures to meet meets them (exit 0)."""
    out = tmp_path / "rep"
    res = CliRunner().invoke(app, ["reproduce", "thesis", "--out", str(out), "--jobs", "2"])
    cases = rp.thesis_cases()
    assert len(cases) == 43
    _matches_the_regression(out, cases)
    with (out / "table.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r for r in rows if r["meets"].startswith("FAIL")] == []
    assert res.exit_code == 0, res.output


def test_only_selects_by_pattern_and_an_empty_selection_is_refused(tmp_path: Path) -> None:
    names = rp.thesis_cases("*tp1-min-time*")
    assert names == [
        "thesis-tp1-min-time-2.8",
        "thesis-tp1-min-time-7.0",
        "thesis-tp1-min-time-2.8-ignore",
        "thesis-tp1-min-time-7.0-ignore",
    ]
    with pytest.raises(rp.ReproduceError, match="selects none"):
        rp.thesis_cases("*tp9*")
    out = tmp_path / "rep"
    res = CliRunner().invoke(app, ["reproduce", "thesis", "--only", "*tp9*", "--out", str(out)])
    assert res.exit_code == 2
    assert "--only '*tp9*' selects none" in res.output
    assert "Traceback" not in res.output
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_the_24_thesis_cases_carry_their_figures_and_numbers() -> None:
    """Every case the thesis ran (a built-in with a reference and not our variant) has its
    figure number; Figs. 8.1-8.47 in steps of two, one per closed-loop response."""
    cases = [rp.case_of(load_scenario(n)) for n in rp.thesis_cases()]
    thesis = [c for c in cases if not c.ours_only]
    assert len(thesis) == 24
    assert sorted(int(str(c.figure).split(".")[1]) for c in thesis) == list(range(1, 48, 2))
    tp1 = next(c for c in thesis if c.name == "thesis-tp1-min-energy-2.8")
    # Fig. 8.5 caption: 10,000.73 m, overshoot 0.73 m, trip 1003.73 s, delay 3.73 s, 3463.84 J
    assert tp1.thesis_overshoot_m == pytest.approx(0.73)
    assert tp1.thesis_delay_s == pytest.approx(3.73)
    assert next(c for c in thesis if c.name == "thesis-tp1-min-time-2.8").thesis_delay_s is None  # "N/A"
    assert {c.family for c in cases if c.name.startswith("thesis-tp4a")} == {"tp4-min-time"}


def _kpi(**kw: Any) -> dict[str, Any]:
    base = {"status": "arrived", "stop_error_m": 0.1, "lateness_s": 0.0, "max_overspeed_mps": -1.0}
    return {**base, "both_applied_s": 0.0, **kw}


def test_the_row_checks_follow_the_figures_set_for_each_row() -> None:
    cases = {n: rp.case_of(load_scenario(n)) for n in rp.thesis_cases()}
    clean_energy = cases["thesis-tp2-min-energy-short"]
    assert rp.requirements(clean_energy, _kpi())[0] == "pass"
    assert rp.requirements(clean_energy, _kpi(stop_error_m=-0.31))[0] == "FAIL"
    assert rp.requirements(clean_energy, _kpi(lateness_s=0.6))[0] == "FAIL"  # t_max + 0.5 s
    assert rp.requirements(clean_energy, _kpi(max_overspeed_mps=0.06))[0] == "FAIL"
    assert rp.requirements(clean_energy, _kpi(both_applied_s=0.07))[0] == "FAIL"
    assert rp.requirements(cases["thesis-tp2-min-time-short-ignore"], _kpi(stop_error_m=30.0))[0] == "n/a"
    raw = cases["thesis-tp4-min-time"]  # the raw noisy measurement: no stop figure
    assert rp.requirements(raw, _kpi(stop_error_m=8.0)) == ("pass", "safety, raw measurement: no stop figure")
    kal = cases["thesis-tp5-min-energy-kalman"]
    assert rp.requirements(kal, _kpi(lateness_s=0.9))[0] == "pass"  # 1 s
    assert rp.requirements(kal, _kpi(stop_error_m=0.6))[0] == "pass"  # one seed: within 1 m
    assert rp.requirements(kal, _kpi(stop_error_m=-1.1))[0] == "FAIL"
    camp = {"runs": 20, "metrics": {"stop_error_m": {"within_0.3_m": 0.95, "abs_max": 0.9}}}
    camp["metrics"]["lateness_s"] = {"p95": 1.0}
    assert rp.requirements(kal, _kpi(stop_error_m=0.5), camp)[0] == "pass"  # the campaign decides
    camp["metrics"]["stop_error_m"]["within_0.3_m"] = 0.9
    assert rp.requirements(kal, _kpi(), camp) == ("FAIL", "90% within ±0.3 m")
    assert rp.requirements(kal, _kpi(status="timeout"))[0] == "FAIL"


def test_an_interrupted_reproduction_leaves_the_previous_folder_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from railmpc.outputs import record_outputs

    out = tmp_path / "rep"
    out.mkdir()
    (out / "table.md").write_text("the previous result\n")
    record_outputs(out, rp.REPRODUCE_COMMAND, ["table.md"])  # an earlier reproduction

    def interrupted(names: list[str], fig_dir: Path, jobs: int) -> Any:
        yield {"name": names[0], "status": "arrived"}
        raise KeyboardInterrupt

    monkeypatch.setattr(reproduction, "_execute", interrupted)
    with pytest.raises(KeyboardInterrupt):
        reproduction.reproduce(out, ["thesis-tp1-min-time-2.8", "thesis-tp1-min-time-7.0"], jobs=1)
    assert (out / "table.md").read_text() == "the previous result\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]  # no partial folder left


def test_a_reproduction_writes_a_whole_self_contained_folder_matching_the_regression(tmp_path: Path) -> None:
    out = tmp_path / "rep"
    res = CliRunner().invoke(
        app, ["reproduce", "thesis", "--only", ",".join(FAST_CASES), "--out", str(out), "--jobs", "1"]
    )
    assert res.exit_code == 0, res.output
    assert "tp1-min-time-2.8" in res.output and "pass" in res.output
    names = {p.name for p in out.iterdir()}
    assert names == {"figures", "index.html", "table.md", "table.csv", "kpis.json", MANIFEST}
    for case in FAST_CASES:
        for suffix in ("response", "solve-times"):
            assert (out / "figures" / f"{case}-{suffix}.png").stat().st_size > 10_000
    page = (out / "index.html").read_text()
    assert page.count('src="data:image/png;base64,') == 2 * len(FAST_CASES)
    assert not re.search(r'src="(?!data:)', page)  # nothing loaded from disk or the network
    assert "Compensating removes the overshoot" in page
    table = (out / "table.md").read_text()
    assert "| `thesis-tp1-min-time-2.8` | 8.1 |" in table and "| `thesis-tp2-min-time-long` | 8.15 |" in table
    _matches_the_regression(out, FAST_CASES)
    with (out / "table.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["case"] for r in rows] == list(FAST_CASES)
    assert [r["figure"] for r in rows] == ["8.1", "8.15"]  # the thesis figures of their responses
    assert all(r["meets"].startswith("pass") for r in rows)


def test_with_seeds_the_disturbed_rows_carry_their_campaign_and_are_judged_by_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The glue of ``--seeds`` (the runs themselves are montecarlo's, tested there): each
    disturbed case gets a campaign, its p50/p95 columns, and its verdict from it."""
    import railmpc.montecarlo as mc

    names = ["thesis-tp4-min-time-kalman", "thesis-tp1-min-time-2.8"]

    def fake_execute(names: list[str], fig_dir: Path, jobs: int) -> Any:
        for n in names:
            yield {"name": n, **_kpi(stop_error_m=0.05, trip_time_s=600.0, energy_j=6000.0, final_position_m=1e4)}

    started: list[tuple[str, int]] = []

    def fake_campaign(spec: Any, seeds: int, out_dir: Path, jobs: Any = None, **kw: Any) -> Any:
        started.append((spec.name, seeds))
        summary = {
            "runs": seeds,
            "metrics": {
                "stop_error_m": {"within_0.3_m": 0.9, "abs_max": 0.5, "median": 0.01, "abs_p95": 0.35},
                "trip_time_s": {"median": 620.0, "p95": 630.0},
                "lateness_s": {"p95": 0.0},
                "energy_j": {"median": 6400.0},
            },
        }
        return mc.Campaign(summary, out_dir, range(seeds), seeds)

    monkeypatch.setattr(reproduction, "_execute", fake_execute)
    monkeypatch.setattr(reproduction, "run_campaign", fake_campaign)
    rep = reproduction.reproduce(tmp_path / "rep", names, jobs=1, seeds=7)
    assert started == [("thesis-tp4-min-time-kalman", 7)]  # the noise-free case has no campaign
    with (tmp_path / "rep" / "table.csv").open() as fh:
        rows = {r["case"]: r for r in csv.DictReader(fh)}
    kal = rows["thesis-tp4-min-time-kalman"]
    assert kal["mc_seeds"] == "7" and float(kal["mc_within"]) == 0.9 and float(kal["mc_trip_p95"]) == 630.0
    assert kal["meets"].startswith("FAIL") and "90% within ±0.3 m" in kal["meets"]  # one seed passed; 7 did not
    assert rows["thesis-tp1-min-time-2.8"]["mc_seeds"] == ""
    assert rep.verdicts()["thesis-tp1-min-time-2.8"][0] == "pass"
    assert "of their stops within ±0.3 m over their campaigns" in (tmp_path / "rep" / "index.html").read_text()
