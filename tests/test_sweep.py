"""Sweeps: the grid expanded and validated before anything runs, one row per run in the
results dataset, and an interrupted sweep completed by running it again."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from conftest import short_tp1_scenario
from railmpc.campaigns.probe import no_simulation_run
from railmpc.cli import app
from railmpc.cli.app import Terminated
from railmpc.scenario import ScenarioError
from railmpc.sweep import SweepRun, execute_run, expand, load_sweep, read_results, repeated_points, run_sweep

runner = CliRunner()
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sweep-tp1-delays.toml"


def _sweep(tmp_path: Path, grid: str, seeds: int = 2) -> Path:
    short_tp1_scenario(tmp_path)  # short.toml
    path = tmp_path / "sweep.toml"
    path.write_text(f'base = "short.toml"\nseeds = {seeds}\n[grid]\n{grid}\n')
    return path


def test_example_expands_to_six_valid_runs() -> None:
    sweep, base = load_sweep(EXAMPLE)
    runs = expand(sweep, base, str(EXAMPLE))
    assert len(runs) == 6 and len({r.run_id for r in runs}) == 6
    assert {(r.overrides["train.braking_delay_s"], r.overrides["simulation.mass_error"]) for r in runs} == {
        (d, e) for d in (0.0, 1.4, 2.8) for e in (-0.05, 0.05)
    }
    assert all(r.data["train"]["traction_delay_s"] == r.overrides["train.traction_delay_s"] for r in runs)


def test_a_bad_value_stops_the_sweep_before_it_starts(tmp_path: Path) -> None:
    path = _sweep(tmp_path, '"simulation.mass_error" = [0.0, -0.95]')
    sweep, base = load_sweep(path)
    with pytest.raises(ScenarioError, match=r"simulation.mass_error = -0.95.*simulation.mass_error"):
        expand(sweep, base, str(path))
    res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "out")])
    assert res.exit_code == 2 and "-0.95" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "out").exists()
    path.write_text('base = "short.toml"\n[grid]\n"train.no_such_key" = [1.0]\n')
    res = runner.invoke(app, ["sweep", str(path)])
    assert res.exit_code == 2 and "no_such_key" in res.output
    path.write_text('base = "short.toml"\nseed = 3\n')
    res = runner.invoke(app, ["sweep", str(path)])
    assert res.exit_code == 2 and "seed: unknown key" in res.output


def test_seeds_over_points_that_draw_nothing_at_random_are_noted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two seeds of a noise-free point run the same trip twice: before it runs, the sweep
    says how many of its points do; a point with process noise is not one of them, and one
    seed is no repetition."""
    path = _sweep(tmp_path, '"simulation.process_accel_bound_mps2" = [0.0, 0.1]')
    sweep, base = load_sweep(path)
    runs = expand(sweep, base, str(path))
    assert [r.random for r in runs] == [False, False, True, True]
    assert repeated_points(runs) == (2, 1)

    class Ran(Exception):
        pass

    def ran(*args: object, **kwargs: object) -> None:
        raise Ran

    monkeypatch.setattr("railmpc.sweep.run_sweep", ran)
    res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "a")])
    assert isinstance(res.exception, Ran)
    assert "1 of its 2 grid points draw nothing at random" in res.stderr and "2 seeds" in res.stderr
    path = _sweep(tmp_path, '"simulation.mass_error" = [0.0, 0.05]')
    res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "b")])
    assert isinstance(res.exception, Ran) and "no grid point draws anything at random" in res.stderr
    res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "c"), "--seeds", "1"])
    assert isinstance(res.exception, Ran) and "note" not in res.stderr


def test_interrupted_sweep_resumes_with_one_row_per_run(tmp_path: Path) -> None:
    """Stopped after two of four runs (as a kill would), the file holds those two; the
    same sweep again runs the other two only, and every run has exactly one row."""
    path = _sweep(tmp_path, '"train.traction_delay_s,train.braking_delay_s" = [[0.0, 0.0], [1.4, 1.4]]')
    sweep, base = load_sweep(path)
    runs = expand(sweep, base, str(path))
    out = tmp_path / "out"

    class Killed(Exception):
        pass

    def two_then_die(items: list[SweepRun]) -> Iterator[dict[str, Any]]:
        for i, run in enumerate(items):
            if i == 2:
                raise Killed
            yield execute_run(run)

    with pytest.raises(Killed):
        run_sweep(runs, out, rows_of=two_then_die)
    assert len(read_results(out)) == 2
    res = runner.invoke(app, ["sweep", str(path), "--out", str(out), "--jobs", "2"])
    assert res.exit_code == 0, res.output
    assert "2 run now, 2 already done" in res.stdout
    rows = read_results(out)
    assert sorted(r["run_id"] for r in rows) == sorted(r.run_id for r in runs)
    for r in rows:
        assert r["status"] == "arrived" and abs(r["stop_error_m"]) < 0.3
        assert r["train.braking_delay_s"] in (0.0, 1.4) and r["seed"] in (0, 1) and r["worker"]
    again = runner.invoke(app, ["sweep", str(path), "--out", str(out)])
    assert again.exit_code == 0 and "0 run now, 4 already done" in again.stdout
    summary = (out / "summary.md").read_text()
    # the 1.4 s row: 2 runs, no errors, none left moving, no speed breach, both within 0.3 m
    assert "| 1.4 | 2 | 0 | 0 | 0 | 100.0 % |" in summary
    assert (out / "sweep.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    ("stop", "code", "name"), [(Terminated, 143, "SIGTERM"), (KeyboardInterrupt, 130, "interrupt")]
)
def test_a_stopped_sweep_says_what_it_kept_and_exits_with_the_shells_code(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, stop: type[KeyboardInterrupt], code: int, name: str
) -> None:
    """A SIGTERM (raised as :class:`Terminated` by ``railmpc``'s handler) or an interrupt
    after two of four runs: one line with the runs kept, exit 128 + the signal's number."""
    import railmpc.sweep as sweep_module

    path = _sweep(tmp_path, '"train.traction_delay_s" = [0.0, 1.4]')
    real = sweep_module.run_sweep

    def stopped_after_two(runs: list[SweepRun], out_dir: Path, jobs: int | None = None, **kw: Any) -> Any:
        def rows(items: list[SweepRun]) -> Iterator[dict[str, Any]]:
            for i, run in enumerate(items):
                if i == 2:
                    raise stop
                yield no_simulation_run(run)

        return real(runs, out_dir, jobs, **{**kw, "rows_of": rows})

    monkeypatch.setattr(sweep_module, "run_sweep", stopped_after_two)
    res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "out")])
    assert res.exit_code == code, res.output
    assert f"stopped ({name}): 2 runs kept in" in " ".join(res.output.split()) and "Traceback" not in res.output
    assert len(read_results(tmp_path / "out")) == 2


