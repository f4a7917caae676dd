"""The convex SOCP against physics (bang-bang and cruise optima), an independent CVXPY
formulation, and its own relaxation (rho * v_bar = 1 at the optimum)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from railmpc.formulations.base import SOLVED, PlanRequest, SolveStatus
from railmpc.formulations.convex import ConvexFormulation, ConvexSettings, EnergyTerm
from railmpc.formulations.convex.layout import Columns
from railmpc.formulations.envelope_fit import fit_envelope
from railmpc.formulations.reference_cvxpy import solve_cvxpy
from railmpc.track import GRAVITY_MPS2, PiecewiseConstant, Track, flat_track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train

NODES = np.linspace(0.0, 10000.0, 401)


def _formulation(train: Train, track: Track, **kw: float) -> ConvexFormulation:
    settings = ConvexSettings(**{"w_rho": 1000.0, "arrival_max_s": 1000.0, **kw})  # type: ignore[arg-type]
    return ConvexFormulation(train, track, NODES, fit_envelope(train.traction, 40.0), settings)


def _frictionless(accel: float, brake: float) -> Train:
    return Train(1.0, 0.0, 0.0, 0.0, TractionEnvelope(EnvelopeKind.CONSTANT, accel), brake)


def test_bang_bang_minimum_time_is_exact() -> None:
    """No resistance, U = B = 1.25: accelerate to 5000 m then brake: T = 2 sqrt(L / a).

    Constant force makes the midpoint form exact, and the switch falls on a node.
    """
    f = _formulation(_frictionless(1.25, 1.25), flat_track(10000.0, 1000.0))
    res = f.solve(PlanRequest(0.0, 0.0, 0.0))
    assert res.status is SolveStatus.OPTIMAL
    assert res.plan is not None
    assert res.plan.arrival_s == pytest.approx(2 * math.sqrt(10000.0 / 1.25), abs=1e-4)
    assert res.plan.v_mps.max() == pytest.approx(math.sqrt(2 * 1.25 * 5000.0), abs=1e-4)


def test_speed_limited_minimum_time_is_exact() -> None:
    """No resistance, a = b = 1, limit 10 m/s: T = L/v + v/(2a) + v/(2b) = 1010 s."""
    f = _formulation(_frictionless(1.0, 1.0), flat_track(10000.0, 10.0), arrival_max_s=2000.0)
    res = f.solve(PlanRequest(0.0, 0.0, 0.0))
    assert res.plan is not None
    assert res.plan.arrival_s == pytest.approx(1010.0, abs=1e-4)
    assert res.plan.v_mps.max() <= 10.0 + 1e-6


def test_coasting_to_rest_uses_the_exact_mean_resistance() -> None:
    """From v0, with constant resistance A only and nothing else, a train coasts v0^2 / (2A).

    Plan the last interval only: the plan must neither brake nor pull (F = 0) when the
    stop is exactly the coasting distance away.
    """
    tr = Train(1.0, 0.05, 0.0, 0.0, TractionEnvelope(EnvelopeKind.CONSTANT, 1.0), 1.0)
    v0 = 1.5
    dist = v0**2 / (2 * 0.05)  # 22.5 m
    f = _formulation(tr, flat_track(10000.0, 100.0), w_e=1e4)
    res = f.solve(PlanRequest(0.0, 10000.0 - dist, v0))
    assert res.plan is not None and res.plan.force_n.size == 1
    assert res.plan.force_n[0] == pytest.approx(0.0, abs=1e-7)
    assert res.plan.arrival_s == pytest.approx(v0 / 0.05, abs=1e-5)


@pytest.mark.parametrize(
    ("w_e", "energy_term", "state"),
    [
        (0.0, EnergyTerm.TRACTION, (0.0, 0.0, 0.0)),
        (1e4, EnergyTerm.TRACTION, (0.0, 0.0, 0.0)),
        (1e4, EnergyTerm.TRACTION, (350.0, 6012.3, 11.0)),
        (568.97, EnergyTerm.TRACTION, (100.0, 2500.0, 18.0)),
        (1e4, EnergyTerm.REGENERATIVE, (0.0, 0.0, 0.0)),
    ],
)
def test_direct_clarabel_matches_independent_cvxpy(
    train: Train, track: Track, w_e: float, energy_term: EnergyTerm, state: tuple[float, float, float]
) -> None:
    f = _formulation(train, track, w_e=w_e, energy_term=energy_term, regen_factor=0.6)
    res = f.solve(PlanRequest(*state))
    assert res.ok and res.plan is not None
    obj, s, t, v, _ = solve_cvxpy(train, track, NODES, f.envelope, f.settings, *state)
    assert res.objective == pytest.approx(obj, rel=1e-6)
    np.testing.assert_allclose(res.plan.s_m, s)
    if w_e == 568.97:
        # a mixed weight puts the arrival at an interior optimum of the time/energy trade-off,
        # where the objective is flat to second order: solver tolerance (1e-8 relative in
        # the objective) moves the arrival by ~0.03 s. Compare the arrival to 0.1 % of the trip.
        assert res.plan.arrival_s == pytest.approx(t[-1], rel=1e-3)
    else:
        np.testing.assert_allclose(res.plan.t_s, t, atol=1e-3)
        np.testing.assert_allclose(res.plan.v_mps, v, atol=1e-3)


def test_relaxation_is_tight_at_the_optimum(train: Train, track: Track) -> None:
    """rho * v_bar = 1 on every interval of the departure solves (min time and min energy)."""
    worst = 0.0
    for w_e in (0.0, 1e4):
        res = _formulation(train, track, w_e=w_e).solve(PlanRequest(0.0, 0.0, 0.0))
        assert res.status is SolveStatus.OPTIMAL
        worst = max(worst, res.relaxation_gap)
    assert worst < 1e-6, f"worst relaxation gap {worst:.2e}"


def test_regenerative_term_lowers_the_energy_objective(train: Train, track: Track) -> None:
    """With sigma > 0 braking earns credit, so the optimum's energy term cannot be higher."""
    plain = _formulation(train, track, w_e=1e4).solve(PlanRequest(0.0, 0.0, 0.0))
    regen = _formulation(train, track, w_e=1e4, energy_term=EnergyTerm.REGENERATIVE, regen_factor=0.6).solve(
        PlanRequest(0.0, 0.0, 0.0)
    )
    assert regen.objective < plain.objective


