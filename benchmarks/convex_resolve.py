"""Convex re-solve speed: railmpc's prebuilt Clarabel problem vs. a naive CVXPY model.

Both solve the same problem (Test Problem 1, N = 401 nodes) from the same states: the
nodes of a nominal trip, so the horizon shrinks from 401 nodes to a few as it would in
closed loop. The naive baseline rebuilds its CVXPY model at every node (and solves it
with Clarabel through CVXPY). Everything is timed in this one process; the script
prints ratios, plus the wall time of one whole closed-loop run.

    python benchmarks/convex_resolve.py [--every 10]
"""

from __future__ import annotations

import argparse
import statistics
import time

from railmpc import load_scenario, run
from railmpc.formulations.base import PlanRequest
from railmpc.formulations.convex import ConvexFormulation, ConvexSettings
from railmpc.formulations.reference_cvxpy import solve_cvxpy
from railmpc.scenario import build


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--every", type=int, default=10, help="time CVXPY at every k-th node (it is slow)")
    args = ap.parse_args()
    tp1 = build(load_scenario("thesis-tp1-min-time-2.8"))  # Test Problem 1 train and track
    train, track, nodes, envelope = tp1.model, tp1.track, tp1.nodes_m, tp1.envelope
    rows = []
    for label, w_e in (("min time (w_e = 0)", 0.0), ("min energy (w_e = 1e4)", 1e4)):
        settings = ConvexSettings(w_rho=1000.0, w_e=w_e, arrival_max_s=1000.0)
        f = ConvexFormulation(train, track, nodes, envelope, settings)
        nominal = f.solve(PlanRequest(0.0, 0.0, 0.0)).plan
        assert nominal is not None
        states = list(zip(nominal.t_s[:-1], nominal.s_m[:-1], nominal.v_mps[:-1], strict=True))
        direct = []
        for st in states:
            direct.append(f.solve(PlanRequest(*st)).solve_time_s)
        subset = list(range(0, len(states), args.every))
        d_sub, c_sub, worst = [], [], 0.0
        for k in subset:
            # the reference has no stop-interval duration factor (kappa, learned from the
            # previous plan), so compare the direct formulation without it
            f.reset_stop_time_factor()
            res = f.solve(PlanRequest(*states[k]))
            obj, *_, wall = solve_cvxpy(train, track, nodes, f.envelope, settings, *states[k])
            d_sub.append(res.solve_time_s)
            c_sub.append(wall)
            worst = max(worst, abs(res.objective - obj) / abs(obj))
        full_direct = min(f.solve(PlanRequest(*states[0])).solve_time_s for _ in range(5))
        full_cvxpy = min(solve_cvxpy(train, track, nodes, f.envelope, settings, *states[0])[-1] for _ in range(3))
        rows.append(
            (
                label,
                statistics.median(direct) * 1e3,
                max(direct) * 1e3,
                full_direct * 1e3,
                statistics.median(c_sub) * 1e3,
                full_cvxpy * 1e3,
                statistics.median(c_sub) / statistics.median(d_sub),
                full_cvxpy / full_direct,
                worst,
            )
        )
    t0 = time.perf_counter()
    res = run(load_scenario("thesis-tp1-min-time-2.8"))
    run_wall = time.perf_counter() - t0

    print(
        "| problem | direct median over trip [ms] | direct max [ms] | direct, full N = 401 [ms] "
        "| CVXPY rebuilt, median [ms] | CVXPY, full N [ms] | ratio (median) | ratio (full N) "
        "| max rel. objective diff |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r[0]} | {r[1]:.1f} | {r[2]:.1f} | {r[3]:.1f} | {r[4]:.1f} | {r[5]:.1f} | "
            f"{r[6]:.1f}x | {r[7]:.1f}x | {r[8]:.1e} |"
        )
    m = res.metrics
    print(
        f"\nclosed loop thesis-tp1-min-time-2.8: {run_wall:.1f} s wall, {m.solves} solves, "
        f"median {m.solve_time_median_s * 1e3:.1f} ms, first (401 nodes) {m.solve_time_first_s * 1e3:.1f} ms, "
        f"stop error {m.stop_error_m:+.3f} m"
    )


if __name__ == "__main__":
    main()
