"""Failing solvers, lost readings, the safe stop and the overspeed guard.

The runs are the built-in ``short-2km-*`` scenarios (2 km, a 50 km/h restriction on a
climb, a descent into the stop; TTOBench's Beijing subway train), without noise unless a
test says otherwise, so each takes a few seconds.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from railmpc.closed_loop import simulate
from railmpc.controllers.fallback import FaultInjector
from railmpc.dynamics import Actuators, KinematicState, integrate
from railmpc.events import Events
from railmpc.history import CommandHistory
from railmpc.metrics import Metrics, compute_metrics
from railmpc.plant import Command, Measurement
from railmpc.predictor import Predictor
from railmpc.report.reproduce import OVERSPEED_MPS
from railmpc.scenario.build import build, make_train
from railmpc.scenario.builtins import BUILTINS
from railmpc.scenario.loader import scenario_from_dict

NOISE = ("sensor_position_var_m2", "sensor_speed_var_m2ps2", "process_accel_bound_mps2")


def _short(formulation: str, noise: bool = False, **sections: dict[str, Any]) -> dict[str, Any]:
    d = BUILTINS[f"short-2km-{formulation}"]()
    if not noise:
        for k in NOISE:
            d["simulation"][k] = 0.0
    for name, values in sections.items():
        d.setdefault(name, {}).update(values)
    return d


def _run(d: dict[str, Any], always_fail: bool = False) -> tuple[Metrics, Any]:
    b = build(scenario_from_dict(d, "test"))
    if always_fail:  # every re-solve fails: the safe stop must drive the whole trip
        faults = FaultInjector(0.5, "fail", 0, 2.0)
        faults.draw = lambda: "fail"  # type: ignore[method-assign]
        b.controller.faults = faults
    log = simulate(b.plant, b.controller, b.timeout_s, None, b.guard)
    sch = b.spec.schedule
    return compute_metrics(log, sch.destination_m, (sch.arrival_min_s, sch.arrival_max_s)), log


def test_the_fault_injector_fails_the_share_asked_for() -> None:
    """10 000 draws at 10 %: within four binomial standard deviations (0.3 %) of 10 %;
    ``mixed`` splits the faults about evenly; the same seed draws the same faults."""
    f = FaultInjector(0.1, "mixed", 7, 2.0)
    draws = [f.draw() for _ in range(10_000)]
    faults = [d for d in draws if d is not None]
    assert abs(len(faults) / 10_000 - 0.1) < 4 * math.sqrt(0.1 * 0.9 / 10_000)
    assert 0.4 < faults.count("fail") / len(faults) < 0.6
    g = FaultInjector(0.1, "mixed", 7, 2.0)
    assert [g.draw() for _ in range(10_000)] == draws
    with pytest.raises(ValueError):
        FaultInjector(1.0, "fail", 0, 2.0)


@pytest.mark.parametrize("formulation", ["convex", "nonconvex"])
def test_the_safe_stop_alone_drives_the_trip_and_stops_at_the_stop(formulation: str) -> None:
    """No re-solve ever gives a plan: the safe stop drives 2 km through the restriction
    and stops within the 0.3 m window, under every limit, inside the schedule."""
    m, _ = _run(_short(formulation), always_fail=True)
    assert m.status == "arrived" and abs(m.stop_error_m) <= 0.3, m
    assert m.max_overspeed_mps < 0.0 and m.lateness_s == 0.0
    assert m.fallback_events >= 1 and m.fallback_s > 0.9 * m.trip_time_s
    assert m.injected_faults == m.failed_solves > 0


@pytest.mark.parametrize(("formulation", "rate"), [("convex", 0.3), ("nonconvex", 0.2)])
def test_injected_faults_keep_the_last_plan_and_the_trip_whole(formulation: str, rate: float) -> None:
    """A share of re-solves fails or times out: the trip still stops within 0.3 m under
    every limit; the faults are counted, and their solve times left out of the timings."""
    m, log = _run(_short(formulation, noise=True, simulation={"solver_fault_rate": rate, "seed": 3}))
    assert m.status == "arrived" and abs(m.stop_error_m) <= 0.3, m
    assert m.max_overspeed_mps < 0.0
    injected = [r for r in log.solves if r.injected]
    assert m.injected_faults == len(injected) > 0
    assert {r.status.value for r in injected} == {"failed", "timeout"}
    # an injected time-out records the budget, which is not a computation: left out
    real = [r.solve_time_s for r in log.solves if not r.injected and r.status.value != "nothing_to_plan"]
    assert m.solve_time_max_s == max(real)


def test_lost_readings_are_bridged_never_passed_on() -> None:
    """A fifth of the readings is lost (NaN): none reaches a re-plan, the trip stops within
    0.3 m, and the count is reported."""
    d = _short("convex", noise=True, simulation={"measurement_loss_rate": 0.2, "seed": 1})
    m, log = _run(d)
    periods = log.t_s.size
    assert abs(m.measurements_lost / periods - 0.2) < 4 * math.sqrt(0.2 * 0.8 / periods)
    assert all(math.isfinite(r.s_pred_m) and math.isfinite(r.v_pred_mps) for r in log.solves)
    assert m.status == "arrived" and abs(m.stop_error_m) <= 0.3 and m.max_overspeed_mps < 0.0


def test_without_an_estimator_a_lost_reading_is_dead_reckoned_exactly() -> None:
    """The predictor's stand-in for a lost reading is the model rolled over the last
    period with the command issued: with the model as the plant it is the plant's state."""
    train = make_train(scenario_from_dict(_short("convex"), "t").train)
    from railmpc.scenario.build import make_track

    track = make_track(scenario_from_dict(_short("convex"), "t"))
    pred = Predictor(train, track, 0.1, 2)
    state, acts = KinematicState(0.0, 0.0, 0.0), Actuators.for_train(train)
    from railmpc.dynamics import fast_model

    fm = fast_model(train, track)
    for k in range(60):
        y = Measurement(state.t, state.s, state.v)
        cmd = Command(200e3 if k < 40 else 0.0, 0.0 if k < 40 else 100e3)
        pred.record(state.t, cmd)
        acts.issue(state.t, cmd.traction_n, cmd.braking_n)
        integrate(fm, state, acts, 0.1, 0.05)
        rolled = pred.roll_last_period(y)
        assert rolled.s == pytest.approx(state.s, abs=1e-9) and rolled.v == pytest.approx(state.v, abs=1e-9)


