"""``railmpc reproduce thesis``: run every Chapter 8 case, in parallel on the local cores,
and write the folder :mod:`railmpc.report.reproduce` describes.

With ``seeds`` the disturbed cases also run as Monte Carlo campaigns
(:mod:`railmpc.montecarlo`), and their p50/p95 stand beside the thesis's single run.

The folder is built under a temporary name beside ``out_dir`` and renamed when
complete: an interrupted reproduction leaves the previous result (or none), never half
of one.
"""

from __future__ import annotations

import functools
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from railmpc.campaigns.engines import local_rows
from railmpc.montecarlo import run_campaign
from railmpc.outputs import check_output_place, current_umask, record_outputs
from railmpc.report.page import write_report
from railmpc.report.reproduce import (
    KPI_FIELDS,
    REPRODUCE_COMMAND,
    ReproduceError,
    Reproduction,
    case_of,
    thesis_cases,
)
from railmpc.scenario import load_scenario

__all__ = ["ReproduceError", "Reproduction", "reproduce", "thesis_cases"]


def _run_case(name: str, fig_dir: str) -> dict[str, Any]:
    """Run one case in a worker: its KPIs and its two figures (never raises)."""
    t0 = time.perf_counter()
    row: dict[str, Any] = {"name": name}
    try:
        import matplotlib.pyplot as plt

        from railmpc.api import run
        from railmpc.report.figures import response_figure, solve_time_figure

        res = run(load_scenario(name))
        m = res.metrics.to_dict()
        row.update({k: m.get(k) for k in KPI_FIELDS})
        for suffix, make in (("response", response_figure), ("solve-times", solve_time_figure)):
            fig = make(res.log, res.metrics, name)
            path = Path(fig_dir) / f"{name}-{suffix}.png"
            tmp = path.with_name(f".{path.name}.tmp.png")  # whole or absent: renamed when complete
            fig.savefig(tmp, dpi=90)
            plt.close(fig)
            tmp.replace(path)
        row["error"] = ""
    except Exception as exc:  # a case that raises is a row with its error
        row.update({"status": "error", "error": f"{type(exc).__name__}: {exc}".replace("\n", " ")[:300]})
    row["wall_s"] = time.perf_counter() - t0
    return row


def _expected_cost(name: str) -> float:
    """Longest first, so the last case to finish is a short one."""
    return (2.0 if "energy" in name else 1.0) * (0.6 if "equalize" in name or "tp1" in name else 1.0)


def _execute(names: list[str], fig_dir: Path, jobs: int) -> Iterator[dict[str, Any]]:
    order = sorted(names, key=_expected_cost, reverse=True)

    def lost(name: str, why: str) -> dict[str, Any]:
        return {"name": name, "status": "error", "error": why, "wall_s": float("nan")}

    return local_rows(functools.partial(_run_case, fig_dir=str(fig_dir)), order, jobs, lost)


def reproduce(
    out_dir: Path,
    names: list[str],
    jobs: int | None = None,
    seeds: int = 0,
    on_case: Callable[[dict[str, Any]], None] | None = None,
    on_campaign: Callable[[str, int], None] | None = None,
    on_seed: Callable[[dict[str, Any]], None] | None = None,
    force: bool = False,
) -> Reproduction:
    """Run ``names`` (thesis built-ins) on ``jobs`` processes and write the folder.

    An existing ``out_dir`` is replaced whole if it is an earlier reproduction (or with
    ``force``); any other non-empty folder, or a file, is refused before any case runs
    (:func:`railmpc.outputs.check_output_place`).

    ``on_case`` sees each finished case, ``on_campaign(name, seeds)`` each campaign as it
    starts and ``on_seed`` each of its runs.
    """
    t0 = time.perf_counter()
    check_output_place(out_dir, force=force, replaces_folder_of=REPRODUCE_COMMAND)
    cases = [case_of(load_scenario(n)) for n in names]
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(names)))
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-", dir=out_dir.parent))
    work.chmod(0o777 & ~current_umask())  # mkdtemp makes it private; the result is an ordinary folder
    try:
        fig_dir = work / "figures"
        fig_dir.mkdir()
        kpis: dict[str, dict[str, Any]] = {}
        for row in _execute(names, fig_dir, jobs):
            kpis[row["name"]] = row
            if on_case is not None:
                on_case(row)
        rep = Reproduction(cases, kpis, out_dir=out_dir)
        if seeds > 0:
            for c in cases:
                if not c.noisy:
                    continue
                if on_campaign is not None:
                    on_campaign(c.name, seeds)
                camp = run_campaign(load_scenario(c.name), seeds, work / "montecarlo" / c.name, jobs, on_done=on_seed)
                rep.campaigns[c.name] = camp.summary
        rep.wall_s = time.perf_counter() - t0
        write_report(rep, work)
        record_outputs(work, REPRODUCE_COMMAND, [p.name for p in work.iterdir()])
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
            out_dir.rename(old)
            work.rename(out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            work.rename(out_dir)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return rep
