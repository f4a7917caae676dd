"""The open-loop planner and the max-effort running time: analytic cases, the planner
against the envelope, the classic energy-optimal phases, convex against nonconvex, a plan
replayed in the plant, and the two commands."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from railmpc.cli import app
from railmpc.dynamics import fast_model
from railmpc.planning.planner import Objective, SectionRequest, plan
from railmpc.planning.runtime import max_effort
from railmpc.scenario import load_scenario, scenario_from_dict
from railmpc.scenario.build import make_track, make_train
from railmpc.track import PiecewiseConstant, Track, flat_track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train

runner = CliRunner()


def _bare_train(u: float = 1.0, b: float = 0.5) -> Train:
    """1 kg, no resistance, constant traction u and braking b [N]."""
    return Train(1.0, 0.0, 0.0, 0.0, TractionEnvelope(EnvelopeKind.CONSTANT, u), b)


def test_envelope_without_a_limit_is_the_triangle() -> None:
    """Accelerate at a, brake at b over L: v_peak^2 = 2 L a b / (a + b), t = v/a + v/b."""
    a, b, length = 1.0, 0.5, 2000.0
    env = max_effort(_bare_train(a, b), flat_track(length, 1e3), 0.0, length)
    vp = math.sqrt(2 * length * a * b / (a + b))
    assert env.v_mps.max() == pytest.approx(vp, rel=1e-3)
    assert env.running_time_s == pytest.approx(vp / a + vp / b, rel=1e-4)


def test_envelope_cruises_at_the_limit_and_brakes_for_a_restriction() -> None:
    """Accelerate to the limit V, cruise, brake: t = L / V + V / (2a) + V / (2b); a
    restriction V2 < V from x: the braking curve reaches V2 exactly at x."""
    a, b, length, lim = 1.0, 0.5, 3000.0, 20.0
    env = max_effort(_bare_train(a, b), flat_track(length, lim), 0.0, length)
    assert env.running_time_s == pytest.approx(length / lim + lim / (2 * a) + lim / (2 * b), rel=1e-4)
    track = Track(length, PiecewiseConstant((0.0,), (0.0,)), PiecewiseConstant((0.0, 2000.0), (20.0, 10.0)))
    env = max_effort(_bare_train(a, b), track, 0.0, length)
    # the 1 m step holding the change already has the lower limit: the curve ends at 1999 m
    at = np.interp([1999.0 - (20**2 - 10**2) / (2 * b) - 1.0, 1990.0, 1999.0], env.s_m, env.v_mps)
    assert at[0] == pytest.approx(20.0, abs=0.01)  # braking starts where v^2 = V2^2 + 2 b (x - s)
    assert at[1] == pytest.approx(math.sqrt(100 + 2 * b * 9.0), abs=1e-3)
    assert at[2] == pytest.approx(10.0, abs=1e-9)


def test_min_time_plans_meet_the_envelope_on_every_beijing_section() -> None:
    """The issue's figure: the planner's minimum time within 0.5 % of the max-effort
    envelope on every section (the envelope honours the same limits, so it is a lower bound
    the plan may only approach)."""
    spec = load_scenario("beijing-yizhuang-journey")
    train, track = make_train(spec.train), make_track(spec)
    stops = spec.track.stops_m
    worst = 0.0
    for a, b in itertools.pairwise(stops):
        env = max_effort(train, track, a, b).running_time_s
        p = plan(train, track, SectionRequest(a, b, intervals=300), "convex")
        assert p.trip_time_s >= env * (1 - 1e-4), (a, b)  # never faster than the envelope
        worst = max(worst, p.trip_time_s / env - 1)
        assert p.relaxation_gap < 1e-4
    assert worst < 0.005
    for a, b in ((stops[1], stops[2]), (stops[4], stops[5])):  # the nonconvex planner on two
        env = max_effort(train, track, a, b).running_time_s
        p = plan(train, track, SectionRequest(a, b, intervals=150), "nonconvex")
        assert env * (1 - 1e-3) <= p.trip_time_s < env * 1.005


def _virm(track: str, a: float, b: float) -> tuple[Train, Track]:
    spec = scenario_from_dict(
        {
            "name": "x",
            "train": {"ttobench": "NL_Intercity_VIRM6"},
            "track": {"ttobench": track},
            "schedule": {"origin_m": a, "destination_m": b, "arrival_max_s": 1e5},
        },
        "test",
    )
    return make_train(spec.train), make_track(spec)


def test_energy_optimal_profile_has_the_classic_phases() -> None:
    """Flat track, a generous running time: full traction, then a cruise at constant speed
    whose force is the Davis resistance at that speed (an independent check: F = C(v)),
    then coasting and braking."""
    train, track = _virm("00_reference", 13710.0, 48531.0)
    t_min = max_effort(train, track, 13710.0, 48531.0).running_time_s
    p = plan(train, track, SectionRequest(13710.0, 48531.0, Objective.MIN_ENERGY, 1.2 * t_min, intervals=400), "convex")
    assert p.late_s == 0.0 and p.trip_time_s == pytest.approx(1.2 * t_min, rel=1e-6)
    f, v, s = p.force_n, p.v_mps, p.s_m
    vbar = 0.5 * (v[:-1] + v[1:])
    model = fast_model(train, track)
    # 1. maximum traction from the start up to 95 % of the top speed: the most the train
    # gives over the whole interval, min(U, P / v) at its faster node
    start = np.flatnonzero(vbar[: int(np.argmax(vbar))] < 0.95 * vbar.max())
    cap = np.array([model.max_traction(x) for x in np.maximum(v[:-1], v[1:])[start]])
    assert start.size > 5 and f[start] == pytest.approx(cap, rel=2e-3)
    # 2. a cruise: speed constant over at least a fifth of the run, force = C(v) there
    flat = np.abs(np.diff(v)) < 1e-4
    assert flat.sum() > 0.2 * flat.size
    assert f[flat] == pytest.approx(train.resistance(vbar[flat]), rel=1e-3)
    # 3. coasting (force zero) and 4. braking at the end
    assert np.any((np.abs(f) < 1e-3 * train.max_braking_force_n) & (s[:-1] > s[0] + 0.5 * (s[-1] - s[0])))
    assert f[-1] < 0 and f[-3:].max() < 0


@pytest.mark.parametrize(
    ("track", "a", "b", "factor"),
    [
        ("00_reference", 0.0, 8500.0, 1.3),
        ("00_var_gradient_plus_10", 0.0, 48531.0, 1.15),
        ("00_var_speed_limit_100", 0.0, 48531.0, 1.1),
    ],
)
def test_convex_and_nonconvex_planners_agree_on_energy(track: str, a: float, b: float, factor: float) -> None:
    """Two formulations (an SOCP in v^2 over position, an NLP in time solved by IPOPT from
    a guess of its own) on the 00_* tracks: the pantograph energy within 1 %, the same
    running time. At 800 intervals: with 300 equal time steps (5.2 s) the NLP stays 4 %
    above the SOCP on the 10 permille climb (474 kWh at 800 against 472 kWh)."""
    train, trk = _virm(track, a, b)
    t = factor * max_effort(train, trk, a, b).running_time_s
    req = SectionRequest(a, b, Objective.MIN_ENERGY, t, intervals=800)
    c, n = plan(train, trk, req, "convex"), plan(train, trk, req, "nonconvex")
    assert c.late_s == 0.0 and n.late_s == 0.0
    assert n.energy_kwh == pytest.approx(c.energy_kwh, rel=0.01)
    assert n.trip_time_s == pytest.approx(c.trip_time_s, rel=1e-4)


def test_convex_plan_replayed_in_the_plant() -> None:
    """The plan's interval forces, applied by position to the plant's force model (RK4 in
    v^2/2 on 0.25 m steps), bring the train to rest at the stop, on the planned time (at
    5 m before the stop: the last metres, run at a walking pace, make the arrival time
    sensitive to a few centimetres)."""
    spec = load_scenario("beijing-yizhuang-journey")
    train, track = make_train(spec.train), make_track(spec)
    p = plan(train, track, SectionRequest(2631.0, 3906.0, Objective.MIN_ENERGY, 110.0, intervals=300), "convex")
    model = fast_model(train, track)
    e, t, s = 0.0, 0.0, p.s_m[0]
    h = 0.25
    t_near = math.nan
    while s < p.s_m[-1] - 1e-9 and (e > 0 or s == p.s_m[0]):
        step = min(h, p.s_m[-1] - s)
        i = min(int(np.searchsorted(p.s_m, s + 0.5 * step)) - 1, p.force_n.size - 1)
        fk = float(p.force_n[i])

        def g(x: float, en: float, fk: float = fk) -> float:
            return model.accel(x, math.sqrt(max(2 * en, 0.0)), max(fk, 0.0), max(-fk, 0.0))[0]

        k1 = g(s, e)
        k2 = g(s + step / 2, e + step / 2 * k1)
        k3 = g(s + step / 2, e + step / 2 * k2)
        k4 = g(s + step, e + step * k3)
        e_new = max(e + step / 6 * (k1 + 2 * k2 + 2 * k3 + k4), 0.0)
        t += 2 * step / max(math.sqrt(2 * e) + math.sqrt(2 * e_new), 1e-9)
        e, s = e_new, s + step
        if math.isnan(t_near) and s >= p.s_m[-1] - 5.0:
            t_near = t
    assert s == pytest.approx(p.s_m[-1], abs=1.0)  # at rest within a metre of the stop
    assert t_near == pytest.approx(float(np.interp(p.s_m[-1] - 5.0, p.s_m, p.t_s)), abs=0.1)


def test_plan_and_runtime_commands(tmp_path: Path) -> None:
    res = runner.invoke(app, ["runtime", "beijing-yizhuang-journey", "--json", "--out", str(tmp_path / "rt")])
    assert res.exit_code == 0, res.output
    rt = json.loads(res.stdout)
    assert len(rt["sections"]) == 13 and set(rt["sections"][0]) >= {"from_m", "to_m", "min_running_time_s"}
    assert rt["total_s"] == pytest.approx(sum(s["min_running_time_s"] for s in rt["sections"]))
    assert (tmp_path / "rt" / "runtime.png").read_bytes()[:4] == b"\x89PNG"
    out = tmp_path / "plan"
    res = runner.invoke(
        app,
        [
            "plan",
            "flirt-fribourg-bern",
            "--objective",
            "min-energy",
            "--running-time",
            "1250",
            "--json",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    pj = json.loads(res.stdout)
    assert {"trip_time_s", "energy_j", "energy_kwh"} <= set(pj)
    assert pj["trip_time_s"] == pytest.approx(1250.0, rel=1e-5)
    header = (out / "plan.csv").read_text().splitlines()[0]
    assert header == "section,s_m,t_s,v_mps,force_n,force_acts"
    assert (out / "plan.png").read_bytes()[:4] == b"\x89PNG"
    for args, msg in (
        (["plan", "flirt-fribourg-bern", "--formulation", "socp"], "--formulation"),
        (["plan", "flirt-fribourg-bern", "--objective", "fast"], "--objective"),
        (["plan", "flirt-fribourg-bern", "--running-time", "-3"], "--running-time"),
        (["runtime", "no-such-scenario"], "not a file and not a built-in"),
    ):
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and msg in res.output and "Traceback" not in res.output


def test_passing_point_window_and_speed_bound_are_honoured() -> None:
    """A passing point at 3300 m between the Beijing stops at 2631 and 3906 m: the free
    min-energy plan passes at 51.9 s and 13.8 m/s; with a window [40, 45] s and at most
    50 km/h there it passes at 45 s and 50 km/h, for more energy."""
    from railmpc.planning.planner import PlanError
    from railmpc.planning.socp import PassingPoint

    spec = load_scenario("beijing-yizhuang-journey")
    train, track = make_train(spec.train), make_track(spec)
    free = plan(train, track, SectionRequest(2631.0, 3906.0, Objective.MIN_ENERGY, 110.0), "convex")
    assert float(np.interp(3300.0, free.s_m, free.t_s)) > 46.0
    pp = PassingPoint(3300.0, 40.0, 45.0, 5.0, 50 / 3.6)
    held = plan(train, track, SectionRequest(2631.0, 3906.0, Objective.MIN_ENERGY, 110.0, passing=(pp,)), "convex")
    assert 40.0 - 1e-6 <= float(np.interp(3300.0, held.s_m, held.t_s)) <= 45.0 + 1e-6
    assert float(np.interp(3300.0, held.s_m, held.v_mps)) <= 50 / 3.6 + 1e-6
    assert held.energy_kwh > free.energy_kwh and held.late_s == 0.0
    with pytest.raises(PlanError, match="convex planner only"):
        plan(train, track, SectionRequest(2631.0, 3906.0, Objective.MIN_ENERGY, 110.0, passing=(pp,)), "nonconvex")


def test_plan_nodes_leave_no_sliver_interval_and_keep_every_cut() -> None:
    """A limit change a rounding error from a grid node (2e-13 m on a TTOBench line:
    Clarabel stalled on the sliver) and two changes 1 m apart: the nodes hold every change
    and no grid node within a tenth of an interval of one."""
    from railmpc.planning.planner import plan_nodes

    near = 1000.0 + 2e-13  # the grid node at 1000 m, rounded
    track = Track(
        3000.0,
        PiecewiseConstant((0.0, 2001.0), (0.0, 0.005)),
        PiecewiseConstant((0.0, near, 2000.0), (20.0, 15.0, 10.0)),
    )
    nodes = plan_nodes(track, 0.0, 3000.0, 30)
    assert {near, 2000.0, 2001.0} <= set(nodes.tolist())
    gaps = np.diff(nodes)
    assert gaps.min() == pytest.approx(1.0)  # the two real changes, 1 m apart
    cuts = np.array([near, 2000.0, 2001.0])
    grid = [x for x in nodes if x not in cuts and 0.0 < x < 3000.0]
    assert min(np.abs(np.subtract.outer(grid, cuts)).min(axis=1)) >= 10.0
