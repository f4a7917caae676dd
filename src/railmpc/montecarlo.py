"""Monte Carlo campaigns: one scenario over many noise seeds, in parallel, nothing lost.

Each run is the scenario with ``simulation.seed`` set to ``seed0 + i``. Runs go to a
local process pool; each finished run is appended to ``runs.csv`` at once (a crash or a
run that raises is a row with its error, never a lost campaign), and the summary
(``summary.json``) and the histogram of stop errors (``stop_errors.png``) are written
when the campaign ends.
"""

from __future__ import annotations

import csv
import functools
import math
import os
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from railmpc.metrics import SAFETY_COUNTS
from railmpc.outputs import record_outputs, write_atomic
from railmpc.plain import json_text
from railmpc.scenario.loader import scenario_from_dict
from railmpc.scenario.schema import ScenarioSpec

FIELDS = (
    "seed",
    "status",
    "error",
    "wall_s",
    "stop_error_m",
    "final_position_m",
    "trip_time_s",
    "lateness_s",
    "energy_j",
    "energy_kwh",
    "max_overspeed_mps",
    "both_applied_s",
    "solves",
    "failed_solves",
    "budget_exceeded",
    "creeps",
    "creep_failed",
    "first_stop_error_m",
    "solve_time_median_s",
    "solve_time_max_s",
    "mass_estimate_kg",
    "mass_estimate_at_braking_kg",
    "true_mass_kg",
    *SAFETY_COUNTS,
    "max_overrun_s",
)
SUMMARY_METRICS = (
    "stop_error_m",
    "trip_time_s",
    "lateness_s",
    "energy_j",
    "energy_kwh",
    "max_overspeed_mps",
    "failed_solves",
    "creeps",
    "first_stop_error_m",
    "solve_time_median_s",
    "solve_time_max_s",
    "mass_estimate_kg",
    "mass_estimate_at_braking_kg",
    "injected_faults",
    "fallback_events",
    "fallback_s",
    "guard_interventions",
    "guard_s",
    "interlock_cuts",
)


def seeded(spec: ScenarioSpec, seed: int) -> ScenarioSpec:
    """``spec`` with ``simulation.seed = seed``."""
    data = spec.model_dump(mode="json", exclude_none=True)
    data["simulation"]["seed"] = seed
    return scenario_from_dict(data, f"{spec.name} (seed {seed})")


def _one_run(data: dict[str, Any], seed: int) -> dict[str, Any]:
    """Run one seed in a worker process; never raises (an error is a row)."""
    t0 = time.perf_counter()
    row: dict[str, Any] = {"seed": seed}
    try:
        from railmpc.api import run

        spec = scenario_from_dict({**data, "simulation": {**data["simulation"], "seed": seed}}, f"seed {seed}")
        m = run(spec).metrics.to_dict()
        row.update({k: m.get(k) for k in FIELDS if k in m})
        row["error"] = ""
    except Exception as exc:  # a failed run is recorded, not fatal to the campaign
        row.update({"status": "error", "error": f"{type(exc).__name__}: {exc}".replace("\n", " ")[:500]})
        row["traceback"] = traceback.format_exc(limit=3)
    row["wall_s"] = time.perf_counter() - t0
    return row


MONTECARLO_FILES = ("runs.csv", "summary.json", "stop_errors.png", "runs.partial.csv")


@dataclass(frozen=True)
class Campaign:
    """What a campaign produced: the rows (sorted by seed) and its summary."""

    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    out_dir: Path


