"""TTOBench train, track and journey files (JSON) read into railmpc's scenario fields (SI).

TTOBench (Kouzoupis, Pendharkar, Corman, Operations Research Forum 4, 67, 2023) stores
every quantity as ``{"unit": ..., "value": ...}`` and every table as ``{"units": ...,
"values": [...]}``; the formats are in ``data/ttobench/*/README.md``. Units are converted
here, at the boundary, and each value is checked: an error names the file, the TTOBench
field and the problem. The result is a plain dict of railmpc's own fields
(:class:`~railmpc.scenario.schema.TrainSpec`, ``TrackSpec``, ``ScheduleSpec.timing_points``),
which the scenario's own keys then complete (delays, rate limits) or override.

A sample of TTOBench v1.5 ships with railmpc (BSD 2-Clause, ``data/ttobench/LICENSE``); a
bare id such as ``"CN_Beijing_Subway"`` names one of those files.
"""

from __future__ import annotations

import json
import math
from importlib import resources
from pathlib import Path
from typing import Any

from railmpc.scenario.errors import ScenarioError
from railmpc.scenario.limits import PLAUSIBLE_ACCEL_MPS2

# unit -> (dimension, factor to SI)
_UNITS: dict[str, tuple[str, float]] = {
    "kg": ("mass", 1.0),
    "t": ("mass", 1000.0),
    "N": ("force", 1.0),
    "kN": ("force", 1e3),
    "W": ("power", 1.0),
    "kW": ("power", 1e3),
    "MW": ("power", 1e6),
    "m/s": ("speed", 1.0),
    "km/h": ("speed", 1.0 / 3.6),
    "%": ("fraction", 0.01),
    "-": ("number", 1.0),
    "m/s^2": ("acceleration", 1.0),
    "kN/(km/h)": ("davis1", 3.6e3),
    "N/(m/s)": ("davis1", 1.0),
    "kN/(km/h)^2": ("davis2", 3.6**2 * 1e3),
    "N/(m/s)^2": ("davis2", 1.0),
    "m": ("length", 1.0),
    "km": ("length", 1000.0),
    "s": ("time", 1.0),
    "min": ("time", 60.0),
    "permil": ("slope", 1.0),
    "m^2": ("area", 1.0),
}

DATA_KINDS = ("trains", "tracks", "journeys")


def shipped(kind: str) -> list[str]:
    """Ids of the TTOBench files of ``kind`` ("trains", "tracks", "journeys") shipped with railmpc."""
    folder = resources.files("railmpc") / "data" / "ttobench" / kind
    return sorted(p.name.removesuffix(".json") for p in folder.iterdir() if p.name.endswith(".json"))


def resolve(ref: str, kind: str, base: Path | None) -> Path:
    """The file ``ref`` names: a path (relative to ``base``, the scenario's folder) or the id
    of a shipped file of ``kind``."""
    path = Path(ref)
    if not path.is_absolute() and base is not None:
        path = base / path
    if path.is_file():
        return path
    if "/" not in ref and not ref.endswith(".json") and ref in shipped(kind):
        return Path(str(resources.files("railmpc") / "data" / "ttobench" / kind / f"{ref}.json"))
    raise ScenarioError(f"{path}: no such TTOBench {kind[:-1]} file (shipped: {', '.join(shipped(kind))})")