@pytest.mark.parametrize("formulation", ["convex", "nonconvex"])
def test_the_guard_never_acts_in_a_nominal_run(formulation: str) -> None:
    m, _ = _run(_short(formulation))
    assert m.guard_interventions == 0 and m.guard_s == 0.0
    assert m.max_overspeed_mps < 0.0


@pytest.mark.parametrize(
    ("error", "margin"),
    [
        ({"mass_error": 0.15}, {"mass_margin": 0.15, "delay_margin": 0.0}),
        ({"delay_error_s": 0.45}, {"mass_margin": 0.0, "delay_margin": 0.65}),
        ({"delay_error_s": 0.5}, {"mass_margin": 0.0, "delay_margin": 0.75}),
    ],
)
def test_the_guard_keeps_a_wrong_controller_under_the_limit(error: dict[str, float], margin: dict[str, float]) -> None:
    """A controller planning at the limits with a wrong model (a train 15 % heavier than it
    thinks, or delays 0.45 or 0.5 s longer) breaks the 50 km/h restriction by more than the
    reproduction allows (``OVERSPEED_MPS``; 0.22, 0.067 and 0.089 m/s); with the guard,
    given margins that cover the error (1.65 and 1.75 times the 0.7 s traction delay cover
    1.15 and 1.2 s), it does not. With delays 0.5 s longer a guard that saw the commands in
    flight with the model's delays ran 0.014 m/s over."""
    blind = {"speed_margin_mps": 0.0, "estimator": "none", "estimate_mass": False, "planning_mass_sigmas": 0.0}
    off, _ = _run(_short("convex", controller=blind, simulation=error, guard={"enabled": False}))
    on, log = _run(_short("convex", controller=blind, simulation=error, guard=margin))
    assert off.max_overspeed_mps > OVERSPEED_MPS and off.guard_interventions == 0
    assert on.max_overspeed_mps <= 0.0 and on.guard_interventions > 0
    assert log.guard is not None and np.count_nonzero(log.guard) * 0.1 == pytest.approx(on.guard_s)