def run_campaign(
    spec: ScenarioSpec,
    seeds: int,
    out_dir: Path,
    jobs: int | None = None,
    seed0: int = 0,
    on_done: Callable[[dict[str, Any]], None] | None = None,
) -> Campaign:
    """Run ``seeds`` seeds of ``spec`` on ``jobs`` processes (default: the cores)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    record_outputs(out_dir, "montecarlo", MONTECARLO_FILES)  # ours from the first row on
    data = spec.model_dump(mode="json", exclude_none=True)
    jobs = max(1, min(jobs or os.cpu_count() or 1, seeds))
    rows: list[dict[str, Any]] = []
    partial = out_dir / "runs.partial.csv"
    with partial.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS, extrasaction="ignore")
        w.writeheader()
        for row in _execute(data, range(seed0, seed0 + seeds), jobs):
            rows.append(row)
            w.writerow(row)
            fh.flush()  # each finished run is on disk at once
            if on_done is not None:
                on_done(row)
    rows.sort(key=lambda r: r["seed"])
    write_atomic(out_dir / "runs.csv", _csv_text(rows))
    partial.unlink(missing_ok=True)
    summary = summarize(rows, spec)
    write_atomic(out_dir / "summary.json", json_text(summary))
    histogram(rows, spec.name, out_dir / "stop_errors.png")
    return Campaign(rows, summary, out_dir)


def pool_rows(
    work: Callable[[Any], dict[str, Any]], items: Iterable[Any], jobs: int, key: str
) -> Iterator[dict[str, Any]]:
    """``work(item)`` for every item on ``jobs`` processes, each row as soon as it is done
    (in order with one job). A worker process that dies gives a row ``{key: item,
    "status": "error", ...}`` instead of ending the campaign."""
    if jobs == 1:
        for item in items:
            yield work(item)
        return
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        pending: dict[Future[dict[str, Any]], Any] = {pool.submit(work, item): item for item in items}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                item = pending.pop(fut)
                try:
                    yield fut.result()
                except Exception as exc:  # the worker process itself died
                    yield {key: item, "status": "error", "error": f"worker died: {exc}", "wall_s": math.nan}


def _execute(data: dict[str, Any], seeds: range, jobs: int) -> Iterator[dict[str, Any]]:
    return pool_rows(functools.partial(_one_run, data), seeds, jobs, "seed")


def _runs_that_crept(rows: list[dict[str, Any]]) -> int:
    return sum(1 for r in rows if isinstance(r.get("creeps"), int) and r["creeps"] > 0)


def summarize(rows: list[dict[str, Any]], spec: ScenarioSpec) -> dict[str, Any]:
    """Per metric: mean, median, p95, max (over runs that finished); the fraction of stops
    within +-0.3 m and +-0.5 m; counts by status."""
    ok = [r for r in rows if r.get("status") not in ("error", None)]
    statuses = [str(r.get("status")) for r in rows]
    out: dict[str, Any] = {
        "scenario": spec.name,
        "runs": len(rows),
        "by_status": {s: statuses.count(s) for s in sorted(set(statuses))},
        "errors": [{"seed": r["seed"], "error": r["error"]} for r in rows if r.get("status") == "error"],
        "runs_that_crept": _runs_that_crept(ok),
        "runs_left_short": [r["seed"] for r in ok if r.get("creep_failed") is True],
        "metrics": {},
    }
    for name in SUMMARY_METRICS:
        vals = np.array([r[name] for r in ok if isinstance(r.get(name), (int, float)) and r[name] is not None], float)
        vals = vals[np.isfinite(vals)]
        if vals.size == 0:
            continue
        stats = {
            "mean": float(np.mean(vals)),
            "median": float(np.median(vals)),
            "p95": float(np.percentile(vals, 95)),
            "max": float(np.max(vals)),
        }
        if name == "mass_estimate_at_braking_kg":
            truth = np.array([r["true_mass_kg"] for r in ok if isinstance(r.get(name), float)], float)
            if truth.size == vals.size and truth.size:
                stats["within_1pct_of_true"] = float(np.mean(np.abs(vals / truth - 1.0) <= 0.01))
        if name in ("stop_error_m", "first_stop_error_m"):
            a = np.abs(vals)
            stats.update(
                {
                    "abs_p95": float(np.percentile(a, 95)),
                    "abs_max": float(np.max(a)),
                    "within_0.3_m": float(np.mean(a <= 0.3)),
                    "within_0.5_m": float(np.mean(a <= 0.5)),
                    "within_1.0_m": float(np.mean(a <= 1.0)),
                }
            )
        out["metrics"][name] = stats
    return out


def histogram(rows: list[dict[str, Any]], title: str, path: Path) -> None:
    """A histogram of the stop errors, with the +-0.3 m tolerance marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def values(name: str) -> np.ndarray:
        v = np.array([r[name] for r in rows if isinstance(r.get(name), (int, float))], float)
        return v[np.isfinite(v)]

    errs, first = values("stop_error_m"), values("first_stop_error_m")
    crept = _runs_that_crept(rows)
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    if errs.size:
        lo, hi = min(errs.min(), first.min() if crept else 0.0, -0.35), max(errs.max(), 0.35)
        bins = np.linspace(lo, hi, max(10, min(60, errs.size // 2)) + 1).tolist()
        if crept:
            ax.hist(first, bins=bins, color="0.6", alpha=0.6, label="first stop (before creeping)")
        ax.hist(errs, bins=bins, color="C0", alpha=0.8, label="final stop")
        within = float(np.mean(np.abs(errs) <= 0.3))
        note = f", {crept} crept on" if crept else ""
        ax.set_title(f"{title}: stop error over {errs.size} seeds\n({within:.0%} within ±0.3 m{note})", fontsize=10)
        if crept:
            ax.legend(fontsize=8)
    for x in (-0.3, 0.3):
        ax.axvline(x, color="k", ls="--", lw=0.8)
    ax.set_xlabel("stop error [m] (positive: past the stop)")
    ax.set_ylabel("runs")
    ax.grid(True, alpha=0.3)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def _csv_text(rows: list[dict[str, Any]]) -> str:
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=FIELDS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    return buf.getvalue()
