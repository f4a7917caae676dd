"""The nonconvex time/tau NLP against an independent bang-bang computation and against the
convex formulation on the same delay-free problem."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from conftest import short_tp3_data
from railmpc.formulations.base import PlanRequest, SolveStatus, TimePlan
from railmpc.formulations.convex import ConvexFormulation, ConvexSettings
from railmpc.formulations.envelope_fit import fit_envelope
from railmpc.formulations.nonconvex import NonconvexFormulation, NonconvexSettings
from railmpc.scenario.loader import ScenarioError, scenario_from_dict
from railmpc.track import flat_track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train


def _nlp(train: Train, length: float, **kw: float) -> NonconvexFormulation:
    settings = NonconvexSettings(**{"arrival_max_s": 5000.0, **kw})  # type: ignore[arg-type]
    return NonconvexFormulation(train, flat_track(length, 1000.0), length, 0.07, 0, "traction", settings)


def _bang_bang_time(U: float, B: float, mu: float, length: float, mu_brake: float | None = None) -> float:
    """Minimum time from rest to rest over ``length`` with no resistance, traction <= U,
    braking <= B, |dF/dt| <= mu: ramp up, hold U, ramp U -> -B, hold -B until rest.
    With ``mu_brake`` the braking rises at that rate once the traction is off.
    The ramp-down start t1 is found by root-finding on the stopping position."""
    mb = mu if mu_brake is None else mu_brake

    def force(t: float, t1: float) -> float:
        if t < t1:
            return min(mu * t, U)
        top = min(mu * t1, U)
        t0 = t1 + top / mu  # traction off
        if t < t0:
            return top - mu * (t - t1)
        return max(-mb * (t - t0), -B)

    def stop(t1: float) -> tuple[float, float]:
        def rhs(t: float, y: np.ndarray) -> list[float]:
            return [y[1], force(t, t1)]

        def rest(t: float, y: np.ndarray) -> float:
            return y[1] if t > t1 else 1.0

        rest.terminal = True  # type: ignore[attr-defined]
        rest.direction = -1  # type: ignore[attr-defined]
        sol = solve_ivp(rhs, (0.0, 10 * t1 + 100), [0.0, 0.0], events=rest, rtol=1e-11, atol=1e-11, max_step=0.05)
        return float(sol.t_events[0][0]), float(sol.y_events[0][0][0])

    t1 = brentq(lambda x: stop(x)[1] - length, U / mu + 1e-3, 200.0, xtol=1e-10)
    return stop(t1)[0]


def test_min_time_matches_an_independent_bang_bang_with_rate_limits() -> None:
    U, B, mu, length = 1.0, 1.0, 0.5, 500.0
    train = Train(1.0, 0.0, 0.0, 0.0, TractionEnvelope(EnvelopeKind.CONSTANT, U), B, mu, mu)
    res = _nlp(train, length).solve(PlanRequest(0.0, 0.0, 0.0, intervals_ahead=200))
    assert res.status is SolveStatus.OPTIMAL and res.plan is not None
    expected = _bang_bang_time(U, B, mu, length)
    # trapezoidal dynamics with a first-order hold over 200 intervals: 0.1 % of the trip
    assert res.plan.arrival_s == pytest.approx(expected, rel=1e-3)
    assert res.plan.traction_n.max() <= U + 1e-6 and res.plan.braking_n.max() <= B + 1e-6


def _braking_rise(plan: TimePlan) -> np.ndarray:
    """The braking's rate of rise between a plan's knots where it already brakes (where the
    net force crosses zero the knot is the crossing, and the net force's rate applies)."""
    dt = np.maximum(np.diff(plan.knots_t), 1e-12)
    return (np.diff(plan.braking_n) / dt)[plan.braking_n[:-1] > 1e-6]


def test_a_braking_rate_reserve_ramps_the_braking_slower_until_the_stop_needs_more() -> None:
    """With ``braking_rate_reserve`` r the plan's braking rises at (1 - r) mu, checked
    against the independent bang-bang with that braking ramp; from a state where that
    ramp no longer stops the train in time the plan uses the full rate and still stops
    on the mark."""
    U, B, mu, length, r = 1.0, 1.0, 0.1, 500.0, 0.2
    train = Train(1.0, 0.0, 0.0, 0.0, TractionEnvelope(EnvelopeKind.CONSTANT, U), B, mu, mu)
    f = _nlp(train, length, braking_rate_reserve=r)
    res = f.solve(PlanRequest(0.0, 0.0, 0.0, intervals_ahead=200))
    assert res.status is SolveStatus.OPTIMAL and res.plan is not None
    p = res.plan
    assert p.arrival_s == pytest.approx(_bang_bang_time(U, B, mu, length, (1 - r) * mu), rel=1e-3)
    assert p.arrival_s > _bang_bang_time(U, B, mu, length) * (1 + 5e-3)  # the reserve costs time
    assert _braking_rise(p).max() <= (1 - r) * mu * (1 + 1e-2)
    # coasting at 4 m/s, 25 m from the stop: a braking ramp at 0.08 N/s needs 26.7 m, at
    # 0.1 N/s 23.9 m (ramping all the way to rest takes sqrt(2 v0 / mu) s over (2/3) v0 of that)
    assert (2 / 3) * 4.0 * np.sqrt(2 * 4.0 / ((1 - r) * mu)) > 25.0 > (2 / 3) * 4.0 * np.sqrt(2 * 4.0 / mu)
    res = f.solve(PlanRequest(100.0, length - 25.0, 4.0, intervals_ahead=200))
    assert res.ok and res.plan is not None
    q = res.plan
    assert q.s_m[-1] == pytest.approx(length, abs=1e-3)
    assert (1 - r) * mu * 1.05 < _braking_rise(q).max() <= mu * (1 + 1e-5)  # IPOPT tolerance


def test_tau_nlp_and_convex_agree_without_delays() -> None:
    """Thesis TP1 train (quadratic envelope, no rate limits), minimum time, delay-free: the
    position-domain SOCP and the tau-domain NLP give the same trip time and energy."""
    env = TractionEnvelope(EnvelopeKind.QUADRATIC, 1.25, coefficients=(1.327, -3.663e-2, 2.528e-4))
    train = Train(1.0, 0.1, 0.01, 0.001, env, 1.25)
    track = flat_track(10000.0, 100.0)
    nodes = np.linspace(0.0, 10000.0, 401)
    convex = ConvexFormulation(train, track, nodes, fit_envelope(env, 40.0), ConvexSettings(arrival_max_s=1000.0))
    cplan = convex.solve(PlanRequest(0.0, 0.0, 0.0)).plan
    assert cplan is not None
    c_energy = float(np.sum(np.maximum(cplan.force_n, 0.0) * np.diff(cplan.s_m)))
    nlp = _nlp(train, 10000.0, w_t=1.0, arrival_max_s=1000.0)
    res = nlp.solve(PlanRequest(0.0, 0.0, 0.0, intervals_ahead=400))
    assert res.plan is not None
    p = res.plan
    power = np.maximum(np.interp(p.t_nodes, p.knots_t, p.traction_n), 0.0) * p.v_mps
    n_energy = float(np.sum(0.5 * (power[1:] + power[:-1]) * np.diff(p.t_nodes)))
    # two discretisations of the same continuous problem (25 m intervals vs 400 FOH steps)
    assert p.arrival_s == pytest.approx(cplan.arrival_s, rel=2e-3)
    assert n_energy == pytest.approx(c_energy, rel=1e-2)


def test_a_solve_past_the_stop_has_nothing_to_plan() -> None:
    train = Train(1.0, 0.1, 0.0, 0.0, TractionEnvelope(EnvelopeKind.CONSTANT, 1.0), 1.0)
    res = _nlp(train, 1000.0).solve(PlanRequest(0.0, 1000.2, 0.5, intervals_ahead=25))
    assert res.status is SolveStatus.NOTHING_TO_PLAN


def test_the_budget_stops_a_solve_and_is_reported() -> None:
    train = Train(1.0, 0.1, 0.01, 0.001, TractionEnvelope(EnvelopeKind.CONSTANT, 1.0), 1.0, 0.2, 0.2)
    f = _nlp(train, 10000.0, budget_s=1e-4)
    res = f.solve(PlanRequest(0.0, 0.0, 0.0, intervals_ahead=200))
    assert not res.ok and res.budget_exceeded


def test_neither_formulation_limits_a_solve_by_the_wall_clock_unless_asked() -> None:
    """A solve's result must not depend on the machine's load: by default only the
    iteration limit ends it, and a wall-clock budget is the caller's to set."""
    assert NonconvexSettings().budget_s is None
    assert ConvexSettings().time_limit_s is None


def test_a_braking_rate_reserve_is_refused_outside_the_nonconvex_formulation() -> None:
    data = short_tp3_data()  # the convex controller
    data["controller"]["braking_rate_reserve"] = 0.15
    with pytest.raises(ScenarioError, match="braking_rate_reserve is implemented in the nonconvex formulation only"):
        scenario_from_dict(data, "x")


def test_a_train_over_the_plans_limit_inside_a_restriction_is_planned() -> None:
    """With a time region (7 periods of 0.1 s coasting on commands already issued), a train
    0.15 m/s over the plans' limit (the line's less a 0.4 m/s margin) inside a restriction
    gets a plan: its committed nodes are over the limit by fact, and the nodes it can still
    change keep the limit. Where the limits change along the line, an interval's start node
    once borrowed the next node's slack (zero beyond the committed nodes), and every such
    re-solve was infeasible."""
    from railmpc.track import PiecewiseConstant, Track

    train = Train(1.0, 0.01, 0.0, 2e-4, TractionEnvelope(EnvelopeKind.CONSTANT, 1.0), 1.0)
    track = Track(
        6000.0, PiecewiseConstant((0.0,), (0.0,)), PiecewiseConstant((0.0, 1000.0, 4000.0), (30.0, 20.0, 30.0))
    )
    settings = NonconvexSettings(arrival_max_s=1000.0, speed_margin_mps=0.4)
    nlp = NonconvexFormulation(train, track, 6000.0, 0.1, 7, "traction", settings)
    v0 = 20.0 - 0.4 + 0.15
    res = nlp.solve(PlanRequest(100.0, 2000.0, v0, intervals_ahead=40))
    assert res.status in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE) and res.plan is not None
    plan = res.plan
    assert isinstance(plan, TimePlan)
    free = (plan.t_nodes > plan.t_nodes[0] + 8 * 0.1 + 1e-9) & (plan.s_m > 1000.0) & (plan.s_m < 4000.0)
    assert free.any() and float(plan.v_mps[free].max()) <= 20.0 - 0.4 + 1e-6


