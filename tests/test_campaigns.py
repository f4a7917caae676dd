"""The bookkeeping of campaigns: the append-only results dataset, bounded and chunked
submission on the local pool and on Dask, resuming a killed campaign with every run once,
and the Monte Carlo campaign resumed into its folder. The runs here do no simulation
(:func:`railmpc.campaigns.probe.no_simulation_run`) unless a test says otherwise."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from conftest import short_tp1_scenario
from railmpc.campaigns.columns import Columns
from railmpc.campaigns.dataset import CampaignMismatch, ResultsWriter, claim, compact, read_table, schema_of, table_of
from railmpc.campaigns.engines import MAX_CHUNK, Chunker, local_rows
from railmpc.campaigns.probe import no_simulation_run
from railmpc.cli import app
from railmpc.sweep import SweepFile, expand, load_sweep, run_sweep

runner = CliRunner()


def _runs(tmp_path: Path, n: int) -> list[Any]:
    spec = tmp_path / "sweep.toml"
    spec.write_text('base = "thesis-tp1-min-time-2.8"\n[grid]\n"simulation.mass_error" = [0.0, 0.01]\n')
    sweep, base = load_sweep(spec)
    return expand(SweepFile.model_validate({**sweep.model_dump(), "seeds": n // 2}), base, str(spec))


def _raw_ids(out: Path, key: str = "run_id") -> list[Any]:
    """Every run id (``key``) in every committed part, duplicates kept (no deduplication on read)."""
    ids: list[Any] = []
    for part in sorted((out / "results").glob("part-*.parquet")):
        ids += pq.read_table(part, columns=[key]).column(key).to_pylist()
    return ids


def test_a_value_that_does_not_fit_its_column_is_kept_as_text(tmp_path: Path) -> None:
    schema = schema_of(["run_id", "seed", "stop_error_m", "creep_failed"])
    table = table_of([{"run_id": "a", "seed": 1, "stop_error_m": 0.1}, {"run_id": "b", "stop_error_m": "n/a"}], schema)
    assert table.column("stop_error_m").to_pylist() == [0.1, None]
    assert table.column("stop_error_m__text").to_pylist() == [None, "n/a"]
    assert table.column("seed").to_pylist() == [1, None] and table.column("creep_failed").null_count == 2


def test_a_run_committed_twice_reads_once_and_parts_of_several_sessions_read_as_one(tmp_path: Path) -> None:
    schema = schema_of(["run_id", "seed", "stop_error_m"])
    for rows in ([{"run_id": "a", "seed": 0, "stop_error_m": 0.1}], [{"run_id": "a", "seed": 0, "stop_error_m": 0.2}]):
        w = ResultsWriter(tmp_path, schema)
        for r in rows:
            w.add(r)
        w.close()
    w = ResultsWriter(tmp_path, schema_of(["run_id", "seed", "stop_error_m", "solves"]))
    w.add({"run_id": "b", "seed": 1, "stop_error_m": 0.3, "solves": 7})
    w.close()
    table = read_table(tmp_path)
    assert table is not None
    assert table.column("run_id").to_pylist() == ["a", "b"] and table.column("stop_error_m").to_pylist() == [0.1, 0.3]
    assert table.column("solves").to_pylist() == [None, 7]
    claim(tmp_path, "sweep", "aaaa")  # the folder with its marker still reads as a dataset (docs/sweeps.md)
    assert ds.dataset(tmp_path / "results", format="parquet").count_rows() == 3
    compact(tmp_path)  # three parts as one, the run committed twice once
    assert len(list((tmp_path / "results").glob("part-*.parquet"))) == 1
    again = read_table(tmp_path)
    assert again is not None and again.to_pylist() == table.to_pylist()


def test_chunks_last_about_the_target() -> None:
    c = Chunker(target_s=0.5)
    assert c.size() == 1
    c.timed(10, 20.0)  # 2 s a run: one at a time
    assert c.size() == 1
    c = Chunker(target_s=0.5)
    c.timed(100, 0.01)  # 0.1 ms a run: capped
    assert c.size() == MAX_CHUNK
    c = Chunker(target_s=0.5)
    c.timed(4, 0.2)  # 50 ms a run
    assert c.size() == 10


def test_the_local_pool_takes_runs_as_it_goes_not_all_at_once(tmp_path: Path) -> None:
    taken = [0]
    runs = _runs(tmp_path, 4000)

    def items() -> Iterator[Any]:
        for r in runs:
            taken[0] += 1
            yield r

    ahead = []
    for i, row in enumerate(local_rows(no_simulation_run, items(), 2, lambda r, why: {})):
        ahead.append(taken[0] - (i + 1))
        assert row["status"] == "arrived"
    assert len(ahead) == len(runs)
    assert max(ahead) <= 2 * 2 * MAX_CHUNK and ahead[0] < len(runs) - MAX_CHUNK


def test_dask_keeps_a_bounded_window_of_tasks(tmp_path: Path) -> None:
    """4000 runs on a 2-worker LocalCluster: at every 100th row the scheduler holds at most
    two chunks per worker thread (and a few it is releasing), never the campaign."""
    from dask.distributed import Client, LocalCluster

    from railmpc.sweep import dask_rows

    runs = _runs(tmp_path, 4000)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with Client(cluster) as watcher:
            seen: list[int] = []
            count = [0]

            def look(row: dict[str, Any]) -> None:
                count[0] += 1
                if count[0] % 100 == 0:
                    seen.append(watcher.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks)))

            result = run_sweep(
                runs, tmp_path / "out", rows_of=dask_rows(cluster.scheduler_address, work=no_simulation_run),
                on_done=look,
            )  # fmt: skip
    assert result.ran == 4000 and sorted(_raw_ids(tmp_path / "out")) == sorted(r.run_id for r in runs)
    assert seen and max(seen) <= 2 * 2 + 4, seen


def test_a_killed_campaign_of_ten_thousand_runs_resumes_with_every_run_once(tmp_path: Path) -> None:
    """10^4 runs (1 ms each) in a child process, killed (SIGKILL) once two parts of the
    dataset are committed; the same campaign run again makes only the runs not committed,
    and the parts then hold every run exactly once."""
    script = tmp_path / "campaign.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import functools, sys
            from pathlib import Path
            sys.path[:0] = {sys.path!r}
            from railmpc.campaigns.probe import no_simulation_run
            from railmpc.sweep import SweepFile, expand, load_sweep, run_sweep
            spec = Path({str(tmp_path / "sweep.toml")!r})
            sweep, base = load_sweep(spec)
            runs = expand(SweepFile.model_validate({{**sweep.model_dump(), "seeds": 5000}}), base, str(spec))
            run_sweep(runs, Path(sys.argv[1]), jobs=2, work=functools.partial(no_simulation_run, sleep_s=0.001))
            """
        )
    )
    runs = _runs(tmp_path, 10000)
    out = tmp_path / "out"
    child = subprocess.Popen([sys.executable, str(script), str(out)])
    try:
        for _ in range(6000):
            if len(list((out / "results").glob("part-*.parquet"))) >= 2 or child.poll() is not None:
                break
            time.sleep(0.01)
        assert child.poll() is None, "the campaign ended before it could be killed"
        child.send_signal(signal.SIGKILL)
        child.wait()
    finally:
        if child.poll() is None:
            child.kill()
    before = _raw_ids(out)
    assert 0 < len(before) < len(runs) and len(set(before)) == len(before)
    result = run_sweep(runs, out, jobs=2, work=functools.partial(no_simulation_run, sleep_s=0.0))
    assert result.skipped == len(before) and result.ran == len(runs) - len(before)
    after = _raw_ids(out)
    assert len(after) == len(runs) and set(after) == {r.run_id for r in runs}
    assert len(list((out / "results").glob("part-*.parquet"))) == 1  # compacted


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, dead but not yet reaped, does not)."""
    try:
        return Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def _held_montecarlo(tmp_path: Path) -> tuple[subprocess.Popen[bytes], list[int]]:
    """``railmpc montecarlo`` in a child process (stderr to ``stderr.txt``), its runs replaced
    by ones that take 20 ms up to seed 200 and never end from there (each writes
    ``held-<pid>``; ``given.txt`` lists the rows the command was given): the child and
    its two pool workers' process ids, once both are held by a run that never ends."""
    script = tmp_path / "campaign.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import os, sys, time
            from pathlib import Path
            sys.path[:0] = {sys.path!r}
            import railmpc.montecarlo as mc
            from railmpc.cli import main

            folder = Path(sys.argv[1])

            def run(data, seed):
                if seed >= 200:
                    (folder / f"held-{{os.getpid()}}").write_text("")
                    time.sleep(3600)
                time.sleep(0.02)
                return {{"seed": seed, "status": "arrived", "error": "", "stop_error_m": 0.0, "wall_s": 0.02}}

            def record(out_dir, schema, rows, on_done=None, runs_before=0):
                def given(row):
                    with open(folder / "given.txt", "a") as f:
                        f.write(f"{{row['seed']}}\\n")
                    on_done(row)

                recorded(out_dir, schema, rows, given, runs_before)

            mc._one_run, recorded, mc.record = run, mc.record, record
            sys.argv = ["railmpc", "montecarlo", "short-2km-convex", "--seeds", "400", "--jobs", "2",
                        "--out", str(folder / "mc")]
            main()
            """
        )
    )
    log = tmp_path / "stderr.txt"  # a file, not a pipe: a worker left running would hold a pipe open
    with log.open("w") as stderr_file:
        child = subprocess.Popen([sys.executable, str(script), str(tmp_path)], stderr=stderr_file)
    held: list[int] = []
    for _ in range(12000):  # both workers held (a guard against a hang, not a time budget)
        held = [int(p.name.removeprefix("held-")) for p in tmp_path.glob("held-*")]
        if len(held) == 2 or child.poll() is not None:
            break
        time.sleep(0.01)
    return child, held


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads /proc")
def test_a_montecarlo_stopped_by_sigterm_commits_what_it_was_given_and_ends_its_workers(tmp_path: Path) -> None:
    """The held campaign (``_held_montecarlo``) gets a SIGTERM: it exits 143 with one line,
    every row it had been given is in the dataset once (none was yet in a part: a part is
    written every 30 s), and no worker is left running."""
    child, held = _held_montecarlo(tmp_path)
    try:
        assert child.poll() is None and len(held) == 2, "the campaign ended before both workers were held"
        child.send_signal(signal.SIGTERM)
        child.wait(timeout=120)
    finally:
        child.kill()
        for pid in held:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    log = tmp_path / "stderr.txt"
    stderr = log.read_text()
    given = [int(x) for x in (tmp_path / "given.txt").read_text().split()]
    kept = _raw_ids(tmp_path / "mc", "seed")
    assert child.returncode == 143, stderr
    assert given and max(given) < 200 and sorted(kept) == sorted(given) and len(set(kept)) == len(kept)
    assert f"stopped (SIGTERM): {len(kept)} runs kept in" in " ".join(stderr.split()), stderr
    assert "Traceback" not in stderr
    assert not [pid for pid in held if _alive(pid)]


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads /proc")
def test_the_workers_of_a_killed_montecarlo_end_with_it(tmp_path: Path) -> None:
    """The held campaign (``_held_montecarlo``) killed with SIGKILL, which it cannot catch:
    its two pool workers, each in a run that never ends, end by themselves once their
    parent is gone, instead of living on re-parented."""
    child, held = _held_montecarlo(tmp_path)
    try:
        assert child.poll() is None and len(held) == 2, "the campaign ended before both workers were held"
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=120)
        for _ in range(12000):  # a guard against a hang, not a time budget: they poll every 0.5 s
            if not [pid for pid in held if _alive(pid)]:
                break
            time.sleep(0.01)
        left = [pid for pid in held if _alive(pid)]
    finally:
        for pid in held:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    assert left == []


def test_a_sweep_over_another_base_is_refused_in_the_same_folder(tmp_path: Path) -> None:
    out = tmp_path / "out"
    claim(out, "sweep", "aaaa")
    with pytest.raises(CampaignMismatch, match="another sweep campaign"):
        claim(out, "sweep", "bbbb")
    claim(out, "sweep", "bbbb", replace=True)
    claim(out, "sweep", "bbbb")


def _noisy_short(tmp_path: Path) -> Path:
    """Thesis TP1 over 2 km with sensor noise and the Kalman filter (as in test_cli)."""
    return short_tp1_scenario(
        tmp_path,
        **{
            "sensor_position_var_m2 = 0.0": "sensor_position_var_m2 = 0.1",
            "sensor_speed_var_m2ps2 = 0.0": "sensor_speed_var_m2ps2 = 0.1",
            'estimator = "none"': 'estimator = "kalman"',
        },
    )


def test_montecarlo_resumes_into_its_folder_and_refuses_another_scenario(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One seed on a Dask LocalCluster, then two into the same folder on the local process:
    one more run; runs.csv and the summary hold both, and the seed run on Dask is bit for
    bit the same run locally. The summary names the code each session's runs were made
    by, and a resume by other code says so. Another scenario into that folder is one line,
    exit 2, unless --force."""
    import json

    import railmpc.campaigns.dataset as dataset

    scen = _noisy_short(tmp_path)
    out, local = tmp_path / "mc", tmp_path / "local"
    first = runner.invoke(app, ["montecarlo", str(scen), "--seeds", "1", "--scheduler", "local:2", "--out", str(out)])
    assert first.exit_code == 0, first.output
    ours = dataset.code_digest()
    assert json.loads((out / "summary.json").read_text())["code"] == [{"digest": ours, "runs_before": 0}]
    assert "more than one railmpc" not in first.output
    monkeypatch.setattr(dataset, "code_digest", lambda: "0123456789ab")  # the code changed between sessions
    more = runner.invoke(app, ["montecarlo", str(scen), "--seeds", "2", "--jobs", "1", "--out", str(out)])
    assert more.exit_code == 0, more.output
    assert "(2 runs, 1 run now)" in more.stdout
    assert "runs the first again with the code that made it (summary.json: code; this railmpc is 0123456789ab)" in (
        " ".join(more.stdout.split())
    )
    note = " ".join(more.stderr.split())  # as one line, however the console wrapped it
    assert f"more than one railmpc (summary.json: code): {ours}, then 0123456789ab after 1 runs" in note
    lines = (out / "runs.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in lines[1:]] == ["0", "1"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 2
    assert summary["code"] == [{"digest": ours, "runs_before": 0}, {"digest": "0123456789ab", "runs_before": 1}]
    again = runner.invoke(app, ["montecarlo", str(scen), "--seeds", "2", "--jobs", "1", "--out", str(out)])
    assert again.exit_code == 0 and len(json.loads((out / "summary.json").read_text())["code"]) == 2  # nothing run
    monkeypatch.undo()
    alone = runner.invoke(app, ["montecarlo", str(scen), "--seeds", "1", "--jobs", "1", "--out", str(local)])
    assert alone.exit_code == 0, alone.output

    def metrics(path: Path) -> dict[str, str]:  # seed 0's simulated figures (not its timings)
        import csv

        with path.open() as fh:
            row = next(csv.DictReader(fh))
        keep = ("seed", "status", "stop_error_m", "trip_time_s", "energy_j", "solves", "mass_estimate_kg")
        return {k: row[k] for k in keep}

    assert metrics(out / "runs.csv") == metrics(local / "runs.csv")
    scen.write_text(scen.read_text().replace("sensor_speed_var_m2ps2 = 0.1", "sensor_speed_var_m2ps2 = 0.2"))
    other = runner.invoke(app, ["montecarlo", str(scen), "--seeds", "1", "--jobs", "1", "--out", str(out)])
    assert other.exit_code == 2 and "another montecarlo campaign" in other.stderr
    assert len(other.stderr.strip().splitlines()) == 1 and "Traceback" not in other.output
    forced = runner.invoke(app, ["montecarlo", str(scen), "--seeds", "1", "--jobs", "1", "--out", str(out), "--force"])
    assert forced.exit_code == 0, forced.output
    assert len((out / "runs.csv").read_text().splitlines()) == 2


def test_the_share_within_has_the_exact_binomial_interval() -> None:
    from railmpc.montecarlo import share_interval

    lo, hi = share_interval(10, 10)  # Clopper-Pearson with k = n: (alpha / 2) ** (1 / n), 1
    assert lo == pytest.approx(0.025**0.1, rel=1e-9) and hi == 1.0
    lo, hi = share_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(1.0 - 0.025**0.1, rel=1e-9)


def test_a_share_short_of_all_never_reads_100_percent() -> None:
    from railmpc.montecarlo import share_text

    assert share_text(1510 / 1513) == "99.80%"
    assert share_text(0.99996) == "99.99%" and share_text(1.0) == "100.00%"
    assert share_text(0.998) == "99.80%" and share_text(0.0) == "0.00%"


def test_the_tail_is_the_share_of_runs_at_least_that_far_off() -> None:
    """The tail panel's curve against its definition counted run by run, with ties (two
    runs at 0.2 m share one value) and unsorted input."""
    from railmpc.montecarlo import exceedance

    errors = np.array([0.2, 0.05, 0.31, 0.2, 0.0, 0.12])
    x, share = exceedance(errors)
    assert x.tolist() == sorted(errors.tolist())
    for xi, si in zip(x, share, strict=True):
        assert si == np.count_nonzero(errors >= xi) / errors.size
    assert share[0] == 1.0 and share[-1] == 1 / 6 and share[3] == share[4] == 3 / 6
    assert exceedance(np.array([]))[1].size == 0


def test_the_worst_stops_are_named_worst_first() -> None:
    """By |stop error|, past or short alike, ties by seed; a run without a stop is left out."""
    from railmpc.montecarlo import worst_stops

    errors = {0: 0.1, 1: -0.35, 2: None, 3: 0.35, 4: -0.02, 5: 0.2}
    cols = Columns.of_rows([{"seed": k, "stop_error_m": e} for k, e in errors.items()])
    assert worst_stops(cols, 3) == [
        {"seed": 1, "stop_error_m": -0.35},
        {"seed": 3, "stop_error_m": 0.35},
        {"seed": 5, "stop_error_m": 0.2},
    ]
    assert [w["seed"] for w in worst_stops(cols)] == [1, 3, 5, 0, 4]


def test_summaries_read_columns_the_same_as_rows() -> None:
    rows = [
        {"run_id": "a", "status": "arrived", "stop_error_m": 0.1, "x": 1.0},
        {"run_id": "b", "status": "error", "stop_error_m": None, "x": 2.0},
        {"run_id": "c", "status": "arrived", "stop_error_m": -0.4, "x": 1.0},
    ]
    cols = Columns.of_rows(rows)
    groups = {k: list(idx) for k, idx in cols.groups(["x"])}
    assert groups == {(1.0,): [0, 2], (2.0,): [1]}
    assert list(cols.finished().num("stop_error_m")) == [0.1, -0.4]
    assert functools.reduce(lambda a, b: a + b, cols.text("status")) == "arrivederrorarrived"


def test_the_code_digest_follows_the_files_and_not_their_caches(tmp_path: Path) -> None:
    from railmpc.campaigns.dataset import code_digest

    pkg = tmp_path / "pkg"
    (pkg / "sub" / "__pycache__").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "data.json").write_text("{}")
    first = code_digest(pkg)
    (pkg / "sub" / "__pycache__" / "a.cpython-311.pyc").write_bytes(b"\0")
    assert code_digest(pkg) == first
    (pkg / "sub" / "data.json").write_text("{ }")
    changed = code_digest(pkg)
    assert changed != first
    (pkg / "sub" / "data.json").rename(pkg / "data.json")  # the same bytes elsewhere
    assert code_digest(pkg) not in (first, changed)
    assert len(code_digest()) == 12  # railmpc's own
