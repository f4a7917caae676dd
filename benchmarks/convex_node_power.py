"""The closed-loop convex controller with and without its node power rows, side by side in
one process: how far its plans ask past the train's power (traction at the faster node of
each interval, or at each node force of a rate-limited plan; braking against the brakes'
limit there) and what the rows cost in KPIs and re-solve time.

    python benchmarks/convex_node_power.py [SCENARIO ...]

Default: the built-ins that run the convex controller with a constant-power train. Prints
a markdown table, a row per scenario and setting (``controller.node_power_limits``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from railmpc import load_scenario, run
from railmpc.formulations.base import PlanRequest, SolveResult
from railmpc.formulations.convex import ConvexFormulation
from railmpc.journey import run_journey
from railmpc.metrics import Metrics
from railmpc.scenario import ScenarioSpec

DEFAULT = ("flirt-fribourg-bern", "ttobench-stgallen-wil-journey-convex", "short-2km-convex")


def plan_ratios(f: ConvexFormulation, res: SolveResult) -> tuple[float, float]:
    """(traction power / P, braking / the braking limit) at the plan's worst node."""
    p = res.plan
    assert p is not None
    power = f.model.traction.power_w
    v = p.v_mps
    if p.node_force_n is not None:  # a force per node, linear in time between them
        g = p.node_force_n
        trk = np.where(g > 0, g * v, 0.0) / power
        brk = np.where(g < 0, -g / f.model.max_braking(v), 0.0)
    else:  # a force per interval: at its faster node
        faster = np.maximum(v[:-1], v[1:])
        trk = np.where(p.force_n > 0, p.force_n * faster, 0.0) / power
        brk = np.where(p.force_n < 0, -p.force_n / f.model.max_braking(faster), 0.0)
    return float(trk.max()), float(brk.max())


@contextmanager
def recording() -> Iterator[list[tuple[float, float, float]]]:
    """Every convex re-solve's (traction ratio, braking ratio, solve time [s]) while open."""
    seen: list[tuple[float, float, float]] = []
    original = ConvexFormulation.solve

    def solve(self: ConvexFormulation, request: PlanRequest) -> SolveResult:
        res = original(self, request)
        if res.plan is not None:
            seen.append((*plan_ratios(self, res), res.solve_time_s))
        return res

    ConvexFormulation.solve = solve  # type: ignore[method-assign]
    try:
        yield seen
    finally:
        ConvexFormulation.solve = original  # type: ignore[method-assign]


def run_all(spec: ScenarioSpec) -> list[Metrics]:
    if spec.schedule.is_journey:
        return [s.result.metrics for s in run_journey(spec).sections]
    return [run(spec).metrics]


def row(name: str, on: bool) -> dict[str, Any]:
    spec = load_scenario(name)
    spec = spec.model_copy(update={"controller": spec.controller.model_copy(update={"node_power_limits": on})})
    t0 = time.perf_counter()
    with recording() as seen:
        metrics = run_all(spec)
    a = np.array(seen)
    return {
        "wall_s": time.perf_counter() - t0,
        "plans": len(seen),
        "traction": float(a[:, 0].max()),
        "traction_p95": float(np.quantile(a[:, 0], 0.95)),
        "braking": float(a[:, 1].max()),
        "median_ms": 1e3 * statistics.median(a[:, 2]),
        "p95_ms": 1e3 * float(np.quantile(a[:, 2], 0.95)),
        "stop_m": max(abs(m.stop_error_m) for m in metrics),
        "trip_s": sum(m.trip_time_s for m in metrics),
        "energy_kwh": sum(m.energy_kwh for m in metrics),
        "overspeed": max(m.max_overspeed_mps for m in metrics),
        "arrived": all(m.status == "arrived" for m in metrics),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=list(DEFAULT))
    args = ap.parse_args()
    head = (
        "scenario", "node rows", "plans", "max traction F v / P (p95)", "max braking / limit", "worst stop [m]",
        "trip [s]", "energy [kWh]", "max overspeed [m/s]", "re-solve median / p95 [ms]", "median vs off",
    )  # fmt: skip
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for name in args.scenarios:
        rows = {}
        for on in (False, True):
            print(f"{name}, node rows {'on' if on else 'off'} ...", file=sys.stderr, flush=True)
            rows[on] = r = row(name, on)
            ratio = r["median_ms"] / rows[False]["median_ms"]
            print(
                f"| {name} | {'on' if on else 'off'} | {r['plans']} | {r['traction']:.4f} ({r['traction_p95']:.4f}) | "
                f"{r['braking']:.4f} | {r['stop_m']:.3f} | {r['trip_s']:.1f} | {r['energy_kwh']:.2f} | "
                f"{r['overspeed']:+.3f} | {r['median_ms']:.1f} / {r['p95_ms']:.1f} | {ratio:.2f} |"
                + ("" if r["arrived"] else " (not arrived)")
            )


if __name__ == "__main__":
    main()