def test_a_mode_channel_takes_the_delay_of_the_mode_it_switches_from() -> None:
    """Braking after coasting acts after 1.5 s, braking straight after traction after
    3.5 s; an episode keeps its delay to its release; no command overtakes another."""
    from railmpc.dynamics import Channel, ModeChannel

    trk, brk = Channel(0.7), ModeChannel(1.5, from_traction_s=3.5)
    brk.issue_after(0.0, 100.0, trk)  # coasting: nothing on or coming on the traction channel
    brk.issue_after(0.1, 120.0, trk)
    brk.issue_after(0.2, 0.0, trk)
    assert [a for a, _ in brk.queue] == pytest.approx([1.5, 1.6, 1.7])
    trk.issue(1.0, 50.0)  # traction comes on (still in its delay line at 1.1 s)
    brk.issue_after(1.1, 80.0, trk)
    brk.issue_after(1.2, 0.0, trk)
    assert [a for a, _ in brk.queue][3:] == pytest.approx([4.6, 4.7])
    brk.issue_after(1.3, 60.0, Channel(0.7))  # a new episode from coasting: queued behind the last
    assert brk.queue[-1][0] == pytest.approx(4.7)


def test_compensate_knows_the_mode_dependent_delay_a_constant_delay_controller_does_not() -> None:
    """Built-ins short-2km-mode-delays(-constant): braking 1.5 s after coasting, 3.5 s
    after traction (metro interface limits), at minimum time so that the braking follows
    the traction. Algorithm 2 with the mode-dependent model stops within 0.3 m; the same
    controller assuming the 1.5 s throughout overruns the stop by metres."""
    aware, _ = _run(BUILTINS["short-2km-mode-delays"]())
    blind, _ = _run(BUILTINS["short-2km-mode-delays-constant"]())
    assert aware.status == "arrived" and abs(aware.stop_error_m) <= 0.3, aware
    assert aware.max_overspeed_mps < 0.0
    assert blind.stop_error_m > 3.0, blind


class _FullTraction:
    """Blind to delays and limits: full traction until ``brake_at_m``, then full braking."""

    solves: list[Any] = []  # noqa: RUF012
    estimates: list[Any] = []  # noqa: RUF012
    events = Events()
    in_fallback = False

    def __init__(self, traction_n: float, braking_n: float, brake_at_m: float) -> None:
        self.f, self.b, self.brake_at_m, self.finished = traction_n, braking_n, brake_at_m, False

    def step(self, y: Measurement, history: CommandHistory) -> Command:
        self.finished = y.s >= self.brake_at_m
        return Command(0.0, self.b) if self.finished else Command(self.f, 0.0)

    def close(self) -> None:
        pass


