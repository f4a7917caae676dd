"""Output places: checked before any work, nothing deleted or overwritten that railmpc did
not write, and results that reach a writer are plain Python values."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import railmpc.reproduction
from railmpc.cli import app
from railmpc.outputs import MANIFEST, OutputError, check_output_place, read_manifest
from railmpc.plain import json_text, plain

runner = CliRunner()
DATA = Path(__file__).parent / "data"


def _no_work(*args: object, **kwargs: object) -> None:
    raise AssertionError("the command started its work before checking its output place")


@pytest.fixture
def no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any computation the commands would start raises: an output check must come first."""
    for target in (
        "railmpc.api.simulate",
        "railmpc.reproduction._execute",
        "railmpc.montecarlo._execute",
        "railmpc.planning.api.min_running_times",
        "railmpc.planning.api.plan_scenario",
        "railmpc.sweep.run_sweep",
    ):
        monkeypatch.setattr(target, _no_work)


COMMANDS = (
    ["run", "thesis-tp1-min-time-2.8"],
    ["run", "beijing-yizhuang-journey"],
    ["montecarlo", "thesis-tp4-min-time-kalman", "--seeds", "2"],
    ["reproduce", "thesis", "--only", "*tp1-min-time-2.8"],
    ["runtime", "thesis-tp1-min-time-2.8"],
    ["plan", "thesis-tp1-min-time-2.8"],
    ["sweep", str(Path(__file__).parents[1] / "examples" / "sweep-tp1-delays.toml")],
)


def _one_line_exit_2(res: object) -> str:
    assert res.exit_code == 2, res.output  # type: ignore[attr-defined]
    lines = res.stderr.strip().splitlines()  # type: ignore[attr-defined]
    assert len(lines) == 1 and "Traceback" not in res.output, res.output  # type: ignore[attr-defined]
    return str(lines[0])


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: " ".join(c[:2]))
@pytest.mark.parametrize("place", ["file", "inside-file", "proc"])
def test_unusable_output_place_is_refused_before_work(
    cmd: list[str], place: str, tmp_path: Path, no_work: None
) -> None:
    afile = tmp_path / "afile"
    afile.write_text("mine\n")
    out = {"file": afile, "inside-file": afile / "sub", "proc": Path("/proc/railmpc-test/out")}[place]
    res = runner.invoke(app, [*cmd, "--out", str(out)])
    line = _one_line_exit_2(res)
    assert "--out" in line and str(out) in line
    assert afile.read_text() == "mine\n"


def test_reproduce_keeps_a_users_folder(tmp_path: Path, no_work: None) -> None:
    """A non-empty folder that is not an earlier reproduction is refused and left whole;
    an existing file is never turned into a folder."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me\n")
    res = runner.invoke(app, ["reproduce", "thesis", "--only", "*tp1-min-time-2.8", "--out", str(out)])
    assert "earlier output" in _one_line_exit_2(res)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    afile = tmp_path / "afile"
    afile.write_text("keep me too\n")
    res = runner.invoke(app, ["reproduce", "thesis", "--only", "*tp1*", "--out", str(afile), "--force"])
    _one_line_exit_2(res)
    assert afile.read_text() == "keep me too\n"


def test_reproduce_replaces_its_own_output_whole(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An earlier reproduction is replaced whole; a user's folder only with --force."""

    recorded = json.loads((DATA / "thesis-kpis.json").read_text())["cases"]

    def fake_rows(names: list[str], fig_dir: Path, jobs: int) -> object:  # the recorded rows, no runs
        for n in names:
            yield {"name": n, **recorded[n]}

    monkeypatch.setattr(railmpc.reproduction, "_execute", fake_rows)
    out = tmp_path / "rep"
    args = ["reproduce", "thesis", "--only", "*tp1-min-time-2.8", "--out", str(out)]
    first = runner.invoke(app, args)
    assert first.exit_code in (0, 1), first.output
    assert (out / "kpis.json").is_file() and (out / MANIFEST).is_file()
    (out / "table.md").write_text("stale\n")
    again = runner.invoke(app, args)
    assert again.exit_code in (0, 1), again.output
    assert (out / "table.md").read_text() != "stale\n"
    (out / "notes.txt").write_text("mine\n")
    assert runner.invoke(app, args).exit_code == 2
    assert (out / "notes.txt").is_file()
    forced = runner.invoke(app, [*args, "--force"])
    assert forced.exit_code in (0, 1), forced.output
    assert not (out / "notes.txt").exists()


