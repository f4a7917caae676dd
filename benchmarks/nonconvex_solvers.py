"""Nonconvex re-solve: today's IPOPT against other settings of the solver, side by side.

Runs the closed loop of each scenario once with today's solver and records the request of
every re-solve. Then every variant gets a fresh formulation and solves the same requests
in the same order (each warm-started from its own last plan, as in closed loop), in this
one process, so the ratios compare like with like. The plans are compared by objective:
a faster variant that finds worse plans is no faster.

    python benchmarks/nonconvex_solvers.py [--scenario NAME ...] [--only "VARIANT;..."] [--json]

Prints a markdown table per scenario: median, p95, p99 and max wall time of a re-solve,
the median's ratio to today's, IPOPT iterations, failed re-solves and the worst relative
objective difference to today's solver on the requests both solved.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time
from typing import Any

import numpy as np

from railmpc import load_scenario
from railmpc.closed_loop import simulate
from railmpc.formulations.base import PlanRequest, SolveResult
from railmpc.formulations.nonconvex import ByBrakingMode, NonconvexFormulation
from railmpc.scenario import build

DEFAULT = ("thesis-tp2-min-time-short", "thesis-tp2-min-energy-short")
# name -> CasADi nlpsol options over the defaults (formulations/nonconvex/build.py)
VARIANTS: dict[str, tuple[tuple[str, Any], ...]] = {
    "ipopt (today)": (),
    "ipopt, mu_init 1e-3": (("ipopt.mu_init", 1e-3),),
    "ipopt, mu_init 1e-5, monotone": (("ipopt.mu_init", 1e-5), ("ipopt.mu_strategy", "monotone")),
    "ipopt, tol 1e-4": (("ipopt.tol", 1e-4),),
    # the NLP's functions compiled to C by the machine's gcc (CasADi's "shell" compiler)
    "ipopt, jit -O1": (("jit", True), ("compiler", "shell"), ("jit_options", {"flags": ["-O1"], "verbose": False})),
    "ipopt, limited-memory Hessian": (("ipopt.hessian_approximation", "limited-memory"),),
}
# variants that change a setting of the formulation rather than a solver option
SETTINGS: dict[str, dict[str, Any]] = {"ipopt, dual warm start": {"dual_warm_start": True}}


def record(name: str) -> tuple[NonconvexFormulation, list[PlanRequest]]:
    """The closed loop of ``name`` with today's solver; its formulation and every request."""
    built = build(load_scenario(name))
    f = built.controller.formulation
    if isinstance(f, ByBrakingMode):
        raise SystemExit(f"{name}: mode-dependent delays (two problems); pick a scenario with one")
    assert isinstance(f, NonconvexFormulation)
    requests: list[PlanRequest] = []
    solve = f.solve

    def recording(request: PlanRequest) -> SolveResult:
        requests.append(copy.deepcopy(request))
        return solve(request)

    f.solve = recording  # type: ignore[method-assign]
    simulate(built.plant, built.controller, built.timeout_s)
    f.solve = solve  # type: ignore[method-assign]
    return f, requests


def replay(
    base: NonconvexFormulation,
    options: tuple[tuple[str, Any], ...],
    requests: list[PlanRequest],
    changes: dict[str, Any] | None = None,
) -> list[SolveResult]:
    """The requests solved in order by a fresh copy of ``base`` with the solver ``options``
    (and the settings ``changes``)."""
    settings = dataclasses.replace(base.settings, solver_options=options, **(changes or {}))
    # its own solvers and no warm start yet (replace would copy the base's)
    f = dataclasses.replace(base, settings=settings, _solvers={}, _warm=None, mass_ratio=1.0)
    return [f.solve(r) for r in requests]


def summary(results: list[SolveResult], reference: list[SolveResult] | None) -> dict[str, float]:
    t = np.array([r.solve_time_s for r in results]) * 1e3
    out = {
        "median_ms": float(np.median(t)),
        "p95_ms": float(np.percentile(t, 95)),
        "p99_ms": float(np.percentile(t, 99)),
        "max_ms": float(t.max()),
        "median_iterations": float(np.median([r.iterations for r in results])),
        "failed": float(sum(not r.ok for r in results)),
    }
    if reference is not None:
        both = [(a.objective, b.objective) for a, b in zip(results, reference, strict=True) if a.ok and b.ok]
        out["objective_worst_rel"] = max((abs(a - b) / max(abs(b), 1e-9) for a, b in both), default=float("nan"))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", action="append", help="a nonconvex built-in (repeatable)")
    ap.add_argument("--every", type=int, default=1, help="replay every K-th request only")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON instead")
    ap.add_argument("--only", help="variant names separated by semicolons (today's is always run)")
    args = ap.parse_args()
    report: dict[str, dict[str, dict[str, float]]] = {}
    for name in args.scenario or DEFAULT:
        t0 = time.perf_counter()
        base, requests = record(name)
        requests = requests[:: args.every]
        print(f"{name}: {len(requests)} requests recorded in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        rows: dict[str, dict[str, float]] = {}
        ref: list[SolveResult] | None = None
        every = {**VARIANTS, **dict.fromkeys(SETTINGS, ())}
        wanted = args.only.split(";") if args.only else list(every)
        chosen = {k: v for k, v in every.items() if k in wanted or k == "ipopt (today)"}
        for label, options in chosen.items():
            res = replay(base, options, requests, SETTINGS.get(label))
            rows[label] = summary(res, ref)
            ref = res if ref is None else ref
            print(f"  {label}: median {rows[label]['median_ms']:.1f} ms", file=sys.stderr)
        today = rows["ipopt (today)"]["median_ms"]
        for r in rows.values():
            r["median_vs_today"] = r["median_ms"] / today
        report[name] = rows
    if args.json:
        print(json.dumps(report, indent=1))
        return
    for name, rows in report.items():
        print(f"\n{name}\n")
        head = ("solver", "median [ms]", "p95", "p99", "max", "median vs today", "median iterations", "failed",
                "worst objective difference")  # fmt: skip
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for label, r in rows.items():
            diff = r.get("objective_worst_rel")
            print(
                f"| {label} | {r['median_ms']:.1f} | {r['p95_ms']:.1f} | {r['p99_ms']:.1f} | {r['max_ms']:.0f} | "
                f"{r['median_vs_today']:.2f} | {r['median_iterations']:.0f} | {r['failed']:.0f} | "
                + ("-" if diff is None else f"{diff:.1e}")
                + " |"
            )


if __name__ == "__main__":
    main()
