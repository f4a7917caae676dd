"""Unequal traction/braking delays: Algorithm 2 follows its own plan, the
signed-force NLP has the optimum of an independent complementarity NLP, and the
delay-equalising convex controller meets the stop targets on the rate-limited plant."""

from __future__ import annotations

import itertools
from typing import Any

import casadi as ca
import numpy as np
import pytest

from conftest import shortened_data
from railmpc import load_scenario, run
from railmpc.closed_loop import simulate
from railmpc.controllers.empc import EmpcController
from railmpc.controllers.readers import ChannelReader
from railmpc.delays import ChannelName
from railmpc.formulations.base import PlanRequest, SolveStatus, TimePlan
from railmpc.formulations.nonconvex import NonconvexFormulation, NonconvexSettings
from railmpc.scenario.build import build
from railmpc.scenario.loader import scenario_from_dict
from railmpc.track import flat_track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train


def _short_tp2(name: str, length_m: float, t_max: float, **controller: int) -> Any:
    """A TP2 built-in on a shorter track, with the ``controller`` fields changed (fewer
    mileposts or nodes; keeps the closed loop inside CI's budget)."""
    return scenario_from_dict(shortened_data(name, length_m, t_max, **controller), f"{name} (shortened)")


def test_compensate_follows_its_own_plan() -> None:
    """Perfect model, delays 1.4 / 2.8 s: every prediction is the state the plant reaches
    (to 1e-6), and until the next re-plan the plant runs along the plan just made, within
    the plan's own discretisation error (the plan is the plant's future, not a wish)."""
    spec = _short_tp2("thesis-tp2-min-time-short", 2000.0, 400.0, mileposts=41)
    b = build(spec)
    ctl = b.controller
    assert isinstance(ctl, EmpcController) and isinstance(ctl.reader, ChannelReader)
    plans: list[tuple[float, TimePlan]] = []
    replan = ctl._replan

    def recording(y: Any) -> None:
        replan(y)
        if ctl.plan is not None and ctl.solves[-1].status is SolveStatus.OPTIMAL:
            plans.append((ctl.solves[-1].t_pred_s, ctl.plan))

    ctl._replan = recording  # type: ignore[method-assign]
    log = simulate(b.plant, ctl, b.timeout_s)
    assert log.status == "arrived"
    assert abs(log.final_s_m - 2000.0) <= 0.3
    for rec in log.solves:
        if rec.status is SolveStatus.NOTHING_TO_PLAN:
            continue
        assert np.interp(rec.t_pred_s, log.t_s, log.s_m) == pytest.approx(rec.s_pred_m, abs=1e-6)
        assert np.interp(rec.t_pred_s, log.t_s, log.v_mps) == pytest.approx(rec.v_pred_mps, abs=1e-6)
    # What separates plan and plant, bounded from the model:
    # - the plan integrates position trapezoidally: over a step h the error is at most
    #   h^3/12 max|da/dt|, with |da/dt| <= (mu + max|dR/dv| a_max) / m for force rate mu;
    # - the plan's force is linear over each period (first-order hold), while a rate
    #   limiter moves at mu until it reaches the command and then holds: over a period T
    #   their means differ by at most mu T / 8, so over a time D the position by at most
    #   mu T D^2 / (16 m);
    # - on its final ramp-down traction runs one period ahead of the plan (so that braking
    #   starts on time): a deficit of at most mu T, so at most mu T D^2 / (2 m).
    tr = b.model
    mu, T = 0.2, spec.simulation.period_s
    a_max = max(tr.traction.max_force_n, tr.max_braking_force_n) / tr.mass_kg
    dr_dv = tr.davis_b_n_per_mps + 2 * tr.davis_c_n_per_mps2 * 20.0
    jerk = (mu + dr_dv * a_max) / tr.mass_kg
    checked = 0
    for (t_start, plan), (t_next, _) in itertools.pairwise(plans):
        on = (plan.t_nodes >= t_start) & (plan.t_nodes <= t_next + 1e-9)
        t_seg = plan.t_nodes[on]
        trapezoid = float(np.sum(np.diff(t_seg) ** 3)) / 12.0 * jerk
        span = t_seg[-1] - t_seg[0]
        hold = mu * T * span**2 / (16.0 * tr.mass_kg)
        ramp_ends = t_start + tr.traction.max_force_n / mu + span
        final_ramp = (
            plan.sample(t_seg[0], ChannelName.TRACTION) > 0 and plan.sample(ramp_ends, ChannelName.TRACTION) == 0.0
        )
        early = mu * T * span**2 / (2.0 * tr.mass_kg) if final_ramp else 0.0
        bound = 1e-6 + trapezoid + hold + early
        realised = np.interp(t_seg, log.t_s, log.s_m)
        dev = float(np.max(np.abs(realised - plan.s_m[on])))
        assert dev <= bound, f"plan from t={t_start:.2f} s: off by {dev:.4f} m (bound {bound:.4f} m)"
        checked += 1
    assert checked >= 35


