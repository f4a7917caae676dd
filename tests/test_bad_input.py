"""Bad input is refused at load with one line naming the file, the field and the problem
(exit 2, no traceback), and the help texts keep their units and defaults."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

import pytest
import tomli_w
import typer
from typer.testing import CliRunner

from railmpc import load_scenario
from railmpc.cli import app
from railmpc.scenario import ScenarioError
from railmpc.scenario.schema import PERIOD_RANGE_S
from railmpc.scenario.ttobench import resolve

runner = CliRunner()


def _data(name: str = "thesis-tp1-min-time-2.8") -> dict[str, Any]:
    data = load_scenario(name).model_dump(mode="json", exclude_none=True)
    data.pop("reference", None)
    return data


def _write(tmp_path: Path, data: dict[str, Any], name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(tomli_w.dumps(data))
    return path


def _refused(args: list[str]) -> str:
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    return str(lines[0])


def test_a_train_too_weak_to_move_is_refused(tmp_path: Path) -> None:
    data = _data()
    data["train"]["davis_a_n"] = 2.0  # above the 1.327 N of full traction at standstill (1 kg)
    path = _write(tmp_path, data)
    for cmd in (["run", str(path), "--check"], ["plan", str(path)], ["runtime", str(path)]):
        line = _refused(cmd)
        assert str(path) in line and "train.traction" in line and "cannot move" in line


@pytest.mark.parametrize("period", [1e-6, 5000.0, 0.0])
def test_implausible_control_periods_are_refused(tmp_path: Path, period: float) -> None:
    data = _data()
    data["simulation"]["period_s"] = period
    path = _write(tmp_path, data)
    line = _refused(["run", str(path), "--check"])
    assert "simulation.period_s" in line and str(path) in line


def test_a_run_of_very_many_periods_is_warned_of(tmp_path: Path) -> None:
    data = _data()
    data["simulation"]["period_s"] = PERIOD_RANGE_S[0]
    data["simulation"]["timeout_s"] = 2e4  # 2e7 periods
    res = runner.invoke(app, ["run", str(_write(tmp_path, data)), "--check"])
    assert res.exit_code == 0, res.output
    assert "warning" in res.stderr and "2e+07 control periods" in res.stderr


@pytest.mark.parametrize(("field", "unit"), [("max traction force", "N"), ("max reg braking force", "N")])
def test_a_ttobench_force_in_the_wrong_unit_is_refused(tmp_path: Path, field: str, unit: str) -> None:
    src = resolve("CN_Beijing_Subway", "trains", None)
    doc = json.loads(src.read_text())
    assert doc[field]["unit"] == "kN"
    doc[field]["unit"] = unit
    train = tmp_path / "train.json"
    train.write_text(json.dumps(doc))
    data = _data("short-2km-nonconvex")
    data["train"] = {"ttobench": str(train), "traction_delay_s": 0.7, "braking_delay_s": 1.5}
    line = _refused(["run", str(_write(tmp_path, data)), "--check"])
    assert str(train) in line and field in line and "m/s^2" in line


def test_a_train_force_in_the_wrong_unit_is_refused(tmp_path: Path) -> None:
    data = _data("short-2km-nonconvex")
    data["train"]["traction"]["max_force_n"] /= 1000.0
    path = _write(tmp_path, data)
    line = _refused(["run", str(path), "--check"])
    assert str(path) in line and "train.traction" in line


def test_a_running_time_needs_no_whole_number_of_periods(tmp_path: Path) -> None:
    """Delays 0.7 / 1.5 s are 11.4 periods of 0.07 s apart: a closed loop cannot take them,
    a running-time calculation (and an open-loop plan) has no period at all."""
    data = _data("short-2km-nonconvex")
    data["simulation"]["period_s"] = 0.07
    path = _write(tmp_path, data)
    assert "whole" in _refused(["run", str(path), "--check"])
    res = runner.invoke(app, ["runtime", str(path), "--out", str(tmp_path / "rt"), "--no-figures"])
    assert res.exit_code == 0, res.output


def test_a_byte_order_mark_is_accepted(tmp_path: Path) -> None:
    path = _write(tmp_path, _data())
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert load_scenario(path).name == "thesis-tp1-min-time-2.8"


def test_a_folder_given_as_scenario_is_named(tmp_path: Path) -> None:
    line = _refused(["run", str(tmp_path), "--check"])
    assert str(tmp_path) in line and "is a folder, not a TOML file" in line


@pytest.mark.parametrize(
    ("text", "key"),
    [('name = "a"\nname = "b"\n', "'name'"), ("[train]\nmass_kg = 1\nmass_kg = 2\n", "'train.mass_kg'")],
)
def test_a_duplicate_key_is_named(tmp_path: Path, text: str, key: str) -> None:
    path = tmp_path / "dup.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=re.escape(key)):
        load_scenario(path)


def test_a_journey_stop_that_is_no_station_is_refused(tmp_path: Path) -> None:
    src = Path(__file__).parent / "data" / "short-noisy-journey.toml"
    path = tmp_path / "j.toml"
    shutil.copy(src, path)
    path.write_text(path.read_text().replace("stops_m = [0.0, 600.0, 1200.0]", "stops_m = [0.0, 650.0, 1200.0]"))
    line = _refused(["run", str(path), "--check"])
    assert "timing_points[1].position_m" in line and "650" in line


def _commands(group: Any, prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    out: list[tuple[tuple[str, ...], Any]] = []
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            out += _commands(cmd, (*prefix, name))
        else:
            out.append(((*prefix, name), cmd))
    return out


def test_no_help_text_loses_its_brackets() -> None:
    root = typer.main.get_command(app)
    commands = _commands(root)
    assert len(commands) >= 7
    checked = 0
    for path, cmd in commands:
        res = runner.invoke(app, [*path, "--help"], terminal_width=400)
        assert res.exit_code == 0, res.output
        shown = " ".join(res.stdout.split())
        texts = [cmd.help or ""] + [getattr(p, "help", None) or "" for p in cmd.params]
        for text in texts:
            for bracket in re.findall(r"\[[^\]]*\]", text):
                assert " ".join(bracket.split()) in shown, (path, bracket)
                checked += 1
    assert checked >= 10


@pytest.mark.parametrize(("value", "hint"), [(1.06, "then write 0.06"), (3.0, "so 6 % of rotating mass is 0.06")])
def test_a_rotating_mass_factor_that_is_not_a_fraction_is_explained(tmp_path: Path, value: float, hint: str) -> None:
    """1.06, the convention of several TTOBench users (inertia = mass x 1.06), is refused
    with the fraction it means, not with a bare bound."""
    data = _data()
    data["train"]["rotating_mass_factor"] = value
    path = _write(tmp_path, data)
    line = _refused(["run", str(path), "--check"])
    assert str(path) in line and "train.rotating_mass_factor" in line and hint in line
    assert "is not a fraction" in line
