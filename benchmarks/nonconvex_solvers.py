"""Nonconvex re-solve: today's IPOPT against other settings of the solver, side by side.

Runs the closed loop of each scenario once with today's solver and records the request of
every re-solve. Then every variant gets a fresh formulation and solves the same requests
in the same order (each warm-started from its own last plan, as in closed loop), in this
one process, so the ratios compare like with like. The plans are compared by objective:
a faster variant that finds worse plans is no faster.

    python benchmarks/nonconvex_solvers.py [--scenario NAME ...] [--only "VARIANT;..."] [--json]
    python benchmarks/nonconvex_solvers.py --shadow [--scenario NAME ...] [--every K] [--only "SOLVER;..."]

Prints a markdown table per scenario: median, p95, p99 and max wall time of a re-solve,
the median's ratio to today's, IPOPT iterations, failed re-solves and the worst relative
objective difference to today's solver on the requests both solved.

``--shadow`` compares other NLP solvers built from the same NLP (SHADOWS: an SQP
real-time iteration with OSQP; fatrop, and SQP with HPIPM, on the NLP rewritten stage by
stage by stage_form.py): each call of today's solver in the replay is repeated by each of
them from the same start and bounds; it reports their times, the share that converged,
their objective's relative distance and their worst constraint violation at the point
they return.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import sys
import time
from typing import Any

import casadi as ca
import numpy as np

from railmpc import load_scenario
from railmpc.closed_loop import simulate
from railmpc.formulations.base import PlanRequest, SolveResult
from railmpc.formulations.nonconvex import ByBrakingMode, NonconvexFormulation
from railmpc.scenario import build
from stage_form import StageForm, node_of, stage_form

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
    # IPOPT's scaling of the NLP: off, or gradients scaled to at most 1 (default 100)
    "ipopt, no NLP scaling": (("ipopt.nlp_scaling_method", "none"),),
    "ipopt, gradients scaled to 1": (("ipopt.nlp_scaling_max_gradient", 1.0),),
}
# variants that change a setting of the formulation rather than a solver option
SETTINGS: dict[str, dict[str, Any]] = {"ipopt, dual warm start": {"dual_warm_start": True}}
_QUIET = {"print_time": False, "print_header": False, "print_iteration": False, "print_status": False}
_QP_QUIET = {"error_on_fail": False}
# other NLP solvers, built from the same NLP (its CasADi oracle): name -> (plugin, options,
# form). They shadow today's solver (same start, same bounds, each call) instead of closing
# a loop of their own: a solver that returns unconverged iterates (a real-time iteration)
# cannot drive the replay, whose warm start needs converged plans. "stages": the NLP
# rewritten stage by stage (stage_form.py), the options given its structure
_HPIPM = {**_QP_QUIET, "hpipm": {"warm_start": 0, "mode": "speed"}}
SHADOWS: dict[str, tuple[str, Any, str | None]] = {
    "sqpmethod + OSQP, 3 iterations (real-time iteration)": (
        "sqpmethod",
        lambda st: {**_QUIET, "qpsol": "osqp", "max_iter": 3, "error_on_fail": False,
                    "convexify_strategy": "regularize",
                    "qpsol_options": {**_QP_QUIET, "verbose": False, "osqp": {"verbose": False},
                                      "warm_start_primal": True}},
        None,
    ),
    "fatrop, stage-wise": (
        "fatrop",
        lambda st: {"print_time": False, "structure_detection": "manual", **st,
                    "fatrop": {"print_level": 0, "max_iter": 500, "tol": 1e-6, "mu_init": 1e-4}},
        "stages",
    ),
    "sqpmethod + HPIPM, stage-wise, to convergence (at most 50 iterations)": (
        "sqpmethod",
        lambda st: {**_QUIET, "qpsol": "hpipm", "max_iter": 50, "error_on_fail": False,
                    "convexify_strategy": "regularize", "qpsol_options": {**_HPIPM, **st}},
        "stages, no last controls",
    ),
    "sqpmethod + HPIPM, stage-wise, 3 iterations (real-time iteration)": (
        "sqpmethod",
        lambda st: {**_QUIET, "qpsol": "hpipm", "max_iter": 3, "error_on_fail": False,
                    "convexify_strategy": "regularize", "qpsol_options": {**_HPIPM, **st}},
        "stages, no last controls",
    ),
}  # fmt: skip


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


class _Shadow:
    """One other solver of one problem size: its CasADi function, and the stage form its
    problem was rewritten to (None: the NLP as built)."""

    def __init__(self, label: str, sol: Any, oracle: ca.Function) -> None:
        plugin, options, form = SHADOWS[label]
        self.form: StageForm | None = None
        nlp: Any = oracle
        structure: dict[str, Any] = {}
        if form is not None:
            x, p = ca.SX.sym("x", oracle.size1_in(0)), ca.SX.sym("p", oracle.size1_in(1))
            out = oracle(x=x, p=p)
            n_cc = sol.layout["s"].stop - sol.layout["s"].start - sol.n_tau - 1
            self.form = stage_form(x, p, out["f"], out["g"], node_of(sol.layout, n_cc), form == "stages")
            nlp, structure = self.form.nlp, self.form.structure
        self.fn = ca.nlpsol(f"shadow_{plugin}_{sol.n_tau}_{sol.n_pass}", plugin, nlp, options(structure))

    def __call__(self, **kw: Any) -> tuple[float, float, float]:
        """Its objective, worst constraint violation and whether it converged, from today's
        start and bounds."""
        args = {k: kw[k] for k in ("x0", "lbx", "ubx", "lbg", "ubg")}
        if self.form is not None:
            args = self.form.inputs(**args)
        out = self.fn(p=kw["p"], **args)
        lbg, ubg = (np.asarray(args[k], dtype=float).ravel() for k in ("lbg", "ubg"))
        g = np.asarray(out["g"], dtype=float).ravel()
        violation = float(np.max(np.maximum(lbg - g, 0.0) + np.maximum(g - ubg, 0.0), initial=0.0))
        return float(out["f"]), violation, float(self.fn.stats().get("success", False))


class _Shadowed:
    """Today's solver, each call of which the shadows repeat from the same inputs."""

    def __init__(self, today: Any, shadows: dict[str, _Shadow], log: dict[str, list[tuple[float, ...]]]) -> None:
        self.today, self.shadows, self.log = today, shadows, log

    def stats(self) -> Any:
        return self.today.stats()

    def __call__(self, **kw: Any) -> Any:
        t0 = time.perf_counter()
        res = self.today(**kw)
        self.log.setdefault("today", []).append((time.perf_counter() - t0,))
        f_today = float(res["f"])
        for label, shadow in self.shadows.items():
            t1 = time.perf_counter()
            try:
                f, violation, converged = shadow(**kw)
            except RuntimeError:
                self.log.setdefault(label, []).append((time.perf_counter() - t1, math.nan, math.nan, 0.0))
                continue
            diff = abs(f - f_today) / max(abs(f_today), 1e-9)
            self.log.setdefault(label, []).append((time.perf_counter() - t1, diff, violation, converged))
        return res


