"""Creeping on to the stop after stopping short (railmpc.controllers.creep)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import short_tp3_data, tp1_train
from railmpc import run
from railmpc.controllers.creep import plan_creep
from railmpc.plant import Command, Plant
from railmpc.predictor import Predictor
from railmpc.scenario.loader import ScenarioError, load_scenario, scenario_from_dict
from railmpc.track import flat_track

T = 0.07


@pytest.mark.parametrize("gap_m", [0.3, 1.0, 12.0])
def test_a_creep_reaches_its_target_on_a_perfect_model(gap_m: float) -> None:
    """From rest with the holding brake on (1.4/2.8 s delays, 0.2 N/s ramps), the creep's
    commands drive a plant with the controller's own model to the target, without ever
    applying traction and braking together."""
    train = replace(
        tp1_train(),
        traction_delay_s=1.4,
        braking_delay_s=2.8,
        traction_rate_limit_n_per_s=0.2,
        braking_rate_limit_n_per_s=0.2,
    )
    track = flat_track(2000.0, 100.0)
    start, target = 1000.0, 1000.0 + gap_m
    plant = Plant(train, track, T, 4, start_m=start)
    pred = Predictor(train, track, T, 4)
    hold = Command(0.0, 1.25)
    last = Command(0.0, 0.0)
    for _ in range(120):  # the holding brake ramps on and arrives
        cmd = hold.slewed(last, 0.2 * T, exclusive=True)
        y = plant.measure()
        pred.record(y.t, cmd)
        plant.advance(cmd)
        last = cmd
    y = plant.measure()
    plan = plan_creep(pred, y.t, y.s, target, last, T, 0.2, 1.25)
    assert plan is not None
    assert plan.predicted_m == pytest.approx(target, abs=1e-3)
    while plant.state.t < plan.end_s:
        y = plant.measure()
        cmd = plan.command(y.t).slewed(last, 0.2 * T, exclusive=True)
        pred.record(y.t, cmd)
        plant.advance(cmd)
        last = cmd
    assert not plant.state.moving
    assert plant.state.s == pytest.approx(target, abs=1e-3)
    assert plant.monitor.both_applied_s == 0.0


def _short_heavy_resistance(estimator: str) -> object:
    """A 1.5 km TP3 trip, no noise, the true Davis resistance 50 % above the model's."""
    data = short_tp3_data()
    data["controller"]["estimator"] = estimator
    if estimator == "none":
        for key in ("estimate_mass", "planning_mass_sigmas"):
            data["controller"].pop(key, None)
    sim = data["simulation"]
    sim.update(sensor_position_var_m2=0.0, sensor_speed_var_m2ps2=0.0, process_accel_bound_mps2=0.0, davis_error=0.5)
    return scenario_from_dict(data, "short, heavy resistance")


@pytest.mark.parametrize("estimator", ["none", "kalman"])
def test_a_train_that_stops_short_creeps_on_to_the_stop(estimator: str) -> None:
    """The model underrates the resistance by a third, so the train first comes to rest
    well short of the stop; creeping (aimed further after a creep that fell short) ends
    it within the stop tolerance."""
    res = run(_short_heavy_resistance(estimator))  # type: ignore[arg-type]
    log, m = res.log, res.metrics
    moving = np.flatnonzero(log.v_mps > 0.5)
    first_rest = moving[0] + int(np.flatnonzero(log.v_mps[moving[0] :] == 0.0)[0])
    assert m.target_position_m - log.s_m[first_rest] > 0.25  # it did stop short
    assert m.status == "arrived"
    assert m.creeps >= 1
    assert abs(m.stop_error_m) <= 0.25
    assert m.max_overspeed_mps < 0.0
    assert m.both_applied_s == 0.0


def test_plans_aimed_short_stop_short_and_creep_on_to_the_mark() -> None:
    """With ``aim_short_m`` the plans end that far short (the first stop, on a perfect
    model, is there) and the creep brings the train to the stop itself."""
    data = short_tp3_data()
    data["controller"].update(estimate_mass=False, planning_mass_sigmas=0.0, aim_short_m=0.6)
    data["simulation"].update(sensor_position_var_m2=0.0, sensor_speed_var_m2ps2=0.0, process_accel_bound_mps2=0.0)
    m = run(scenario_from_dict(data, "aimed short")).metrics
    assert m.first_stop_error_m == pytest.approx(-0.6, abs=0.05)
    assert m.creeps == 1 and not m.creep_failed
    assert abs(m.stop_error_m) < 0.05
    assert m.both_applied_s == 0.0


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("delay_mode", "ignore", "aim_short_m needs a delay-aware controller"),
        ("aim_short_m", 4.9, None),  # within the field's bound: valid on a long trip
    ],
)
def test_aim_short_is_validated(field: str, value: object, message: str | None) -> None:
    data = short_tp3_data()
    data["controller"].update(aim_short_m=0.3, estimator="none")
    for key in ("estimate_mass", "planning_mass_sigmas"):
        data["controller"].pop(key, None)
    data["controller"][field] = value
    if message is None:
        scenario_from_dict(data, "x")
        return
    with pytest.raises(ScenarioError, match=message):
        scenario_from_dict(data, "x")


def test_aim_short_must_leave_a_trip() -> None:
    data = short_tp3_data()
    data["track"]["length_m"] = data["schedule"]["destination_m"] = 8.0
    data["controller"]["aim_short_m"] = 4.0
    with pytest.raises(ScenarioError, match="aim_short_m = 4 m is not short of a 8 m trip"):
        scenario_from_dict(data, "x")


