"""Loading scenarios from TOML files or by built-in name; writing them back as TOML."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

import tomli_w
from pydantic import ValidationError

from railmpc.scenario import ttobench
from railmpc.scenario.builtins import BUILTINS
from railmpc.scenario.errors import ScenarioError, validation_message
from railmpc.scenario.feasibility import check_feasible
from railmpc.scenario.schema import STATION_TOLERANCE_M, ScenarioSpec
from railmpc.scenario.timetable import expand_timetable

__all__ = ["ScenarioError", "builtin_names", "expand_ttobench", "load_scenario", "scenario_from_dict"]


def expand_ttobench(data: dict[str, Any], source: str, base: Path | None) -> dict[str, Any]:
    """``data`` with its TTOBench references read in: ``train.ttobench``, ``track.ttobench``
    (a file path, relative to ``base``, or a shipped id) and ``schedule.journey``. The
    scenario's own keys in those tables complete or override what the files give."""
    out = dict(data)
    track_id: str | None = None
    for section, kind, reader in (("train", "trains", ttobench.read_train), ("track", "tracks", ttobench.read_track)):
        table = out.get(section)
        if not isinstance(table, dict) or "ttobench" not in table:
            continue
        rest = dict(table)
        ref = rest.pop("ttobench")
        if not isinstance(ref, str):
            raise ScenarioError(f"{source}: {section}.ttobench: expected a file path or a TTOBench id, got {ref!r}")
        path = ttobench.resolve(ref, kind, base)
        out[section] = {**reader(path), **rest}
        if section == "track":
            track_id = ttobench.track_id(path)
    sched = out.get("schedule")
    if isinstance(sched, dict) and "journey" in sched:
        rest = dict(sched)
        ref = rest.pop("journey")
        if not isinstance(ref, str):
            raise ScenarioError(f"{source}: schedule.journey: expected a file path or a TTOBench id, got {ref!r}")
        points = ttobench.read_journey(ttobench.resolve(ref, "journeys", base), track_id)
        out["schedule"] = {"timing_points": points, **rest}
        track = out.get("track")
        if isinstance(track, dict) and isinstance(track.get("stops_m"), list):
            out["track"] = {**track, "stops_m": with_journey_stops(track["stops_m"], points)}
    return out


def with_journey_stops(stations: list[Any], points: list[dict[str, Any]]) -> list[Any]:
    """The track's stations and a TTOBench journey's stopping points that are none of them
    (TTOBench's St Gallen-Wil journey halts at 15 km, where its track lists no stop)."""
    try:
        known = [float(x) for x in stations]
    except (TypeError, ValueError):
        return stations  # the schema reports it
    out = list(known)
    for p in points:
        x = p.get("position_m")
        stop = p.get("min_speed_mps") == 0.0 and p.get("max_speed_mps") == 0.0
        if stop and isinstance(x, float | int) and all(abs(x - s) > STATION_TOLERANCE_M for s in out):
            out.append(float(x))
    return sorted(out)


def scenario_from_dict(
    data: dict[str, Any], source: str, base: Path | None = None, closed_loop: bool = True
) -> ScenarioSpec:
    """Validate ``data`` (TTOBench references resolved against ``base``); errors name
    ``source``, the field and the problem. ``closed_loop``: see :func:`load_scenario`."""

    def validated(d: dict[str, Any]) -> ScenarioSpec:
        try:
            return ScenarioSpec.model_validate(d, context={"closed_loop": closed_loop})
        except ValidationError as err:
            raise ScenarioError(validation_message(source, err)) from None

    data = expand_timetable(expand_ttobench(data, source, base), source, validated)
    spec = validated(data)
    check_feasible(spec, source)
    return spec


def read_toml(path: Path) -> dict[str, Any]:
    """The TOML file at ``path`` (a UTF-8 byte-order mark is allowed); a file that cannot be
    read or parsed is a ScenarioError that says where and, for a repeated key, which key."""
    if path.is_dir():
        raise ScenarioError(f"{path}: is a folder, not a TOML file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"{path}: cannot read: {err}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: not valid TOML: {_toml_problem(text, err)}") from None


def _toml_problem(text: str, err: tomllib.TOMLDecodeError) -> str:
    """tomllib's message, naming the key where it only says a value cannot be overwritten."""
    msg = str(err)
    where = re.search(r"\(at line (\d+), column \d+\)", msg)
    if not msg.startswith("Cannot overwrite a value") or where is None:
        return msg
    lines = text.splitlines()
    n = int(where.group(1))
    line = lines[n - 1] if 0 < n <= len(lines) else ""
    key = line.split("=", 1)[0].strip()
    if not key:
        return msg
    table = next((m.group(1) for m in map(_TABLE_RE.match, reversed(lines[: n - 1])) if m), "")
    full = f"{table}.{key}" if table else key
    return f"the key {full!r} is given twice (line {n})"


_TABLE_RE = re.compile(r"^\s*\[+\s*([^\]]+?)\s*\]+")


def load_scenario(ref: str | Path, closed_loop: bool = True) -> ScenarioSpec:
    """A scenario from a TOML file path or a built-in name (see :func:`builtin_names`).

    ``closed_loop=False`` (running times, open-loop plans) leaves out the rules only a
    closed-loop run needs (delays that are whole numbers of control periods, the delay
    split a controller can compensate)."""
    path = Path(ref)
    if path.is_file() or path.is_dir():
        return scenario_from_dict(read_toml(path), str(path), path.parent, closed_loop)
    name = str(ref)
    if name in BUILTINS:
        return scenario_from_dict(BUILTINS[name](), f"built-in {name}", closed_loop=closed_loop)
    if path.suffix == ".toml" or "/" in name:
        raise ScenarioError(f"{name}: no such file")
    raise ScenarioError(f"{name}: not a file and not a built-in scenario (run 'railmpc scenarios' to list them)")


def builtin_names() -> list[str]:
    return list(BUILTINS)


def scenario_to_toml(spec: ScenarioSpec) -> str:
    """The complete TOML text of ``spec``: ``railmpc run`` accepts it as a file."""
    data = spec.model_dump(mode="json", exclude_none=True)
    header = f"# railmpc scenario '{spec.name}'\n"
    if spec.description:
        header += "".join(f"# {line}\n" for line in spec.description.splitlines())
    return header + tomli_w.dumps(data)


MANY_PERIODS = 10**7


def size_warnings(spec: ScenarioSpec) -> list[str]:
    """What to warn of before a run starts: more than :data:`MANY_PERIODS` control periods
    (at about 10 microseconds of plant work each, a day of computing)."""
    sim, sch = spec.simulation, spec.schedule
    horizon = sim.timeout_s if sim.timeout_s is not None else (sch.arrival_max_s + 600.0)
    if sch.arrival_max_s >= 1e6 and sim.timeout_s is None:  # a journey without a last latest time
        return []
    periods = horizon / sim.period_s
    if periods <= MANY_PERIODS:
        return []
    return [
        f"{spec.name}: up to {periods:.3g} control periods ({horizon:g} s at simulation.period_s = "
        f"{sim.period_s:g} s); this run may take very long"
    ]
