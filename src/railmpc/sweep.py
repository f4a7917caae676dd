"""Parameter sweeps: a base scenario, a grid of overrides by dotted path, seeds; every run a
row of the results dataset (``results/``, :mod:`railmpc.campaigns.dataset`), written in
parts as runs complete and resumed where it stopped.

A sweep file (TOML)::

    base = "thesis-tp1-min-time-2.8"        # a built-in, or a scenario file beside this one
    seeds = 2                               # simulation.seed = seed0 .. seed0 + seeds - 1
    [grid]                                  # the cartesian product of these
    "simulation.mass_error" = [-0.05, 0.05]
    # paths joined by commas move together (zipped): one value list per combination
    "train.traction_delay_s,train.braking_delay_s" = [[0.0, 0.0], [1.4, 1.4], [2.8, 2.8]]
    [[cases]]                               # optional: override sets, each crossed with the grid
    "controller.formulation" = "convex"
    [[cases]]
    "controller.formulation" = "nonconvex"

Every combination is validated before anything runs: one bad value stops the sweep with a
message naming it. A run is identified by its overrides and seed (``run_id``); running the
same sweep into the same folder again skips the runs already in ``results/`` (or in the
``results.parquet`` of a sweep made before the dataset).
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import socket
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from railmpc.campaigns.dataset import (
    RESULTS_DIR,
    identity_of,
    read_table,
    record,
    resume,
    schema_of,
)
from railmpc.campaigns.engines import Work, local_rows
from railmpc.campaigns.engines import dask_rows as dask_engine
from railmpc.lines import LINE_FIELDS
from railmpc.montecarlo import FIELDS
from railmpc.scenario.builtins import BUILTINS
from railmpc.scenario.errors import ScenarioError, validation_message
from railmpc.scenario.loader import load_scenario, read_toml, scenario_from_dict

METRIC_FIELDS = tuple(f for f in FIELDS if f not in ("seed", "status", "error", "wall_s"))


class SweepFile(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    base: str = Field(min_length=1, description="a built-in scenario or a scenario file (relative to the sweep file)")
    seeds: int = Field(1, ge=1, le=100000)
    seed0: int = Field(0, ge=0)
    grid: dict[str, list[Any]] = Field(default_factory=dict)
    cases: list[dict[str, Any]] = Field(
        default_factory=list, description="a list of override sets (dotted path -> value), each crossed with the grid"
    )
    plan_energy: bool = Field(
        False, description="also plan each run's timetable open loop (min energy) for plan_energy_kwh"
    )


@dataclass(frozen=True)
class SweepRun:
    """One run: its overrides (dotted path -> value) and its seed over the sweep's base
    scenario (``plan_energy``: plan its timetable open loop as well). ``base`` is the one
    dict all the runs of a sweep share (never changed); :attr:`data` makes the run's."""

    run_id: str
    overrides: dict[str, Any]
    seed: int
    base: dict[str, Any] = field(repr=False, compare=False)
    plan_energy: bool = False
    random: bool = field(default=True, compare=False)  # its scenario draws something from the seed

    @property
    def data(self) -> dict[str, Any]:
        """The run's scenario data: the base with the overrides and the seed."""
        d = with_overrides(self.base, self.overrides)
        d.setdefault("simulation", {})["seed"] = self.seed
        return d


