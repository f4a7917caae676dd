"""The Python API: everything the CLI does, as function calls.

>>> from railmpc import load_scenario, run, write_outputs
>>> result = run(load_scenario("thesis-tp1-min-time-2.8"))   # doctest: +SKIP
>>> result.metrics.stop_error_m                               # doctest: +SKIP
>>> write_outputs(result, "out/")                             # doctest: +SKIP
"""

from __future__ import annotations

import csv
import io
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from railmpc.closed_loop import TripLog, simulate
from railmpc.metrics import Metrics, compute_metrics
from railmpc.outputs import record_outputs
from railmpc.plain import json_text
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
    log = simulate(built.plant, built.controller, built.timeout_s, on_period, built.guard)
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


@contextmanager
def staged(out_dir: str | Path, command: str = "run") -> Iterator[tuple[Path, list[Path]]]:
    """A private folder beside ``out_dir`` to write a result into, and the list to name the
    files in: when the block ends, every file is moved into ``out_dir`` in one quick pass
    (each by an atomic rename, ``metrics.json`` last), so the slow work (figures) never
    leaves a half-replaced result behind; if the block raises, nothing is moved. Other
    files already in ``out_dir`` are left alone; the moved ones are recorded in its manifest
    as written by ``command`` (:mod:`railmpc.outputs`)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    names: list[Path] = []
    try:
        yield work, names
        for path in sorted(names, key=lambda p: p.name == "metrics.json"):
            os.chmod(path, 0o666 & ~current_umask())
            os.replace(path, out / path.name)
        record_outputs(out, command, [p.name for p in names])
    finally:
        shutil.rmtree(work, ignore_errors=True)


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
