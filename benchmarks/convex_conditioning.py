"""How well Clarabel solves a closed-loop run's convex re-plans: every Clarabel problem of
the run captured as it was posed, then solved again in the same process under each of a
few settings, side by side.

    python benchmarks/convex_conditioning.py [--scenarios short-2km-convex,...] [--seed 3] [--json]

Per scenario and settings: how the solves ended (Clarabel's statuses), their iterations
(mean, median, max; Clarabel stops at 200), Clarabel's CPU time, the worst violation of
the constraints by a solution (the residual of Ax + s = b, s in the cones, in the rows'
own units), and how far the objective is from the run's own solve (``max_rel_obj``,
relative). ``fast`` is what the controller used, its settings as it gave them but for
its time limit; ``equilibrate`` adds Clarabel's equilibration, ``defaults`` is Clarabel's
defaults at the controller's tolerances (the controller's retry), ``tol_1e-6`` the fast
settings at looser tolerances.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from typing import Any

import clarabel
import numpy as np

import railmpc.formulations.convex.clarabel_solve as cs
from railmpc import load_scenario, run
from railmpc.montecarlo import seeded

VARIANTS: dict[str, dict[str, Any]] = {
    "fast": {},
    "equilibrate": {"equilibrate_enable": True},
    "defaults": {"equilibrate_enable": True, "iterative_refinement_enable": True},
    "tol_1e-6": {"tol_gap_abs": 1e-6, "tol_gap_rel": 1e-6, "tol_feas": 1e-6},
}


class _Problem:
    """One Clarabel problem as the controller posed it, and how its own solve ended."""

    def __init__(self, P: Any, q: Any, A: Any, b: Any, cones: list[Any], settings: Any) -> None:
        self.data = (P.copy(), np.array(q), A.copy(), np.array(b))
        self.cones = [(type(c).__name__, int(c.dim)) for c in cones]
        # the settings as the controller gave them, but the re-solve's time limit (the
        # replays run to their end)
        self.settings = {
            k: getattr(settings, k)
            for k in dir(settings)
            if not k.startswith("_") and k != "time_limit" and not callable(getattr(settings, k))
        }
        self.fast = not settings.equilibrate_enable  # the retry runs at Clarabel's defaults

    def solve(self, **kw: Any) -> tuple[str, int, float, float, np.ndarray]:
        """(status, iterations, Clarabel's CPU time [s], objective, solution) at the
        controller's settings changed by ``kw``."""
        P, q, A, b = self.data
        st = clarabel.DefaultSettings()
        for k, v in {**self.settings, **kw}.items():
            setattr(st, k, v)
        cones = [getattr(clarabel, name)(dim) for name, dim in self.cones]
        t0 = time.process_time()
        sol = clarabel.DefaultSolver(P, q, A, b, cones, st).solve()
        cpu = time.process_time() - t0
        x = np.asarray(sol.x)
        return str(sol.status), int(sol.iterations), cpu, float(0.5 * x @ (P @ x) + q @ x), x

    def violation(self, x: np.ndarray) -> float:
        """The largest amount by which ``x`` leaves the cones: s = b - A x."""
        _, _, A, b = self.data
        s, at, worst = b - A @ x, 0, 0.0
        for name, dim in self.cones:
            seg = s[at : at + dim]
            at += dim
            if not dim:
                continue
            if name == "ZeroConeT":
                worst = max(worst, float(np.max(np.abs(seg))))
            elif name == "NonnegativeConeT":
                worst = max(worst, float(-seg.min()))
            else:
                worst = max(worst, float(np.linalg.norm(seg[1:]) - seg[0]))
        return worst


def capture(name: str, seed: int) -> tuple[list[_Problem], float]:
    """Every Clarabel problem of the run of ``name`` with ``seed``, and the run's time."""
    problems: list[_Problem] = []
    solver = cs.clarabel.DefaultSolver

    class Capturing:
        def __init__(self, P: Any, q: Any, A: Any, b: Any, cones: list[Any], settings: Any) -> None:
            self.problem = _Problem(P, q, A, b, cones, settings)
            self.solver = solver(P, q, A, b, cones, settings)

        def solve(self) -> Any:
            sol = self.solver.solve()
            problems.append(self.problem)
            return sol

    cs.clarabel.DefaultSolver = Capturing
    try:
        t0 = time.perf_counter()
        run(seeded(load_scenario(name), seed))
        run_s = time.perf_counter() - t0
    finally:
        cs.clarabel.DefaultSolver = solver
    return problems, run_s


def measure(name: str, seed: int) -> dict[str, Any]:
    captured, run_s = capture(name, seed)
    problems = [p for p in captured if p.fast]
    own = [p.solve() for p in problems]  # the fast settings again: the run's own solves
    out: dict[str, Any] = {"scenario": name, "seed": seed, "solves": len(problems), "run_s": round(run_s, 2)}
    for label, kw in VARIANTS.items():
        ends = own if not kw else [p.solve(**kw) for p in problems]
        iters = np.array([e[1] for e in ends]) if ends else np.zeros(1, dtype=int)
        feasible = [(p, e, o) for p, e, o in zip(problems, ends, own, strict=True) if "Infeasible" not in e[0]]
        out[label] = {
            "statuses": dict(Counter(e[0] for e in ends)),
            "iterations_mean": round(float(iters.mean()), 1),
            "iterations_median": float(np.median(iters)),
            "iterations_max": int(iters.max()),
            "cpu_s": round(sum(e[2] for e in ends), 3),
            "max_violation": max((p.violation(e[4]) for p, e, _ in feasible), default=0.0),
            "max_rel_obj": max((abs(e[3] - o[3]) / max(abs(o[3]), 1e-12) for _, e, o in feasible), default=0.0),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="short-2km-convex,thesis-tp1-min-time-2.8")
    ap.add_argument("--seed", type=int, default=3, help="the noise seed (of scenarios with noise)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = [measure(name, args.seed) for name in args.scenarios.split(",")]
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    for r in rows:
        print(f"{r['scenario']} (seed {r['seed']}): {r['solves']} Clarabel solves at the fast settings")
        for label in VARIANTS:
            v = r[label]
            print(
                f"  {label:12s} iterations mean {v['iterations_mean']:5.1f} median {v['iterations_median']:4.0f} "
                f"max {v['iterations_max']:4d}; {v['cpu_s']:6.2f} s; worst violation {v['max_violation']:.1e}; "
                f"objective off by up to {v['max_rel_obj']:.1e}; {v['statuses']}"
            )


if __name__ == "__main__":
    main()