@pytest.mark.parametrize(("change_m", "intervals"), [(2400.0, 8), (2400.0, 10), (2150.0, 8)])
def test_a_lower_limit_met_in_the_first_tau_interval_is_planned_from_its_committed_start(
    change_m: float, intervals: int
) -> None:
    """A train 0.9 m/s over the plans' limit (20 m/s less a 0.4 m/s margin) of a restriction
    ahead, with a time region of 7 periods of 0.1 s: the first tau interval of non-zero
    length (about 25 s here) starts at the committed end of the time region and meets the
    restriction, beyond 10 s ahead (2400 m) or within (2150 m), with collapsed intervals in
    front of it (8 intervals of a tier of 10) or none. A lower limit an interval meets holds
    from its start, so that committed node is over it by fact: the plan exists, and every
    node it can still change within the restriction keeps the limit."""
    from railmpc.track import PiecewiseConstant, Track

    train = Train(1.0, 0.01, 0.0, 2e-4, TractionEnvelope(EnvelopeKind.CONSTANT, 1.0), 1.0)
    track = Track(6000.0, PiecewiseConstant((0.0,), (0.0,)), PiecewiseConstant((0.0, change_m), (30.0, 20.0)))
    settings = NonconvexSettings(arrival_max_s=1000.0, speed_margin_mps=0.4)
    nlp = NonconvexFormulation(train, track, 6000.0, 0.1, 7, "traction", settings, min_tau_intervals=3)
    res = nlp.solve(PlanRequest(100.0, 2000.0, 20.5, intervals_ahead=intervals))
    assert res.status in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE) and res.plan is not None
    plan = res.plan
    assert isinstance(plan, TimePlan)
    free = plan.t_nodes > plan.t_nodes[0] + 7 * 0.1 + 1e-9
    assert float(plan.s_m[free][0] - plan.s_m[~free][-1]) > change_m - 2000.0  # the first interval meets it
    inside = free & (plan.s_m >= change_m)
    assert inside.any() and float(plan.v_mps[inside].max()) <= 20.0 - 0.4 + 1e-6