def shadow(base: NonconvexFormulation, requests: list[PlanRequest], labels: list[str]) -> dict[str, dict[str, float]]:
    """Today's solver over the requests, each of its calls repeated by the other NLP solvers
    ``labels`` from the same start and bounds; their times, the share that converged, and
    how far their objective and constraints end from today's solution."""
    f = dataclasses.replace(base, _solvers={}, _warm=None, mass_ratio=1.0)
    f.prepare_run(requests[0])  # every size built before the timed calls
    log: dict[str, list[tuple[float, ...]]] = {}
    for sol in f._solvers.values():
        oracle = sol.solver.oracle()
        sol.solver = _Shadowed(sol.solver, {lb: _Shadow(lb, sol, oracle) for lb in labels}, log)  # type: ignore[assignment]  # the benchmark's spy
    for r in requests:
        f.solve(r)
    today = np.array([x[0] for x in log["today"]]) * 1e3
    rows = {"ipopt (today)": {"median_ms": float(np.median(today)), "p99_ms": float(np.percentile(today, 99)),
                              "max_ms": float(today.max()), "median_vs_today": 1.0}}  # fmt: skip
    for label in labels:
        a = np.array(log[label], dtype=float)
        t = a[:, 0] * 1e3
        rows[label] = {
            "median_ms": float(np.median(t)),
            "p99_ms": float(np.percentile(t, 99)),
            "max_ms": float(t.max()),
            "median_vs_today": float(np.median(t) / np.median(today)),
            "converged_share": float(a[:, 3].mean()),
            "objective_median_rel": float(np.nanmedian(a[:, 1])),
            "violation_max": float(np.nanmax(a[:, 2])),
        }
    return rows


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
    ap.add_argument("--shadow", action="store_true", help="run the other NLP solvers (SHADOWS) instead")
    args = ap.parse_args()
    if args.shadow:
        return shadow_main(args)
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


def shadow_main(args: argparse.Namespace) -> None:
    """``--shadow``: today's solver against the other NLP solvers, call by call."""
    report: dict[str, dict[str, dict[str, float]]] = {}
    labels = args.only.split(";") if args.only else list(SHADOWS)
    for name in args.scenario or DEFAULT:
        t0 = time.perf_counter()
        base, requests = record(name)
        requests = requests[:: args.every]
        print(f"{name}: {len(requests)} requests recorded in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        report[name] = shadow(base, requests, labels)
    if args.json:
        print(json.dumps(report, indent=1))
        return
    for name, rows in report.items():
        print(f"\n{name} (each solver from today's start, call by call)\n")
        head = ("solver", "median [ms]", "p99", "max", "median vs today", "converged", "objective (median)",
                "worst violation")  # fmt: skip
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for label, r in rows.items():
            rest = (
                "- | - | -"
                if label == "ipopt (today)"
                else f"{r['converged_share']:.0%} | {r['objective_median_rel']:.1e} | {r['violation_max']:.1e}"
            )
            print(
                f"| {label} | {r['median_ms']:.1f} | {r['p99_ms']:.1f} | {r['max_ms']:.0f} | "
                f"{r['median_vs_today']:.2f} | {rest} |"
            )


if __name__ == "__main__":
    main()
