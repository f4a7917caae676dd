"""Monte Carlo campaigns: one scenario over many noise seeds, in parallel, nothing lost.

Each run is the scenario with ``simulation.seed`` set to ``seed0 + i``. Runs go to a
local process pool in chunks (:mod:`railmpc.campaigns.engines`); finished runs are
committed in parts to the results dataset ``results/`` (:mod:`railmpc.campaigns.dataset`;
a crash or a run that raises is a row with its error, never a lost campaign), and the
campaign run again into the same folder makes only the seeds not yet there. When it
ends, ``runs.csv`` (every seed asked for, by seed), the summary (``summary.json``) and the
histogram and tail of the stop errors (``stop_errors.png``) are written from the dataset's columns.
"""

from __future__ import annotations

import functools
import math
import os
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from railmpc.campaigns.columns import Columns
from railmpc.campaigns.dataset import (
    RESULTS_DIR,
    code_history,
    identity_of,
    read_table,
    record,
    resume,
    schema_of,
)
from railmpc.campaigns.engines import dask_rows, local_rows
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
    "force_reversals",
    "solves",
    "failed_solves",
    "inaccurate_solves",
    "budget_exceeded",
    "braking_holds",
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
    "force_reversals",
    "failed_solves",
    "inaccurate_solves",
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


MONTECARLO_FILES = (RESULTS_DIR, "runs.csv", "summary.json", "stop_errors.png")


@dataclass(frozen=True)
class Campaign:
    """What a campaign produced: its summary, and its rows in the dataset of ``out_dir``
    (:meth:`table`, by seed; :attr:`rows` as dicts, for a few)."""

    summary: dict[str, Any]
    out_dir: Path
    seeds: range = field(repr=False)
    ran: int = 0  # runs made by this call (the rest were in the dataset already)

    def table(self, columns: list[str] | None = None) -> Any:
        import pyarrow.compute as pc

        table = read_table(
            self.out_dir, columns if columns is None or "seed" in columns else [*columns, "seed"], "seed"
        )
        if table is None:
            return None
        seed = table.column("seed")
        table = table.filter(pc.and_(pc.greater_equal(seed, self.seeds.start), pc.less(seed, self.seeds.stop)))
        return table.take(pc.sort_indices(table.column("seed")))

    @property
    def rows(self) -> list[dict[str, Any]]:
        table = self.table()
        return [] if table is None else table.to_pylist()


def campaign_identity(spec: ScenarioSpec) -> str:
    """What the runs of a campaign share: the scenario but its seed."""
    data = spec.model_dump(mode="json", exclude_none=True)
    data.get("simulation", {}).pop("seed", None)
    return identity_of(data)


