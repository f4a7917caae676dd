"""A Monte Carlo campaign's stop-error tail and its bookkeeping, from its folder: the
figures docs/sweeps.md gives of a real campaign.

    python benchmarks/campaign_tail.py benchmarks/campaigns/short-2km-convex-988c68e
    python benchmarks/campaign_tail.py FOLDER --first 5320 --json

The folder's results are read as committed, every part file with no run counted once
for it (``railmpc.campaigns.dataset.read_table`` keeps a run's first row; here a run in
two parts counts twice), so the first line says whether every seed 0..N-1 is there
exactly once. Then: the share of stops within ±0.3 m with its exact 95 % interval, within
±0.5 and ±1 m; the mean and standard deviation; |stop error| p95, p99, p99.9 and max;
every stop outside ±0.3 m and every run over 0.5 s late, by seed; the seeds with a failed
re-solve; the worst overspeed and time with both applied; and how many runs the
interlock cut, the guard acted in, crept (and crept twice or more, by seed), or held their
final braking in a re-plan. ``--first N``: the runs of seeds 0..N-1 only (the figures of
the campaign when it held N runs).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.dataset as ds

from railmpc.campaigns.dataset import part_files
from railmpc.controllers.creep import STOP_WINDOW_M
from railmpc.montecarlo import share_text, stop_error_tail

COLUMNS = (
    "seed",
    "status",
    "stop_error_m",
    "lateness_s",
    "failed_solves",
    "max_overspeed_mps",
    "both_applied_s",
    "interlock_cuts",
    "guard_interventions",
    "creeps",
    "braking_holds",
)
LATE_S = 0.5  # a run later than this is listed


def read(folder: Path, first: int | None) -> dict[str, np.ndarray]:
    """The campaign's columns, every committed row (a run in two parts twice)."""
    files = part_files(folder)
    table = ds.dataset([str(f) for f in files], format="parquet")
    names = [c for c in COLUMNS if c in table.schema.names]
    got = table.to_table(columns=names)
    cols = {n: got.column(n).to_numpy(zero_copy_only=False) for n in names}
    if first is not None:
        keep = cols["seed"] < first
        cols = {n: v[keep] for n, v in cols.items()}
    return cols


def tail(cols: dict[str, np.ndarray]) -> dict[str, Any]:
    """The figures (see the module's description) of at least one run."""
    seeds = cols["seed"].astype(np.int64)
    n = int(seeds.size)
    unique = np.unique(seeds)
    e = cols["stop_error_m"].astype(float)
    a = np.abs(e)
    outside = [(int(seeds[i]), round(float(e[i]), 3)) for i in np.argsort(-a, kind="stable") if a[i] > STOP_WINDOW_M]
    late = cols["lateness_s"].astype(float)
    late_runs = [(int(seeds[i]), round(float(late[i]), 2)) for i in np.argsort(seeds) if late[i] > LATE_S]

    def column(name: str) -> np.ndarray:
        return cols[name] if name in cols else np.zeros(n)

    def runs_with(name: str) -> int:
        return int(np.count_nonzero(column(name) > 0))

    def seeds_where(mask: np.ndarray) -> list[int]:
        return sorted(int(s) for s in seeds[mask])

    holds = column("braking_holds")
    statuses, counts = np.unique(cols["status"].astype(str), return_counts=True)
    return {
        "rows": n,
        "seeds": int(unique.size),
        "exactly_once_0_to_n": bool(unique.size == n and n > 0 and unique[0] == 0 and unique[-1] == n - 1),
        "statuses": {str(s): int(c) for s, c in zip(statuses, counts, strict=True)},
        **stop_error_tail(e),
        "mean_m": float(np.mean(e)),
        "sd_m": float(np.std(e, ddof=1)) if n > 1 else 0.0,
        "outside_0.3_m": outside,
        "late_over_0.5_s": late_runs,
        "failed_solve_seeds": seeds_where(cols["failed_solves"] > 0),
        "max_overspeed_mps": float(np.max(cols["max_overspeed_mps"])),
        "both_applied_s_max": float(np.max(cols["both_applied_s"])),
        "interlock_cut_runs": runs_with("interlock_cuts"),
        "interlock_cuts": int(np.sum(column("interlock_cuts"))),
        "guard_acted_runs": runs_with("guard_interventions"),
        "crept_runs": runs_with("creeps"),
        "crept_twice_or_more": seeds_where(column("creeps") > 1),
        "held_runs": runs_with("braking_holds"),
        "held_replans": int(np.sum(holds)),
        "held_most": [int(np.max(holds)), int(seeds[int(np.argmax(holds))])],
    }


def report(t: dict[str, Any]) -> str:
    lo, hi = t["within_0.3_m_ci95"]

    def pairs(xs: list[tuple[int, float]], unit: str) -> str:
        return ", ".join(f"{s} {v:+.3f}" if unit == "m" else f"{s} {v:.2f}" for s, v in xs) or "none"

    return "\n".join(
        [
            f"{t['rows']} rows, {t['seeds']} seeds; every seed 0..{t['rows'] - 1} exactly once: "
            f"{'yes' if t['exactly_once_0_to_n'] else 'NO'}; statuses {t['statuses']}",
            f"within ±0.3 m {share_text(t['within_0.3_m'])} (95 % interval {lo:.2%}-{hi:.2%}), "
            f"±0.5 m {share_text(t['within_0.5_m'])}, ±1 m {share_text(t['within_1.0_m'])}",
            f"mean {t['mean_m']:+.3f} m, sd {t['sd_m']:.3f} m; |error| p95 {t['abs_p95']:.3f}, "
            f"p99 {t['abs_p99']:.3f}, p99.9 {t['abs_p999']:.3f}, max {t['abs_max']:.3f} m",
            f"outside ±0.3 m ({len(t['outside_0.3_m'])}): {pairs(t['outside_0.3_m'], 'm')}",
            f"over 0.5 s late ({len(t['late_over_0.5_s'])}): {pairs(t['late_over_0.5_s'], 's')}",
            f"a failed re-solve: {t['failed_solve_seeds'] or 'none'}",
            f"worst overspeed {t['max_overspeed_mps']:+.3f} m/s; both applied at most {t['both_applied_s_max']} s",
            f"interlock cuts in {t['interlock_cut_runs']} runs ({t['interlock_cuts']} in all); "
            f"the guard acted in {t['guard_acted_runs']} runs",
            f"crept {t['crept_runs']} runs, twice or more {len(t['crept_twice_or_more'])}: "
            f"{t['crept_twice_or_more'] or 'none'}",
            f"held the final braking in {t['held_runs']} runs ({t['held_replans']} re-plans; "
            f"most {t['held_most'][0]}, seed {t['held_most'][1]})",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="a railmpc montecarlo folder")
    ap.add_argument("--first", type=int, default=None, help="only the runs of seeds 0..N-1")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)
    if not part_files(args.folder):
        ap.error(f"{args.folder}: no results (no part file in {args.folder / 'results'})")
    cols = read(args.folder, args.first)
    if cols["seed"].size == 0:
        ap.error(f"--first {args.first}: no run of {args.folder} has a seed below it")
    t = tail(cols)
    print(json.dumps(t, indent=1) if args.json else report(t))
    return 0 if t["exactly_once_0_to_n"] else 1


if __name__ == "__main__":
    sys.exit(main())
