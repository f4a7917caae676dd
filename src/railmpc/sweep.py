"""Parameter sweeps: a base scenario, a grid of overrides by dotted path, seeds; every run a
row of ``results.parquet``, written as runs complete and resumed where it stopped.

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
same sweep into the same folder again skips the runs already in ``results.parquet``.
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from railmpc.lines import LINE_FIELDS
from railmpc.montecarlo import FIELDS, pool_rows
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
    """One run: its overrides (dotted path -> value), its seed and the validated scenario
    (``plan_energy``: plan its timetable open loop as well)."""

    run_id: str
    overrides: dict[str, Any]
    seed: int
    data: dict[str, Any]
    plan_energy: bool = False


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
        data = copy.deepcopy(base)
        label = ", ".join(f"{k} = {v!r}" for k, v in overrides.items()) or "the base scenario"
        try:
            for k, v in overrides.items():
                _set(data, k, v)
        except KeyError as e:
            raise ScenarioError(f"{source}: grid: {e.args[0]}") from None
        try:
            scenario_from_dict(data, f"{source} ({label})")
        except ScenarioError as e:
            raise ScenarioError(str(e)) from None
        for seed in range(sweep.seed0, sweep.seed0 + sweep.seeds):
            d = copy.deepcopy(data)
            d.setdefault("simulation", {})["seed"] = seed
            runs.append(SweepRun(run_id(overrides, seed), overrides, seed, d, sweep.plan_energy))
    return runs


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

    spec = scenario_from_dict(run.data, f"run {run.run_id}")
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
        table = run.data.get(kind)
        out[key] = table.get("ttobench", "") if isinstance(table, dict) else ""
    if run.plan_energy:
        out.update(plan_energies(spec))
    else:
        out.update(plan_energy_kwh=math.nan, plan_energy_aimed_kwh=math.nan, plan_error="")
    return out


def _columns(runs: list[SweepRun]) -> list[str]:
    keys: list[str] = []
    for r in runs:
        for k in r.overrides:
            if k not in keys:
                keys.append(k)
    metrics = [*METRIC_FIELDS, *(f for f in LINE_FIELDS if f not in METRIC_FIELDS)]
    return ["run_id", *keys, "seed", "status", "error", *metrics, "worker", "wall_s"]


def read_results(path: Path) -> list[dict[str, Any]]:
    """The rows of a results.parquet (none if it does not exist)."""
    if not path.exists():
        return []
    import pyarrow.parquet as pq

    rows: list[dict[str, Any]] = pq.read_table(path).to_pylist()
    return rows


def write_results(path: Path, rows: list[dict[str, Any]], columns: list[str]) -> None:
    """All ``rows`` to ``path`` as Parquet, under a temporary name renamed when complete."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols: dict[str, list[Any]] = {c: [] for c in columns}
    for r in rows:
        for c in columns:
            v = r.get(c)
            cols[c].append(None if isinstance(v, float) and not math.isfinite(v) else v)
    arrays = {}
    for c, vals in cols.items():
        present = [v for v in vals if v is not None]
        if present and all(isinstance(v, bool) for v in present):
            arrays[c] = pa.array(vals, type=pa.bool_())
        elif present and all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
            arrays[c] = pa.array([None if v is None else float(v) for v in vals], type=pa.float64())
        else:
            arrays[c] = pa.array([None if v is None else str(v) for v in vals], type=pa.string())
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(pa.table(arrays), tmp)
    tmp.replace(path)


@dataclass(frozen=True)
class SweepResult:
    rows: list[dict[str, Any]]
    ran: int  # runs made by this call (the rest were in results.parquet already)
    skipped: int
    out_dir: Path


# every file a sweep may put in its folder but the heatmaps (checked before the runs)
SWEEP_FILES = ("results.parquet", "summary.md", "sweep.png", "stop_errors.png", "lines.md", "lines.png")


