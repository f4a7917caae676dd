"""One physics, written three ways: the scalar force model the plant and the predictor
integrate (:class:`railmpc.dynamics.ForceModel`), the vectorised :class:`railmpc.train.Train`
(the planners, the convex template, the metrics) and the nonconvex problem's CasADi
expressions (:class:`railmpc.formulations.nonconvex.model.NlpModel`). Property tests over
random trains, tracks and states: they agree wherever they model the same thing.

The CasADi model is smooth where the others step: static friction ``A tanh(v / 0.05)``
and gradient steps ``tanh((s - start) / 2 m)``. Away from them (v >= 1 m/s, 20 m from a
change of gradient) those differ from a step by under ``1e-8`` relative, so the
comparison there holds to ``1e-7``."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railmpc.dynamics import ForceModel
from railmpc.formulations.nonconvex import NonconvexSettings
from railmpc.formulations.nonconvex.model import NlpModel
from railmpc.track import PiecewiseConstant, Track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train

SETTINGS = settings(max_examples=150, deadline=None, derandomize=True)  # the same examples every run


@st.composite
def envelopes(draw: st.DrawFn) -> TractionEnvelope:
    kind = draw(st.sampled_from(list(EnvelopeKind)))
    cap = draw(st.floats(5e4, 5e5))
    if kind is EnvelopeKind.CONSTANT:
        return TractionEnvelope(kind, cap)
    if kind is EnvelopeKind.QUADRATIC:
        r0 = draw(st.floats(0.5, 1.0)) * cap
        return TractionEnvelope(kind, cap, coefficients=(r0, -draw(st.floats(0.0, 0.05)) * cap / 10, 0.0))
    if kind is EnvelopeKind.TABLE:
        forces = sorted((draw(st.floats(0.1, 1.0)) * cap for _ in range(4)), reverse=True)
        return TractionEnvelope(kind, max(forces), speeds_mps=(0.0, 10.0, 20.0, 40.0), forces_n=tuple(forces))
    power = draw(st.floats(0.5e6, 5e6))
    if kind is EnvelopeKind.CONSTANT_POWER:
        return TractionEnvelope(kind, cap, power_w=power)
    return TractionEnvelope(kind, cap, power_w=power, field_weakening_speed_mps=draw(st.floats(15.0, 30.0)))


@st.composite
def trains(draw: st.DrawFn) -> Train:
    mass = draw(st.floats(5e4, 5e5))
    regen = draw(st.booleans())
    return Train(
        mass_kg=mass,
        davis_a_n=draw(st.floats(0.0, 5e3)),
        davis_b_n_per_mps=draw(st.floats(0.0, 200.0)),
        davis_c_n_per_mps2=draw(st.floats(0.0, 20.0)),
        traction=draw(envelopes()),
        max_braking_force_n=draw(st.floats(5e4, 5e5)),
        rotating_mass_factor=draw(st.floats(0.0, 0.15)),
        regen_max_force_n=draw(st.floats(2e4, 3e5)) if regen else None,
        regen_power_w=draw(st.floats(1e6, 5e6)) if regen and draw(st.booleans()) else None,
        pneumatic_max_force_n=draw(st.floats(0.0, 2e5)) if regen else 0.0,
    )


@st.composite
def tracks(draw: st.DrawFn) -> Track:
    n = draw(st.integers(1, 4))
    starts = sorted({0.0, *(draw(st.floats(100.0, 4900.0)) for _ in range(n - 1))})
    sines = [draw(st.floats(-0.03, 0.03)) for _ in starts]
    return Track(5000.0, PiecewiseConstant(tuple(starts), tuple(sines)), PiecewiseConstant((0.0,), (30.0,)))


@SETTINGS
@given(trains(), st.floats(0.0, 40.0))
def test_the_scalar_model_has_the_trains_envelope_and_brake(train: Train, v: float) -> None:
    fm = ForceModel(train, _flat())
    assert fm.max_traction(v) == pytest.approx(float(train.max_traction(np.array([v]))[0]), rel=1e-12)
    assert fm.max_braking(v) == pytest.approx(float(train.max_braking(np.array([v]))[0]), rel=1e-12)


@SETTINGS
@given(trains(), tracks(), st.floats(0.0, 5000.0), st.floats(0.1, 40.0), st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_the_scalar_acceleration_is_newtons_law_on_the_trains_forces(
    train: Train, track: Track, s: float, v: float, trk_share: float, brk_share: float
) -> None:
    """a = (min(F_trk, F_max(v)) - min(F_brk, B(v)) - R(v) + G(s)) / m_inertial."""
    fm = ForceModel(train, track)
    f_trk, f_brk = trk_share * 1.2 * train.traction.max_force_n, brk_share * 1.2 * train.max_braking_force_n
    a, applied = fm.accel(s, v, f_trk, f_brk)
    vv, ss = np.array([v]), np.array([s])
    trk = min(f_trk, float(train.max_traction(vv)[0])) if f_trk > 0 else 0.0
    brk = min(f_brk, float(train.max_braking(vv)[0]))
    force = trk - brk - float(train.resistance(vv)[0]) + float(track.grade_force(ss, train.mass_kg)[0])
    assert applied == pytest.approx(trk, rel=1e-12)
    assert a == pytest.approx(force / train.inertial_mass_kg, rel=1e-9, abs=1e-12)


@SETTINGS
@given(trains(), tracks(), st.floats(0.0, 5000.0), st.floats(1.0, 40.0), st.floats(-1.0, 1.0))
def test_the_casadi_acceleration_is_the_scalar_one_away_from_its_smoothing(
    train: Train, track: Track, s: float, v: float, share: float
) -> None:
    """The NLP's acceleration (per unit of inertial mass, a signed force within the
    envelope and the brake) is the plant's, away from static friction and gradient steps."""
    starts = np.asarray(track.gradient.starts_m)
    if np.min(np.abs(starts[1:] - s), initial=math.inf) < 20.0:
        s = float(s + 40.0) if s + 40.0 < 5000.0 else float(s - 40.0)
        if np.min(np.abs(starts[1:] - s), initial=math.inf) < 20.0:
            return
    fm = ForceModel(train, track)
    vv = np.array([v])
    f = share * (float(train.max_traction(vv)[0]) if share > 0 else float(train.max_braking(vv)[0]))
    expected, _ = fm.accel(s, v, max(f, 0.0), max(-f, 0.0))
    nm = NlpModel(train.per_unit_mass(), track, 0.0, 5000.0, NonconvexSettings())
    m = train.inertial_mass_kg
    got = float(ca.evalf(nm.accel(ca.DM(v), ca.DM(s), ca.DM(f / m), ca.DM(1.0))))
    assert got == pytest.approx(expected, rel=1e-7, abs=1e-9)


@SETTINGS
@given(trains(), st.floats(1.0, 40.0))
def test_the_casadi_traction_constraint_is_the_envelope(train: Train, v: float) -> None:
    """The NLP's traction constraints hold just under the envelope and fail just over it
    (the cap is a bound of its own; the constraints carry the speed-dependent part)."""
    nm = NlpModel(train.per_unit_mass(), _flat(), 0.0, 5000.0, NonconvexSettings())
    m = train.inertial_mass_kg
    f_max = float(train.max_traction(np.array([v]))[0]) / m
    cap = train.traction.max_force_n / m

    def holds(f: float) -> bool:
        return all(float(ca.evalf(c)) <= 1e-12 for c in nm.traction_cons(ca.DM(f), ca.DM(v)))

    assert holds(f_max * (1 - 1e-6))
    if f_max < cap * (1 - 1e-6):  # the speed-dependent part binds: just over it fails
        assert not holds(f_max * (1 + 1e-6))


def _flat() -> Track:
    return Track(5000.0, PiecewiseConstant((0.0,), (0.0,)), PiecewiseConstant((0.0,), (30.0,)))