def _complementarity_min_time(train: Train, length: float, n: int) -> float:
    """Minimum time, rest to rest, as an independent NLP with traction and braking as two
    non-negative controls and traction * braking = 0 (the complementarity form), first-order
    hold on each, trapezoidal dynamics on a uniform grid of n intervals of free length
    (relaxed complementarity, thesis Sec. 7 lists it among the options)."""
    opti = ca.Opti()
    h = opti.variable()
    s, v = opti.variable(n + 1), opti.variable(n + 1)
    trk, brk = opti.variable(n + 1), opti.variable(n + 1)
    dt = h / n
    m = train.mass_kg

    def acc(k: int) -> Any:
        drag = train.davis_a_n * ca.tanh(50 * v[k]) + train.davis_b_n_per_mps * v[k]
        drag = drag + train.davis_c_n_per_mps2 * v[k] ** 2
        return (trk[k] - brk[k] - drag) / m

    for k in range(n):
        opti.subject_to(s[k + 1] == s[k] + 0.5 * dt * (v[k] + v[k + 1]))
        opti.subject_to(v[k + 1] == v[k] + 0.5 * dt * (acc(k) + acc(k + 1)))
        mu = train.traction_rate_limit_n_per_s
        opti.subject_to(opti.bounded(-mu * dt, trk[k + 1] - trk[k], mu * dt))
        opti.subject_to(opti.bounded(-mu * dt, brk[k + 1] - brk[k], mu * dt))
    opti.subject_to(opti.bounded(0, trk, train.traction.max_force_n))
    opti.subject_to(opti.bounded(0, brk, train.max_braking_force_n))
    # traction * braking = 0, relaxed to <= 1e-6: IPOPT stalls on the exact complementarity
    # (no strictly feasible interior; the solver prototype hit max_iter with it)
    opti.subject_to(trk * brk <= 1e-6)
    opti.subject_to([s[0] == 0, v[0] == 0, s[n] == length, v[n] == 0, trk[0] == 0, brk[0] == 0, v >= 0])
    opti.subject_to(h >= 1.0)
    opti.minimize(h)
    t_guess = 2.2 * np.sqrt(length / 0.5)
    opti.set_initial(h, t_guess)
    opti.set_initial(s, np.linspace(0, length, n + 1))
    opti.set_initial(v, length / t_guess)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "max_iter": 3000})
    sol = opti.solve()
    return float(sol.value(h))


@pytest.mark.slow  # 45-60 s: two NLPs of 200 intervals
def test_signed_force_split_has_the_complementarity_optimum() -> None:
    """Our NLP carries one signed force F and splits it after solving (traction = F+,
    braking = F-); the complementarity form is the textbook statement of 'never both'.
    On the same rate-limited min-time problem both reach the same trip time (the two are
    discretised differently: tau grid with FOH vs a uniform time grid)."""
    env = TractionEnvelope(EnvelopeKind.CONSTANT, 1.0)
    train = Train(1.0, 0.1, 0.01, 0.001, env, 1.0, 0.5, 0.5)
    length = 500.0
    settings = NonconvexSettings(w_t=1.0, arrival_max_s=5000.0)
    nlp = NonconvexFormulation(train, flat_track(length, 1000.0), length, 0.07, 0, "traction", settings)
    res = nlp.solve(PlanRequest(0.0, 0.0, 0.0, intervals_ahead=200))
    assert res.status is SolveStatus.OPTIMAL and res.plan is not None
    assert float(np.max(np.minimum(res.plan.traction_n, res.plan.braking_n))) == 0.0
    t_comp = _complementarity_min_time(train, length, 200)
    assert res.plan.arrival_s == pytest.approx(t_comp, rel=2e-3)


# The equalising rows over 2 km (81 nodes: the 10 km rows' 25 m spacing): the minimum time
# due within 400 s (it takes 150.5 s), the minimum energy due at 240 s, 1.6 times that, as
# the 10 km row's 1000 s is of its 621 s. The whole 10 km rows (55-73 s each in a
# loaded suite) run with ``-m slow``, where the whole reproduction also holds every row to
# its regression.
SHORT_EQUALIZE = {"thesis-tp2-min-time-short-equalize": 400.0, "thesis-tp2-min-energy-long-equalize": 240.0}


