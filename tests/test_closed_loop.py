"""Closed-loop runs of the built-in scenarios: the figures they must reach.

Targets: compensate runs stop within +-0.3 m of the stop (10 000 m; 2 000 m shortened),
min-energy runs arrive no later than t_max + 0.5 s, never over the speed limit
(<= 0.05 m/s), never traction and braking together; the ignore baselines overshoot
visibly more.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from conftest import short_tp1_scenario, shortened_data
from railmpc import builtin_names, load_scenario, run
from railmpc.api import RunResult
from railmpc.scenario.loader import scenario_from_dict

_CACHE: dict[tuple[str, bool], RunResult] = {}
SHORT_M, SHORT_DUE_S = 2000.0, 200.0  # a fifth of the thesis trip, due at its mean speed
SHORT = {"nodes": 81, "mileposts": 41}  # the thesis rows' spacing of both (25 m, 50 m)


def _run(name: str, short: bool = False) -> RunResult:
    if (name, short) not in _CACHE:
        spec = load_scenario(name)
        if short:
            spec = scenario_from_dict(shortened_data(name, SHORT_M, SHORT_DUE_S, **SHORT), f"{name} (2 km)")
        _CACHE[name, short] = run(spec)
    return _CACHE[name, short]


# Each row's tests share one worker (pytest's --dist loadgroup), so the cache above runs the
# compensated row once for both of its tests. Of the whole 10 km rows only minimum time at
# 2.8 s runs by default; the others (55-57 s each in a loaded suite, their blind twins
# 35-55 s) run with ``-m slow``, where the whole reproduction also holds every TP1 row to
# its regression. Minimum energy at 2.8 s runs by default over 2 km as well.
COMPENSATE = [
    pytest.param(
        n,
        False,
        marks=[pytest.mark.xdist_group(n), *([] if n == "thesis-tp1-min-time-2.8" else [pytest.mark.slow])],
        id=n,
    )
    for n in builtin_names()
    if n.startswith("thesis-tp1") and not n.endswith("-ignore")
] + [pytest.param("thesis-tp1-min-energy-2.8", True, marks=pytest.mark.xdist_group("tp1-short"), id="2km-min-energy")]


@pytest.mark.parametrize(("name", "short"), COMPENSATE)
def test_compensated_run_stops_on_the_mark(name: str, short: bool) -> None:
    m = _run(name, short).metrics
    assert m.status == "arrived"
    assert abs(m.stop_error_m) <= 0.3, f"stop error {m.stop_error_m:+.3f} m"
    assert m.lateness_s <= 0.5, f"{m.lateness_s:.2f} s late"
    assert m.max_overspeed_mps <= 0.05
    assert m.both_applied_s == 0.0
    assert m.failed_solves == 0
    nodes = SHORT["nodes"] if short else 401
    assert m.solves >= nodes - 2  # a re-plan at (nearly) every node


@pytest.mark.parametrize(("name", "short"), COMPENSATE)
def test_ignoring_the_delay_overshoots(name: str, short: bool) -> None:
    """The delay-blind baseline overshoots: outside the +-0.3 m the compensated run meets,
    and at least ten times further from the mark."""
    blind = _run(name + "-ignore", short).metrics
    comp = _run(name, short).metrics
    assert blind.stop_error_m > 0.3
    assert blind.stop_error_m > 10 * abs(comp.stop_error_m)


def test_every_builtin_is_valid_and_round_trips_through_toml(tmp_path: object) -> None:
    from railmpc.scenario import scenario_to_toml

    for name in builtin_names():
        spec = load_scenario(name)
        path = tmp_path / f"{name}.toml"  # type: ignore[operator]
        path.write_text(scenario_to_toml(spec))
        assert load_scenario(path) == spec


def test_failed_solves_keep_the_last_plan_and_are_counted(tmp_path: Path) -> None:
    """Every third re-solve fails (injected): the controller keeps the last good plan, the
    failures are counted, and the compensated train still stops on the mark (TP1 over
    2 km, 81 nodes). Every fifth that gives a plan is reported solved to reduced accuracy
    only: its plan is used, and the run counts those re-plans."""
    from dataclasses import replace

    from railmpc.closed_loop import simulate
    from railmpc.formulations.base import PlanRequest, SolveResult, SolveStatus
    from railmpc.metrics import compute_metrics
    from railmpc.scenario import build

    built = build(load_scenario(short_tp1_scenario(tmp_path)))
    real = built.controller.formulation
    calls = {"n": 0, "inaccurate": 0}

    class Flaky:
        def solve(self, request: PlanRequest) -> SolveResult:
            calls["n"] += 1
            if calls["n"] % 3 == 0 and request.s_m < 1900.0:
                return SolveResult(SolveStatus.FAILED, None, 0.0, 0.0, 0, float("nan"), float("nan"))
            res = real.solve(request)
            if calls["n"] % 5 == 0 and res.status is SolveStatus.OPTIMAL:
                calls["inaccurate"] += 1
                return replace(res, status=SolveStatus.INACCURATE)
            return res

        def set_mass(self, mass_kg: float) -> None:
            real.set_mass(mass_kg)

    built.controller.formulation = Flaky()
    log = simulate(built.plant, built.controller, built.timeout_s)
    m = compute_metrics(log, 2000.0, (0.0, 1000.0))
    assert m.failed_solves == sum(1 for r in log.solves if r.status is SolveStatus.FAILED) > 20
    assert m.inaccurate_solves == calls["inaccurate"] > 10
    assert abs(m.stop_error_m) <= 0.3
    assert m.max_overspeed_mps <= 0.05


def test_force_reversals_count_traction_followed_by_braking_or_back() -> None:
    """Pull, coast, brake, pull, brake: three reversals; coasting between two pulls, or two
    brakings, is none, and a force under 5 % of the trip's largest is no force."""
    import numpy as np

    from railmpc.metrics import force_reversals

    traction = np.array([0, 100, 100, 0, 0, 0, 0, 80, 0, 100, 0, 0, 0, 4, 0], dtype=float)
    braking = np.array([0, 0, 0, 0, 50, 0, 0, 0, 0, 0, 0, 90, 90, 0, 4], dtype=float)
    assert force_reversals(traction, braking) == 3
    assert force_reversals(traction, np.zeros_like(braking)) == 0
    assert force_reversals(np.zeros(3), np.zeros(3)) == 0
