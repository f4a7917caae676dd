"""The plant against analytic physics and an independent integrator (scipy's solve_ivp)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from railmpc.dynamics import KinematicState
from railmpc.plant import Command, Plant
from railmpc.track import PiecewiseConstant, Track, flat_track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train


def _moving(plant: Plant, v0: float) -> Plant:
    plant.state = KinematicState(0.0, 0.0, v0, moving=True, departed=True)
    return plant


def test_cruise_traction_equals_resistance(train: Train, track: Track) -> None:
    """On a level track, traction equal to C(v0) holds the speed: s = v0 t exactly."""
    v0 = 12.0
    f = float(train.resistance(v0))
    assert f < float(train.max_traction(v0))
    plant = _moving(Plant(replace(train, traction_delay_s=0.0), track, 0.1, 4), v0)
    for _ in range(1000):
        plant.advance(Command(f, 0.0))
    assert plant.state.v == pytest.approx(v0, abs=1e-9)
    assert plant.state.s == pytest.approx(v0 * 100.0, abs=1e-6)
    assert plant.monitor.energy_j == pytest.approx(f * v0 * 100.0, rel=1e-9)  # P = F v


def test_braking_distance_v2_over_2b() -> None:
    """No resistance, constant braking b: the train stops after v0^2 / (2 b) in v0 / b."""
    env = TractionEnvelope(EnvelopeKind.CONSTANT, 1.0)
    tr = Train(2.0, 0.0, 0.0, 0.0, env, max_braking_force_n=3.0)
    b = 3.0 / 2.0
    v0 = 15.0
    plant = _moving(Plant(tr, flat_track(1000.0, 50.0), 0.07, 4), v0)
    while not plant.at_rest_after_departure:
        plant.advance(Command(0.0, 3.0))
    assert plant.state.s == pytest.approx(v0**2 / (2 * b), abs=1e-9)
    assert plant.state.stopped_at_s == pytest.approx(v0 / b, abs=1e-9)


def test_full_traction_matches_solve_ivp(train: Train) -> None:
    """Full traction from rest up a grade, the plant's RK4 against scipy's adaptive RK45."""
    grade = 0.002  # sine of the slope
    track = Track(10000.0, PiecewiseConstant((0.0,), (grade,)), PiecewiseConstant((0.0,), (100.0,)))
    tr = replace(train, traction_delay_s=0.0, braking_delay_s=0.0)
    plant = Plant(tr, track, 0.07, 4)
    for _ in range(1000):
        plant.advance(Command(10.0, 0.0))  # far above the envelope: the envelope binds

    def rhs(_t: float, y: np.ndarray) -> list[float]:
        v = y[1]
        return [v, float(tr.max_traction(v)) - float(tr.resistance(v)) - 9.80665 * grade]

    ref = solve_ivp(rhs, (0.0, 70.0), [0.0, 0.0], rtol=1e-11, atol=1e-11)
    assert plant.state.t == pytest.approx(70.0)
    assert plant.state.v == pytest.approx(ref.y[1, -1], abs=1e-4)
    assert plant.state.s == pytest.approx(ref.y[0, -1], abs=1e-3)


def test_command_acts_after_its_delay(train: Train, track: Track) -> None:
    """A traction step issued at t = 0 moves the train only from t = delay on."""
    plant = Plant(train, track, 0.07, 4)
    times = []
    while plant.state.t < 5.0:
        plant.advance(Command(1.25, 0.0))
        times.append((plant.state.t, plant.state.v))
    moving = [t for t, v in times if v > 0]
    assert moving[0] == pytest.approx(2.8 + 0.07, abs=1e-9)  # first period after the delay
    assert all(v == 0.0 for t, v in times if t <= 2.8 + 1e-9)


def test_no_rolling_back_on_an_uphill() -> None:
    """At rest on an uphill with no traction the train stays put (it never rolls back)."""
    env = TractionEnvelope(EnvelopeKind.CONSTANT, 1.0)
    tr = Train(1.0, 0.01, 0.0, 0.0, env, 1.0)
    track = Track(1000.0, PiecewiseConstant((0.0,), (0.02,)), PiecewiseConstant((0.0,), (30.0,)))
    plant = Plant(tr, track, 0.1, 4)
    for _ in range(100):
        plant.advance(Command(0.0, 0.0))
    assert plant.state.s == 0.0 and plant.state.v == 0.0
    assert not plant.state.departed


def test_never_both_channels_with_a_single_signed_command(train: Train, track: Track) -> None:
    plant = Plant(train, track, 0.07, 4)
    for k in range(600):
        plant.advance(Command(1.0, 0.0) if k < 300 else Command(0.0, 1.0))
    assert plant.monitor.both_applied_s == 0.0


def test_field_weakening_envelope_values() -> None:
    """Eq. 3.3.1 with the thesis Sec. 8.2.3 values: U = 1.25, P = 12.5, k_P = 12.5."""
    env = TractionEnvelope(EnvelopeKind.FIELD_WEAKENING, 1.25, power_w=12.5, field_weakening_speed_mps=12.5)
    v = np.array([0.0, 5.0, 10.0, 11.0, 12.5, 20.0])
    expected = [1.25, 1.25, 1.25, 12.5 / 11.0, 1.0, 12.5 * 12.5 / 400.0]
    np.testing.assert_allclose(env.max_force(v), expected)


def test_rate_limited_traction_ramps_exactly() -> None:
    """Rate limit mu on a traction step: F(t) = mu t until the command is reached, so with
    no resistance v(t) = mu t^2 / (2 m) while ramping and the impulse is exact after it."""
    env = TractionEnvelope(EnvelopeKind.CONSTANT, 10.0)
    mu, m, target = 0.2, 2.0, 1.0  # reaches the command after 5 s
    tr = Train(m, 0.0, 0.0, 0.0, env, 1.0, traction_rate_limit_n_per_s=mu)
    plant = Plant(tr, flat_track(10000.0, 100.0), 0.07, 4)
    plant.advance(Command(target, 0.0))
    for _ in range(round(3.5 / 0.07) - 1):
        plant.advance(Command(target, 0.0))
    assert plant.state.v == pytest.approx(mu * 3.5**2 / (2 * m), abs=1e-12)
    for _ in range(100):  # to t = 10.5 s: ramp ends at 5 s, impulse = target (t - 2.5)
        plant.advance(Command(target, 0.0))
    assert plant.state.t == pytest.approx(10.5)
    assert plant.state.v == pytest.approx(target * (10.5 - 2.5) / m, abs=1e-12)