def run_campaign(
    spec: ScenarioSpec,
    seeds: int,
    out_dir: Path,
    jobs: int | None = None,
    seed0: int = 0,
    on_done: Callable[[dict[str, Any]], None] | None = None,
    on_start: Callable[[int], None] | None = None,
    replace: bool = False,
    scheduler: str | None = None,
) -> Campaign:
    """Run the seeds ``seed0 .. seed0 + seeds - 1`` of ``spec`` not yet in ``out_dir``'s
    dataset on ``jobs`` processes (default: the cores); ``on_start`` is told how many were
    there already; with ``scheduler`` (a Dask scheduler address, or ``local:N``) on a Dask
    cluster instead. A dataset of another scenario is refused
    (:class:`~railmpc.campaigns.dataset.CampaignMismatch`), or replaced with ``replace``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    record_outputs(out_dir, "montecarlo", MONTECARLO_FILES)  # ours from the first part on
    done = resume(out_dir, "montecarlo", campaign_identity(spec), replace, "seed")
    data = spec.model_dump(mode="json", exclude_none=True)
    wanted = range(seed0, seed0 + seeds)
    todo = [s for s in wanted if s not in done]
    if on_start is not None:
        on_start(seeds - len(todo))
    jobs = max(1, min(jobs or os.cpu_count() or 1, max(len(todo), 1)))
    rows = _execute(data, todo, jobs) if scheduler is None else _on_dask(scheduler, data, todo)
    record(out_dir, schema_of(FIELDS), rows, on_done, runs_before=len(done))
    table = Campaign({}, out_dir, wanted).table()
    write_runs_csv(table, out_dir / "runs.csv")
    cols = Columns.of(table)
    summary = {**summarize(cols, spec), "code": code_history(out_dir)}
    write_atomic(out_dir / "summary.json", json_text(summary))
    histogram(cols, spec.name, out_dir / "stop_errors.png", summary["metrics"].get("stop_error_m", {}))
    return Campaign(summary, out_dir, wanted, len(todo))


def _lost(seed: int, why: str) -> dict[str, Any]:
    return {"seed": seed, "status": "error", "error": why, "wall_s": math.nan}


def _execute(data: dict[str, Any], seeds: list[int], jobs: int) -> Iterator[dict[str, Any]]:
    return local_rows(functools.partial(_one_run, data), seeds, jobs, _lost)


def _on_dask(scheduler: str, data: dict[str, Any], seeds: list[int]) -> Iterator[dict[str, Any]]:
    if not seeds:
        return iter(())
    return dask_rows(scheduler, functools.partial(_one_run, data), seeds, _lost)


def _runs_that_crept(cols: Columns) -> int:
    return int(np.count_nonzero(cols.num("creeps") > 0))


def summarize(cols: Columns, spec: ScenarioSpec) -> dict[str, Any]:
    """Per metric: mean, median, p95, max (over runs that finished); the fraction of stops
    within +-0.3 m and +-0.5 m; counts by status; the worst stops (:func:`worst_stops`)."""
    status = cols.text("status")
    ok = cols.where(status != "error")
    kinds, counts = np.unique(status.astype(str), return_counts=True)
    errors = cols.where(status == "error")
    out: dict[str, Any] = {
        "scenario": spec.name,
        "runs": len(cols),
        "by_status": {str(k): int(c) for k, c in zip(kinds, counts, strict=True)},
        "errors": [
            {"seed": int(s), "error": str(e)} for s, e in zip(errors.num("seed"), errors.text("error"), strict=True)
        ],
        "runs_that_crept": _runs_that_crept(ok),
        "runs_left_short": [int(s) for s in ok.num("seed")[ok.num("creep_failed") == 1.0]],
        "worst_stops": worst_stops(ok),
        "metrics": {},
    }
    for name in SUMMARY_METRICS:
        vals = ok.num(name)
        finite = np.isfinite(vals)
        vals = vals[finite]
        if vals.size == 0:
            continue
        stats: dict[str, Any] = {
            "mean": float(np.mean(vals)),
            "median": float(np.median(vals)),
            "p95": float(np.percentile(vals, 95)),
            "max": float(np.max(vals)),
        }
        if name == "mass_estimate_at_braking_kg":
            truth = ok.num("true_mass_kg")[finite]
            if np.all(np.isfinite(truth)):
                stats["within_1pct_of_true"] = float(np.mean(np.abs(vals / truth - 1.0) <= 0.01))
        if name in ("stop_error_m", "first_stop_error_m"):
            stats.update(stop_error_tail(vals))
        out["metrics"][name] = stats
    return out


def stop_error_tail(errors_m: np.ndarray) -> dict[str, Any]:
    """The tail of finite stop errors [m]: |error| p95, p99, p99.9 and max, and the shares
    within +-0.3 m (with its exact 95 % interval, :func:`share_interval`), +-0.5 and +-1 m."""
    a = np.abs(errors_m)
    return {
        "abs_p95": float(np.percentile(a, 95)),
        "abs_p99": float(np.percentile(a, 99)),
        "abs_p999": float(np.percentile(a, 99.9)),
        "abs_max": float(np.max(a)),
        "within_0.3_m": float(np.mean(a <= 0.3)),
        "within_0.3_m_ci95": share_interval(int(np.count_nonzero(a <= 0.3)), int(a.size)),
        "within_0.5_m": float(np.mean(a <= 0.5)),
        "within_1.0_m": float(np.mean(a <= 1.0)),
    }


WORST_STOPS = 10  # the runs summary.json names by their stop error, the worst first


def worst_stops(cols: Columns, count: int = WORST_STOPS) -> list[dict[str, float | int]]:
    """The ``count`` runs furthest from the stop, the worst first (ties by seed): their seed
    and stop error, to be run again with ``railmpc run SCENARIO --seed N``."""
    seeds, errs = cols.num("seed"), cols.num("stop_error_m")
    keep = np.isfinite(errs)
    seeds, errs = seeds[keep], errs[keep]
    order = np.lexsort((seeds, -np.abs(errs)))[:count]
    return [{"seed": int(seeds[i]), "stop_error_m": float(errs[i])} for i in order]


def share_text(share: float) -> str:
    """A share as a percentage to two decimals, rounded down: 99.996 % of the stops reads
    99.99 %, and only all of them read 100.00 %."""
    return f"{math.floor(share * 1e4 + 1e-9) / 100:.2f}%"


def share_interval(k: int, n: int, level: float = 0.95) -> list[float]:
    """The exact (Clopper-Pearson) ``level`` confidence interval of a share of ``k`` in
    ``n`` (``scipy.stats.binomtest``)."""
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=level, method="exact")
    return [float(ci.low), float(ci.high)]


def exceedance(abs_errors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tail of the stop errors: the sorted ``abs_errors`` and, at each, the share of the
    runs whose error is at least that large (1 at the smallest; ``1 / n`` at the largest,
    unless runs share it)."""
    a = np.sort(np.asarray(abs_errors, dtype=float))
    n = a.size
    # ties: the share at a value counts every run at it, so the first of equal values decides
    first_of = np.searchsorted(a, a, side="left")
    return a, (n - first_of) / n if n else np.zeros(0)


