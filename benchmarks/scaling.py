"""How cost grows: re-solve time against the number of nodes, the convex re-solve against a
naive CVXPY model, the nonconvex warm start against a cold start, and sweep throughput on
the local pool against a Dask LocalCluster of the same size. All in this one process (the
sweep runs in worker processes); it prints a markdown table and writes it to
``benchmarks/scaling.md``.

    python benchmarks/scaling.py [--quick]
"""

from __future__ import annotations

import argparse
import math
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from railmpc import load_scenario
from railmpc.formulations.base import PlanRequest
from railmpc.formulations.convex import ConvexFormulation, ConvexSettings
from railmpc.formulations.nonconvex import NonconvexFormulation, NonconvexSettings
from railmpc.formulations.reference_cvxpy import solve_cvxpy
from railmpc.scenario import build
from railmpc.sweep import dask_rows, expand, load_sweep, run_sweep

SIZES = (101, 201, 401, 801, 1601)


def _median_time(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def convex_times(sizes: tuple[int, ...], repeat: int) -> list[float]:
    """Median re-solve of Test Problem 1 from a mid-trip state (the plan already made once)."""
    tp1 = build(load_scenario("thesis-tp1-min-time-2.8"))
    out = []
    for n in sizes:
        nodes = np.linspace(0.0, 10000.0, n)
        f = ConvexFormulation(tp1.model, tp1.track, nodes, tp1.envelope, ConvexSettings(arrival_max_s=1000.0))
        plan = f.solve(PlanRequest(0.0, 0.0, 0.0)).plan
        assert plan is not None
        i = plan.s_m.size // 4
        state = (float(plan.t_s[i]), float(plan.s_m[i]) + 1.0, float(plan.v_mps[i]))
        out.append(_median_time(lambda f=f, state=state: f.solve(PlanRequest(*state)), repeat))
    return out


def nonconvex_times(sizes: tuple[int, ...], repeat: int) -> tuple[list[float], list[float]]:
    """Test Problem 2 (the thesis's NLP) from rest over n - 1 tau intervals: (warm, cold)."""
    tp2 = build(load_scenario("thesis-tp2-min-time-short"))
    form = tp2.controller.formulation
    assert isinstance(form, NonconvexFormulation)
    warm, cold = [], []
    for n in sizes:
        f = NonconvexFormulation(
            form.model, form.track, form.destination_m, form.period_s, form.n_cc, form.free_channel,
            NonconvexSettings(**{**form.settings.__dict__, "budget_s": 60.0}),
        )  # fmt: skip
        f.solve(PlanRequest(0.0, 0.0, 0.0, intervals_ahead=n - 1))  # builds this size, leaves a warm start
        warm.append(_median_time(lambda f=f, n=n: f.solve(PlanRequest(0.0, 0.5, 0.5, intervals_ahead=n - 1)), repeat))

        def cold_solve(f: NonconvexFormulation = f, n: int = n) -> None:
            f.reset_warm_start()
            f.solve(PlanRequest(0.0, 0.5, 0.5, intervals_ahead=n - 1))

        cold.append(_median_time(cold_solve, repeat))
    return warm, cold


def cvxpy_ratio(repeat: int) -> tuple[float, float]:
    """(direct re-solve, CVXPY model rebuilt and solved) at N = 401 from rest [s]."""
    tp1 = build(load_scenario("thesis-tp1-min-time-2.8"))
    settings = ConvexSettings(arrival_max_s=1000.0)
    f = ConvexFormulation(tp1.model, tp1.track, tp1.nodes_m, tp1.envelope, settings)
    f.solve(PlanRequest(0.0, 0.0, 0.0))
    f.reset_stop_time_factor()
    direct = _median_time(lambda: (f.reset_stop_time_factor(), f.solve(PlanRequest(0.0, 0.0, 0.0))), repeat)
    naive = _median_time(
        lambda: solve_cvxpy(tp1.model, tp1.track, tp1.nodes_m, tp1.envelope, settings, 0.0, 0.0, 0.0), repeat
    )
    return direct, naive


def _eta_recorder(total: int) -> tuple[Any, dict[str, float]]:
    """An ``on_done`` that drives a rich progress bar (as ``railmpc sweep`` does, into a
    string) and records its time remaining when the first tenth of the runs is done."""
    import io

    from rich.console import Console
    from rich.progress import Progress

    bar = Progress(console=Console(file=io.StringIO(), force_terminal=True))
    task = bar.add_task("sweep", total=total)
    bar.start()
    rec: dict[str, float] = {"t0": time.perf_counter()}
    count = {"n": 0}

    def done(row: dict[str, Any]) -> None:
        count["n"] += 1
        bar.update(task, advance=1)
        if count["n"] == max(total // 10, 1):
            rec["at"] = time.perf_counter()
            rec["eta"] = float(bar.tasks[0].time_remaining or math.nan)
        if count["n"] == total:
            rec["end"] = time.perf_counter()
            bar.stop()

    return done, rec


def throughput(runs_n: int, workers: int) -> tuple[float, float, float]:
    """Runs per minute of a short convex sweep on the process pool and on a LocalCluster,
    and the progress bar's time remaining after the first tenth over the true rest."""
    with tempfile.TemporaryDirectory() as tmp:
        base = load_scenario("thesis-tp1-min-time-2.8").model_dump(mode="json", exclude_none=True)
        base["track"]["length_m"] = base["schedule"]["destination_m"] = 2000.0
        base["controller"]["nodes"] = 81
        import tomli_w

        (Path(tmp) / "short.toml").write_text(tomli_w.dumps(base))
        sweep_path = Path(tmp) / "sweep.toml"
        sweep_path.write_text(f'base = "short.toml"\nseeds = {runs_n}\n')
        sweep, data = load_sweep(sweep_path)
        runs = expand(sweep, data, "benchmark")
        t0 = time.perf_counter()
        on_done, rec = _eta_recorder(len(runs))
        run_sweep(runs, Path(tmp) / "pool", jobs=workers, on_done=on_done)
        pool = len(runs) / (time.perf_counter() - t0) * 60.0
        eta_ratio = rec["eta"] / (rec["end"] - rec["at"])
        t0 = time.perf_counter()
        run_sweep(runs, Path(tmp) / "dask", rows_of=dask_rows(f"local:{workers}"))
        dask = len(runs) / (time.perf_counter() - t0) * 60.0
    return pool, dask, eta_ratio


def _exponent(sizes: tuple[int, ...], times: list[float]) -> float:
    return float(np.polyfit(np.log(sizes), np.log(times), 1)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and sizes up to 801")
    args = ap.parse_args()
    sizes = SIZES[:-1] if args.quick else SIZES
    repeat = 3 if args.quick else 5
    conv = convex_times(sizes, repeat)
    warm, cold = nonconvex_times(sizes, 1 if args.quick else 3)
    direct, naive = cvxpy_ratio(repeat)
    n_runs = 16 if args.quick else 100
    pool, dask, eta = throughput(n_runs, 2)
    lines = [
        "| N nodes | convex re-solve [ms] | nonconvex warm [ms] | nonconvex cold [ms] | cold / warm |",
        "|---|---|---|---|---|",
    ]
    for n, c, w, k in zip(sizes, conv, warm, cold, strict=True):
        lines.append(f"| {n} | {c * 1e3:.1f} | {w * 1e3:.0f} | {k * 1e3:.0f} | {k / w:.1f}x |")
    lines += [
        "",
        f"Growth exponent (least squares of log time on log N): convex {_exponent(sizes, conv):.2f}, "
        f"nonconvex warm {_exponent(sizes, warm):.2f}, cold {_exponent(sizes, cold):.2f} (target <= 1.2).",
        "",
        f"Convex at N = 401 from rest: {direct * 1e3:.1f} ms; the same problem as a CVXPY model built and "
        f"solved each time: {naive * 1e3:.0f} ms ({naive / direct:.1f}x).",
        "",
        f"Sweep throughput, 2 km Test Problem 1 runs on 2 workers: process pool {pool:.0f} runs/min, "
        f"Dask LocalCluster {dask:.0f} runs/min (Dask's overhead {100 * (pool / dask - 1):+.0f} %, target <= 10 %).",
        "",
        f"The progress bar's time remaining after the first tenth of the {n_runs} pool runs was "
        f"{100 * (eta - 1):+.0f} % off the true rest (target within 20 %).",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    (Path(__file__).parent / "scaling.md").write_text(
        f"# benchmarks/scaling.py ({'quick' if args.quick else 'full'}, {time.strftime('%Y-%m-%d')})\n\n{text}"
    )


if __name__ == "__main__":
    main()
