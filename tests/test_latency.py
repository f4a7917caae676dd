"""Computing time inside the loop (``simulation.compute_latency``): a re-plan started at t
acts from t + L; the predictor foresees the commands issued meanwhile; a re-solve past its
deadline is abandoned; and runs that charge no wall clock give the same KPIs on a busy
machine as on an idle one."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from railmpc import load_scenario, run
from railmpc.controllers.latency import ComputeLatency, LatencyMode
from railmpc.formulations.base import SolveResult
from railmpc.metrics import Metrics
from railmpc.plant import Command, Plant
from railmpc.predictor import Predictor
from railmpc.scenario import ScenarioSpec, build
from railmpc.track import Track
from railmpc.train import Train


def _with(name: str, controller: dict | None = None, simulation: dict | None = None) -> ScenarioSpec:  # type: ignore[type-arg]
    spec = load_scenario(name)
    return spec.model_copy(
        update={
            "controller": spec.controller.model_copy(update=controller or {}),
            "simulation": spec.simulation.model_copy(update=simulation or {}),
        }
    )


def test_upcoming_commands_are_predicted_exactly(train: Train, track: Track) -> None:
    """Predicting over five upcoming commands and then the delay gives, to 1e-9, the state
    the plant reaches when it is sent those commands (a perfect model)."""
    tr = replace(train, traction_delay_s=1.4, braking_delay_s=1.4)
    plant, pred = Plant(tr, track, 0.07, 4), Predictor(tr, track, 0.07, 4)
    for k in range(300):  # a past the delay lines hold
        y = plant.measure()
        cmd = Command(1.0 if k < 250 else 0.0, 0.0 if k < 250 else 0.4)
        pred.record(y.t, cmd)
        plant.advance(cmd)
    y = plant.measure()
    upcoming = [Command(0.0, 0.2 * i) for i in range(5)]
    p = pred.predict(y, 1.4, upcoming)
    for cmd in upcoming:
        plant.advance(cmd)
    for _ in range(20):  # 1.4 s at 0.07 s; what is sent now no longer acts before then
        plant.advance(Command(0.0, 0.0))
    end = plant.measure()
    assert (p.t, p.s, p.v) == pytest.approx((end.t, end.s, end.v), abs=1e-9)


@pytest.mark.parametrize("periods", [1, 5])
def test_a_budget_latency_run_plans_from_the_state_it_will_reach(periods: int) -> None:
    """With a latency of L periods every re-plan starts from the state predicted for L
    periods and the delay after its measurement; noise-free with a perfect model that is
    the state the train reaches then (within 1e-6: the loop's periods are summed in
    floating point); and the run still stops on the mark, on time, under every limit."""
    spec = _with("thesis-tp1-min-time-2.8", {"compute_periods": periods}, {"compute_latency": "budget"})
    res = run(spec)
    m, log = res.metrics, res.log
    assert abs(m.stop_error_m) <= 0.3 and m.lateness_s == 0.0 and m.max_overspeed_mps < 0.0
    assert m.both_applied_s == 0.0
    delay = spec.train.traction_delay_s
    lead = periods * spec.simulation.period_s + delay
    checked = 0
    for rec in log.solves:
        assert rec.t_pred_s == pytest.approx(rec.t_s + lead, abs=1e-9)
        k = int(np.argmin(np.abs(log.t_s - rec.t_pred_s)))
        if abs(log.t_s[k] - rec.t_pred_s) < 1e-6 and log.v_mps[k] > 0.5:
            assert rec.s_pred_m == pytest.approx(log.s_m[k], abs=1e-6)
            checked += 1
    assert checked > 20


def test_a_re_solve_past_its_deadline_is_abandoned(monkeypatch: pytest.MonkeyPatch) -> None:
    """In the real-time mode a re-solve whose wall time passes its deadline is abandoned
    and counted (its overrun too); the plan in force goes on and the train still stops on
    the mark. Every fifth re-solve is made to report 0.5 s against a 0.21 s deadline (a
    wall time the test sets, so that no clock decides it)."""
    spec = _with("thesis-tp1-min-time-2.8", {"compute_periods": 3}, {"compute_latency": "measured"})
    built = build(spec)
    f = built.controller.formulation
    original = f.solve
    calls = {"n": 0}

    def slow(request):  # type: ignore[no-untyped-def]
        out = original(request)
        calls["n"] += 1
        return dataclasses.replace(out, solve_time_s=0.5) if calls["n"] % 5 == 0 and calls["n"] > 1 else out

    monkeypatch.setattr(f, "solve", slow)
    from railmpc.closed_loop import simulate
    from railmpc.metrics import compute_metrics

    log = simulate(built.plant, built.controller, built.timeout_s, None, built.guard)
    sch = spec.schedule
    m = compute_metrics(log, sch.destination_m, (sch.arrival_min_s, sch.arrival_max_s), built.true_train.mass_kg)
    missed = [r for r in log.solves if r.overrun_s > 0]
    assert m.deadline_misses == len(missed) == calls["n"] // 5 and m.deadline_misses > 0
    assert m.max_overrun_s == pytest.approx(0.5 - 3 * spec.simulation.period_s)
    assert abs(m.stop_error_m) <= 0.3 and m.max_overspeed_mps < 0.0


def test_latency_of_a_budget() -> None:
    """The default latency is the budget rounded up to whole periods; none charges none."""
    assert ComputeLatency.of("budget", None, 0.2, 0.07).periods == 3
    assert ComputeLatency.of("measured", None, 0.14, 0.07).periods == 2
    assert ComputeLatency.of("budget", 4, 2.0, 0.07).periods == 4
    assert ComputeLatency.of("none", 4, 2.0, 0.07).periods == 0
    lat = ComputeLatency(LatencyMode.MEASURED, 2, 0.07)
    assert lat.overrun_s(SolveResult(None, None, 0.2, 0.2, 0, 0.0)) == pytest.approx(0.06)  # type: ignore[arg-type]


def _kpis(m: Metrics) -> tuple[float, ...]:
    return (m.stop_error_m, m.trip_time_s, m.energy_j, m.max_overspeed_mps, float(m.solves), float(m.failed_solves))


def test_a_run_charged_no_wall_clock_gives_the_same_kpis_under_load() -> None:
    """Algorithm 2 with a 10 ms wall-clock budget, which its re-solves would pass if the
    wall clock limited them: in the deterministic mode only the iteration limit does (none
    is stopped by the clock), and the same run with two CPU-bound processes beside it gives
    the same KPIs to 1e-9."""
    spec = _with("thesis-tp2-min-time-short", {"solve_budget_s": 0.01})
    first = run(spec).metrics
    assert first.budget_exceeded == 0  # no re-solve was stopped by the wall clock
    alone = _kpis(first)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        loaded = _kpis(run(spec).metrics)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert loaded == pytest.approx(alone, abs=1e-9, rel=0.0)