def histogram(cols: Columns, title: str, path: Path, stats: dict[str, Any]) -> None:
    """The stop errors: their histogram with the +-0.3 m tolerance marked, and beside it
    their tail (:func:`exceedance`, on a log scale down to one run in all of them), where a
    share such as 99.9 % within the tolerance is read; the title gives the share and its
    interval from ``stats``, the summary's stop-error entry (:func:`summarize`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def values(name: str) -> np.ndarray:
        v = cols.num(name)
        return v[np.isfinite(v)]

    errs, first = values("stop_error_m"), values("first_stop_error_m")
    crept = _runs_that_crept(cols)
    fig, (ax, tail) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True, width_ratios=(3, 2))
    if errs.size:
        lo, hi = min(errs.min(), first.min() if crept else 0.0, -0.35), max(errs.max(), 0.35)
        bins = np.linspace(lo, hi, max(10, min(60, errs.size // 2)) + 1).tolist()
        if crept:
            ax.hist(first, bins=bins, color="0.6", alpha=0.6, label="first stop (before creeping)")
        ax.hist(errs, bins=bins, color="C0", alpha=0.8, label="final stop")
        low, high = stats["within_0.3_m_ci95"]
        note = f"{share_text(stats['within_0.3_m'])} within ±0.3 m, 95 % CI {low:.2%}-{high:.2%}"
        fig.suptitle(f"{title}: stop error over {errs.size} seeds ({note})", fontsize=10)
        if crept:
            ax.legend(fontsize=8)
            x, share = exceedance(np.abs(first))
            tail.step(x, share, where="post", color="0.6", label="first stop (before creeping)")
        x, share = exceedance(np.abs(errs))
        tail.step(x, share, where="post", color="C0", label="final stop")
        tail.set_yscale("log")
        tail.set_ylim(0.5 / errs.size, 1.5)
        if crept:
            tail.legend(fontsize=8)
    for x0 in (-0.3, 0.3):
        ax.axvline(x0, color="k", ls="--", lw=0.8)
    tail.axvline(0.3, color="k", ls="--", lw=0.8)
    ax.set_xlabel("stop error [m] (positive: past the stop)")
    ax.set_ylabel("runs")
    ax.grid(True, alpha=0.3)
    tail.set_xlabel("|stop error| [m]")
    tail.set_ylabel("share of runs at least this far off")
    tail.grid(True, which="both", alpha=0.3)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def write_runs_csv(table: Any, path: Path) -> None:
    """``runs.csv``: the table's :data:`FIELDS` (every one, empty where missing), a row per
    run, written a batch of rows at a time under a temporary name renamed when complete."""
    import csv

    import pyarrow as pa

    schema = schema_of(FIELDS)
    if table is None:
        table = schema.empty_table()
    cols = [
        table.column(f) if f in table.column_names else pa.nulls(table.num_rows, schema.field(f).type) for f in FIELDS
    ]
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(FIELDS)
        for batch in pa.table(cols, names=list(FIELDS)).to_batches(max_chunksize=20000):
            w.writerows(zip(*(c.to_pylist() for c in batch.columns), strict=True))
    tmp.replace(path)