def with_overrides(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``base`` with ``overrides`` set (KeyError naming a path it lacks)."""
    data = copy.deepcopy(base)
    for k, v in overrides.items():
        _set(data, k, copy.deepcopy(v))
    return data


def _set(data: dict[str, Any], path: str, value: Any) -> None:
    keys = path.split(".")
    node = data
    for k in keys[:-1]:
        nxt = node.get(k)
        if not isinstance(nxt, dict):
            raise KeyError(f"{path}: no table {k!r} in the base scenario")
        node = nxt
    node[keys[-1]] = value


def run_id(overrides: dict[str, Any], seed: int) -> str:
    key = json.dumps({"overrides": overrides, "seed": seed}, sort_keys=True)
    return hashlib.sha1(key.encode()).hexdigest()[:16]


def load_sweep(path: Path) -> tuple[SweepFile, dict[str, Any]]:
    """The sweep file and its base scenario's data (complete, validated)."""
    raw = read_toml(path)
    try:
        sweep = SweepFile.model_validate(raw)
    except ValidationError as err:
        raise ScenarioError(validation_message(str(path), err)) from None
    ref = Path(sweep.base)
    if not ref.is_absolute() and sweep.base not in BUILTINS:
        ref = path.parent / ref
    spec = load_scenario(ref if ref.is_file() else sweep.base)
    data = spec.model_dump(mode="json", exclude_none=True)
    raw = read_toml(ref) if ref.is_file() else BUILTINS[sweep.base]()
    sched = raw.get("schedule")
    if isinstance(sched, dict) and "timetable" in sched:  # made again for each run's train and track
        data["schedule"] = sched
    for kind in ("train", "track"):  # the TTOBench ids, for the rows (the tables override the files)
        table = raw.get(kind)
        if isinstance(table, dict) and isinstance(table.get("ttobench"), str) and not Path(table["ttobench"]).suffix:
            data[kind] = {"ttobench": table["ttobench"], **data[kind]}
    return sweep, data


def expand(sweep: SweepFile, base: dict[str, Any], source: str) -> list[SweepRun]:
    """Every run of the sweep, each validated; a bad combination raises naming it."""
    axes: list[tuple[list[str], list[Any]]] = []
    for key, values in sweep.grid.items():
        paths = [p.strip() for p in key.split(",")]
        if not values:
            raise ScenarioError(f"{source}: grid.{key}: no values")
        if len(paths) > 1:
            for v in values:
                if not isinstance(v, list) or len(v) != len(paths):
                    raise ScenarioError(f"{source}: grid.{key}: {v!r} is not a list of {len(paths)} values")
            axes.append((paths, values))
        else:
            axes.append((paths, [[v] for v in values]))
    runs: list[SweepRun] = []
    for i, case in enumerate(sweep.cases or [{}]):
        if not isinstance(case, dict):
            raise ScenarioError(f"{source}: cases[{i}]: expected a table of dotted paths and values")
        clash = set(case) & {p for paths, _ in axes for p in paths}
        if clash:
            raise ScenarioError(f"{source}: cases[{i}]: {', '.join(sorted(clash))} is also swept by the grid")
    for case, combo in itertools.product(sweep.cases or [{}], itertools.product(*(vals for _, vals in axes))):
        overrides: dict[str, Any] = dict(case)
        for (paths, _), values in zip(axes, combo, strict=True):
            overrides.update(dict(zip(paths, values, strict=True)))
        label = ", ".join(f"{k} = {v!r}" for k, v in overrides.items()) or "the base scenario"
        try:
            data = with_overrides(base, overrides)
        except KeyError as e:
            raise ScenarioError(f"{source}: grid: {e.args[0]}") from None
        random = bool(scenario_from_dict(data, f"{source} ({label})").simulation.random_sources)
        for seed in range(sweep.seed0, sweep.seed0 + sweep.seeds):
            runs.append(SweepRun(run_id(overrides, seed), overrides, seed, base, sweep.plan_energy, random))
    return runs


def repeated_points(runs: list[SweepRun]) -> tuple[int, int]:
    """(grid points run with more than one seed, of them those whose scenario draws nothing
    at random: each of their seeds runs the same trip)."""
    seeds: dict[str, set[int]] = {}
    fixed: set[str] = set()
    for r in runs:
        key = json.dumps(r.overrides, sort_keys=True)
        seeds.setdefault(key, set()).add(r.seed)
        if not r.random:
            fixed.add(key)
    several = {k for k, s in seeds.items() if len(s) > 1}
    return len(several), len(several & fixed)


def execute_run(run: SweepRun) -> dict[str, Any]:
    """One run in a worker; never raises (an error is a row)."""
    t0 = time.perf_counter()
    row: dict[str, Any] = {"run_id": run.run_id, "seed": run.seed, **run.overrides}
    try:
        row.update(_measured(run))
        row["error"] = ""
    except Exception as exc:  # recorded, not fatal to the sweep
        row.update({"status": "error", "error": f"{type(exc).__name__}: {exc}".replace("\n", " ")[:500]})
        row["traceback"] = traceback.format_exc(limit=3)
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    row["wall_s"] = time.perf_counter() - t0
    return row


def _measured(run: SweepRun) -> dict[str, Any]:
    """The run's metrics (a journey's: its totals) and its line fields (:mod:`railmpc.lines`)."""
    from railmpc.api import run as run_trip
    from railmpc.journey import run_journey
    from railmpc.lines import line_row, plan_energies

    data = run.data
    spec = scenario_from_dict(data, f"run {run.run_id}")
    out: dict[str, Any] = {}
    if spec.schedule.is_journey:
        journey = run_journey(spec)
        m = journey.to_dict()
        out.update({k: m.get(k) for k in METRIC_FIELDS if k in m})
        out["trip_time_s"] = m["arrival_s"]
        out.update(line_row(journey))
    else:
        result = run_trip(spec)
        m = result.metrics.to_dict()
        out.update({k: m.get(k) for k in METRIC_FIELDS})
        out.update(line_row(result))
    out["status"] = m.get("status")
    out["controller_id"] = f"{spec.controller.formulation}-{spec.controller.delay_mode}"
    for key, kind in (("track_id", "track"), ("train_id", "train")):
        table = data.get(kind)
        out[key] = table.get("ttobench", "") if isinstance(table, dict) else ""
    if run.plan_energy:
        out.update(plan_energies(spec))
    else:
        out.update(plan_energy_kwh=math.nan, plan_energy_aimed_kwh=math.nan, plan_error="")
    return out


def _columns(runs: list[SweepRun]) -> list[str]:
    keys = list(dict.fromkeys(k for r in {id(r.overrides): r for r in runs}.values() for k in r.overrides))
    metrics = [*METRIC_FIELDS, *(f for f in LINE_FIELDS if f not in METRIC_FIELDS)]
    return ["run_id", *keys, "seed", "status", "error", *metrics, "worker", "wall_s"]


def _schema(runs: list[SweepRun]) -> Any:
    combos = {id(r.overrides): r.overrides for r in runs}.values()  # one overrides dict per combination
    values: dict[str, list[Any]] = {}
    for o in combos:
        for k, v in o.items():
            values.setdefault(k, []).append(str(v) if isinstance(v, dict | list) else v)
    return schema_of(_columns(runs), values)


def read_results(out_dir: Path) -> list[dict[str, Any]]:
    """The rows of a sweep's results (none if it has none): ``out_dir`` is the sweep's
    folder. For a few rows (tests, a look at a small sweep); a summary reads columns."""
    table = read_table(out_dir)
    return [] if table is None else table.to_pylist()


@dataclass(frozen=True)
class SweepResult:
    ran: int  # runs made by this call (the rest were in the results already)
    skipped: int
    out_dir: Path
    run_ids: tuple[str, ...] = field(repr=False)

    def table(self, columns: list[str] | None = None) -> Any:
        """This sweep's rows of the dataset (a ``pyarrow.Table``), in the sweep's order;
        rows of other runs in the same folder are left out."""
        import pyarrow as pa
        import pyarrow.compute as pc

        table = read_table(self.out_dir, None if columns is None else ["run_id", *columns])
        if table is None:
            return None
        at = pc.index_in(table.column("run_id"), value_set=pa.array(self.run_ids))
        keep = pc.is_valid(at)
        return table.filter(keep).take(pc.sort_indices(at.filter(keep)))

    @property
    def rows(self) -> list[dict[str, Any]]:
        table = self.table()
        return [] if table is None else table.to_pylist()


# every file and folder a sweep may put in its folder but the heatmaps (checked before the runs)
SWEEP_FILES = (RESULTS_DIR, "summary.md", "sweep.png", "stop_errors.png", "lines.md", "lines.png")


def _lost(run: SweepRun, why: str) -> dict[str, Any]:
    return {
        "run_id": run.run_id,
        "seed": run.seed,
        **run.overrides,
        "status": "error",
        "error": why,
        "wall_s": math.nan,
    }


def run_sweep(
    runs: list[SweepRun],
    out_dir: Path,
    jobs: int | None = None,
    on_done: Callable[[dict[str, Any]], None] | None = None,
    rows_of: Callable[[list[SweepRun]], Iterator[dict[str, Any]]] | None = None,
    on_start: Callable[[int], None] | None = None,
    work: Work = execute_run,
    replace: bool = False,
) -> SweepResult:
    """Run every run not yet in ``out_dir``'s results; each batch of finished runs is a part
    of the dataset at once (:class:`~railmpc.campaigns.dataset.ResultsWriter`), so an
    interrupted sweep keeps what it committed. ``rows_of`` runs a list of runs and yields
    their rows (default: ``work`` on the local process pool); ``on_start`` is told how
    many runs were already done. A dataset of a sweep over another base is refused
    (:class:`~railmpc.campaigns.dataset.CampaignMismatch`), or replaced with ``replace``."""
    from railmpc.outputs import record_outputs

    out_dir.mkdir(parents=True, exist_ok=True)
    record_outputs(out_dir, "sweep", [RESULTS_DIR])  # ours from its first part on (a resumed sweep reads it)
    done = resume(out_dir, "sweep", identity_of(runs[0].base if runs else {}), replace)
    todo = [r for r in runs if r.run_id not in done]
    if on_start is not None:
        on_start(len(runs) - len(todo))
    if rows_of is None:
        n_jobs = max(1, min(jobs or os.cpu_count() or 1, max(len(todo), 1)))

        def local(items: list[SweepRun]) -> Iterator[dict[str, Any]]:
            return local_rows(work, items, n_jobs, _lost)

        rows_of = local
    record(out_dir, _schema(runs), rows_of(todo), on_done, runs_before=len(done))
    return SweepResult(len(todo), len(runs) - len(todo), out_dir, tuple(r.run_id for r in runs))


def dask_rows(scheduler: str, work: Work = execute_run) -> Callable[[list[SweepRun]], Iterator[dict[str, Any]]]:
    """Runs on a Dask distributed cluster (:func:`railmpc.campaigns.engines.dask_rows`):
    ``scheduler`` is a scheduler address (``tcp://host:8786``) or ``local:N`` for a
    LocalCluster of N single-threaded worker processes started here."""

    def rows(items: list[SweepRun]) -> Iterator[dict[str, Any]]:
        if items:
            yield from dask_engine(scheduler, work, items, _lost)

    return rows


def check_scheduler(scheduler: str) -> str:
    """``scheduler`` if it is ``local:N`` (N >= 1) or looks like an address; else raise."""
    if scheduler.startswith("local:"):
        n = scheduler.removeprefix("local:")
        if not n.isdigit() or int(n) < 1:
            raise ScenarioError(f"--scheduler {scheduler!r}: local:N needs a number of workers N >= 1")
        return scheduler
    if "://" not in scheduler and ":" not in scheduler:
        raise ScenarioError(f"--scheduler {scheduler!r}: expected a scheduler address (tcp://host:8786) or local:N")
    return scheduler
