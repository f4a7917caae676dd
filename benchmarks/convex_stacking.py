"""Stacking a convex re-plan's rows into Clarabel's constraint matrix: the generic
``scipy.sparse.vstack(rows, format="csc")`` (through COO) against
:func:`railmpc.formulations.convex.clarabel_solve.stack` (CSR blocks joined, then one
conversion), on the rows of every re-solve of closed-loop runs.

    python benchmarks/convex_stacking.py [--scenarios short-2km-convex,...] [--seed 3] [--json]

The rows are captured during the run and both stackings are timed afterwards in the same
process, each re-solve's rows in turn; every matrix is checked to be the same, entry for
entry (shape, index arrays, values to the bit). ``ratio`` is the generic time over
``stack``'s; ``run_s`` is the run's own time, for scale.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np
import scipy.sparse as sp

import railmpc.formulations.convex.clarabel_solve as cs
import railmpc.formulations.convex.formulation as formulation
from railmpc import load_scenario, run
from railmpc.montecarlo import seeded


def same(a: sp.csc_matrix, b: sp.csc_matrix) -> bool:
    """The same CSC matrix to the bit: shape, index arrays and their types, values."""
    return (
        a.shape == b.shape
        and a.indptr.dtype == b.indptr.dtype
        and a.indices.dtype == b.indices.dtype
        and np.array_equal(a.indptr, b.indptr)
        and np.array_equal(a.indices, b.indices)
        and a.data.tobytes() == b.data.tobytes()
    )


def measure(name: str, seed: int) -> dict[str, Any]:
    spec = seeded(load_scenario(name), seed)
    captured: list[list[sp.csr_matrix]] = []
    solve = formulation.clarabel_solve

    def capturing(P: Any, q: Any, stacked: Any, *args: Any, **kw: Any) -> Any:
        captured.append(list(stacked[0]))
        return solve(P, q, stacked, *args, **kw)

    formulation.clarabel_solve = capturing  # the name the formulation calls
    try:
        t0 = time.perf_counter()
        run(spec)
        run_s = time.perf_counter() - t0
    finally:
        formulation.clarabel_solve = solve
    generic_s = stack_s = 0.0
    identical = 0
    for rows in captured:
        t0 = time.perf_counter()
        a = sp.vstack(rows, format="csc")
        t1 = time.perf_counter()
        b = cs.stack(rows)
        t2 = time.perf_counter()
        generic_s += t1 - t0
        stack_s += t2 - t1
        identical += same(a, b)
    return {
        "scenario": name,
        "seed": seed,
        "solves": len(captured),
        "identical": identical,
        "generic_s": round(generic_s, 4),
        "stack_s": round(stack_s, 4),
        "ratio": round(generic_s / stack_s, 2) if stack_s > 0 else None,
        "run_s": round(run_s, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="short-2km-convex,thesis-tp2-min-time-short-convex")
    ap.add_argument("--seed", type=int, default=3, help="the noise seed (of scenarios with noise)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for name in args.scenarios.split(","):
        rows.append(measure(name, args.seed))
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    for r in rows:
        print(
            f"{r['scenario']:38s} {r['solves']:5d} solves, {r['identical']} identical; generic {r['generic_s']:.3f} s,"
            f" stack {r['stack_s']:.3f} s, ratio {r['ratio']}; the run {r['run_s']:.1f} s"
        )


if __name__ == "__main__":
    main()
