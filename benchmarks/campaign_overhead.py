"""The bookkeeping cost of a campaign per run: expanding the sweep, submitting, collecting,
writing the results dataset and resuming, with runs that do no simulation
(:func:`railmpc.campaigns.probe.no_simulation_run`), so that the bookkeeping is all that
is timed.

    python benchmarks/campaign_overhead.py [--sizes 1000,10000,100000] [--engines local,dask] [--json]

Each (engine, size) runs in a fresh process (its peak memory is its own): a sweep of
``size`` seeds of a built-in scenario, run into a new folder on the local process pool
(2 processes) or on a Dask LocalCluster of 2 single-threaded workers (started before
the clock, its start-up is not per-run bookkeeping), then the same sweep again, which
finds every run done (resuming). ``overhead_ms_per_run`` is the expansion, the campaign
and the resume over the runs; ``growth_exponent`` is the slope of log(total seconds)
against log(runs) from the smallest size to the largest; ``peak_rss_mib`` is the
submitting process's peak resident memory (the Dask scheduler runs in it too). The
summary (the table read back, ``summary.md``) is timed apart (``summary_s``), and the
progress bar's time remaining at 10 % and 50 % of the runs is compared with the time the
rest took (``eta_error_at_10_pct``, ``..._50_pct``: the share it was off).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

BASE = "thesis-tp1-min-time-2.8"


class _Eta:
    """The progress bar ``railmpc sweep`` shows, fed every row: its time remaining
    (:func:`railmpc.cli.app.remaining_s`) when 10 % and 50 % of the runs are done, against
    the time the rest then took."""

    def __init__(self, runs: int) -> None:
        from railmpc.cli.app import counting_progress, remaining_s

        self.remaining = remaining_s

        self.bar = counting_progress()
        self.task = self.bar.add_task("overhead", total=runs, info="")
        self.runs, self.count = runs, 0
        self.marks = [max(1, runs // 10), max(1, runs // 2)]
        self.said: list[tuple[float, float]] = []  # (when, time remaining it said)

    def done(self, row: dict[str, Any]) -> None:
        self.bar.update(self.task, advance=1)
        self.count += 1
        if self.count in self.marks:
            left = self.remaining(self.bar.tasks[0])
            self.said.append((time.perf_counter(), math.nan if left is None else left))
        if self.count == self.runs:
            self.end = time.perf_counter()

    def error(self, i: int) -> float:
        """The share by which the bar's time remaining was off at mark ``i``."""
        when, said = self.said[i]
        true = self.end - when
        return (said - true) / true if true > 0 else math.nan


def one(engine: str, runs: int, out: Path) -> dict[str, Any]:
    """One campaign of ``runs`` no-simulation runs on ``engine``, into ``out``."""
    from railmpc.campaigns.columns import Columns
    from railmpc.campaigns.probe import no_simulation_run
    from railmpc.report.sweep import write_summary
    from railmpc.sweep import SweepFile, dask_rows, expand, run_sweep
    from railmpc.sweep import load_sweep as _load

    spec_file = out.parent / "sweep.toml"
    spec_file.write_text(f'base = "{BASE}"\nseeds = 1\n')
    sweep, base = _load(spec_file)
    cluster = None
    if engine == "dask":
        from dask.distributed import LocalCluster

        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
        rows_of = dask_rows(cluster.scheduler_address, work=no_simulation_run)
    t0 = time.perf_counter()
    todo = expand(SweepFile.model_validate({**sweep.model_dump(), "seeds": runs}), base, str(spec_file))
    t_expand = time.perf_counter() - t0
    eta = _Eta(runs)
    t0 = time.perf_counter()
    if engine == "dask":
        result = run_sweep(todo, out, rows_of=rows_of, on_done=eta.done)
    else:
        result = run_sweep(todo, out, jobs=2, work=no_simulation_run, on_done=eta.done)
    t_run = time.perf_counter() - t0
    t0 = time.perf_counter()
    again = run_sweep(todo, out, jobs=2, work=no_simulation_run)
    t_resume = time.perf_counter() - t0
    t0 = time.perf_counter()
    cols = Columns.of(result.table())
    write_summary(cols, {}, "overhead", out)
    t_summary = time.perf_counter() - t0
    if cluster is not None:
        cluster.close()
    assert result.ran == runs and again.ran == 0 and len(cols) == runs, (result.ran, again.ran, len(cols))
    parts = len(list((out / "results").glob("part-*.parquet")))
    total = t_expand + t_run + t_resume
    return {
        "engine": engine, "runs": runs, "expand_s": t_expand, "campaign_s": t_run, "resume_s": t_resume,
        "summary_s": t_summary, "total_s": total, "overhead_ms_per_run": 1e3 * total / runs, "parts": parts,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "eta_error_at_10_pct": eta.error(0), "eta_error_at_50_pct": eta.error(1),
    }  # fmt: skip


def _measure(engine: str, runs: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="railmpc-overhead-") as tmp:
        out = Path(tmp) / "out"
        proc = subprocess.run(
            [sys.executable, __file__, "--one", engine, str(runs), str(out)], capture_output=True, text=True
        )
        if proc.returncode != 0:
            raise SystemExit(f"{engine} at {runs} runs failed:\n{proc.stderr}")
        result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
        return result


def growth_exponent(sizes: list[int], totals: list[float]) -> float:
    """The least-squares slope of log(total) against log(size)."""
    import numpy as np

    return float(np.polyfit(np.log(sizes), np.log(totals), 1)[0]) if len(sizes) > 1 else math.nan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1000,10000,100000")
    ap.add_argument("--engines", default="local,dask")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--one", nargs=3, metavar=("ENGINE", "RUNS", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        engine, runs, out = args.one
        print(json.dumps(one(engine, int(runs), Path(out))))
        return
    sizes = [int(s) for s in args.sizes.split(",")]
    report: dict[str, Any] = {}
    for engine in args.engines.split(","):
        measured = []
        for n in sizes:
            m = _measure(engine, n)
            measured.append(m)
            if not args.json:
                print(
                    f"{engine:5s} {n:>7d} runs: {m['overhead_ms_per_run']:.3f} ms/run (expand {m['expand_s']:.2f} s, "
                    f"campaign {m['campaign_s']:.2f} s, resume {m['resume_s']:.2f} s; summary {m['summary_s']:.2f} s), "
                    f"{m['parts']} parts, peak {m['peak_rss_mib']:.0f} MiB; time remaining off by "
                    f"{100 * m['eta_error_at_10_pct']:+.0f} % at 10 %, {100 * m['eta_error_at_50_pct']:+.0f} % at 50 %",
                    flush=True,
                )
        report[engine] = {
            "runs": sizes,
            "overhead_ms_per_run": [m["overhead_ms_per_run"] for m in measured],
            "growth_exponent": growth_exponent(sizes, [m["total_s"] for m in measured]),
            "peak_rss_mib": [m["peak_rss_mib"] for m in measured],
            "detail": measured,
        }
        if not args.json:
            print(f"{engine}: growth exponent {report[engine]['growth_exponent']:.3f}", flush=True)
    if args.json:
        print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
