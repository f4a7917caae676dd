"""Computing time inside the loop (``simulation.compute_latency``): a re-plan started at t
acts from t + L; the predictor foresees the commands issued meanwhile; a re-solve past its
deadline is abandoned; and runs that charge no wall clock give the same KPIs on a busy
machine as on an idle one."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from conftest import shortened_data
from railmpc import load_scenario, run
from railmpc.controllers.latency import ComputeLatency, LatencyMode
from railmpc.formulations.base import PlanRequest, SolveResult, SolveStatus
from railmpc.formulations.nonconvex import NonconvexFormulation, NonconvexSettings
from railmpc.metrics import Metrics
from railmpc.plant import Command, Plant
from railmpc.predictor import Predictor
from railmpc.scenario import ScenarioSpec, build
from railmpc.scenario.loader import scenario_from_dict
from railmpc.track import Track, flat_track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train


def _with(
    scenario: str | ScenarioSpec,
    controller: dict | None = None,  # type: ignore[type-arg]
    simulation: dict | None = None,  # type: ignore[type-arg]
) -> ScenarioSpec:
    """``scenario`` (a built-in's name, or a spec) with those controller and simulation fields changed."""
    spec = load_scenario(scenario) if isinstance(scenario, str) else scenario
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
    """With a latency of L periods every re-plan after the departure plan starts from the
    state predicted for L periods and the delay after its measurement; noise-free with a
    perfect model that is the state the train reaches then (within 1e-6: the loop's
    periods are summed in floating point); and the run still stops on the mark, on time,
    under every limit. The departure plan, made at rest before the train has any, is
    charged no latency (it is computed while the train waits), so the run leaves at once.
    TP1 over 2 km (81 nodes)."""
    tp1 = scenario_from_dict(shortened_data("thesis-tp1-min-time-2.8", 2000.0, 1000.0, nodes=81), "TP1 over 2 km")
    spec = _with(tp1, {"compute_periods": periods}, {"compute_latency": "budget"})
    res = run(spec)
    m, log = res.metrics, res.log
    assert abs(m.stop_error_m) <= 0.3 and m.lateness_s == 0.0 and m.max_overspeed_mps < 0.0
    assert m.both_applied_s == 0.0
    delay = spec.train.traction_delay_s
    lead = periods * spec.simulation.period_s + delay
    checked = 0
    departure, *rest = log.solves
    assert departure.t_s == 0.0 and departure.t_pred_s == pytest.approx(delay, abs=1e-9)
    assert log.traction_cmd_n[0] > 0.0  # the first command is the departure plan's
    for rec in rest:
        assert rec.t_pred_s == pytest.approx(rec.t_s + lead, abs=1e-9)
        k = int(np.argmin(np.abs(log.t_s - rec.t_pred_s)))
        if abs(log.t_s[k] - rec.t_pred_s) < 1e-6 and log.v_mps[k] > 0.5:
            assert rec.s_pred_m == pytest.approx(log.s_m[k], abs=1e-6)
            checked += 1
    assert checked > 20


def test_a_re_solve_past_its_deadline_is_abandoned(monkeypatch: pytest.MonkeyPatch) -> None:
    """In the real-time mode a re-solve whose wall time passes its deadline is abandoned
    and counted (its overrun too); the plan in force goes on and the train still stops on
    the mark. TP1 over 2 km; every fifth re-solve is made to report 0.5 s against a 0.21 s
    deadline and the others 0.01 s, and the solver is given no wall-clock limit of its own
    (its deadline is tested below), so that no clock decides the run."""
    data = shortened_data("thesis-tp1-min-time-2.8", 2000.0, 1000.0, nodes=81)
    data["controller"]["compute_periods"] = 3
    data["simulation"]["compute_latency"] = "measured"
    spec = scenario_from_dict(data, "thesis-tp1-min-time-2.8 over 2 km, measured latency")
    built = build(spec)
    f = built.controller.formulation
    original = f.solve
    calls = {"n": 0}

    def timed(request: PlanRequest) -> SolveResult:
        out = original(dataclasses.replace(request, deadline_s=None))
        calls["n"] += 1
        return dataclasses.replace(out, solve_time_s=0.5 if calls["n"] % 5 == 0 and calls["n"] > 1 else 0.01)

    monkeypatch.setattr(f, "solve", timed)
    from railmpc.closed_loop import simulate
    from railmpc.metrics import compute_metrics

    log = simulate(built.plant, built.controller, built.timeout_s, None, built.guard)
    sch = spec.schedule
    m = compute_metrics(log, sch.destination_m, (sch.arrival_min_s, sch.arrival_max_s), built.true_train.mass_kg)
    departure, *rest = log.solves
    assert math.isnan(departure.deadline_s)  # made at rest before departure: no deadline
    assert all(r.deadline_s == pytest.approx(3 * spec.simulation.period_s) for r in rest)
    missed = [r for r in log.solves if r.overrun_s > 0]
    assert m.deadline_misses == len(missed) == calls["n"] // 5 and m.deadline_misses >= 10
    assert m.max_overrun_s == pytest.approx(0.5 - 3 * spec.simulation.period_s)
    assert abs(m.stop_error_m) <= 0.3 and m.max_overspeed_mps < 0.0


class _Clock:
    """Stands in for ``time.perf_counter``: one second later at every reading, so that the
    deadline tests do not depend on the machine's speed."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 1.0
        return self.t


def _nlp() -> NonconvexFormulation:
    train = Train(1.0, 0.1, 0.01, 0.001, TractionEnvelope(EnvelopeKind.CONSTANT, 1.0), 1.0, 0.2, 0.2)
    settings = NonconvexSettings(arrival_max_s=5000.0, budget_s=None)
    return NonconvexFormulation(train, flat_track(3000.0, 1000.0), 3000.0, 0.07, 0, "traction", settings)


def test_a_nonconvex_re_solve_stops_within_an_iteration_of_its_deadline(monkeypatch: pytest.MonkeyPatch) -> None:
    """IPOPT's iteration callback stops a re-solve once the clock passes its deadline: on
    a clock one second later at each reading (IPOPT reads it once an iteration), a 5.5 s
    deadline stops after at most six iterations a solve that takes more than ten without
    one; the re-solve is a time-out with no plan, reported as past its budget."""
    request = PlanRequest(0.0, 0.0, 0.0, intervals_ahead=50)
    free = _nlp().solve(request)
    assert free.status is SolveStatus.OPTIMAL and free.iterations > 10
    f = _nlp()
    f.prepare_run(request)  # built beforehand, as the real-time mode does before departure
    monkeypatch.setattr(time, "perf_counter", _Clock())
    res = f.solve(dataclasses.replace(request, deadline_s=5.5))
    assert res.status is SolveStatus.TIMEOUT and res.plan is None and res.budget_exceeded
    assert 1 <= res.iterations <= 6
    monkeypatch.undo()
    again = f.solve(request)  # the deadline was that solve's alone
    assert again.status is SolveStatus.OPTIMAL


def test_a_convex_re_solve_past_its_deadline_is_a_time_out(monkeypatch: pytest.MonkeyPatch) -> None:
    """The convex re-solve starts no Clarabel solve (nor its retry) past its deadline, and
    gives each the time that is left."""
    f = build(load_scenario("thesis-tp1-min-time-2.8")).controller.formulation
    request = PlanRequest(0.0, 0.0, 0.0)
    monkeypatch.setattr(time, "perf_counter", _Clock())
    res = f.solve(dataclasses.replace(request, deadline_s=0.5))
    assert res.status is SolveStatus.TIMEOUT and res.plan is None and res.budget_exceeded and res.iterations == 0
    monkeypatch.undo()
    assert f.solve(request).status is SolveStatus.OPTIMAL


def test_the_real_time_mode_builds_every_problem_size_before_departure() -> None:
    """Before the departure plan the real-time mode builds the NLP of every size tier the
    run's re-solves meet, so that none builds one against its deadline."""
    f = _nlp()
    f.prepare_run(PlanRequest(0.0, 0.0, 0.0, intervals_ahead=120))
    assert sorted(tier for tier, _ in f._solvers) == [25, 35, 50, 75, 100, 150]
    for ahead in (120, 90, 40, 3):
        f.prepare(max(ahead, f.min_tau_intervals))
    assert len(f._solvers) == 6  # none built in the run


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
    is stopped by the clock), and the same run with a CPU-bound process beside it (and the
    suite's other workers) gives the same KPIs to 1e-9. With 21 mileposts, not the built-in's
    41: each run takes half the time (6.7 s of CPU against 11.8 s)."""
    spec = _with("short-2km-nonconvex", {"solve_budget_s": 0.01, "mileposts": 21})
    first = run(spec).metrics
    assert first.budget_exceeded == 0  # no re-solve was stopped by the wall clock
    alone = _kpis(first)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])]
    try:
        loaded = _kpis(run(spec).metrics)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert loaded == pytest.approx(alone, abs=1e-9, rel=0.0)