@pytest.mark.parametrize(
    ("name", "length_m"),
    [
        pytest.param("thesis-tp2-min-energy-short", None, marks=pytest.mark.slow),  # 35-40 s
        *[(name, 2000.0) for name in SHORT_EQUALIZE],
        *[pytest.param(name, None, marks=pytest.mark.slow) for name in SHORT_EQUALIZE],
    ],
)
def test_unequal_delay_runs_meet_the_targets(name: str, length_m: float | None) -> None:
    """Issue #3 targets on the 1.4 / 2.8 s (3.5 / 7.0 s) plant with 0.2 N/s rate limits,
    for Algorithm 2 (compensate) and for the delay-equalising convex Algorithm 1 with the
    rate limits in its plan: on the mark, on time, no overspeed, never both channels at
    the plant, issued commands within the rate limits, no failed or over-budget solve.
    ``length_m``: the row over that length (None: the whole row)."""
    spec = load_scenario(name) if length_m is None else _short_tp2(name, length_m, SHORT_EQUALIZE[name], nodes=81)
    m = run(spec).metrics
    assert m.status == "arrived"
    assert abs(m.stop_error_m) <= 0.3, f"stop error {m.stop_error_m:+.3f} m"
    assert m.lateness_s <= 0.5
    assert m.max_overspeed_mps <= 0.05
    assert m.both_applied_s == 0.0
    assert m.max_traction_cmd_rate_n_per_s <= 0.2 + 1e-9
    assert m.max_braking_cmd_rate_n_per_s <= 0.2 + 1e-9
    assert m.failed_solves == 0 and m.budget_exceeded == 0


def test_ignoring_unequal_delays_overshoots() -> None:
    """The delay-blind NLP believes its braking acts at once: it runs past the stop by
    metres where Algorithm 2 stops on the mark (thesis Fig. 8.9 vs 8.11). A 2.8 s braking
    delay at 16.8 m/s is 47 m at speed before braking starts; 10 m is a floor well short
    of that, so the check does not hinge on how much the re-plans recover. On 2 km: the
    train reaches 16.8 m/s there too (the full 10 km rows are in the reproduction)."""
    blind = run(_short_tp2("thesis-tp2-min-time-short-ignore", 2000.0, 400.0, mileposts=41)).metrics
    aware = run(_short_tp2("thesis-tp2-min-time-short", 2000.0, 400.0, mileposts=41)).metrics
    assert abs(aware.stop_error_m) <= 0.3
    assert blind.stop_error_m >= 10.0, f"ignore stopped at {blind.stop_error_m:+.2f} m"


def test_braking_does_not_wait_for_a_traction_tail_and_never_overlaps_it() -> None:
    """An interior-point plan ends its traction with a tail far below the rate limit (here
    1.6e-3 N over 0.5 s, the 1.25 N train of TP2) while braking starts: the reader starts
    braking when the plan does (waiting for the tail to end started it 0.5 s late and
    overshot a min-time stop by 5 m), and cuts the tail, so that no period has traction
    acting, or ramping off, while braking acts."""
    T, d_trk, d_brk, mu = 0.07, 1.4, 2.8, 0.2
    plan = TimePlan(
        knots_t=np.array([0.0, 9.5, 10.0, 10.5, 20.0]),
        traction_n=np.array([0.1, 0.1, 1.6e-3, 0.0, 0.0]),
        braking_n=np.array([0.0, 0.0, 0.0, 0.1, 1.25]),
        t_nodes=np.array([0.0, 20.0]),
        s_m=np.array([0.0, 100.0]),
        v_mps=np.array([10.0, 0.0]),
    )
    reader = ChannelReader(T, 1.25, mu, first_order_hold=True)
    cmds = [reader.command(plan, k * T, d_trk, d_brk) for k in range(200)]
    lag = round((d_brk - d_trk) / T)  # braking issued at k acts with traction issued at k + lag
    first_brake = next(k for k, c in enumerate(cmds) if c.braking_n > 0.0)
    assert first_brake * T + d_brk + T == pytest.approx(10.0 + T, abs=T + 1e-9)  # when the plan brakes
    for k in range(len(cmds) - lag):
        if cmds[k].braking_n > 0.0:
            assert cmds[k + lag].traction_n == 0.0 and cmds[k + lag - 1].traction_n == 0.0, k
