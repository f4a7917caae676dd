"""The real-time mode's worker process: a re-solve past its deadline is abandoned (the
worker killed, a new one forked), and the answers are those of the formulation solving in
the loop's process, bit for bit, warm starts included, across a kill."""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import time

import numpy as np
import pytest

from railmpc import load_scenario
from railmpc.controllers.worker import SolveWorker, forking_available
from railmpc.formulations.base import Plan, PlanRequest, SolveResult, SolveStatus, TimePlan
from railmpc.formulations.nonconvex import NonconvexFormulation, NonconvexSettings
from railmpc.scenario.build import build
from railmpc.track import flat_track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train

pytestmark = pytest.mark.skipif(not forking_available(), reason="the worker needs fork")

HANG = -1.0  # a request from this position never finishes
RAISE = -2.0  # a request from this position raises


class _Counting:
    """A formulation whose answer is its state: the re-solves it has made, plus the
    planning mass in tonnes as a fraction (its warm state is the count)."""

    def __init__(self) -> None:
        self.count = 0
        self.mass_kg = 0.0

    def solve(self, request: PlanRequest) -> SolveResult:
        if request.s_m == HANG:
            time.sleep(3600.0)
        if request.s_m == RAISE:
            raise ValueError("no plan from here")
        self.count += 1
        return SolveResult(SolveStatus.OPTIMAL, None, 0.0, 0.0, self.count, self.count + self.mass_kg / 1e6)

    def set_mass(self, mass_kg: float) -> None:
        self.mass_kg = mass_kg

    def prepare_run(self, request: PlanRequest) -> None:
        pass

    def warm_state(self) -> object:
        return self.count

    def restore_warm_state(self, state: object) -> None:
        assert isinstance(state, int)
        self.count = state


def test_a_re_solve_not_done_by_its_deadline_is_abandoned_and_the_next_starts_from_the_last_answer() -> None:
    """A re-solve that never finishes is a time-out once its deadline has passed (the
    worker is killed); the worker forked after it starts from the state of the last answer
    and from the mass set; an error in the worker is raised in the loop's process, and a
    worker lost between re-solves fails the next one, which the spare then takes over."""
    w = SolveWorker(_Counting())
    ok = PlanRequest(0.0, 0.0, 0.0, deadline_s=None)
    assert [w.solve(ok).iterations for _ in range(2)] == [1, 2]
    w.set_mass(250e3)
    lost = w.solve(dataclasses.replace(ok, s_m=HANG, deadline_s=0.2))
    assert lost.status is SolveStatus.TIMEOUT and lost.plan is None and lost.budget_exceeded
    assert lost.solve_time_s >= 0.2 and w.restarts == 1
    after = w.solve(ok)
    assert after.iterations == 3 and after.objective == pytest.approx(3.25)
    with pytest.raises(ValueError, match="no plan from here"):
        w.solve(dataclasses.replace(ok, s_m=RAISE))
    assert w.solve(ok).iterations == 4  # the worker goes on after an error
    assert w._pool.active is not None
    os.kill(w._pool.active.pid, signal.SIGKILL)  # a worker lost between re-solves (not yet reaped)
    assert w.solve(ok).status is SolveStatus.FAILED and w.restarts == 2
    assert w.solve(ok).iterations == 5  # the spare, from the last answer
    w.close()
    assert not w._pool.living() and not w._pool.dead


def _nlp() -> NonconvexFormulation:
    train = Train(1.0, 0.1, 0.01, 0.001, TractionEnvelope(EnvelopeKind.CONSTANT, 1.0), 1.0, 0.2, 0.2)
    settings = NonconvexSettings(arrival_max_s=5000.0, budget_s=None)
    return NonconvexFormulation(train, flat_track(3000.0, 1000.0), 3000.0, 0.07, 0, "traction", settings)


def _along(plan: Plan | TimePlan, t_s: float, ahead: int) -> PlanRequest:
    """A re-plan from the plan's own state at ``t_s``, slightly off it (as a measured one)."""
    t, s, v = plan.nodes
    s_m, v_mps = float(np.interp(t_s, t, s)) + 0.5, float(np.interp(t_s, t, v)) * 0.99
    return PlanRequest(t_s, s_m, v_mps, intervals_ahead=ahead)


def _same(a: SolveResult, b: SolveResult) -> None:
    assert a.status is b.status and a.iterations == b.iterations and a.objective == b.objective
    assert a.plan is not None and b.plan is not None
    for x, y in zip(a.plan.nodes, b.plan.nodes, strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("kind", ["nonconvex", "convex"])
def test_the_worker_answers_as_the_formulation_in_the_loop_s_process_across_a_kill(kind: str) -> None:
    """The same re-plans, solved in the loop's process and by a worker that is killed
    between them (as at a deadline): the same plans to the bit, because the worker forked
    after the kill warm-starts from the last answer."""
    if kind == "nonconvex":
        here, there = _nlp(), SolveWorker(_nlp())
        first = PlanRequest(0.0, 0.0, 0.0, intervals_ahead=50)
    else:
        here, there = (build(load_scenario("thesis-tp1-min-time-2.8")).controller.formulation for _ in range(2))
        there = SolveWorker(there)
        first = PlanRequest(0.0, 0.0, 0.0)
    there.prepare_run(first)
    a, b = here.solve(first), there.solve(first)
    _same(a, b)
    plan = a.plan
    assert plan is not None
    t0, end = float(plan.nodes[0][0]), plan.end_s
    for i, share in enumerate((0.2, 0.45, 0.7)):
        if i == 1:
            there._lost(time.perf_counter(), SolveStatus.TIMEOUT)  # killed, as at a deadline
        a, b = (f.solve(_along(plan, t0 + share * (end - t0), 40)) for f in (here, there))
        _same(a, b)
    assert there.restarts == 1 and math.isfinite(b.objective)
    there.close()


def test_the_real_time_mode_without_fork_says_its_deadlines_hold_between_iterations_only(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Where no worker can be forked, the real-time mode solves in the run's process and
    warns that its deadlines are then held by the solvers' own checks only."""
    import railmpc.controllers.empc as empc

    monkeypatch.setattr(empc, "forking_available", lambda: False)
    spec = load_scenario("thesis-tp1-min-time-2.8")
    spec = spec.model_copy(update={"simulation": spec.simulation.model_copy(update={"compute_latency": "measured"})})
    with pytest.warns(RuntimeWarning, match="without fork"):
        built = build(spec)
    assert not isinstance(built.controller.formulation, SolveWorker)
