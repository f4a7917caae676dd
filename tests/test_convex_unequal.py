"""The convex controller with unequal delays kept apart (formulations/convex/window.py):
the committed window is the output the delay line will apply, the plan in time keeps its
channels apart, and reading a plan channel by channel is the interval reading when the
delays are equal."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import shortened_data
from railmpc import load_scenario
from railmpc.closed_loop import simulate
from railmpc.controllers.readers import ChannelReader, PlanReader
from railmpc.delays import ChannelName
from railmpc.dynamics import Actuators, Channel, KinematicState, ModeChannel, fast_model, integrate
from railmpc.formulations.base import Plan, PlanRequest, SolveResult, TimePlan
from railmpc.formulations.convex import formulation as convex_formulation
from railmpc.formulations.convex.approach import into_stop, roll_window
from railmpc.formulations.convex.window import CommittedWindow, committed_output, time_plan, window_of
from railmpc.plant import Command
from railmpc.scenario import ScenarioSpec, build
from railmpc.scenario.loader import scenario_from_dict

T = 0.07


def test_the_committed_window_is_what_the_delay_line_will_apply() -> None:
    """TP2's channels (1.4 s / 2.8 s, 0.2 N/s): braking commands rising, then falling, one
    per period. From the plan's start (the shorter delay ahead) the window's knots are the
    braking output the channel itself then produces, period by period."""
    acts = Actuators(Channel(1.4, 0.2), Channel(2.8, 0.2))
    n_issued = 60
    cmds = np.concatenate((np.linspace(0.0, 0.5, 40), np.linspace(0.5, 0.3, n_issued - 40)))
    # the plant's braking channel, period by period: commands issued up to now, then none
    # (those issued later arrive after the window)
    applied_at: list[float] = []
    t0 = (n_issued - 1) * T + 1.4  # the last command is issued now; the plan starts 1.4 s on
    for j in range(n_issued + 40):
        t = j * T
        if j < n_issued:
            acts.issue(t, 0.0, float(cmds[j]))
        if j == n_issued - 1:
            committed = acts.copy()  # the delay lines as the request carries them
        acts.braking.pull(t)
        if t >= t0 - 1e-9 and len(applied_at) < 21:
            applied_at.append(acts.braking.applied)
        acts.braking.slew(T)
    assert len(applied_at) == 21
    request = PlanRequest(t0, 0.0, 10.0, 0.0, applied_at[0], committed=committed)
    out = committed_output(request, CommittedWindow(20, T, ChannelName.BRAKING), ramps=True)
    kt, kf = out.times_s, out.forces_n
    np.testing.assert_allclose(kt, t0 + T * np.arange(21), atol=1e-12)
    np.testing.assert_allclose(kf, applied_at, atol=1e-12)
    assert kf.max() > 0.3  # the window holds braking (not an empty check)


def test_a_plan_in_time_never_has_both_channels_on() -> None:
    """A ramp from traction to braking between two nodes gets a knot where it passes zero:
    each channel's own ramp ends or starts there, and their difference is the plan's ramp."""
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    g = np.array([0.5, 0.2, -0.3, -0.6, 1e-13])  # the last: a solver's zero
    plan = Plan(np.arange(5.0), t, np.ones(5), np.zeros(4), node_force_n=g)
    tp = time_plan(plan)
    for x in np.linspace(0.0, 4.0, 401):
        trk, brk = tp.sample(float(x), ChannelName.TRACTION), tp.sample(float(x), ChannelName.BRAKING)
        assert trk * brk == 0.0, x
        assert trk - brk == pytest.approx(float(np.interp(x, t, np.where(abs(g) < 1e-9, 0.0, g))), abs=1e-12)
    assert tp.sample(3.9999, ChannelName.BRAKING) > 0.0 and tp.braking_n[-1] == 0.0


def _tp2_equalized_2km() -> ScenarioSpec:
    name = "thesis-tp2-min-energy-short-equalize"
    return scenario_from_dict(shortened_data(name, 2000.0, 400.0, nodes=81), f"{name} over 2 km")


def test_reading_by_channel_with_equal_delays_is_the_interval_reading(monkeypatch: pytest.MonkeyPatch) -> None:
    """thesis-tp2-min-energy-short-equalize over 2 km (rate-limited; equalised, so both
    channels act after the longer delay): its plans, put in time and read channel by
    channel at that one delay, give the interval reader's command at every period, to the
    last digit, and drive the same run: the channel path adds nothing of its own.

    The plans' channels that are off are exactly zero (the formulation sets its solver's
    zeros, about 1e-9 N on a 0.35 N traction tail, to zero): read as the solver returns
    them, the interval reader took such a tail for traction still on, so its final
    ramp-down did not start a period early and this run arrived 2.9 ms sooner. (With the
    channel reader's default, which takes a force under half a period's ramp for off, the
    10 km run arrived 0.76 s later: the minimum-energy plan's last traction is a few
    thousandths of a newton.)"""
    spec = _tp2_equalized_2km()
    solve = convex_formulation.ConvexFormulation._solve
    source: dict[int, Plan] = {}  # each plan in time -> the position plan it was put from

    def in_time(self: convex_formulation.ConvexFormulation, *a: object, **kw: object) -> SolveResult:
        res: SolveResult = solve(self, *a, **kw)  # type: ignore[arg-type]
        if res.plan is None:
            return res
        tp = time_plan(res.plan)  # type: ignore[arg-type]
        source[id(tp)] = res.plan  # type: ignore[assignment]
        return dataclasses.replace(res, plan=tp)

    plain = build(spec)
    ref = simulate(plain.plant, plain.controller, plain.timeout_s, None, plain.guard)

    monkeypatch.setattr(convex_formulation.ConvexFormulation, "_solve", in_time)
    b = build(spec)
    interval = b.controller.reader
    mu = b.model.command_rate_limit_n_per_s
    channel = ChannelReader(spec.simulation.period_s, b.model.max_braking_force_n, mu, True, 0.0)
    apart: list[float] = []

    def read(plan: Plan | TimePlan, t: float, d_trk: float, d_brk: float) -> Command:
        got = channel.command(plan, t, d_trk, d_brk)
        want = interval.command(source[id(plan)], t, d_trk, d_brk)
        apart.append(max(abs(got.traction_n - want.traction_n), abs(got.braking_n - want.braking_n)))
        return got

    monkeypatch.setattr(b.controller, "reader", SimpleNamespace(command=read))
    got = simulate(b.plant, b.controller, b.timeout_s, None, b.guard)
    assert len(apart) > 3000 and max(apart) <= 1e-12  # every period's command, forces of order 1 N
    # the runs agree to what the re-solves make of one-ulp differences in the commands
    # (observed 5e-9 m, 8e-7 s, 3e-10 of the energy)
    assert got.final_s_m == pytest.approx(ref.final_s_m, abs=1e-6)
    assert got.final_t_s == pytest.approx(ref.final_t_s, abs=1e-6)
    assert got.energy_j == pytest.approx(ref.energy_j, rel=1e-9)
    assert abs(ref.final_s_m - 2000.0) < 0.01  # a whole run to its stop


def test_a_braking_command_waits_behind_a_slower_episode_still_on_its_way() -> None:
    """Braking 1.5 s after coasting, 3.5 s after traction (short-2km-mode-delays): an episode
    begun from traction is released, and the next brake, begun from coasting, cannot arrive
    before that release. ``arrival_delay`` is the arrival the channel itself then gives."""
    acts = Actuators(Channel(0.7), ModeChannel(1.5, from_traction_s=3.5))
    T2 = 0.1
    acts.issue(0.0, 100.0, 0.0)  # traction on
    acts.issue(T2, 0.0, 50.0)  # brake from traction: 3.5 s
    acts.issue(2 * T2, 0.0, 0.0)  # its release, also 3.5 s
    brk = acts.braking
    assert isinstance(brk, ModeChannel)
    for t in (1.0, 3.0):  # traction off long since: coasting, but the release is on its way
        acts.traction.pull(t)
        acts.traction.slew(T2)
        promised = brk.arrival_delay(t, 50.0, acts.traction)
        trial = brk.copy()
        trial.issue_after(t, 50.0, acts.traction)
        assert trial.queue[-1][0] - t == pytest.approx(promised, abs=1e-12)
    assert brk.arrival_delay(1.0, 50.0, acts.traction) == pytest.approx(2 * T2 + 3.5 - 1.0)
    assert brk.arrival_delay(3.0, 50.0, acts.traction) == pytest.approx(1.5)


def test_the_window_stretches_to_the_braking_delay_of_the_mode() -> None:
    """short-2km-mode-delays-convex: the braking channel's committed window spans the
    request's braking delay less the traction delay, 0.8 s from coasting, 2.8 s from
    traction."""
    b = build(load_scenario("short-2km-mode-delays-convex"))
    f = b.controller.formulation
    assert isinstance(f, convex_formulation.ConvexFormulation)
    for delay, periods in ((1.5, 8), (3.5, 28)):
        assert f.settings.window is not None
        w = window_of(f.settings.window, PlanRequest(0.0, 0.0, 10.0, braking_delay_s=delay), f.model)
        assert w is not None and w.periods == periods and w.slow is ChannelName.BRAKING


def test_mode_dependent_delays_kept_apart_stop_on_the_mark() -> None:
    """short-2km-mode-delays-convex, noise-free: within 0.3 m of the stop, on time, never
    over a limit, never both channels applied (the thesis's safety bar for every row)."""
    spec = load_scenario("short-2km-mode-delays-convex")
    b = build(spec)
    log = simulate(b.plant, b.controller, b.timeout_s, None, b.guard)
    assert log.status == "arrived"
    assert abs(log.final_s_m - spec.schedule.destination_m) <= 0.3
    assert log.final_t_s <= spec.schedule.arrival_max_s + 0.5
    assert log.max_overspeed_mps <= 0.0
    assert log.both_applied_s == 0.0


def _braking_into_the_stop(
    b_c: float, v_a: float, gap_a: float
) -> tuple[convex_formulation.ConvexFormulation, PlanReader, KinematicState, Actuators, PlanRequest]:
    """thesis-tp2-min-time-short-convex's train braking steadily at ``b_c`` [N/kg] for 5.6 s
    from ``v_a`` [m/s], ``gap_a`` [m] before the stop: its formulation and reader, the state
    and actuators now, and the re-plan from where a command issued now first acts (1.4 s
    on), the braking committed until then still ``b_c``."""
    controller = build(load_scenario("thesis-tp2-min-time-short-convex")).controller
    f = controller.formulation
    assert isinstance(f, convex_formulation.ConvexFormulation)
    model = fast_model(f.model, f.track)
    acts = Actuators.for_train(f.model)
    acts.braking.applied = acts.braking.target = b_c
    now = KinematicState(0.0, float(f.nodes[-1]) - gap_a, v_a, moving=True, departed=True)
    for _ in range(80):
        acts.issue(now.t, 0.0, b_c)
        integrate(model, now, acts, T, T / 4)
    at0, start = acts.copy(), now.copy()
    integrate(model, start, at0, 1.4, T / 4)  # the predictor's roll over the traction delay
    request = PlanRequest(
        start.t,
        start.s,
        start.v,
        0.0,
        at0.braking.applied,
        committed=acts.copy(),
        braking_delay_s=2.8,
        actuators_at_start=at0,
    )
    return f, controller.reader, now, acts, request


def test_into_the_stop_the_plan_starts_where_the_committed_braking_ends() -> None:
    """16 m before the stop at 5.1 m/s, with 0.6 N/kg of braking committed over the window
    (1.4 s) and more needed to stop: the re-plan rolls the committed braking out and plans
    from the window's end. Played open loop through the train's own actuators (the model
    as plant), the plan is where it says it is over the window, to rounding, and stops
    0.06 m past the mark. That is the ramp from 0.6 to the plan's 0.67 N/kg at 0.2 N/(kg s),
    which the one constant force into the stop does not model: 0.07 N/kg lost over the
    ramp's 1.7 m takes the train about 0.06 m further at 1 m/s^2. The same request without
    the rollout (one force from the plan's start, the committed braking ignored) stops
    0.37 m past."""
    f, reader, now, acts, request = _braking_into_the_stop(0.6, 11.0, 72.0)
    model = fast_model(f.model, f.track)
    past: list[float] = []
    for req in (request, dataclasses.replace(request, actuators_at_start=None)):
        res = f.solve(req)
        assert res.ok and isinstance(res.plan, TimePlan)
        train, a = now.copy(), acts.copy()
        played = []
        while train.moving:
            cmd = reader.command(res.plan, train.t, 1.4, 2.8)
            a.issue(train.t, cmd.traction_n, cmd.braking_n)
            integrate(model, train, a, T, T / 4)
            played.append((train.t, train.s, train.v))
        past.append(train.s - float(f.nodes[-1]))
        if req.actuators_at_start is not None:  # over the window: the plan's states are the train's
            t, s, v = np.array(played).T
            inside = (t >= request.t_s - 1e-9) & (t <= request.t_s + 1.4 + 1e-9)
            assert np.count_nonzero(inside) == 21
            plan_t, plan_s, plan_v = res.plan.nodes
            np.testing.assert_allclose(np.interp(t[inside], plan_t, plan_s), s[inside], atol=1e-9)
            np.testing.assert_allclose(np.interp(t[inside], plan_t, plan_v), v[inside], atol=1e-9)
    assert 0.0 < past[0] <= 0.1
    assert past[1] > 0.3


def test_coasting_into_the_stop_leaves_the_interval_into_it_free() -> None:
    """A minimum-energy approach coasts into the stop with no braking committed: the
    traction over the window is the plan's to choose, so the rollout (which issues none)
    is not used and the interval into the stop keeps its free force. Rolled out, the train
    would coast over the window into that interval; only the missing braking decides."""
    f, _, _, _, request = _braking_into_the_stop(0.0, 6.0, 40.0)
    window = f.settings.window
    assert window is not None
    roll = roll_window(request, window, fast_model(f.model, f.track), 1.4)
    assert roll is not None and roll.moving and roll.end[1] >= float(f.nodes[-2])
    assert not np.any(roll.braking_n > 0.0)
    assert into_stop(request, window, f.model, f.track, float(f.nodes[-2])) is None
    braking = _braking_into_the_stop(0.6, 11.0, 72.0)
    assert into_stop(braking[4], window, f.model, f.track, float(f.nodes[-2])) is not None
