"""The convex controller with unequal delays kept apart (formulations/convex/window.py):
the committed window is the output the delay line will apply, the plan in time keeps its
channels apart, and reading a plan channel by channel is the interval reading when the
delays are equal."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from railmpc import load_scenario
from railmpc.closed_loop import simulate
from railmpc.controllers.readers import ChannelReader
from railmpc.delays import ChannelName
from railmpc.dynamics import Actuators, Channel, ModeChannel
from railmpc.formulations.base import Plan, PlanRequest
from railmpc.formulations.convex import formulation as convex_formulation
from railmpc.formulations.convex.window import CommittedWindow, committed_output, time_plan
from railmpc.scenario import build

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


def test_reading_by_channel_with_equal_delays_is_the_interval_reading(monkeypatch: pytest.MonkeyPatch) -> None:
    """thesis-tp2-min-energy-short-equalize (rate-limited; equalised, so both channels act
    after the longer delay): its plans, put in time and read channel by channel at that one
    delay, drive the same run as the interval reader, to the last digits: the channel path
    adds nothing of its own. (With the channel reader's default, which takes a force under
    half a period's ramp for off, the same run arrives 0.76 s later: the minimum-energy
    plan's last traction is a few thousandths of a newton.)"""
    spec = load_scenario("thesis-tp2-min-energy-short-equalize")
    plain = build(spec)
    ref = simulate(plain.plant, plain.controller, plain.timeout_s, None, plain.guard)

    solve = convex_formulation.ConvexFormulation._solve

    def in_time(self: convex_formulation.ConvexFormulation, *a: object, **kw: object) -> object:
        res = solve(self, *a, **kw)  # type: ignore[arg-type]
        return res if res.plan is None else dataclasses.replace(res, plan=time_plan(res.plan))  # type: ignore[arg-type]

    monkeypatch.setattr(convex_formulation.ConvexFormulation, "_solve", in_time)
    b = build(spec)
    mu = b.model.command_rate_limit_n_per_s
    b.controller.reader = ChannelReader(spec.simulation.period_s, b.model.max_braking_force_n, mu, True, 0.0)
    got = simulate(b.plant, b.controller, b.timeout_s, None, b.guard)
    assert got.final_s_m == pytest.approx(ref.final_s_m, abs=1e-6)
    assert got.final_t_s == pytest.approx(ref.final_t_s, abs=1e-6)
    assert got.energy_j == pytest.approx(ref.energy_j, rel=1e-9)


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
        w = f._window_for(PlanRequest(0.0, 0.0, 10.0, braking_delay_s=delay))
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