def test_arrival_window_is_met_and_lateness_is_reported(train: Train, track: Track) -> None:
    res = _formulation(train, track, w_e=1e4, arrival_max_s=900.0).solve(PlanRequest(0.0, 0.0, 0.0))
    assert res.plan is not None
    assert res.plan.arrival_s == pytest.approx(900.0, abs=1e-3)
    # an impossible window (faster than the minimum time, ~523 s) is soft: late, with the lateness reported
    res = _formulation(train, track, arrival_max_s=400.0).solve(PlanRequest(0.0, 0.0, 0.0))
    assert res.plan is not None
    assert res.plan.planned_lateness_s == pytest.approx(res.plan.arrival_s - 400.0, abs=1e-4)
    assert res.plan.arrival_s > 500.0


def test_nothing_to_plan_at_the_stop(train: Train, track: Track) -> None:
    assert _formulation(train, track).solve(PlanRequest(0.0, 10000.0, 0.0)).status is SolveStatus.NOTHING_TO_PLAN


@pytest.mark.parametrize("short_m", [0.6, 5.0, 20.0])
def test_nothing_to_plan_at_rest_in_the_interval_into_the_stop(train: Train, track: Track, short_m: float) -> None:
    """At rest short of the stop, inside the last interval: that interval would start and
    end at rest (v_bar = 0, so rho v_bar >= 1 has no solution). There is no plan to make,
    and the creep takes the train on, instead of a solver failure at every re-plan."""
    f = _formulation(train, track)
    assert f.nodes[-1] - f.nodes[-2] > short_m
    res = f.solve(PlanRequest(0.0, float(f.nodes[-1]) - short_m, 0.0))
    assert res.status is SolveStatus.NOTHING_TO_PLAN
    moving = f.solve(PlanRequest(0.0, float(f.nodes[-1]) - short_m, 0.5))  # still rolling: a plan
    assert moving.ok


def test_field_weakening_fit_lies_under_the_curve() -> None:
    env = TractionEnvelope(EnvelopeKind.FIELD_WEAKENING, 1.25, power_w=12.5, field_weakening_speed_mps=12.5)
    fit = fit_envelope(env, 25.0, n_pieces=3)
    v = np.linspace(0.0, 25.0, 2001)
    assert np.all(fit.max_force(v) <= env.max_force(v) + 1e-9)
    assert fit.worst_gap_n < 0.1


