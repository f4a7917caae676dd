"""The Python API: everything the CLI does, as function calls.

>>> from railmpc import load_scenario, run, write_outputs
>>> result = run(load_scenario("thesis-tp1-min-time-2.8"))   # doctest: +SKIP
>>> result.metrics.stop_error_m                               # doctest: +SKIP
>>> write_outputs(result, "out/")                             # doctest: +SKIP
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable
from pathlib import Path

import numpy as np

from railmpc.closed_loop import simulate
from railmpc.metrics import compute_metrics
from railmpc.outputs import current_umask, staged, write_atomic
from railmpc.plain import json_text
from railmpc.plant import Measurement
from railmpc.records import TripLog
from railmpc.results import RunResult
from railmpc.scenario import Built, ScenarioError, ScenarioSpec, build, scenario_to_toml

__all__ = [
    "RUN_FILES",
    "RunResult",
    "current_umask",
    "run",
    "run_built",
    "staged",
    "trajectory_csv",
    "write_atomic",
    "write_outputs",
]


def run(spec: ScenarioSpec, on_period: Callable[[Measurement], None] | None = None) -> RunResult:
    """Run one closed-loop trip of ``spec``; ``on_period`` sees every measurement. A journey
    of several sections runs with :func:`railmpc.journey.run_journey`."""
    if spec.schedule.is_journey:
        raise ScenarioError(
            f"{spec.name}: the schedule is a journey of several sections; run it with railmpc run "
            "(railmpc.journey.run_journey), not as one trip"
        )
    return run_built(build(spec), on_period)


def run_built(built: Built, on_period: Callable[[Measurement], None] | None = None) -> RunResult:
    """Run the trip ``built`` was built for (:func:`railmpc.scenario.build`), with whatever
    its parts were changed to since, and compute its metrics as :func:`run` does."""
    log = simulate(built.plant, built.controller, built.timeout_s, on_period, built.guard)
    sch = built.spec.schedule
    window = (sch.arrival_min_s, sch.arrival_max_s)
    metrics = compute_metrics(log, sch.destination_m, window, built.true_train.mass_kg)
    return RunResult(built.spec, log, metrics)


TRAJECTORY_COLUMNS = (
    "t_s",
    "s_m",
    "v_mps",
    "a_mps2",
    "traction_cmd_n",
    "braking_cmd_n",
    "traction_applied_n",
    "braking_applied_n",
    "speed_limit_mps",
)


def trajectory_csv(log: TripLog) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    names = list(TRAJECTORY_COLUMNS)
    cols = np.column_stack([getattr(log, c) for c in TRAJECTORY_COLUMNS])
    if log.estimate is not None and len(log.estimate) == cols.shape[0]:
        names += ["s_estimate_m", "v_estimate_mps", "mass_estimate_kg"]
        cols = np.column_stack((cols, log.estimate))
    w.writerow(names)
    for row in cols:
        w.writerow([f"{x:.6g}" for x in row])
    return buf.getvalue()


# every file write_outputs may put in its folder (the CLI checks them before the run)
RUN_FILES = ("metrics.json", "trajectory.csv", "scenario.toml", "response.png", "solve_times.png", "estimation.png")


def write_outputs(result: RunResult, out_dir: str | Path, figures: bool = True) -> list[Path]:
    """Write metrics.json, trajectory.csv, scenario.toml and the figures into ``out_dir``
    (:func:`staged`: all or none of them)."""
    out = Path(out_dir)
    with staged(out) as (work, names):
        names += [work / "metrics.json", work / "trajectory.csv", work / "scenario.toml"]
        write_atomic(names[0], json_text(result.metrics.to_dict()))
        write_atomic(names[1], trajectory_csv(result.log))
        write_atomic(names[2], scenario_to_toml(result.spec))
        if figures:
            from railmpc.report.figures import save_figures

            names += save_figures(result.log, result.metrics, result.spec.name, work)
    return [out / p.name for p in names]
