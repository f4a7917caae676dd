"""Unequal delays: the convex controller that keeps them apart against Algorithm 2 and the
equalising baseline, on the same rows, in one process.

    python benchmarks/convex_unequal.py [--only "min-time-short;..."] [--json] [--figure PATH]

For each TP2 row (minimum time and minimum energy, short and long delays) it runs the
closed loop of ``thesis-tp2-<row>`` (Algorithm 2), ``-convex`` (the committed window,
docs/convex-unequal-delays.md) and ``-equalize``, one after the other, and prints their
stop, trip time, lateness, energy, safety figures and re-solve times, with the median's
ratio of Algorithm 2 to the convex controller. It counts the sequential solves of every
convex re-solve (the window and the rate limits are linearised at the last plan) and,
with ``--figure``, plots how they converge: the change of the plan's objective from one
solve to the next.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from typing import Any

import numpy as np

from railmpc import load_scenario
from railmpc.api import run
from railmpc.formulations.convex import formulation as convex_formulation

ROWS = ("min-time-short", "min-time-long", "min-energy-short", "min-energy-long")
VARIANTS = (("Algorithm 2", ""), ("convex, delays apart", "-convex"), ("convex, equalised", "-equalize"))


class _Passes:
    """Counts the Clarabel solves of each convex re-solve and keeps their objectives."""

    def __init__(self) -> None:
        self.current: list[float] = []
        self.resolves: list[list[float]] = []
        self._solve = convex_formulation.clarabel_solve
        self._formulation_solve = convex_formulation.ConvexFormulation.solve

    def __enter__(self) -> _Passes:
        def counted(*a: Any, **kw: Any) -> Any:
            out = self._solve(*a, **kw)
            sol = out[1]
            self.current.append(float(sol.obj_val) if sol is not None else float("nan"))
            return out

        def per_resolve(f: Any, request: Any) -> Any:
            self.current = []
            res = self._formulation_solve(f, request)
            self.resolves.append(self.current)
            return res

        convex_formulation.clarabel_solve = counted  # type: ignore[assignment]
        convex_formulation.ConvexFormulation.solve = per_resolve  # type: ignore[method-assign]
        return self

    def __exit__(self, *exc: object) -> None:
        convex_formulation.clarabel_solve = self._solve
        convex_formulation.ConvexFormulation.solve = self._formulation_solve  # type: ignore[method-assign]


def _row(name: str) -> tuple[dict[str, float], list[list[float]]]:
    spec = load_scenario(name)
    with _Passes() as passes:
        t0 = time.perf_counter()
        res = run(spec)
        wall = time.perf_counter() - t0
    m = res.metrics
    times = np.array([s.solve_time_s for s in res.log.solves]) * 1e3
    return {
        "stop_error_m": m.stop_error_m,
        "trip_time_s": m.trip_time_s,
        "lateness_s": m.lateness_s,
        "energy_j": m.energy_j,
        "max_overspeed_mps": m.max_overspeed_mps,
        "both_applied_s": m.both_applied_s,
        "failed_solves": float(m.failed_solves),
        "median_ms": float(np.median(times)),
        "p99_ms": float(np.percentile(times, 99)),
        "wall_s": wall,
        "relaxation_gap_max": m.relaxation_gap_max,
    }, passes.resolves


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="rows separated by semicolons (default: all four)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument("--figure", help="write the convergence figure (PNG) here")
    args = ap.parse_args()
    rows = args.only.split(";") if args.only else list(ROWS)
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise SystemExit(f"--only: unknown row {unknown[0]!r} (the rows: {'; '.join(ROWS)})")
    report: dict[str, dict[str, dict[str, float]]] = {}
    passes: dict[str, list[list[float]]] = {}
    for row in rows:
        report[row] = {}
        for label, suffix in VARIANTS:
            figures, p = _row(f"thesis-tp2-{row}{suffix}")
            report[row][label] = figures
            if suffix == "-convex":
                passes[row] = p
                n = np.array([len(x) for x in p])
                figures["passes_median"] = float(np.median(n))
                figures["passes_max"] = float(n.max())
            print(f"{row} {label}: {figures['wall_s']:.0f} s", file=sys.stderr)
        a2, cx = report[row]["Algorithm 2"], report[row]["convex, delays apart"]
        cx["alg2_median_over_this"] = a2["median_ms"] / cx["median_ms"]
    if args.figure:
        _figure(passes, args.figure)
    if args.json:
        print(json.dumps(report, indent=1))
        return
    head = ("row", "controller", "stop [m]", "trip [s]", "late [s]", "energy [J]", "over limit [m/s]",
            "both [s]", "failed", "median [ms]", "p99 [ms]", "Alg. 2 median / this",
            "solves per re-solve (median, max)")  # fmt: skip
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for row, by in report.items():
        for label, r in by.items():
            ratio = f"{r['alg2_median_over_this']:.2f}" if "alg2_median_over_this" in r else "-"
            solves = f"{r['passes_median']:.0f}, {r['passes_max']:.0f}" if "passes_median" in r else "-"
            print(
                f"| {row} | {label} | {r['stop_error_m']:+.3f} | {r['trip_time_s']:.2f} | {r['lateness_s']:.2f} | "
                f"{r['energy_j']:.1f} | {r['max_overspeed_mps']:.3f} | {r['both_applied_s']:.2f} | "
                f"{r['failed_solves']:.0f} | {r['median_ms']:.1f} | {r['p99_ms']:.1f} | {ratio} | {solves} |"
            )


def _figure(passes: dict[str, list[list[float]]], path: str) -> None:
    """Per row: the share of re-solves that took k solves, and the relative change of the
    objective at each further solve (each re-solve's line)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for row, resolves in passes.items():
        n = np.array([len(x) for x in resolves])
        ks = np.arange(1, n.max() + 1)
        ax1.plot(ks, [(n == k).mean() for k in ks], marker="o", label=row)
        changes = [abs(b - a) / max(abs(b), 1e-12) for r in resolves for a, b in itertools.pairwise(r)]
        steps = [k + 2 for r in resolves for k in range(len(r) - 1)]
        ax2.scatter(steps, np.maximum(changes, 1e-12), s=6, alpha=0.4, label=row)
    top = max(len(r) for rs in passes.values() for r in rs)
    ax1.set_xticks(range(1, top + 1))
    ax2.set_xticks(range(2, top + 1))
    ax1.set(xlabel="solves in one re-solve", ylabel="share of re-solves", title="sequential solves per re-solve")
    ax2.set(xlabel="solve within the re-solve", ylabel="|objective change| / objective", yscale="log",
            title="change from the solve before")  # fmt: skip
    ax1.legend()
    ax2.legend(markerscale=3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
