"""The real-time mode on every compensating and equalising built-in: stops, arrival,
limits, deadline misses and re-solve times, several runs in parallel.

    python benchmarks/realtime_loop.py [--jobs 2] [--budget S | --periods L] [--only PATTERN] [--hogs N] [--json]
    python benchmarks/realtime_loop.py --table ROWS.json

Each built-in whose controller compensates or equalises the delays (the thesis's rows and
the shipped lines and journeys) runs with ``simulation.compute_latency = "measured"``:
every re-plan after the departure plan acts ``L`` control periods after its start and is
abandoned if its wall time passes ``L T_S``. ``--budget`` sets ``controller.solve_budget_s``
(L is it rounded up to whole periods), ``--periods`` sets L itself; without either, each
built-in keeps its own. ``--jobs`` runs that many built-ins side by side (two: both cores
busy); ``--hogs`` adds CPU-bound processes beside them. A row meets the targets it has
without the real-time mode (those of ``railmpc reproduce`` for the thesis's rows): it
arrives, passes no speed limit and never applies traction and braking together; a
noise-free row also
stops within 0.3 m and arrives at most 0.5 s past its window; a noisy row planned from a
Kalman filter's estimate (one seed) stops within 1 m, at most 1 s late; the rows planned from the raw noisy
measurement, and the mode-dependent-delay baseline that assumes one braking delay, have
no stop figure. The re-solve times leave out the departure plans (computed at rest before
departure, with no deadline).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import subprocess
import sys
import time
from multiprocessing import Pool
from pathlib import Path
from typing import Any

import numpy as np

# railmpc reproduce's figures: a noise-free row, and one seed of a -kalman row
from railmpc.report.reproduce import CAMPAIGN_MAX_M as KALMAN_STOP_M
from railmpc.report.reproduce import LATE_KALMAN_S as KALMAN_LATE_S
from railmpc.report.reproduce import LATE_NOMINAL_S as LATE_TOL_S
from railmpc.report.reproduce import STOP_WINDOW_M as STOP_TOL_M

BASELINES = {"short-2km-mode-delays-constant"}  # assumes one braking delay: shows what that costs


def _names(only: str) -> list[str]:
    from railmpc import load_scenario
    from railmpc.scenario.builtins import BUILTINS

    out = []
    for name in BUILTINS:
        if not fnmatch.fnmatch(name, only):
            continue
        if load_scenario(name).controller.delay_mode in ("compensate", "equalize"):
            out.append(name)
    return out


def _row(job: tuple[str, float | None, int | None]) -> dict[str, Any]:
    from railmpc import load_scenario, run
    from railmpc.journey import run_journey

    name, budget_s, periods = job
    spec = load_scenario(name)
    ctl: dict[str, Any] = {}
    if budget_s is not None:
        ctl["solve_budget_s"] = budget_s
    if periods is not None:
        ctl["compute_periods"] = periods
    spec = spec.model_copy(
        update={
            "controller": spec.controller.model_copy(update=ctl),
            "simulation": spec.simulation.model_copy(update={"compute_latency": "measured"}),
        }
    )
    t0 = time.perf_counter()
    if spec.schedule.is_journey:
        runs = [s.result for s in run_journey(spec).sections]
    else:
        runs = [run(spec)]
    wall = time.perf_counter() - t0
    metrics = [r.metrics for r in runs]
    times = [rec.solve_time_s for r in runs for rec in r.log.solves if np.isfinite(rec.deadline_s)]
    deadline = max((rec.deadline_s for r in runs for rec in r.log.solves if np.isfinite(rec.deadline_s)), default=0)
    worst = max((m.stop_error_m for m in metrics), key=abs)
    out = {
        "name": name,
        "formulation": spec.controller.formulation,
        "delay_mode": spec.controller.delay_mode,
        "sections": len(runs),
        "arrived": all(m.status == "arrived" for m in metrics),
        "worst_stop_error_m": worst,
        "max_lateness_s": max(m.lateness_s for m in metrics),
        "max_overspeed_mps": max(m.max_overspeed_mps for m in metrics),
        "both_applied_s": sum(m.both_applied_s for m in metrics),
        "deadline_s": deadline,
        "deadline_misses": sum(m.deadline_misses for m in metrics),
        "max_overrun_s": max(m.max_overrun_s for m in metrics),
        "re_solves": len(times),
        "solve_times_s": times,
        "wall_s": wall,
    }
    noisy = spec.simulation.noisy
    safe = out["arrived"] and out["max_overspeed_mps"] <= 0.0 and out["both_applied_s"] == 0.0
    if (noisy and spec.controller.estimator != "kalman") or name in BASELINES:
        out["stop_figure"] = "none"
        on_mark = True
    elif noisy:
        out["stop_figure"] = f"within {KALMAN_STOP_M} m, {KALMAN_LATE_S} s late"
        on_mark = abs(worst) <= KALMAN_STOP_M and out["max_lateness_s"] <= KALMAN_LATE_S
    else:
        out["stop_figure"] = f"within {STOP_TOL_M} m, {LATE_TOL_S} s late"
        on_mark = abs(worst) <= STOP_TOL_M and out["max_lateness_s"] <= LATE_TOL_S
    out["meets_targets"] = bool(safe and on_mark)
    return out


def _ms(x: list[float], q: float) -> float:
    return float(np.percentile(x, q) * 1e3) if x else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2, help="built-ins run side by side (default 2)")
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--budget", type=float, default=None, help="controller.solve_budget_s for every row [s]")
    group.add_argument("--periods", type=int, default=None, help="controller.compute_periods for every row")
    ap.add_argument("--only", default="*", help="built-ins matching this pattern")
    ap.add_argument("--hogs", type=int, default=0, help="CPU-bound processes run beside them (load)")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    ap.add_argument("--table", type=Path, default=None, help="print the table of rows saved with --json, run none")
    args = ap.parse_args()
    if args.table is not None:
        table(json.loads(args.table.read_text()))
        return
    names = _names(args.only)
    if not names:
        print(f"no compensating or equalising built-in matches {args.only!r}", file=sys.stderr)
        sys.exit(2)
    rows: dict[str, dict[str, Any]] = {}
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.hogs)]
    try:
        with Pool(args.jobs) as pool:
            jobs = [(n, args.budget, args.periods) for n in names]
            for i, row in enumerate(pool.imap_unordered(_row, jobs), 1):
                rows[row["name"]] = row
                print(f"[{i}/{len(names)}] {row['name']} in {row['wall_s']:.0f} s", file=sys.stderr, flush=True)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    ordered = [rows[n] for n in names]
    if args.json:
        print(json.dumps(ordered, indent=1))
        return
    table(ordered)


def table(ordered: list[dict[str, Any]]) -> None:
    """The rows as a Markdown table, with the re-solve times per formulation."""
    print("| built-in | deadline [ms] | worst stop [m] | late [s] | stop figure | targets | misses | max over [ms] "
          "| re-solves | median [ms] | p99 [ms] | max [ms] |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in ordered:
        t = r["solve_times_s"]
        verdict = "met" if r["meets_targets"] else "**missed**"
        print(
            f"| `{r['name']}` | {r['deadline_s'] * 1e3:.0f} | {r['worst_stop_error_m']:+.3f} | "
            f"{max(r['max_lateness_s'], 0.0):.2f} | {r['stop_figure']} | {verdict} | "
            f"{r['deadline_misses']} | {r['max_overrun_s'] * 1e3:.0f} | {r['re_solves']} | {_ms(t, 50):.1f} | "
            f"{_ms(t, 99):.1f} | {_ms(t, 100):.0f} |"
        )
    for form in ("nonconvex", "convex"):
        t = [x for r in ordered if r["formulation"] == form for x in r["solve_times_s"]]
        if t:
            print(f"\n{form}: {len(t)} re-solves, median {_ms(t, 50):.1f} ms, p99 {_ms(t, 99):.1f} ms, "
                  f"max {_ms(t, 100):.0f} ms")  # fmt: skip
    met = sum(r["meets_targets"] for r in ordered)
    misses = sum(r["deadline_misses"] for r in ordered)
    print(f"\n{met} of {len(ordered)} rows meet their targets; {misses} deadline misses in all")


if __name__ == "__main__":
    main()
