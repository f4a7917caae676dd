"""The predictor: zero delay is the identity; a perfect model predicts the plant exactly."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from railmpc.plant import Command, Measurement, Plant
from railmpc.predictor import Predictor
from railmpc.track import Track
from railmpc.train import Train


def _commands(n: int) -> list[Command]:
    """A varied command sequence: traction ramps, coasting, braking pulses."""
    rng = np.random.default_rng(7)
    out = []
    for k in range(n):
        if k < 200:
            out.append(Command(1.25 * min(1.0, k / 50), 0.0))
        elif k % 40 < 20:
            out.append(Command(float(rng.uniform(0.2, 1.0)), 0.0))
        else:
            out.append(Command(0.0, float(rng.uniform(0.0, 0.5))))
    return out


def test_zero_horizon_is_the_identity(train: Train, track: Track) -> None:
    pred = Predictor(train, track, 0.07, 4)
    y = Measurement(12.3, 456.7, 8.9)
    st = pred.predict(y, 0.0)
    assert (st.t, st.s, st.v) == (y.t, y.s, y.v)


@pytest.mark.parametrize("delay", [0.07, 2.8, 7.0, 1.33])
def test_perfect_model_predicts_the_plant_exactly(train: Train, track: Track, delay: float) -> None:
    """At every period, the prediction over the delay equals the plant's state a delay later.

    1.33 s is not a multiple of T_S = 0.07 s: commands then arrive mid-period.
    """
    tr = replace(train, traction_delay_s=delay, braking_delay_s=delay)
    plant = Plant(tr, track, 0.07, 4)
    pred = Predictor(tr, track, 0.07, 4)
    cmds = _commands(600)
    predictions = {}
    history = {}
    for k, cmd in enumerate(cmds):
        y = plant.measure()
        history[k] = (y.t, y.s, y.v)
        if k % 25 == 0:
            p = pred.predict(y, delay)
            predictions[k] = (p.t, p.s, p.v)
        pred.record(y.t, cmd)
        plant.advance(cmd)
    steps = round(delay / 0.07)
    checked = 0
    for k, (t, s, v) in predictions.items():
        if abs(steps * 0.07 - delay) < 1e-9 and k + steps in history:
            assert history[k + steps] == pytest.approx((t, s, v), abs=1e-9)
            checked += 1
    if abs(steps * 0.07 - delay) >= 1e-9:  # off-grid delay: compare with the plant advanced by hand
        y = plant.measure()
        p = pred.predict(y, delay)
        ref = Plant(tr, track, 0.07, 4)
        ref.state, ref.actuators = plant.state.copy(), plant.actuators.copy()
        from railmpc.dynamics import fast_model, integrate

        integrate(fast_model(tr, track), ref.state, ref.actuators, delay, 0.07 / 4)
        assert (p.s, p.v) == pytest.approx((ref.state.s, ref.state.v), abs=1e-9)
        checked += 1
    assert checked > 0


def test_wrong_model_mispredicts(train: Train, track: Track) -> None:
    """Sanity: with a 10 % heavier model the prediction is measurably off (the test above can fail)."""
    plant = Plant(train, track, 0.07, 4)
    pred = Predictor(train.with_mass_factor(1.1), track, 0.07, 4)
    cmds = _commands(400)
    for cmd in cmds[:300]:
        pred.record(plant.state.t, cmd)
        plant.advance(cmd)
    p = pred.predict(plant.measure(), 2.8)
    for cmd in cmds[300:340]:
        plant.advance(cmd)
    assert abs(p.v - plant.state.v) > 1e-3