class _Doc:
    """One TTOBench file and the checks that name it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise ScenarioError(f"{path}: not valid JSON: {err}") from None
        except (OSError, UnicodeDecodeError) as err:
            raise ScenarioError(f"{path}: cannot read: {err}") from None
        if not isinstance(data, dict):
            raise ScenarioError(f"{path}: a TTOBench file holds a JSON object")
        self.data: dict[str, Any] = data

    def fail(self, field: str, problem: str) -> ScenarioError:
        return ScenarioError(f"{self.path}: {field}: {problem}")

    def number(self, value: Any, field: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(field, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise self.fail(field, f"{value} is not a finite number")
        return float(value)

    def factor(self, unit: Any, dimension: str, field: str) -> float:
        if unit not in _UNITS:
            raise self.fail(field, f"unknown unit {unit!r}")
        dim, factor = _UNITS[unit]
        if dim != dimension:
            raise self.fail(field, f"unit {unit!r} is a {dim}, expected a {dimension}")
        return factor

    def quantity(self, key: str, dimension: str, required: bool = True, minimum: float | None = 0.0) -> float | None:
        """``data[key]`` = {"unit", "value"} in SI; ``minimum`` is exclusive (None: any value)."""
        entry = self.data.get(key)
        if entry is None:
            if required:
                raise self.fail(key, "required field is missing")
            return None
        if not isinstance(entry, dict) or "value" not in entry or "unit" not in entry:
            raise self.fail(key, 'expected {"unit": ..., "value": ...}')
        value = self.number(entry["value"], key) * self.factor(entry["unit"], dimension, f"{key}.unit")
        if minimum is not None and value <= minimum:
            raise self.fail(key, f"must be greater than {minimum:g}, got {entry['value']!r} {entry['unit']}")
        return value

    def table(self, key: str, columns: dict[str, str], required: bool = True) -> list[list[float | None]]:
        """Rows of ``data[key]`` = {"units" | "unit", "values"}, one SI value per column
        (``columns``: name -> dimension; a null stays None, "infinity" becomes inf)."""
        entry = self.data.get(key)
        if entry is None:
            if required:
                raise self.fail(key, "required field is missing")
            return []
        if not isinstance(entry, dict) or not isinstance(entry.get("values"), list):
            raise self.fail(key, 'expected {"units": ..., "values": [...]}')
        units = entry.get("units", entry.get("unit"))
        names = list(columns)
        if isinstance(units, str):
            units = {names[0]: units}
        if not isinstance(units, dict):
            raise self.fail(f"{key}.units", "expected the unit of each column")
        factors = []
        for name, dim in columns.items():
            if name not in units:
                raise self.fail(f"{key}.units", f"no unit for {name!r}")
            factors.append(self.factor(units[name], dim, f"{key}.units.{name}"))
        rows: list[list[float | None]] = []
        for i, row in enumerate(entry["values"]):
            cells = row if isinstance(row, list) else [row]
            if len(cells) != len(names):
                raise self.fail(f"{key}[{i}]", f"expected {len(names)} values ({', '.join(names)}), got {row!r}")
            out: list[float | None] = []
            for name, cell, factor in zip(names, cells, factors, strict=True):
                if cell is None:
                    out.append(None)
                elif isinstance(cell, str) and cell.lower() in ("infinity", "inf", "-infinity", "-inf"):
                    out.append(-math.inf if cell.startswith("-") else math.inf)
                else:
                    out.append(self.number(cell, f"{key}[{i}].{name}") * factor)
            rows.append(out)
        return rows

    def increasing(self, key: str, positions: list[float], strict: bool = True) -> None:
        for i in range(1, len(positions)):
            if positions[i] < positions[i - 1] or (strict and positions[i] == positions[i - 1]):
                raise self.fail(
                    f"{key}[{i}]", f"position {positions[i]:g} m is not after the previous {positions[i - 1]:g} m"
                )

    @property
    def id(self) -> str:
        meta = self.data.get("metadata")
        return str(meta.get("id", "")) if isinstance(meta, dict) else ""


def read_train(path: Path) -> dict[str, Any]:
    """A TTOBench train as :class:`~railmpc.scenario.schema.TrainSpec` fields (no delays)."""
    doc = _Doc(path)
    q = doc.quantity
    mass = q("mass", "mass")
    out: dict[str, Any] = {
        "mass_kg": mass,
        "rotating_mass_factor": q("rho", "fraction", required=False, minimum=None) or 0.0,
        "davis_a_n": q("rolling resistance r0", "force", minimum=None),
        "davis_b_n_per_mps": q("rolling resistance r1", "davis1", minimum=None),
        "davis_c_n_per_mps2": q("rolling resistance r2", "davis2", minimum=None),
        "traction": {
            "kind": "constant_power",
            "max_force_n": q("max traction force", "force"),
            "power_w": q("max traction power", "power"),
        },
        "max_speed_mps": q("max speed", "speed"),
    }
    for key in ("rolling resistance r0", "rolling resistance r1", "rolling resistance r2", "rho"):
        entry = doc.data.get(key)
        if isinstance(entry, dict) and isinstance(entry.get("value"), int | float) and entry["value"] < 0:
            raise doc.fail(key, f"must not be negative, got {entry['value']!r}")
    regen_force = q("max reg braking force", "force", minimum=None)
    regen_power = q("max reg braking power", "power", minimum=None)
    pn = q("max pn braking force", "force", required=False, minimum=None) or 0.0
    for key, value in (("max reg braking force", regen_force), ("max reg braking power", regen_power), ("pn", pn)):
        if value is not None and value < 0:
            raise doc.fail(key if key != "pn" else "max pn braking force", "must not be negative")
    if regen_force and regen_power:
        out["regen_max_force_n"] = regen_force
        out["regen_power_w"] = regen_power
    elif pn <= 0:
        raise doc.fail("max reg braking force", "the train has no brake (no electric and no pneumatic braking force)")
    else:
        out["max_braking_force_n"] = pn
    out["pneumatic_max_force_n"] = pn
    for key, name in (("max acceleration", "max_acceleration_mps2"), ("max deceleration", "max_deceleration_mps2")):
        value = q(key, "acceleration", required=False)
        if value is not None:
            out[name] = value
    for key, name in (("efficiency traction", "traction_efficiency"), ("efficiency reg brake", "regen_efficiency")):
        value = q(key, "fraction", required=False)
        if value is not None:
            if value > 1.0:
                raise doc.fail(key, f"an efficiency above 100 % ({100 * value:g} %)")
            out[name] = value
    length = q("length", "length", required=False)
    if length is not None:
        out["length_m"] = length
    assert mass is not None  # required above
    inertia = mass * (1.0 + out["rotating_mass_factor"])
    lo, hi = PLAUSIBLE_ACCEL_MPS2
    forces = (
        ("max traction force", out["traction"]["max_force_n"]),
        ("max reg braking force", regen_force or 0.0),
        ("max pn braking force", pn),
    )
    for key, force in forces:
        if force == 0.0 and key != "max traction force":
            continue  # a brake the train does not have
        a = force / inertia
        # a force above the train's comfort limit is capped by it (the FLIRT's 1220 kN
        # pneumatic brake, 9.1 m/s^2, acts as its 1.1 m/s^2), so only the lower bound applies
        comfort = out.get("max_acceleration_mps2" if key == "max traction force" else "max_deceleration_mps2")
        if not lo <= a <= (hi if comfort is None else max(hi, a)):
            entry = doc.data[key]
            raise doc.fail(
                key,
                f"{entry['value']} {entry['unit']} on a train of {mass / 1e3:g} t is {a:.3g} m/s^2, outside the "
                f"plausible {lo:g} to {hi:g} m/s^2 (a force in the wrong unit, N for kN or kN for N?)",
            )
    tunnels = doc.table("tunnel resistance", {"cross section": "area", "coefficient": "davis2"}, required=False)
    out["tunnel_resistance"] = [
        {"cross_section_m2": row[0], "coefficient_n_per_mps2": row[1]} for row in tunnels if None not in row
    ]
    return out


def read_track(path: Path) -> dict[str, Any]:
    """A TTOBench track as :class:`~railmpc.scenario.schema.TrackSpec` fields."""
    doc = _Doc(path)
    stops_entry = doc.data.get("stops")
    if not isinstance(stops_entry, dict) or not isinstance(stops_entry.get("values"), list):
        raise doc.fail("stops", 'expected {"unit": "m", "values": [...]}')
    factor = doc.factor(stops_entry.get("unit"), "length", "stops.unit")
    stops = [doc.number(x, f"stops[{i}]") * factor for i, x in enumerate(stops_entry["values"])]
    if len(stops) < 2:
        raise doc.fail("stops", "a track needs at least two stops (its start and its end)")
    if stops[0] != 0.0:
        raise doc.fail("stops[0]", f"the first stop must be at 0 m, got {stops[0]:g}")
    doc.increasing("stops", stops)
    length = stops[-1]
    limits = doc.table("speed limits", {"position": "length", "velocity": "speed"})
    if not limits:
        raise doc.fail("speed limits", "a track needs at least one speed limit")
    for i, (pos, v) in enumerate(limits):
        if pos is None or v is None:
            raise doc.fail(f"speed limits[{i}]", "a speed limit needs a position and a speed")
        if v <= 0:
            raise doc.fail(f"speed limits[{i}]", f"speed limit {v * 3.6:g} km/h must be above zero")
    grads = doc.table("gradients", {"position": "length", "slope": "slope"}, required=False) or [[0.0, 0.0]]
    curves = doc.table(
        "curvatures", {"position": "length", "radius at start": "length", "radius at end": "length"}, required=False
    )
    tunnels = doc.table("tunnels", {"position": "length", "length": "length", "cross section": "area"}, required=False)
    for key, rows in (("speed limits", limits), ("gradients", grads), ("curvatures", curves), ("tunnels", tunnels)):
        positions = [float(r[0]) if r[0] is not None else math.nan for r in rows]
        for i, pos in enumerate(positions):
            if not math.isfinite(pos):
                raise doc.fail(f"{key}[{i}].position", "a position is required")
            if pos >= length:
                raise doc.fail(f"{key}[{i}].position", f"{pos:g} m is not before the track end {length:g} m")
        doc.increasing(key, positions)
        if key != "tunnels" and rows and positions[0] != 0.0:
            raise doc.fail(f"{key}[0].position", f"the first section must start at 0 m, got {positions[0]:g}")

    def radius(r: float | None) -> float | None:
        return None if r is None or math.isinf(r) else r

    return {
        "length_m": length,
        "stops_m": stops,
        "speed_limits": [{"start_m": p, "limit_mps": v} for p, v in limits],
        "gradients": [{"start_m": p, "gradient_permille": g if g is not None else 0.0} for p, g in grads],
        "curvatures": [{"start_m": p, "radius_start_m": radius(a), "radius_end_m": radius(b)} for p, a, b in curves],
        "tunnels": [{"start_m": p, "length_m": n, "cross_section_m2": c} for p, n, c in tunnels],
    }


def read_journey(path: Path, track_id: str | None = None) -> list[dict[str, Any]]:
    """A TTOBench journey as ``ScheduleSpec.timing_points`` (the rules of its README are
    checked by the schema). ``track_id``: the track's id, which the journey must name."""
    doc = _Doc(path)
    meta = doc.data.get("metadata")
    assoc = meta.get("associated track") if isinstance(meta, dict) else None
    if track_id and assoc and assoc != track_id:
        raise doc.fail("metadata.associated track", f"the journey is for track {assoc!r}, not {track_id!r}")
    rows = doc.table(
        "timing points",
        {
            "position": "length",
            "lower time constraint": "time",
            "upper time constraint": "time",
            "lower speed constraint": "speed",
            "upper speed constraint": "speed",
        },
    )
    names = ("position_m", "earliest_s", "latest_s", "min_speed_mps", "max_speed_mps")
    out = []
    for i, row in enumerate(rows):
        if row[0] is None:
            raise doc.fail(f"timing points[{i}].position", "a position is required")
        out.append({n: v for n, v in zip(names, row, strict=True) if v is not None})
    return out


def track_id(path: Path) -> str:
    return _Doc(path).id
