"""The convex controller's node-force smoothing (or another of its settings) against how
drivable its closed-loop runs are.

    python3 benchmarks/node_smoothing.py short-2km-convex --seeds 8 --weights 1e-4,1e-2 [--jobs 2]
    python3 benchmarks/node_smoothing.py short-2km-convex --seeds 8 --setting energy_cone_slack --weights 0,1e-3

Runs seeds 0..N-1 of a scenario (with ``--seeds 0`` its own seed only) under each weight of
``ConvexSettings.node_smoothing`` (``--setting``: another number of ``ConvexSettings``), set
on the built formulation, the same seeds for every weight. Prints per weight the mean and
range over the seeds of the traction <-> braking reversals (``Metrics.force_reversals``),
the energy at the pantograph, the stop error, the trip time and the re-plans solved to
reduced accuracy; then, for every weight after the first, the largest change of the stop
error and the energy against the first, seed by seed.
A weight's runs are those the controller would make with it as its default: nothing else
changes. The scenario must use the convex formulation with rate limits (node forces).
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import fields, replace

import numpy as np

from railmpc import load_scenario
from railmpc.api import run_built
from railmpc.formulations.convex import ConvexFormulation, ConvexSettings
from railmpc.metrics import Metrics
from railmpc.montecarlo import seeded
from railmpc.scenario import ScenarioError, build

COLUMNS = ("force_reversals", "energy_kwh", "stop_error_m", "trip_time_s", "inaccurate_solves")


def one(job: tuple[str, int | None, str, float]) -> tuple[float, int | None, Metrics, float]:
    """The run of ``scenario`` at ``seed`` (None: its own) with ``setting`` at ``weight``."""
    scenario, seed, setting, weight = job
    spec = load_scenario(scenario)
    built = build(spec if seed is None else seeded(spec, seed))
    f = built.controller.formulation
    if not isinstance(f, ConvexFormulation) or f.settings.rate_limit_n_per_s is None:
        raise ScenarioError(f"{scenario}: not a convex controller with rate limits, which has no node forces")
    f.settings = replace(f.settings, **{setting: weight})
    t0 = time.process_time()
    m = run_built(built).metrics
    return weight, seed, m, time.process_time() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--seeds", type=int, default=8, help="seeds 0..N-1 (0: the scenario's own seed)")
    ap.add_argument("--weights", default="1e-4,1e-2", help="comma-separated node_smoothing weights")
    ap.add_argument("--setting", default="node_smoothing", help="the ConvexSettings number the weights set")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    numbers = {f.name for f in fields(ConvexSettings) if f.type in ("float", float)}
    if args.setting not in numbers:
        ap.error(f"--setting {args.setting}: not a number of ConvexSettings ({', '.join(sorted(numbers))})")
    weights = [float(w) for w in args.weights.split(",")]
    seeds: list[int | None] = list(range(args.seeds)) if args.seeds > 0 else [None]
    jobs = [(args.scenario, seed, args.setting, w) for w in weights for seed in seeds]
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(one, jobs))
    by = {(w, seed): m for w, seed, m, _ in rows}
    cpu = {w: sum(c for w2, _, _, c in rows if w2 == w) for w in weights}
    print(f"{args.scenario}, {args.setting}: {len(seeds)} seed(s) per value; mean [min, max] over the seeds")
    print("weight   " + "  ".join(f"{c:>28s}" for c in COLUMNS) + "     CPU s")
    for w in weights:
        cells = []
        for c in COLUMNS:
            x = np.array([getattr(by[w, s], c) for s in seeds], dtype=float)
            cells.append(f"{x.mean():9.3f} [{x.min():8.3f}, {x.max():8.3f}]")
        print(f"{w:<8g} " + "  ".join(f"{c:>28s}" for c in cells) + f"  {cpu[w]:8.1f}")
    for w in weights[1:]:
        d_stop = max(abs(by[w, s].stop_error_m - by[weights[0], s].stop_error_m) for s in seeds)
        d_energy = [by[w, s].energy_kwh / by[weights[0], s].energy_kwh - 1.0 for s in seeds]
        print(f"{w:g} against {weights[0]:g}: stop errors moved by at most {d_stop:.3f} m; energy "
              f"{min(d_energy):+.2%} to {max(d_energy):+.2%}")  # fmt: skip
    late = sum(by[k].lateness_s > 0.5 for k in by)
    bad = sum(by[k].failed_solves > 0 or by[k].max_overspeed_mps > 0 or by[k].both_applied_s > 0 for k in by)
    print(f"runs more than 0.5 s late: {late}; with a failed re-solve, over a limit or both applied: {bad}")


if __name__ == "__main__":
    main()
