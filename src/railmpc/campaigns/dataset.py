"""A campaign's results as an append-only Parquet dataset: a folder ``results/`` of part
files, one per batch of finished runs, each written under a temporary name and renamed
when complete. Nothing is ever rewritten, so the cost of recording a run does not grow
with the campaign; an interrupted campaign keeps every batch it committed, and the
campaign run again skips the run ids already there (reading that one column only).

Every part has the campaign's schema (:func:`schema_of`): a column's type is fixed
before the first run, from the metrics' types and from the values the runs override,
so the parts read as one table (``pyarrow.dataset``). A row's value that does not fit
its column (text in a number column) is written as its text in ``<column>__text``
rather than lost.
"""

from __future__ import annotations

import math
import os
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from railmpc.outputs import write_atomic

RESULTS_DIR = "results"
LEGACY_FILE = "results.parquet"  # a sweep's results before the dataset: read, never written

TEXT_COLUMNS = frozenset(
    {"run_id", "status", "error", "traceback", "worker", "controller_id", "track_id", "train_id", "plan_error"}
)
INT_COLUMNS = frozenset(
    {
        "seed", "solves", "failed_solves", "inaccurate_solves", "force_reversals", "budget_exceeded",
        "braking_holds", "creeps", "injected_faults", "fallback_events", "measurements_lost", "guard_interventions",
        "interlock_cuts", "deadline_misses", "stops", "stops_within_0_3_m", "timing_points", "timing_points_kept",
    }
)  # fmt: skip
BOOL_COLUMNS = frozenset({"creep_failed"})


def _kind_of_values(values: Iterable[Any]) -> pa.DataType:
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return pa.bool_()
    if present and all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
        return pa.float64()
    return pa.string()


def schema_of(columns: Sequence[str], override_values: Mapping[str, Iterable[Any]] | None = None) -> pa.Schema:
    """The campaign's schema: the metrics by their known types (text, counts, flags, else
    numbers); an overridden column by the values the runs give it."""
    override_values = override_values or {}
    fields = []
    for c in columns:
        if c in override_values:
            typ = _kind_of_values(override_values[c])
        elif c in TEXT_COLUMNS:
            typ = pa.string()
        elif c in INT_COLUMNS:
            typ = pa.int64()
        elif c in BOOL_COLUMNS:
            typ = pa.bool_()
        else:
            typ = pa.float64()
        fields.append(pa.field(c, typ))
    return pa.schema(fields)


def _fits(v: Any, typ: pa.DataType) -> Any:
    """``v`` as a value of ``typ``; a ``_Misfit`` if it is none."""
    if v is None:
        return None
    if pa.types.is_string(typ):
        return v if isinstance(v, str) else str(v)
    if pa.types.is_boolean(typ):
        return v if isinstance(v, bool | np.bool_) else _Misfit(v)
    if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
        return _Misfit(v)
    if pa.types.is_integer(typ):
        if isinstance(v, float | np.floating):
            if not math.isfinite(v):
                return None
            return int(v) if float(v).is_integer() else _Misfit(v)
        return int(v)
    return None if not math.isfinite(float(v)) else float(v)


class _Misfit:
    __slots__ = ("value",)

    def __init__(self, value: Any) -> None:
        self.value = value


def table_of(rows: Sequence[dict[str, Any]], schema: pa.Schema) -> pa.Table:
    """``rows`` as a table of ``schema`` (missing values null, misfits in ``__text`` columns)."""
    arrays, fields = [], []
    for f in schema:
        vals = [_fits(r.get(f.name), f.type) for r in rows]
        misfits = [v.value if isinstance(v, _Misfit) else None for v in vals]
        arrays.append(pa.array([None if isinstance(v, _Misfit) else v for v in vals], type=f.type))
        fields.append(f)
        if any(m is not None for m in misfits):
            arrays.append(pa.array([None if m is None else str(m) for m in misfits], type=pa.string()))
            fields.append(pa.field(f"{f.name}__text", pa.string()))
    return pa.Table.from_arrays(arrays, schema=pa.schema(fields))


def part_files(out_dir: Path) -> list[Path]:
    """The committed parts of ``out_dir``'s dataset, oldest first (the legacy file first)."""
    folder = out_dir / RESULTS_DIR
    parts = sorted(folder.glob("part-*.parquet")) if folder.is_dir() else []
    legacy = out_dir / LEGACY_FILE
    return ([legacy] if legacy.is_file() else []) + parts


