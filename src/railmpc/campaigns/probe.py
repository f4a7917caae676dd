"""For ``benchmarks/campaign_overhead.py`` and the campaign tests only: a run function
that does no simulation, so that what is timed or killed is the bookkeeping around the
runs (submission, collection, the dataset, resuming), not the runs."""

from __future__ import annotations

import os
import random
import socket
import time
from typing import Any

from railmpc.campaigns.dataset import BOOL_COLUMNS, INT_COLUMNS, TEXT_COLUMNS
from railmpc.lines import LINE_FIELDS
from railmpc.sweep import METRIC_FIELDS, SweepRun

_FIELDS = tuple(dict.fromkeys([*METRIC_FIELDS, *LINE_FIELDS]))


def no_simulation_run(run: SweepRun, sleep_s: float = 0.0) -> dict[str, Any]:
    """A row of a sweep run's shape, every metric made up from the run's seed (the same
    seed, the same row); ``sleep_s``: wait that long first, as a stand-in for work."""
    t0 = time.perf_counter()
    if sleep_s > 0.0:
        time.sleep(sleep_s)
    rng = random.Random(run.seed)
    row: dict[str, Any] = {"run_id": run.run_id, "seed": run.seed, **run.overrides, "status": "arrived", "error": ""}
    for f in _FIELDS:
        if f in TEXT_COLUMNS:
            row[f] = "probe"
        elif f in INT_COLUMNS:
            row[f] = rng.randrange(100)
        elif f in BOOL_COLUMNS:
            row[f] = False
        else:
            row[f] = rng.gauss(0.0, 0.1)
    row["plan_error"] = ""
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    row["wall_s"] = time.perf_counter() - t0
    return row
