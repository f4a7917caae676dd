"""The Kalman filter and the mass estimate: the filter's covariance is the
error it makes, the mass is recovered from noisy motion, and noisy runs are
reproducible by seed."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import short_tp3_data
from railmpc import load_scenario, run
from railmpc.dynamics import KinematicState
from railmpc.estimation import KalmanEstimator, KalmanSettings
from railmpc.plant import Command, Disturbance, Plant
from railmpc.scenario.loader import scenario_from_dict
from railmpc.track import flat_track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train

T = 0.07
NOISE = Disturbance(position_var_m2=0.1, speed_var_m2ps2=0.1, accel_bound_mps2=0.1)


def test_covariance_matches_the_empirical_error_of_a_linear_case() -> None:
    """No resistance, no force, a train rolling at 10 m/s: s' = v, v' = w with w uniform
    in +-0.1 held per period, sensors with variance 0.1. The model is then linear and
    the filter's Q (0.1^2/3 held per period) and R are exact, so its covariance P must be
    the variance of the error it actually makes. Over 20 seeds x 1500 periods (after 300
    periods of settling) the errors are correlated over about 50 periods, i.e. about 500
    independent samples: a sample variance is then within 20 % (3 sigma) of the truth."""
    train = Train(1.0, 0.0, 0.0, 0.0, TractionEnvelope(EnvelopeKind.CONSTANT, 1.0), 1.0)
    track = flat_track(1e6, 100.0)
    errs, variances = [], []
    for seed in range(20):
        plant = Plant(train, track, T, 4, disturbance=Disturbance(0.1, 0.1, 0.1, seed))
        plant.state = KinematicState(0.0, 0.0, 10.0, moving=True, departed=True)
        kf = KalmanEstimator(train, track, T, 4, KalmanSettings(), start_m=0.0, start_v=10.0)
        for k in range(1800):
            y = plant.measure()
            est = kf.update(y)
            if k >= 300:
                errs.append((est.s - plant.state.s, est.v - plant.state.v))
                variances.append(np.diag(kf.P)[:2])
            cmd = Command(0.0, 0.0)
            kf.record(y.t, cmd)
            plant.advance(cmd)
    e = np.asarray(errs)
    empirical = e.var(axis=0)
    predicted = np.asarray(variances).mean(axis=0)
    assert np.all(np.abs(e.mean(axis=0)) < 3 * np.sqrt(empirical / 500))  # unbiased
    assert empirical == pytest.approx(predicted, rel=0.2)


def _accelerate_then_coast(plant: Plant, kf: KalmanEstimator) -> None:
    """Full traction (1 N) for 30 s, then 10 s of coasting, the filter following."""
    for k in range(round(40.0 / T)):
        y = plant.measure()
        kf.update(y)
        cmd = Command(1.0 if k * T < 30.0 else 0.0, 0.0)
        kf.record(y.t, cmd)
        plant.advance(cmd)


def test_mass_is_recovered_from_noisy_motion() -> None:
    """A train 5 % heavier than its model (Davis resistance, grade-free) accelerates at
    full traction for 30 s and coasts for 10 s, measured with the thesis's sensor noise
    and process noise. The filter's mass estimate ends within 1 % of the true mass."""
    model = Train(1.0, 0.1, 0.01, 0.001, TractionEnvelope(EnvelopeKind.CONSTANT, 1.0), 1.25)
    true = model.with_mass_factor(1.05)
    track = flat_track(1e5, 100.0)
    plant = Plant(true, track, T, 4, disturbance=Disturbance(0.1, 0.1, 0.1, seed=3))
    kf = KalmanEstimator(model, track, T, 4, KalmanSettings(estimate_mass=True), start_m=0.0)
    _accelerate_then_coast(plant, kf)
    assert kf.mass_kg == pytest.approx(1.05, rel=0.01)


def _short_noisy(seed: int) -> object:
    data = short_tp3_data()
    data["simulation"]["seed"] = seed
    return scenario_from_dict(data, "short noisy equalize")


def test_a_seed_reproduces_its_run_and_seeds_differ() -> None:
    """Everything but the wall-clock solve times is a function of the seed."""
    a, b, c = (run(_short_noisy(seed)).metrics.to_dict() for seed in (7, 7, 8))  # type: ignore[arg-type]
    same = [k for k in a if not k.startswith("solve_time")]
    assert {k: a[k] for k in same} == {k: b[k] for k in same}
    assert a["final_position_m"] != c["final_position_m"]
    assert a["status"] == c["status"] == "arrived"
    # the estimate when the final braking began is reported, and is near the truth
    assert abs(a["mass_estimate_at_braking_kg"] / a["true_mass_kg"] - 1.0) < 0.05


def test_the_planning_mass_is_the_estimate_plus_its_margin() -> None:
    """The planner's mass is the estimate plus ``planning_sigmas`` standard deviations of
    it, capped at 1 % of the nominal mass: at departure (prior sigma 10 %) the cap
    binds; after 40 s of noisy acceleration the estimate's own sigma sets the margin."""
    model = Train(1.0, 0.1, 0.01, 0.001, TractionEnvelope(EnvelopeKind.CONSTANT, 1.0), 1.25)
    track = flat_track(1e5, 100.0)
    plant = Plant(model, track, T, 4, disturbance=Disturbance(0.1, 0.1, 0.1, seed=5))
    kf = KalmanEstimator(model, track, T, 4, KalmanSettings(estimate_mass=True, planning_sigmas=2.0), start_m=0.0)
    assert kf.mass_sigma_kg == pytest.approx(0.1)
    assert kf.planning_mass_kg == pytest.approx(kf.mass_kg + 0.01)
    _accelerate_then_coast(plant, kf)
    sigma = kf.mass_sigma_kg
    assert 0.0 < 2.0 * sigma < 0.01  # the estimate has converged below the cap
    assert kf.planning_mass_kg == pytest.approx(kf.mass_kg + 2.0 * sigma)
    without = KalmanEstimator(model, track, T, 4, KalmanSettings(), start_m=0.0)
    assert without.planning_mass_kg == without.mass_kg == 1.0


def test_a_planning_margin_needs_the_mass_estimate() -> None:
    data = load_scenario("thesis-tp3-min-time-equalize-kalman").model_dump(mode="json", exclude_none=True)
    data["controller"]["estimate_mass"] = False
    with pytest.raises(ValueError, match="planning_mass_sigmas needs estimate_mass"):
        scenario_from_dict(data, "x")