def run_sweep(
    runs: list[SweepRun],
    out_dir: Path,
    jobs: int | None = None,
    on_done: Callable[[dict[str, Any]], None] | None = None,
    rows_of: Callable[[list[SweepRun]], Iterator[dict[str, Any]]] | None = None,
    on_start: Callable[[int], None] | None = None,
) -> SweepResult:
    """Run every run not yet in ``out_dir/results.parquet``; the file is rewritten (whole,
    atomically) after each completed run, so an interrupted sweep keeps what finished.
    ``rows_of`` runs a list of runs and yields their rows (default: the local process pool);
    ``on_start`` is told how many runs were already done."""
    from railmpc.outputs import record_outputs

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "results.parquet"
    record_outputs(out_dir, "sweep", [path.name])  # ours from its first row on (a resumed sweep reads it)
    columns = _columns(runs)
    wanted = {r.run_id for r in runs}
    rows = [r for r in read_results(path) if r.get("run_id") in wanted]
    done = {r["run_id"] for r in rows}
    todo = [r for r in runs if r.run_id not in done]
    if on_start is not None:
        on_start(len(runs) - len(todo))
    if rows_of is None:
        n_jobs = max(1, min(jobs or os.cpu_count() or 1, max(len(todo), 1)))

        def local(items: list[SweepRun]) -> Iterator[dict[str, Any]]:
            for row in pool_rows(execute_run, items, n_jobs, "run_id"):
                lost = row.get("run_id")
                if isinstance(lost, SweepRun):  # its worker process died: name the run
                    rest = {k: v for k, v in row.items() if k != "run_id"}
                    row = {"run_id": lost.run_id, "seed": lost.seed, **lost.overrides, **rest}
                yield row

        rows_of = local
    for row in rows_of(todo):
        rows.append(row)
        write_results(path, rows, columns)
        if on_done is not None:
            on_done(row)
    order = {r.run_id: i for i, r in enumerate(runs)}
    rows.sort(key=lambda r: order.get(r.get("run_id", ""), 0))
    write_results(path, rows, columns)
    return SweepResult(rows, len(todo), len(runs) - len(todo), out_dir)


DASK_RETRIES = 3  # resubmissions of a run whose result the cluster lost


def dask_rows(scheduler: str) -> Callable[[list[SweepRun]], Iterator[dict[str, Any]]]:
    """Runs on a Dask distributed cluster: ``scheduler`` is a scheduler address
    (``tcp://host:8786``) or ``local:N`` for a LocalCluster of N single-threaded worker
    processes started here. A worker that dies mid-run has its task run again elsewhere by
    the scheduler (Dask's ``distributed.scheduler.allowed-failures``); a result the client
    cannot collect is submitted again (``DASK_RETRIES`` times); a run that still cannot
    complete is a row with its error."""

    def rows(items: list[SweepRun]) -> Iterator[dict[str, Any]]:
        if not items:
            return
        from dask.distributed import Client, LocalCluster, as_completed

        cluster = None
        if scheduler.startswith("local:"):
            n = int(scheduler.removeprefix("local:"))
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None)
            client = Client(cluster)
        else:
            client = Client(scheduler, timeout=30)
        try:
            futures = client.map(execute_run, items, key=[f"railmpc-run-{r.run_id}" for r in items], pure=False)
            by_key = {f.key: (r, 0) for f, r in zip(futures, items, strict=True)}
            pending = as_completed(futures)
            for fut in pending:
                try:
                    yield fut.result()
                except Exception as exc:
                    # execute_run never raises, so this is the cluster's failure (a lost worker,
                    # a result that could not be gathered): submit the run again, a few times.
                    r, tries = by_key.pop(fut.key)
                    if tries < DASK_RETRIES:
                        key = f"railmpc-run-{r.run_id}-retry{tries + 1}"
                        again = client.submit(execute_run, r, key=key, pure=False)
                        by_key[again.key] = (r, tries + 1)
                        pending.add(again)
                        continue
                    yield {
                        "run_id": r.run_id, "seed": r.seed, **r.overrides, "status": "error",
                        "error": f"{type(exc).__name__}: {exc}"[:500], "wall_s": math.nan,
                    }  # fmt: skip
        finally:
            client.close()
            if cluster is not None:
                cluster.close()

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
