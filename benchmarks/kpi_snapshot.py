"""Every built-in scenario's stop error, trip time and energy, to compare two versions.

    python benchmarks/kpi_snapshot.py snap OUT.json [--jobs 2] [--only PATTERN] [--exclude PATTERN]
    python benchmarks/kpi_snapshot.py compare BEFORE.json AFTER.json
    python benchmarks/kpi_snapshot.py table SNAP.json

``snap`` runs every built-in (a journey through :func:`railmpc.journey.run_journey`) and
writes its KPIs; ``compare`` prints the rows that moved by more than 0.02 m of stop
error, 0.5 s of trip time or 0.5 % of energy, and exits 1 if any did; ``table`` prints a
snap as a Markdown table. To compare a change, snap the old version
(``PYTHONPATH=<old clone>/src``) and the new one.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import sys
import time
from multiprocessing import Pool
from pathlib import Path
from typing import Any

STOP_TOL_M = 0.02
TRIP_TOL_S = 0.5
ENERGY_TOL_REL = 5e-3


def _kpis(name: str) -> tuple[str, dict[str, Any]]:
    from railmpc import load_scenario, run
    from railmpc.journey import run_journey

    spec = load_scenario(name)
    t0 = time.perf_counter()
    if spec.schedule.is_journey:
        j = run_journey(spec)
        rows = [s.result.metrics for s in j.sections]
        out = {
            "status": "arrived" if j.arrived else "timeout",
            "stop_error_m": [m.stop_error_m for m in rows],
            "trip_time_s": [m.trip_time_s for m in rows],
            "energy_j": [m.energy_j for m in rows],
            "budget_exceeded": sum(m.budget_exceeded for m in rows),
        }
    else:
        m = run(spec).metrics
        out = {
            "status": str(m.status),
            "stop_error_m": [m.stop_error_m],
            "trip_time_s": [m.trip_time_s],
            "energy_j": [m.energy_j],
            "budget_exceeded": m.budget_exceeded,
        }
    out["wall_s"] = time.perf_counter() - t0
    return name, out


def snap(path: Path, jobs: int, only: str, exclude: str = "") -> None:
    from railmpc.scenario.builtins import BUILTINS

    names = [n for n in BUILTINS if fnmatch.fnmatch(n, only) and not (exclude and fnmatch.fnmatch(n, exclude))]
    with Pool(jobs) as pool:
        rows = {}
        for i, (name, kpis) in enumerate(pool.imap_unordered(_kpis, names), 1):
            rows[name] = kpis
            print(f"[{i}/{len(names)}] {name}: {kpis['status']} in {kpis['wall_s']:.0f} s", flush=True)
    path.write_text(json.dumps({n: rows[n] for n in names}, indent=1) + "\n")


def _moved(a: float, b: float, tol: float, rel: bool = False) -> bool:
    if math.isnan(a) and math.isnan(b):
        return False
    scale = abs(a) if rel else 1.0
    return not abs(a - b) <= tol * scale


def compare(before: Path, after: Path) -> int:
    a, b = json.loads(before.read_text()), json.loads(after.read_text())
    moved = 0
    for name in a:
        if name not in b:
            print(f"{name}: missing from {after}")
            moved += 1
            continue
        x, y = a[name], b[name]
        notes = []
        if x["status"] != y["status"]:
            notes.append(f"status {x['status']} -> {y['status']}")
        for key, tol, rel in (
            ("stop_error_m", STOP_TOL_M, False),
            ("trip_time_s", TRIP_TOL_S, False),
            ("energy_j", ENERGY_TOL_REL, True),
        ):
            for i, (u, v) in enumerate(zip(x[key], y[key], strict=False)):
                if _moved(u, v, tol, rel):
                    notes.append(f"{key}[{i}] {u:.6g} -> {v:.6g}")
        if notes:
            moved += 1
            budget = (x.get("budget_exceeded"), y.get("budget_exceeded"))
            if budget[0] or budget[1]:  # a re-solve stopped by its wall-clock budget: load-dependent
                notes.append(f"re-solves over their budget {budget[0]} -> {budget[1]}")
            print(f"{name}: " + "; ".join(notes))
    print(f"{len(a) - moved} of {len(a)} built-ins within 0.02 m, 0.5 s and 0.5 %")
    return 1 if moved else 0


def table(path: Path) -> None:
    rows = json.loads(path.read_text())
    print("| built-in | status | stop error [m] | trip time [s] | energy [J] | run [s] |")
    print("|---|---|---|---|---|---|")
    for name, k in rows.items():
        errs, trips, energy = k["stop_error_m"], k["trip_time_s"], k["energy_j"]
        if len(errs) == 1:
            cells = f"{errs[0]:+.3f} | {trips[0]:.2f} | {energy[0]:.6g}"
        else:  # a journey: its worst stop, its sections' running times and energy summed
            worst = max(errs, key=abs)
            cells = f"{worst:+.3f} (worst of {len(errs)}) | {sum(trips):.2f} | {sum(energy):.6g}"
        print(f"| `{name}` | {k['status']} | {cells} | {k['wall_s']:.0f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("snap")
    s.add_argument("out", type=Path)
    s.add_argument("--jobs", type=int, default=2)
    s.add_argument("--only", default="*")
    s.add_argument("--exclude", default="", help="leave out the built-ins matching this pattern")
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    tb = sub.add_parser("table")
    tb.add_argument("snap", type=Path)
    args = ap.parse_args()
    if args.cmd == "snap":
        snap(args.out, args.jobs, args.only, args.exclude)
    elif args.cmd == "table":
        table(args.snap)
    else:
        sys.exit(compare(args.before, args.after))


if __name__ == "__main__":
    main()
