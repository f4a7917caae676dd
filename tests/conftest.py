"""Shared test fixtures: the thesis Test Problem 1 train and track, and short scenarios."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from railmpc import load_scenario
from railmpc.track import Track, flat_track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train


def short_tp1_scenario(tmp_path: Path, **changes: str) -> Path:
    """``short.toml`` in ``tmp_path``: the thesis TP1 scenario over 2 km (81 nodes), so a run
    takes seconds, with the text replacements ``changes`` (each must apply)."""
    from typer.testing import CliRunner

    from railmpc.cli import app

    res = CliRunner().invoke(app, ["scenarios", "--show", "thesis-tp1-min-time-2.8"])
    assert res.exit_code == 0
    text = res.stdout.replace("length_m = 10000.0", "length_m = 2000.0")
    text = text.replace("destination_m = 10000.0", "destination_m = 2000.0").replace("nodes = 401", "nodes = 81")
    for old, new in changes.items():
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "short.toml"
    path.write_text(text)
    return path


def tp1_train(delay_s: float = 2.8) -> Train:
    """Thesis Sec. 8.2.2 train (m = 1 kg)."""
    env = TractionEnvelope(EnvelopeKind.QUADRATIC, 1.25, coefficients=(1.327, -3.663e-2, 2.528e-4))
    return Train(1.0, 0.1, 0.01, 0.001, env, 1.25, traction_delay_s=delay_s, braking_delay_s=delay_s)


@pytest.fixture
def train() -> Train:
    return tp1_train()


@pytest.fixture
def track() -> Track:
    return flat_track(10000.0, 100.0)


def shortened_data(name: str, length_m: float, arrival_max_s: float, **controller: object) -> dict:  # type: ignore[type-arg]
    """The built-in ``name`` over its first ``length_m`` with the stop there, due within
    ``arrival_max_s``, with the ``controller`` fields changed (fewer nodes or mileposts), as
    a scenario dict without its thesis reference."""
    data = load_scenario(name).model_dump(mode="json", exclude_none=True)
    data["track"]["length_m"] = data["schedule"]["destination_m"] = length_m
    data["schedule"]["arrival_max_s"] = arrival_max_s
    data["controller"].update(controller)
    data.pop("reference", None)
    return data


def short_tp3_data() -> dict:  # type: ignore[type-arg]
    """Thesis TP3 (equalised, Kalman) shortened to a 1.5 km trip, as a scenario dict."""
    return shortened_data("thesis-tp3-min-time-equalize-kalman", 1500.0, 300.0, nodes=61)


def flirt_climb_data(formulation: str = "convex", comfort_limits: str = "total") -> dict:  # type: ignore[type-arg]
    """flirt-fribourg-bern's train (TTOBench's FLIRT, 1.1 m/s^2 both ways) over 3 km of a
    20 permille climb at 25 m/s, noise-free, at minimum time, as a scenario dict; the NLP
    (Algorithm 2, both delays compensated) prices |dF/dt| as the lines campaign does (at
    minimum time with no such price its force alternates between nodes at a cruise)."""
    d = load_scenario("flirt-fribourg-bern").model_dump(mode="json", exclude_none=True)
    d["name"] = "flirt-climb"
    d["train"]["comfort_limits"] = comfort_limits
    d["track"] = {
        "length_m": 3000.0,
        "gradients": [{"start_m": 0.0, "gradient_permille": 20.0}],
        "speed_limits": [{"start_m": 0.0, "limit_mps": 25.0}],
        "stops_m": [0.0, 3000.0],
    }
    d["schedule"] = {"origin_m": 0.0, "destination_m": 3000.0, "arrival_max_s": 200.0}
    d["controller"]["nodes"] = 201
    if formulation == "nonconvex":
        d["controller"].update(formulation="nonconvex", delay_mode="compensate", mileposts=41, w_dctrl=1e-5)
    return d