def test_the_guard_reaches_as_far_as_a_brake_called_after_traction_takes() -> None:
    """Mode-dependent delays (braking 1.5 s after coasting, 3.5 s straight after
    traction): a controller that only ever asks for full traction runs at the 50 km/h
    restriction; the guard, counting the 3.5 s the brake takes after traction, keeps it
    under (counting 1.5 s it let the train 2.1 m/s over)."""
    from railmpc.guard import GuardSettings, OverspeedGuard
    from railmpc.plant import Plant
    from railmpc.scenario.build import make_track

    spec = scenario_from_dict(BUILTINS["short-2km-mode-delays"](), "test")
    train, track, sim = make_train(spec.train), make_track(spec), spec.simulation
    plant = Plant(train, track, sim.period_s, sim.substeps)
    guard = OverspeedGuard(train, track, sim.period_s, sim.substeps, GuardSettings(), 0.0)
    blind = _FullTraction(train.traction.max_force_n, train.max_braking_force_n, 1500.0)
    log = simulate(plant, blind, 300.0, None, guard)
    assert guard.interventions > 0
    assert log.max_overspeed_mps <= 0.0 and log.both_applied_s == 0.0


def test_the_guard_brakes_no_harder_than_it_must() -> None:
    """With full traction on for a second, 20 m before the 50 km/h restriction: at
    13.5 m/s cutting the traction is enough and the guard applies no brake; at 13.9 m/s
    it brakes; far from the restriction full traction passes."""
    from railmpc.guard import GuardSettings, OverspeedGuard
    from railmpc.scenario.build import make_track

    spec = scenario_from_dict(_short("nonconvex"), "test")
    train, track, sim = make_train(spec.train), make_track(spec), spec.simulation
    full = Command(train.traction.max_force_n, 0.0)

    history = CommandHistory()
    for k in range(10):
        history.append(k * sim.period_s, full, full)

    def guard_after_a_second_of_traction(y: Measurement) -> Command:
        guard = OverspeedGuard(train, track, sim.period_s, sim.substeps, GuardSettings(), 0.0)
        return guard.supervise(y, full, history)

    assert guard_after_a_second_of_traction(Measurement(1.0, 780.0, 13.5)) == Command(0.0, 0.0)
    braked = guard_after_a_second_of_traction(Measurement(1.0, 780.0, 13.9))
    assert braked.traction_n == 0.0 and braked.braking_n > 0.0
    assert guard_after_a_second_of_traction(Measurement(1.0, 100.0, 5.0)) == full


def test_the_guard_leaves_a_noisy_run_on_its_plan_alone() -> None:
    """Thesis noise on the first Beijing section, convex controller: the plans keep the
    margin the guard needs (its tolerance and 2 + 3 standard deviations of its estimate,
    0.205 m/s) and the guard does not act: energy and stop as with the guard off. With
    the plans 0.1 m/s under the limits it braked 3 times and the run took 22 % more
    energy."""
    from railmpc.journey import section_spec
    from railmpc.planning.sections import scenario_sections
    from railmpc.scenario import load_scenario
    from railmpc.scenario.build import plan_speed_margin

    def section(guard: bool) -> Any:
        d = load_scenario("beijing-yizhuang-journey").model_dump(mode="json", exclude_none=True)
        d["simulation"].update(dict.fromkeys(NOISE, 0.1))
        ctl = d["controller"]
        for k in ("mileposts", "w_dctrl", "energy_at"):
            ctl.pop(k)
        ctl.update(formulation="convex", delay_mode="equalize", nodes=151, w_rho=1000.0, w_e=100.0, estimator="kalman")
        d["guard"] = {"enabled": guard}
        spec = scenario_from_dict(d, "test")
        sec = scenario_sections(spec)[0]
        return section_spec(spec, 0, sec, sec.from_m, sec.depart_s)

    on_spec = section(True)
    assert plan_speed_margin(on_spec) == pytest.approx(0.205, abs=1e-3)
    off, _ = _run(section(False).model_dump(mode="json", exclude_none=True))
    on, _ = _run(on_spec.model_dump(mode="json", exclude_none=True))
    assert on.guard_interventions == 0 and on.max_overspeed_mps < 0.0
    assert abs(on.energy_kwh / off.energy_kwh - 1.0) < 0.02 and abs(on.stop_error_m - off.stop_error_m) < 0.1