def test_an_arrival_allowance_must_leave_a_window() -> None:
    data = short_tp3_data()
    data["schedule"].update(arrival_min_s=100.0, arrival_max_s=120.0)
    data["controller"]["arrival_allowance_s"] = 20.0
    with pytest.raises(ScenarioError, match="arrival_allowance_s = 20 s leaves no arrival window"):
        scenario_from_dict(data, "x")


def test_a_train_left_short_with_no_creep_to_take_it_on_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    """When no creep reaches the stop (here: the creep planner finds none), the run says so
    in its metrics instead of passing off the short stop as a finished trip."""
    import railmpc.controllers.filters.creep as creep

    monkeypatch.setattr(creep, "plan_creep", lambda *args, **kwargs: None)
    data = short_tp3_data()
    data["controller"].update(estimate_mass=False, planning_mass_sigmas=0.0, aim_short_m=0.6)
    data["simulation"].update(sensor_position_var_m2=0.0, sensor_speed_var_m2ps2=0.0, process_accel_bound_mps2=0.0)
    m = run(scenario_from_dict(data, "no creep")).metrics
    assert m.stop_error_m == pytest.approx(-0.6, abs=0.05)
    assert m.creeps == 0 and m.creep_failed


@pytest.mark.slow
def test_a_train_whose_plan_ended_before_it_stopped_still_creeps_on() -> None:
    """TP4-A equalised with the filter, seed 0: the plan (its end predicted a delay ahead)
    is over 3 s before the train stops 0.45 m short, and the trip would end as it stops,
    before its estimate reads at rest. With an estimator the controller waits for the
    estimate to read at rest, and creeps on. A whole 10 km row (about a minute), so it runs
    with ``-m slow``; the whole reproduction's regression holds this row's stop to 2 cm of
    its creep's +0.06 m as well."""
    m = run(load_scenario("thesis-tp4a-min-time-equalize-kalman")).metrics
    assert m.first_stop_error_m < -0.3  # the short stop this is about
    assert m.creeps >= 1 and not m.creep_failed
    assert abs(m.stop_error_m) <= 0.3


@pytest.mark.parametrize(
    ("moved_m", "lo_m", "hi_m"), [(-0.05, 100.0, 100.0), (0.15, 100.05, 100.4), (0.3, 100.0, 100.0)]
)
def test_a_creep_that_fell_short_aims_the_next_further_one_that_went_backwards_does_not(
    monkeypatch: pytest.MonkeyPatch, moved_m: float, lo_m: float, hi_m: float
) -> None:
    """The last creep was predicted to take the train 0.3 m, and the mean of the noisy rest
    readings (0.15 m either side) says it went ``moved_m``, to 0.4 m short of the stop.
    Half the way predicted: the next aims further past the stop, at most twice as far (the
    readings' noise tempers it). All of it: at the stop. Backwards: a train creeps forwards,
    the readings moved and not the train, and the next aims at the stop (learnt from, it
    aimed 1.2 m past it)."""
    import railmpc.controllers.filters.creep as cf
    from railmpc.controllers.creep import CreepPlan
    from railmpc.controllers.filters.creep import CreepFilter
    from railmpc.controllers.final_approach import FinalApproach
    from railmpc.plant import Measurement

    aims: list[float] = []
    monkeypatch.setattr(cf, "plan_creep", lambda pred, t0, s0, target, *a: aims.append(target))
    creep = CreepFilter(FinalApproach(destination_m=100.0), None, 0.1, None, 1e5)
    creep._moved = True
    start = 99.6 - moved_m
    creep.plan = CreepPlan(0.0, start, 0.1, 0, 1.0, 1.0, 1.0, 5.0, start + 0.3)
    for k in range(30):  # the train rests after the creep, read with noise
        creep.track_rest(Measurement(10.0 + 0.1 * k, 99.6 + 0.15 * (-1) ** k, 0.0), plan_done=True)
    creep.consider(Measurement(12.9, 99.6, 0.0), None, Command(0.0, 1e5), stuck=True)  # type: ignore[arg-type]
    assert len(aims) == 1 and lo_m - 1e-9 <= aims[0] <= hi_m + 1e-9, aims


def test_an_estimated_crawl_is_not_a_rest() -> None:
    """An estimated speed of 0.04 m/s is a train crawling on its plan's last traction, not
    one at rest (at rest the Kalman estimate reads at most about 0.01 m/s): a creep planned
    from rest on top of such a crawl overshot the stop. A raw reading of 0.04 m/s, whose
    noise is larger, still counts as at rest."""
    from railmpc.controllers.filters.creep import CreepFilter
    from railmpc.controllers.final_approach import FinalApproach
    from railmpc.estimation import KalmanEstimator, KalmanSettings
    from railmpc.plant import Measurement

    train = tp1_train()
    kalman = KalmanEstimator(train, flat_track(200.0, 20.0), 0.1, 2, KalmanSettings(), 0.0)
    for estimator, v, at_rest in [(kalman, 0.04, False), (kalman, 0.01, True), (None, 0.04, True)]:
        creep = CreepFilter(FinalApproach(destination_m=100.0), estimator, 0.1, None, 1e5)
        for k in range(30):
            creep.track_rest(Measurement(0.1 * k, 99.6, v), plan_done=True)
        assert creep.at_rest() is at_rest, (estimator, v)
        assert creep.settled(2.9) is at_rest