def read_table(out_dir: Path, columns: Sequence[str] | None = None, key: str = "run_id") -> pa.Table | None:
    """The dataset of ``out_dir`` as one table (None if it has no part yet): ``columns``
    only if given (those the parts lack are left out); a run committed twice (a part
    renamed just before a kill, its runs run again) counted once, its first row kept."""
    files = part_files(out_dir)
    if not files:
        return None
    schema = pa.unify_schemas([pq.read_schema(f) for f in files], promote_options="permissive")
    dataset = ds.dataset([str(f) for f in files], schema=schema, format="parquet")
    names = None if columns is None else [c for c in dict.fromkeys([*columns, key]) if c in schema.names]
    table = dataset.to_table(columns=names)
    if key in table.column_names:
        ids = table.column(key).to_numpy(zero_copy_only=False)
        _, first = np.unique(ids.astype(str), return_index=True)
        if first.size < table.num_rows:
            table = table.take(np.sort(first))
    if columns is not None and key not in columns and key in table.column_names:
        table = table.drop_columns([key])
    return table


def done_ids(out_dir: Path, key: str = "run_id") -> set[Any]:
    """The ids of the runs already in the dataset (its ``key`` column only)."""
    files = part_files(out_dir)
    if not files:
        return set()
    dataset = ds.dataset([str(f) for f in files], format="parquet")
    if key not in dataset.schema.names:
        return set()
    return set(dataset.to_table(columns=[key]).column(key).to_pylist())


IDENTITY_FILE = "_campaign.json"  # "_": pyarrow.dataset leaves it out of the table


class CampaignMismatch(Exception):
    """The folder's dataset holds the runs of another campaign."""


def claim(out_dir: Path, command: str, identity: str, replace: bool = False) -> None:
    """Make ``out_dir/results/`` the dataset of the campaign ``identity`` (a digest of what
    its runs share: the scenario, a sweep's base). A dataset of another campaign is an
    error (resuming it would skip runs that were never made), or, with ``replace``, its
    parts are removed (they are this command's own output) and the new campaign starts."""
    import json

    folder = out_dir / RESULTS_DIR
    marker = folder / IDENTITY_FILE
    if marker.is_file():
        found = json.loads(marker.read_text(encoding="utf-8")).get("identity")
        if found == identity:
            return
        if not replace:
            raise CampaignMismatch(
                f"{folder} holds the runs of another {command} campaign (a different scenario, or one "
                "this railmpc reads differently); choose another folder or pass --force to replace them"
            )
        for part in folder.glob("part-*.parquet"):
            part.unlink()
    folder.mkdir(parents=True, exist_ok=True)
    write_atomic(marker, json.dumps({"command": command, "identity": identity}) + "\n")


def code_digest(root: Path | None = None) -> str:
    """A digest of railmpc's own files as they are installed (its modules and data; or of
    the files under ``root``), compiled caches left out: runs made under the same digest
    were made by the same code."""
    import hashlib

    root = root or Path(__file__).resolve().parents[1]
    h = hashlib.sha1()
    for f in sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:12]


def code_history(out_dir: Path) -> list[dict[str, Any]]:
    """The code the campaign's runs were made by, in order: ``digest`` (:func:`code_digest`)
    and ``runs_before``, the runs already in the folder when that code made its first (the
    runs before the first entry were made by code that was not recorded)."""
    import json

    marker = out_dir / RESULTS_DIR / IDENTITY_FILE
    if not marker.is_file():
        return []
    return list(json.loads(marker.read_text(encoding="utf-8")).get("code", []))


def note_code(out_dir: Path, runs_before: int) -> None:
    """Add this railmpc's code to the campaign's history (:func:`code_history`) unless it
    made the last runs too (the marker rewritten atomically)."""
    import json

    marker = out_dir / RESULTS_DIR / IDENTITY_FILE
    data = json.loads(marker.read_text(encoding="utf-8"))
    history = data.setdefault("code", [])
    digest = code_digest()
    if history and history[-1]["digest"] == digest:
        return
    history.append({"digest": digest, "runs_before": runs_before})
    write_atomic(marker, json.dumps(data) + "\n")


