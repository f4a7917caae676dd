"""Shared test fixtures: the thesis Test Problem 1 train and track."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from railmpc import load_scenario
from railmpc.track import Track, flat_track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train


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


def short_tp3_data() -> dict:  # type: ignore[type-arg]
    """Thesis TP3 (equalised, Kalman) shortened to a 1.5 km trip, as a scenario dict."""
    data = load_scenario("thesis-tp3-min-time-equalize-kalman").model_dump(mode="json", exclude_none=True)
    data["track"]["length_m"] = data["schedule"]["destination_m"] = 1500.0
    data["schedule"]["arrival_max_s"] = 300.0
    data["controller"]["nodes"] = 61
    data.pop("reference", None)
    return data