def test_run_overwrites_only_what_railmpc_wrote(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text("my own metrics\n")
    with pytest.raises(OutputError, match=r"metrics\.json"):
        check_output_place(out, ("metrics.json", "trajectory.csv"))
    check_output_place(out, ("metrics.json",), force=True)
    (out / "metrics.json").unlink()
    (out / "other.txt").write_text("untouched\n")
    check_output_place(out, ("metrics.json",))
    from railmpc.api import staged

    with staged(out) as (work, names):
        names.append(work / "metrics.json")
        (work / "metrics.json").write_text("{}\n")
    assert read_manifest(out) == {"metrics.json": "run"}
    check_output_place(out, ("metrics.json",))  # its own file now
    assert (out / "other.txt").read_text() == "untouched\n"


def test_plain_turns_numpy_values_into_python_ones() -> None:
    x = {
        "i": np.int64(3),
        "b": np.bool_(True),
        "f": np.float64(0.5),
        "nan": np.float64("nan"),
        "arr": np.array([1.0, math.inf]),
        "nested": [(np.int32(1), {"k": np.float32(2.0)})],
    }
    p = plain(x, finite=True)
    assert p == {"i": 3, "b": True, "f": 0.5, "nan": None, "arr": [1.0, None], "nested": [[1, {"k": 2.0}]]}
    assert type(p["i"]) is int and type(p["b"]) is bool and type(p["f"]) is float
    assert json.loads(json_text(x)) == p


def test_noisy_journey_writes_its_results(tmp_path: Path) -> None:
    """A short journey with the Kalman filter, mass estimation, thesis noise and a spread of
    true masses runs through the CLI and writes a metrics.json of plain numbers."""
    scen = tmp_path / "journey.toml"
    shutil.copy(DATA / "short-noisy-journey.toml", scen)
    out = tmp_path / "out"
    res = runner.invoke(app, ["run", str(scen), "--out", str(out), "--no-figures", "--json"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["sections_run"] == 2 and json.loads(res.stdout) == metrics
    assert isinstance(metrics["stops_within_0_3_m"], int) and isinstance(metrics["sections"][0]["on_time"], bool)


def test_an_interrupted_campaign_may_be_run_again_into_its_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A campaign stopped after its first run leaves that run in results/; it is railmpc's,
    so the same command may write into that folder again without --force."""
    import railmpc.montecarlo as mc
    from railmpc.scenario import load_scenario

    def interrupted(data: object, seeds: range, jobs: int) -> object:
        yield {"seed": seeds[0], "status": "arrived", "stop_error_m": 0.0, "error": ""}
        raise KeyboardInterrupt

    monkeypatch.setattr(mc, "_execute", interrupted)
    out = tmp_path / "mc"
    with pytest.raises(KeyboardInterrupt):
        mc.run_campaign(load_scenario("thesis-tp1-min-time-2.8"), 2, out, jobs=1)
    assert len(list((out / "results").glob("part-*.parquet"))) == 1
    check_output_place(out, mc.MONTECARLO_FILES)


def test_the_files_checked_before_a_command_are_the_files_it_writes(tmp_path: Path) -> None:
    """What run, runtime and plan write (their manifests) is among the names the CLI
    checks before the work: a file they add without naming it would be overwritten
    unchecked."""
    from railmpc.api import RUN_FILES
    from railmpc.planning.api import PLAN_FILES, RUNTIME_FILES

    scen = tmp_path / "short.toml"
    text = runner.invoke(app, ["scenarios", "--show", "thesis-tp1-min-time-2.8"]).stdout
    text = text.replace("length_m = 10000.0", "length_m = 2000.0").replace(
        "destination_m = 10000.0", "destination_m = 2000.0"
    )
    scen.write_text(text.replace("nodes = 401", "nodes = 81"))
    for cmd, names in (("run", RUN_FILES), ("runtime", RUNTIME_FILES), ("plan", PLAN_FILES)):
        out = tmp_path / cmd
        extra = ["--formulation", "nonconvex", "--intervals", "40"] if cmd == "plan" else []
        res = runner.invoke(app, [cmd, str(scen), "--out", str(out), *extra])
        assert res.exit_code == 0, res.output
        written = set(read_manifest(out))
        assert written and written <= set(names), (cmd, written - set(names))
        assert {p.name for p in out.iterdir()} - {MANIFEST} == written