def identity_of(data: Any) -> str:
    """A digest of ``data`` (JSON text, keys sorted)."""
    import hashlib
    import json

    return hashlib.sha1(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


def compact(out_dir: Path) -> None:
    """The dataset's parts as one part: written (under a temporary name, renamed) before the
    parts it replaces are removed, so a kill in between leaves every row, some twice, which
    :func:`read_table` reads once. A campaign compacts when it starts and when it ends, so
    a folder holds a few parts however many batches its sessions committed."""
    folder = out_dir / RESULTS_DIR
    parts = sorted(folder.glob("part-*.parquet")) if folder.is_dir() else []
    if len(parts) < 2:
        return
    schema = pa.unify_schemas([pq.read_schema(f) for f in parts], promote_options="permissive")
    table = ds.dataset([str(f) for f in parts], schema=schema, format="parquet").to_table()
    key = "run_id" if "run_id" in table.column_names else "seed"
    if key in table.column_names:
        _, first = np.unique(table.column(key).to_numpy(zero_copy_only=False).astype(str), return_index=True)
        table = table.take(np.sort(first))
    name = f"part-{time.time_ns():020d}-{uuid.uuid4().hex[:8]}-compacted.parquet"
    tmp = folder / f".{name}.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, folder / name)
    for part in parts:
        part.unlink()


class ResultsWriter:
    """Rows to ``out_dir/results/`` in parts: a part when ``batch_rows`` rows wait, or the
    oldest waiting row is ``batch_s`` old, and at :meth:`close` (a kill loses at most the
    rows not yet in a part, the last ``batch_s`` of finished runs; they run again on
    resume)."""

    def __init__(self, out_dir: Path, schema: pa.Schema, batch_rows: int = 2000, batch_s: float = 30.0) -> None:
        self.folder = out_dir / RESULTS_DIR
        self.folder.mkdir(parents=True, exist_ok=True)
        self.schema = schema
        self.batch_rows, self.batch_s = batch_rows, batch_s
        self._waiting: list[dict[str, Any]] = []
        self._since = 0.0
        self._tag = f"{time.time_ns():020d}-{uuid.uuid4().hex[:8]}"  # parts sort in the order written
        self._seq = 0
        self.written = 0

    def add(self, row: dict[str, Any]) -> None:
        if not self._waiting:
            self._since = time.monotonic()
        self._waiting.append(row)
        if len(self._waiting) >= self.batch_rows or time.monotonic() - self._since >= self.batch_s:
            self.flush()

    def flush(self) -> None:
        if not self._waiting:
            return
        name = f"part-{self._tag}-{self._seq:06d}.parquet"
        tmp = self.folder / f".{name}.tmp"
        pq.write_table(table_of(self._waiting, self.schema), tmp)
        os.replace(tmp, self.folder / name)
        self._seq += 1
        self.written += len(self._waiting)
        self._waiting = []

    def close(self) -> None:
        self.flush()


def resume(out_dir: Path, command: str, identity: str, replace: bool = False, key: str = "run_id") -> set[Any]:
    """Open ``out_dir/results/`` for the campaign ``identity`` (:func:`claim`), merge the
    parts an earlier session left (:func:`compact`) and return the ids of the runs already
    there (:func:`done_ids`): the ones not to run again."""
    claim(out_dir, command, identity, replace)
    compact(out_dir)
    return done_ids(out_dir, key)


def record(
    out_dir: Path,
    schema: pa.Schema,
    rows: Iterable[dict[str, Any]],
    on_done: Callable[[dict[str, Any]], None] | None = None,
    runs_before: int = 0,
) -> None:
    """Commit ``rows`` as they come (:class:`ResultsWriter`; an interruption commits the
    rows already given), telling ``on_done`` of each, then merge the parts into one. The code
    that makes them is noted in the campaign's history (:func:`note_code`; ``runs_before``:
    the runs already there) with the first row."""
    writer = ResultsWriter(out_dir, schema)
    try:
        for i, row in enumerate(rows):
            if i == 0:
                note_code(out_dir, runs_before)
            writer.add(row)
            if on_done is not None:
                on_done(row)
    finally:
        try:
            writer.close()
        finally:
            close = getattr(rows, "close", None)
            if close is not None:  # a generator left early (an interrupt): its workers end now, not at exit
                close()
    compact(out_dir)
