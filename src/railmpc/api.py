"""The Python API: everything the CLI does, as function calls.

>>> from railmpc import load_scenario, run, write_outputs
>>> result = run(load_scenario("thesis-tp1-min-time-2.8"))   # doctest: +SKIP
>>> result.metrics.stop_error_m                               # doctest: +SKIP
>>> write_outputs(result, "out/")                             # doctest: +SKIP
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from railmpc.closed_loop import TripLog, simulate
from railmpc.metrics import Metrics, compute_metrics
from railmpc.plant import Measurement
from railmpc.scenario import ScenarioError, ScenarioSpec, build, scenario_to_toml


@dataclass(frozen=True)
class RunResult:
    spec: ScenarioSpec
    log: TripLog
    metrics: Metrics


def run(spec: ScenarioSpec, on_period: Callable[[Measurement], None] | None = None) -> RunResult:
    """Run one closed-loop trip of ``spec``; ``on_period`` sees every measurement. A journey
    of several sections runs with :func:`railmpc.journey.run_journey`."""
    if spec.schedule.is_journey:
        raise ScenarioError(
            f"{spec.name}: the schedule is a journey of several sections; run it with railmpc run "
            "(railmpc.journey.run_journey), not as one trip"
        )
    built = build(spec)
    log = simulate(built.plant, built.controller, built.timeout_s, on_period)
    sch = spec.schedule
    window = (sch.arrival_min_s, sch.arrival_max_s)
    metrics = compute_metrics(
        log, sch.destination_m, window, built.controller.budget_exceeded, built.true_train.mass_kg
    )
    return RunResult(spec, log, metrics)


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


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` under a temporary name, renamed when complete."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp makes it private; a result is an ordinary file
    os.replace(tmp, path)


def current_umask() -> int:
    """The process's file-creation mask (read by setting it and setting it back)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_outputs(result: RunResult, out_dir: str | Path, figures: bool = True) -> list[Path]:
    """Write metrics.json, trajectory.csv, scenario.toml and the figures into ``out_dir``.

    Each file is written under a temporary name and renamed when complete.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "metrics.json", out / "trajectory.csv", out / "scenario.toml"]
    write_atomic(paths[0], json.dumps(result.metrics.to_dict(), indent=2) + "\n")
    write_atomic(paths[1], trajectory_csv(result.log))
    write_atomic(paths[2], scenario_to_toml(result.spec))
    if figures:
        from railmpc.report.figures import save_figures

        paths += save_figures(result.log, result.metrics, result.spec.name, out)
    return paths