def test_dask_local_cluster_gives_the_same_rows_as_the_local_pool(tmp_path: Path) -> None:
    """The same four runs on the process pool and on a 2-worker Dask LocalCluster: the same
    metrics for the same seeds, bit for bit (every run is deterministic given its seed)."""
    path = _sweep(tmp_path, '"simulation.mass_error" = [0.0, 0.02]')
    local = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "local"), "--jobs", "2"])
    assert local.exit_code == 0, local.output
    dask = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "dask"), "--scheduler", "local:2"])
    assert dask.exit_code == 0, dask.output
    a = {r["run_id"]: r for r in read_results(tmp_path / "local")}
    b = {r["run_id"]: r for r in read_results(tmp_path / "dask")}
    assert a.keys() == b.keys() and len(a) == 4
    for k in a:
        for col in ("stop_error_m", "trip_time_s", "energy_j", "solves"):
            assert a[k][col] == b[k][col], (k, col)
    bad = runner.invoke(app, ["sweep", str(path), "--scheduler", "local:zero"])
    assert bad.exit_code == 2 and "local:N" in bad.output


def test_a_worker_killed_mid_sweep_loses_no_run(tmp_path: Path) -> None:
    """A 2-worker LocalCluster; when the first run is in, one worker process is killed
    (SIGKILL) while the other runs are executing. The scheduler runs its tasks again on the
    restarted or the other worker: every run has its row."""
    import os
    import signal

    from dask.distributed import Client, LocalCluster

    from railmpc.sweep import dask_rows

    path = _sweep(tmp_path, '"simulation.mass_error" = [0.0, 0.01, 0.02]')
    sweep, base = load_sweep(path)
    runs = expand(sweep, base, str(path))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with Client(cluster) as killer:
            victims: list[str] = []

            def kill_one(row: dict[str, Any]) -> None:
                if not victims:
                    pids = killer.run(os.getpid)  # worker address -> its process id
                    worker = sorted(pids)[0]
                    victims.append(worker)
                    os.kill(pids[worker], signal.SIGKILL)

            result = run_sweep(runs, tmp_path / "out", rows_of=dask_rows(cluster.scheduler_address), on_done=kill_one)
    assert victims
    rows = read_results(tmp_path / "out")
    assert sorted(r["run_id"] for r in rows) == sorted(r.run_id for r in runs) and result.ran == 6
    assert all(r["status"] == "arrived" for r in rows), [(r["status"], r["error"]) for r in rows]


def test_cases_cross_the_grid(tmp_path: Path) -> None:
    """Two override sets (cases) times a 2-value grid times 2 seeds: 8 distinct runs."""
    path = _sweep(tmp_path, '"simulation.mass_error" = [0.0, 0.01]')
    path.write_text(
        path.read_text()
        + '[[cases]]\n"controller.w_e" = 0.0\n[[cases]]\n"controller.w_e" = 10000.0\n"schedule.arrival_max_s" = 300.0\n'
    )
    sweep, base = load_sweep(path)
    runs = expand(sweep, base, str(path))
    assert len(runs) == 8 and len({r.run_id for r in runs}) == 8
    assert {r.overrides["controller.w_e"] for r in runs} == {0.0, 10000.0}
    assert all(r.data["schedule"]["arrival_max_s"] == 300.0 for r in runs if r.overrides["controller.w_e"] > 0)
    path.write_text(path.read_text() + '[[cases]]\n"simulation.mass_error" = 0.5\n')
    sweep, base = load_sweep(path)
    with pytest.raises(ScenarioError, match=r"cases\[2\]: simulation.mass_error is also swept by the grid"):
        expand(sweep, base, str(path))