def _stopping_distance(v0: float, force_n: float, train: Train) -> float:
    """Distance [m] to rest from v0 under a constant braking force (plus Davis resistance),
    by quadrature of ds = v dv / decel (an independent check of the plan)."""
    x, w = np.polynomial.legendre.leggauss(64)
    v = 0.5 * v0 * (x + 1.0)
    decel = (force_n + train.davis_a_n + train.davis_b_n_per_mps * v + train.davis_c_n_per_mps2 * v**2) / train.mass_kg
    return 0.5 * v0 * float(np.sum(w * v / decel))


@pytest.mark.parametrize("v0", [7.40, 7.50, 7.62])
def test_a_plan_into_the_stop_brakes_as_hard_as_the_stop_needs(v0: float) -> None:
    """In the interval into the stop a rate-limited plan once kept braking at the edge of
    its 3 % reserve and opened the relaxation instead (a train that needed 1.46 N planned
    1.21 N and overshot by 0.8 m). Its energy cone makes the planned force stop the train
    at the stop, checked by quadrature of the stopping distance: within the reserve
    (7.40 m/s over 20 m needs 1.193 N), beyond it (7.50 m/s: 1.229 N); where even the
    limit is not enough (7.62 m/s: 1.273 N) the plan brakes at the limit."""
    train = Train(
        1.0, 0.1, 0.01, 0.001, TractionEnvelope(EnvelopeKind.CONSTANT, 1.25), 1.25,
        traction_rate_limit_n_per_s=0.2, braking_rate_limit_n_per_s=0.2,
    )  # fmt: skip
    f = _formulation(train, flat_track(10000.0, 100.0), rate_limit_n_per_s=0.2, braking_reserve=0.03)
    assert f.solve(PlanRequest(0.0, 0.0, 0.0)).ok  # the first plan: the linearisation point
    s0 = 9980.0
    res = f.solve(PlanRequest(600.0, s0, v0, braking_applied_n=1.2))
    assert res.ok and res.plan is not None
    assert res.plan.node_force_n is not None
    brake = -float(res.plan.node_force_n[-1])
    limit_distance = _stopping_distance(v0, 1.25, train)
    if limit_distance > 10000.0 - s0:  # not even the limit stops it: brake at the limit
        assert brake == pytest.approx(1.25, abs=1e-4)
    else:
        if v0 >= 7.5:  # beyond the reserve's edge: the stop needs it
            assert brake > 1.25 * 0.97 + 0.01
        assert s0 + _stopping_distance(v0, brake, train) == pytest.approx(10000.0, abs=0.05)


def _rest_position(s_nodes: np.ndarray, force_n: np.ndarray, v0: float, train: Train) -> float:
    """Where the train comes to rest under the plan's interval forces, each held over its
    interval of distance, by integrating d(v^2/2)/ds = (F - resistance) / m (an independent
    check of the plan's forces against its own positions)."""
    from scipy.integrate import solve_ivp

    def rhs(_s: float, y: np.ndarray, f: float) -> list[float]:
        v = math.sqrt(max(2.0 * y[0], 0.0))
        res = train.davis_a_n + train.davis_b_n_per_mps * v + train.davis_c_n_per_mps2 * v**2
        return [(f - res) / train.mass_kg]

    def at_rest(_s: float, y: np.ndarray, f: float) -> float:
        return float(y[0])

    at_rest.terminal = True  # type: ignore[attr-defined]
    ke = 0.5 * v0**2
    for k in range(s_nodes.size - 1):
        f = float(force_n[k])
        sol = solve_ivp(rhs, (s_nodes[k], s_nodes[k + 1]), [ke], args=(f,), events=at_rest, rtol=1e-10, atol=1e-12)
        if sol.t_events[0].size:
            return float(sol.t_events[0][0])
        ke = float(sol.y[0, -1])
    return math.inf  # still moving at the plan's end


