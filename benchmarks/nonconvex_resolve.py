"""Nonconvex re-solve speed: warm start from the shifted previous plan vs a cold start.

Runs the closed loop of ``thesis-tp2-min-energy-short`` (or ``--scenario``), records the
inputs of every re-solve, then re-solves a subset of them cold (no warm start) in the
same process and prints both distributions and their ratio.

    python benchmarks/nonconvex_resolve.py [--every 10] [--scenario NAME]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

from railmpc import load_scenario
from railmpc.closed_loop import simulate
from railmpc.formulations.nonconvex import NonconvexFormulation
from railmpc.scenario import build


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--scenario", default="thesis-tp2-min-energy-short")
    args = ap.parse_args()
    built = build(load_scenario(args.scenario))
    f = built.controller.formulation
    assert isinstance(f, NonconvexFormulation)
    calls: list[tuple[tuple[object, ...], float, int]] = []
    solve = f.solve

    def recording(*a: object) -> object:
        res = solve(*a)  # type: ignore[arg-type]
        calls.append((copy.deepcopy(a), res.solve_time_s, res.iterations))
        return res

    f.solve = recording  # type: ignore[method-assign]
    t0 = time.perf_counter()
    simulate(built.plant, built.controller, built.timeout_s)
    run_wall = time.perf_counter() - t0
    warm = [c[1] for c in calls]
    cold, warm_sub, cold_it, warm_it = [], [], [], []
    for a, t_warm, it in calls[:: args.every]:
        f.reset_warm_start()
        res = solve(*a)  # type: ignore[arg-type]
        cold.append(res.solve_time_s)
        cold_it.append(res.iterations)
        warm_sub.append(t_warm)
        warm_it.append(it)
    print(f"scenario {args.scenario}: closed loop {run_wall:.1f} s wall, {len(calls)} re-solves")
    print("| start | median [ms] | p95 [ms] | max [ms] | median iterations |")
    print("|---|---|---|---|---|")
    q = statistics.quantiles
    print(
        f"| warm, all re-solves | {statistics.median(warm) * 1e3:.0f} | {q(warm, n=20)[-1] * 1e3:.0f} | "
        f"{max(warm) * 1e3:.0f} | - |"
    )
    print(
        f"| warm, subset | {statistics.median(warm_sub) * 1e3:.0f} | - | {max(warm_sub) * 1e3:.0f} | "
        f"{statistics.median(warm_it):.0f} |"
    )
    print(
        f"| cold, same subset | {statistics.median(cold) * 1e3:.0f} | - | {max(cold) * 1e3:.0f} | "
        f"{statistics.median(cold_it):.0f} |"
    )
    print(f"\ncold / warm (median, same subset): {statistics.median(cold) / statistics.median(warm_sub):.2f}x")


if __name__ == "__main__":
    main()
