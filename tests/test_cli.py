"""The command line, headless: run, --json, scenarios, and bad input (exit 2, one line)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from conftest import short_tp1_scenario
from railmpc.cli import app

runner = CliRunner()


_short_scenario = short_tp1_scenario


def test_run_writes_metrics_trajectory_and_figures(tmp_path: Path) -> None:
    scen = _short_scenario(tmp_path)
    out = tmp_path / "out"
    res = runner.invoke(app, ["run", str(scen), "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    metrics = json.loads(res.stdout)
    for key in (
        "final_position_m",
        "target_position_m",
        "stop_error_m",
        "trip_time_s",
        "lateness_s",
        "energy_j",
        "max_overspeed_mps",
        "both_applied_s",
        "solves",
        "failed_solves",
        "solve_time_median_s",
        "solve_time_p95_s",
        "solve_time_max_s",
    ):
        assert key in metrics
    assert abs(metrics["stop_error_m"]) < 0.3
    assert json.loads((out / "metrics.json").read_text()) == metrics
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["t_s", "s_m", "v_mps"]
    assert "traction_cmd_n" in header and "braking_applied_n" in header
    for fig in ("response.png", "solve_times.png"):
        assert (out / fig).read_bytes()[:4] == b"\x89PNG"


def test_run_prints_a_kpi_table(tmp_path: Path) -> None:
    res = runner.invoke(app, ["run", str(_short_scenario(tmp_path)), "--out", str(tmp_path / "o"), "--no-figures"])
    assert res.exit_code == 0, res.output
    assert "final position [m]" in res.stdout and "stop error [m]" in res.stdout


def test_scenarios_lists_the_builtins() -> None:
    res = runner.invoke(app, ["scenarios"])
    assert res.exit_code == 0
    assert "thesis-tp1-min-energy-7.0-ignore" in res.stdout


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ({"mass_kg = 1.0": "mass_kg = -1.0"}, "train.mass_kg: Input should be greater than 0"),
        ({"mass_kg = 1.0": "mass_kg = nan"}, "train.mass_kg"),
        ({"w_rho = 1000.0": "w_rho = 1000.0\nw_x = 3"}, "controller.w_x: unknown key"),
        ({"destination_m = 2000.0": "destination_m = 2500.0"}, "beyond the track end"),
        ({'kind = "quadratic"': 'kind = "magic"'}, "train.traction"),
        (
            {"braking_delay_s = 2.8": "braking_delay_s = 2.8\nbraking_delay_from_traction_s = 4.25"},
            "train.braking_delay_from_traction_s = 4.25 s must exceed traction_delay_s by a whole number",
        ),
        (
            {
                "braking_delay_s = 2.8": "braking_delay_s = 2.8\nbraking_delay_from_traction_s = 4.2",
                'delay_mode = "compensate"': 'delay_mode = "equalize"',
            },
            "train.braking_delay_from_traction_s: equalising pads to one braking delay",
        ),
        (
            {"braking_delay_s = 2.8": "braking_delay_s = 2.1\nbraking_delay_from_traction_s = 4.2"},
            "train.braking_delay_s = 2.1 s: with mode-dependent delays the convex controller needs it at least",
        ),
        ({"arrival_max_s = 1000.0": "arrival_max_s = 0.0"}, "schedule.arrival_max_s"),
        ({"[schedule]": "[schedule"}, "not valid TOML"),
        ({"limit_mps = 100.0": "limit_mps = 0.0"}, "track.speed_limits.0.limit_mps: Input should be greater than 0"),
        (
            {
                "{ start_m = 0.0, gradient_permille = 0.0 },": "{ start_m = 0.0, gradient_permille = 0.0 },"
                "{ start_m = 500.0, gradient_permille = 1.0 },{ start_m = 400.0, gradient_permille = 0.0 },"
            },
            "track: gradients[2].start_m = 400.0 must be greater than the previous 500.0",
        ),
        ({"origin_m = 0.0": "origin_m = 2500.0"}, "origin"),
        (
            {
                "traction_delay_s = 2.8": "traction_delay_s = 1500.0",
                "braking_delay_s = 2.8": "braking_delay_s = 1500.0",
            },
            "train.traction_delay_s = 1500 s is as long as the whole trip",
        ),
        # the minimum is what `railmpc runtime` prints for this 2 km file: 121.7 s
        ({"arrival_max_s = 1000.0": "arrival_max_s = 60.0"}, "cannot be met: the minimum running time is 121.7 s"),
    ],
)
def test_bad_input_is_one_line_exit_2_no_output(tmp_path: Path, change: dict[str, str], expected: str) -> None:
    scen = _short_scenario(tmp_path, **change)
    out = tmp_path / "never"
    res = runner.invoke(app, ["run", str(scen), "--out", str(out)])
    assert res.exit_code == 2
    text = res.stderr.strip()
    assert "Traceback" not in res.output
    assert len(text.splitlines()) == 1, text
    assert str(scen) in text and expected in text, text
    assert not out.exists()


def test_unknown_scenario_name() -> None:
    res = runner.invoke(app, ["run", "no-such-scenario"])
    assert res.exit_code == 2
    assert "not a file and not a built-in" in res.stderr


def test_a_run_that_has_not_arrived_by_its_time_out_exits_1(tmp_path: Path) -> None:
    """The time-out comes 60 s into a 2 km trip: the run ends there, writes its results
    and says so. (A train too weak to move is refused at load, tests/test_bad_input.py.)"""
    scen = _short_scenario(tmp_path, **{"[simulation]\n": "[simulation]\ntimeout_s = 60.0\n"})
    out = tmp_path / "o"
    res = runner.invoke(app, ["run", str(scen), "--out", str(out), "--json", "--no-figures"])
    assert res.exit_code == 1
    assert "did not come to rest" in res.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "timeout"
    assert 0.0 < metrics["final_position_m"] < 2000.0


def test_montecarlo_writes_one_row_per_seed_a_summary_and_a_histogram(tmp_path: Path) -> None:
    """Two seeds of a short noisy run: every seed is a row, the summary counts them and
    the seeds differ (the noise is seeded, not shared); ``railmpc run --seed`` makes a
    row's run again, to the bit."""
    scen = _short_scenario(
        tmp_path,
        **{
            "sensor_position_var_m2 = 0.0": "sensor_position_var_m2 = 0.1",
            "sensor_speed_var_m2ps2 = 0.0": "sensor_speed_var_m2ps2 = 0.1",
            'estimator = "none"': 'estimator = "kalman"',
        },
    )
    out = tmp_path / "mc"
    res = runner.invoke(app, ["montecarlo", str(scen), "--seeds", "2", "--jobs", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    rows = (out / "runs.csv").read_text().splitlines()
    assert rows[0].startswith("seed,status,error")
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1"]
    assert all(",arrived," in r for r in rows[1:])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 2 and summary["by_status"] == {"arrived": 2}
    assert 0.0 <= summary["metrics"]["stop_error_m"]["within_0.3_m"] <= 1.0
    assert (out / "stop_errors.png").stat().st_size > 0
    worst = summary["worst_stops"]
    assert sorted(w["seed"] for w in worst) == [0, 1] and abs(worst[0]["stop_error_m"]) >= abs(worst[1]["stop_error_m"])
    assert f"--seed {worst[0]['seed']} runs the first again" in res.output
    stops = {r.split(",")[4] for r in rows[1:]}
    assert len(stops) == 2  # different seeds, different runs
    holds = rows[0].split(",").index("braking_holds")  # none here: this controller has no reserve
    assert [r.split(",")[holds] for r in rows[1:]] == ["0", "0"]
    # the run of one seed again, on its own with its trajectory: the campaign's row
    again = runner.invoke(
        app, ["run", str(scen), "--seed", "1", "--json", "--no-figures", "--out", str(tmp_path / "s1")]
    )
    assert again.exit_code == 0, again.output
    m, fields = json.loads(again.stdout), rows[0].split(",")
    for key in ("stop_error_m", "energy_j", "trip_time_s"):
        assert m[key] == float(rows[2].split(",")[fields.index(key)]), key
    assert (tmp_path / "s1" / "trajectory.csv").stat().st_size > 0


def test_montecarlo_rejects_bad_input_before_running(tmp_path: Path) -> None:
    scen = _short_scenario(tmp_path, **{"mass_kg = 1.0": "mass_kg = -1.0"})
    out = tmp_path / "mc"
    res = runner.invoke(app, ["montecarlo", str(scen), "--seeds", "2", "--out", str(out)])
    assert res.exit_code == 2
    assert "mass_kg" in res.output
    assert not out.exists()


def test_a_campaign_of_a_scenario_that_draws_nothing_at_random_is_refused(tmp_path: Path) -> None:
    """Without noise, spreads, faults or lost readings every seed runs the same trip: montecarlo
    says so in one line, exit 2, and writes nothing; ``run --seed`` runs it with a note."""
    from railmpc.scenario import load_scenario

    scen = _short_scenario(tmp_path)
    assert load_scenario(scen).simulation.random_sources == ()
    out = tmp_path / "mc"
    res = runner.invoke(app, ["montecarlo", str(scen), "--seeds", "2", "--jobs", "1", "--out", str(out)])
    assert res.exit_code == 2
    assert res.stderr.count("\n") == 1 and "draws nothing at random" in res.stderr
    assert not out.exists()
    one = runner.invoke(app, ["run", str(scen), "--seed", "4", "--check"])
    assert one.exit_code == 0 and "draws nothing at random: --seed 4" in one.stderr
    noisy = _short_scenario(tmp_path, **{"measurement_loss_rate = 0.0": "measurement_loss_rate = 0.01"})
    assert load_scenario(noisy).simulation.random_sources == ("measurement_loss_rate",)
    assert "at random" not in runner.invoke(app, ["run", str(noisy), "--seed", "4", "--check"]).stderr


def test_a_run_that_raises_is_a_row_not_a_lost_campaign(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import railmpc.api
    from railmpc.montecarlo import run_campaign
    from railmpc.scenario import load_scenario

    real = railmpc.api.run

    def flaky(spec, *a, **k):  # type: ignore[no-untyped-def]
        if spec.simulation.seed == 1:
            raise RuntimeError("solver exploded")
        return real(spec, *a, **k)

    monkeypatch.setattr(railmpc.api, "run", flaky)
    spec = load_scenario(_short_scenario(tmp_path))
    campaign = run_campaign(spec, 3, tmp_path / "mc", jobs=1)
    assert [r["status"] for r in campaign.rows] == ["arrived", "error", "arrived"]
    assert "solver exploded" in campaign.rows[1]["error"]
    assert campaign.summary["errors"] == [{"seed": 1, "error": "RuntimeError: solver exploded"}]
    assert len((tmp_path / "mc" / "runs.csv").read_text().splitlines()) == 4


def test_a_run_interrupted_while_writing_leaves_the_previous_results_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The figures fail (as a kill while drawing would): the folder keeps the last complete
    run's files, byte for byte, and no staging folder is left beside it."""
    import railmpc.report.figures as figures
    from railmpc import load_scenario, run, write_outputs

    scen = _short_scenario(tmp_path)
    out = tmp_path / "out"
    first = run(load_scenario(str(scen)))
    write_outputs(first, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def broken(*args: object, **kwargs: object) -> list[Path]:
        raise KeyboardInterrupt

    monkeypatch.setattr(figures, "save_figures", broken)
    with pytest.raises(KeyboardInterrupt):
        write_outputs(first, out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".out.partial")] == []


def test_with_no_terminal_the_progress_is_a_plain_line_a_minute() -> None:
    """Under ``nohup`` or a batch system the bar is off. A line says how far the work is at
    most once a minute (a fake clock: a run every 25 s), with the time left at the average
    rate so far (7 runs at 25 s after 3 in 75 s: 175 s), and once more when the work ends;
    work done within the minute prints nothing."""
    import io

    from rich.console import Console

    from railmpc.cli.app import CountingProgress

    buf, clock = io.StringIO(), [0.0]
    bar = CountingProgress(Console(file=buf), every_s=60.0, get_time=lambda: clock[0])
    with bar:
        quick = bar.add_task("quick", total=2, info="")
        for _ in range(2):
            clock[0] += 1.0
            bar.update(quick, advance=1)
        t0 = clock[0]
        task = bar.add_task("short-2km-convex", total=10, info="")
        for k in range(10):
            clock[0] = t0 + 25.0 * (k + 1)
            bar.update(task, advance=1, info=f"{k + 1}/{k + 1} within ±0.3 m")
    assert buf.getvalue().splitlines() == [
        "short-2km-convex: 3/10 (30.0%), 3/3 within ±0.3 m, 0:01:15 elapsed, about 0:02:55 left",
        "short-2km-convex: 6/10 (60.0%), 6/6 within ±0.3 m, 0:02:30 elapsed, about 0:01:40 left",
        "short-2km-convex: 9/10 (90.0%), 9/9 within ±0.3 m, 0:03:45 elapsed, about 0:00:25 left",
        "short-2km-convex: 10/10 (100.0%), 10/10 within ±0.3 m, 0:04:10 elapsed",
    ]