@pytest.mark.parametrize(("v0", "beyond"), [(11.3, False), (11.9, True)])
def test_a_piecewise_constant_plan_keeps_its_braking_reserve(v0: float, beyond: bool) -> None:
    """A minimum-energy plan without a rate limit and with a 10 % braking reserve, 50 m
    from the stop: at 11.3 m/s it can stop within 0.9 B_max (1.125 N) and must, at
    11.9 m/s it needs more (up to B_max). The plan's forces, held over their intervals,
    bring the train to rest at the stop (integrated independently; within 0.1 m, the
    plan's mean-speed resistance against the exact one)."""
    train = Train(1.0, 0.1, 0.01, 0.001, TractionEnvelope(EnvelopeKind.CONSTANT, 1.25), 1.25)
    f = _formulation(train, flat_track(10000.0, 100.0), w_e=1e4, braking_reserve=0.1)
    assert f.solve(PlanRequest(0.0, 0.0, 0.0)).ok  # the first plan: the cones' linearisation point
    for _ in range(2):  # the second re-plan linearises at the first
        res = f.solve(PlanRequest(600.0, 9950.0, v0))
        assert res.ok and res.plan is not None
    plan = res.plan
    brake = -float(plan.force_n.min())
    assert _rest_position(plan.s_m, plan.force_n, v0, train) == pytest.approx(10000.0, abs=0.1)
    if beyond:
        assert 1.125 + 0.01 < brake <= 1.25 + 1e-9
    else:
        assert brake <= 1.125 + 1e-6


def test_a_rate_limited_plan_holds_the_limit_on_a_climb_with_a_steady_force() -> None:
    """A minimum-time re-plan on a 1 % climb, 0.05 m/s under its 15 m/s limit, with the
    applied traction 0.22 N short of what holds the limit. The dynamics see only each
    interval's mean force, so once the first interval has regained the limit any node
    forces alternating about the holding force keep it; the node smoothing must pick the
    steady one. Physics: holding 15 m/s takes m g sin(theta) + a + b v + c v^2 = 0.5731 N.
    With the smoothing weight at 1e-4 the node forces still swung by 0.11 N three nodes on
    (in closed loop on short-2km-convex the swing grew from re-plan to re-plan until the
    train alternated traction and braking every 1.5 s)."""
    rate = 1.0  # N/s: one interval (1.7 s) can take the force anywhere it needs
    train = Train(
        1.0, 0.1, 0.01, 0.001, TractionEnvelope(EnvelopeKind.CONSTANT, 1.25), 1.25,
        traction_rate_limit_n_per_s=rate, braking_rate_limit_n_per_s=rate,
    )  # fmt: skip
    track = Track(10000.0, PiecewiseConstant((0.0,), (0.01,)), PiecewiseConstant((0.0,), (15.0,)))
    f = _formulation(train, track, rate_limit_n_per_s=rate, arrival_max_s=800.0)
    assert f.solve(PlanRequest(0.0, 0.0, 0.0)).ok  # the first plan: the linearisation point
    res = f.solve(PlanRequest(150.0, 2000.0, 14.95, traction_applied_n=0.35))
    assert res.ok and res.plan is not None and res.plan.node_force_n is not None
    holding = GRAVITY_MPS2 * 0.01 + 0.1 + 0.01 * 15.0 + 0.001 * 15.0**2
    assert res.plan.node_force_n[2:40] == pytest.approx(holding, abs=0.01)
    assert res.plan.v_mps[2:40] == pytest.approx(15.0, abs=1e-3)  # and so at the limit


def test_an_open_relaxation_brakes_as_the_planned_speeds_need() -> None:
    """Where rho v_bar > 1 the plan's braking force is the one that changes the planned
    speeds over the interval's distance (the kinetic-energy balance with the mean-speed
    resistance), not m gamma / rho, which understates it by the factor rho v_bar."""
    train = Train(1.0, 0.1, 0.01, 0.001, TractionEnvelope(EnvelopeKind.CONSTANT, 1.25), 1.25)
    f = _formulation(train, flat_track(10000.0, 100.0), w_e=1e4)
    ds, v0, v1, a, b, c = 25.0, 10.0, 7.0, 0.1, 0.01, 0.001
    vbar = 0.5 * (v0 + v1)
    rho = 1.3 / vbar  # the relaxation open by 30 %
    # gamma from the template's dynamics row of an interval not at rest
    gam = ((1 + 0.5 * c * ds) * v1 - (1 - 0.5 * c * ds) * v0 + ds * a * rho + ds * b) / ds
    cols = Columns(f.n_per, 1)
    x = np.zeros(cols.ncols)
    x[[cols.v(0), cols.rho(0), cols.gamma(0), cols.v(1)]] = v0, rho, gam, v1
    plan, gap = f._extract(x, 0.0, 10000.0 - ds, NODES.size - 1, np.array([ds]), np.array([ds]), None, np.zeros(1))
    energy_force = (v1**2 - v0**2) / (2 * ds) + a + b * vbar + c * vbar**2
    assert gap == pytest.approx(0.3)
    assert plan.force_n[0] == pytest.approx(energy_force, rel=1e-12)
    assert plan.force_n[0] < gam / rho - 0.05  # m gamma / rho would brake less


def test_stacking_rows_gives_scipys_csc_matrix_entry_for_entry() -> None:
    """:func:`clarabel_solve.stack` against scipy's generic ``vstack(format="csc")``: the
    same index arrays and values to the bit, with a block that repeats an entry (summed in
    the same order), an explicit zero (kept) and an empty block."""
    import scipy.sparse as sp

    from railmpc.formulations.convex.clarabel_solve import stack

    rng = np.random.default_rng(7)
    dense = sp.random(30, 12, density=0.3, format="csr", random_state=rng)
    repeated = sp.csr_matrix(
        (np.array([0.1, 0.2, 0.7, 0.0, 1e-300]), np.array([3, 3, 5, 2, 3]), np.array([0, 3, 3, 5])), shape=(3, 12)
    )
    rows = [dense, repeated, sp.csr_matrix((0, 12)), dense[:4]]
    a, b = sp.vstack(rows, format="csc"), stack(rows)
    assert a.shape == b.shape == (37, 12)
    assert a.indptr.dtype == b.indptr.dtype and a.indices.dtype == b.indices.dtype
    assert np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)
    assert a.data.tobytes() == b.data.tobytes()
    assert b[30, 3] == 0.1 + 0.2 and b[32, 2] == 0.0 and b.nnz == a.nnz == dense.nnz + 4 + dense[:4].nnz


def test_a_later_linearisation_that_fails_leaves_the_plan_before_it(
    train: Train, track: Track, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A rate-limited plan is solved again at its own plan until consistent (the first from
    rest takes all four solves). When a later solve fails, and the solve from scratch after
    it too, the last linearised plan stands: to the bit the plan of a formulation allowed
    two solves (before, the whole re-plan failed and left no plan)."""
    import railmpc.formulations.convex.formulation as cf

    rate = 0.2 * train.max_braking_force_n  # [N/s]
    two = _formulation(train, track, rate_limit_n_per_s=rate, rate_iterations=2)
    ref = two.solve(PlanRequest(0.0, 0.0, 0.0))
    assert ref.status in SOLVED and ref.plan is not None
    real, calls = cf.clarabel_solve, []

    def fails_after_the_second(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        status, *rest = real(*args, **kwargs)
        return (status if len(calls) <= 2 else SolveStatus.FAILED, *rest)

    monkeypatch.setattr(cf, "clarabel_solve", fails_after_the_second)
    res = _formulation(train, track, rate_limit_n_per_s=rate).solve(PlanRequest(0.0, 0.0, 0.0))
    assert len(calls) == 4  # two that solve, a failed re-linearisation, a failed solve from scratch
    assert res.status is ref.status and res.plan is not None
    for got, want in zip(res.plan.nodes, ref.plan.nodes, strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(res.plan.force_n, ref.plan.force_n)


def test_the_rate_limited_re_plans_of_a_noisy_run_are_solved_to_full_accuracy() -> None:
    """``short-2km-convex``, thesis noise, seed 3 (rate limits, a braking reserve, power
    limits): at most one re-plan in ten ends at Clarabel's reduced accuracy ("almost
    solved", ``Metrics.inaccurate_solves``); it is 6 of 119. With the braking intervals'
    energy cones active together with the momentum form wherever the relaxation was tight
    (``ConvexSettings.energy_cone_slack`` 0) it was 88 of 119, some of them run to Clarabel's 200
    iterations. The train stops within 0.3 m, no re-solve failing."""
    from railmpc import load_scenario, run
    from railmpc.montecarlo import seeded

    m = run(seeded(load_scenario("short-2km-convex"), 3)).metrics
    assert m.inaccurate_solves <= 0.1 * m.solves, (m.inaccurate_solves, m.solves)
    assert abs(m.stop_error_m) <= 0.3 and m.failed_solves == 0
