"""The final braking is not released to be made up beyond the reserve (``release.py``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import railmpc.formulations.convex.formulation as cf
from railmpc import load_scenario, run
from railmpc.formulations.base import SolveStatus
from railmpc.formulations.convex.layout import Columns
from railmpc.formulations.convex.release import hold_rows, holds_up, relaxation_gap, releases, releases_into_reserve
from railmpc.formulations.convex.settings import HELD_RELAXATION_TOL
from railmpc.montecarlo import seeded

SOFT, TOL = 0.9, 1e-6  # the braking the reserve leaves, per unit mass (B_max = 1)


@pytest.mark.parametrize(
    ("forces", "released"),
    [
        ([-0.3, 0.1, -0.95, -1.0], True),  # released, then beyond the reserve
        ([-0.3, -0.2, -0.95], True),  # eased off, then beyond
        ([-0.3, -0.5, -0.95, -1.0], False),  # not released
        ([-0.3, 0.1, -0.9, -0.9], False),  # released, within the reserve
        ([0.0, 0.2, -0.95, -1.0], False),  # no braking at the start
        ([-0.3, 0.1], False),  # the interval into the stop alone
    ],
)
def test_a_release_into_the_reserve_is_told_from_the_plan_s_node_forces(forces: list[float], released: bool) -> None:
    assert releases_into_reserve(np.array(forces), SOFT, TOL) is released


def test_only_a_plan_in_the_final_brake_with_a_reserve_is_held() -> None:
    """The same released plan: held in the final brake (the last plan braked over every
    interval ahead), not where the last plan coasted over one of them, nor without a
    reserve; the hold rows bound every node force after the first."""
    cols = Columns(n_per=3, n_int=3, ng=4)
    x = np.zeros(cols.nx)
    x[cols.node_forces] = [-0.3, 0.1, -0.95, -0.95]
    assert releases(cols, x, np.array([-0.2, -0.9, -0.9]), 0.1, 1.0)
    assert not releases(cols, x, np.array([-0.2, 0.0, -0.9]), 0.1, 1.0)
    assert not releases(cols, x, np.array([-0.2, -0.9, -0.9]), 0.0, 1.0)
    A, b = hold_rows(cols, -0.3)
    assert A.shape == (3, cols.nx) and np.all(b == -0.3)
    assert list(A.indices) == list(range(cols.node_forces.start + 1, cols.node_forces.start + 4))


def test_a_held_plan_that_opens_the_relaxation_does_not_replace_the_first() -> None:
    """Held braking that cannot reach the stop may still "solve" by an interval that takes
    longer than its speeds allow (rho v_bar > 1), gaining speed under the braking: that
    plan is not drivable, and the first plan stands. A held plan as tight as the first, or
    within the tolerance, replaces it."""
    cols = Columns(n_per=3, n_int=2, ng=3)

    def solution(v: list[float], rho: list[float]) -> np.ndarray:
        x = np.zeros(cols.nx)
        x[cols.speeds], x[cols.rhos] = v, rho
        return x

    tight = solution([11.25, 11.0, 0.0], [1 / 11.125, 1 / 5.5])
    assert relaxation_gap(cols, tight) < 1e-12
    # seed 2484's held plan: 2 m at 11.25-11.37 m/s taking 78 s (rho v_bar = 447)
    opened = solution([11.246, 11.374, 0.0], [39.557, 1 / 5.687])
    assert relaxation_gap(cols, opened) == pytest.approx(446.38, abs=0.01)
    assert not holds_up(cols, tight, opened, HELD_RELAXATION_TOL)
    assert holds_up(cols, tight, tight, HELD_RELAXATION_TOL)
    assert holds_up(cols, opened, opened, HELD_RELAXATION_TOL)  # no looser than the first
    almost = solution([11.25, 11.0, 0.0], [1.00025 / 11.125, 1 / 5.5])  # an "almost solved" held plan
    assert holds_up(cols, tight, almost, HELD_RELAXATION_TOL) and not holds_up(cols, tight, almost, 1e-4)


def test_a_re_plan_that_releases_the_committed_braking_is_held_and_the_train_stops_on_the_mark(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``short-2km-convex``, seed 102 of its campaign: re-plans in its final braking release
    the braking committed at their start. Held, every re-plan solved so keeps at least the
    braking at its start, each that replaces the first (``holds_up``) is counted in the
    run's metrics (7), and the train stops within 0.3 m of the mark, no re-solve failing.
    On the way it holds the restriction on the climb without alternating traction and
    braking: 7 reversals in all."""
    held: list[tuple[float, np.ndarray]] = []
    taken: list[bool] = []  # whether each held plan replaced the first (release.holds_up)
    iterate, holds = cf.ConvexFormulation._iterate, cf.holds_up

    def recording(self: cf.ConvexFormulation, sub: Any, *args: Any) -> Any:
        out = iterate(self, sub, *args)
        if sub.hold is not None and out[0] in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE):
            held.append((sub.hold, np.asarray(out[1].x)[sub.cols.node_forces]))
        return out

    def judged(*args: Any) -> bool:
        taken.append(holds(*args))
        return taken[-1]

    monkeypatch.setattr(cf.ConvexFormulation, "_iterate", recording)
    monkeypatch.setattr(cf, "holds_up", judged)
    m = run(seeded(load_scenario("short-2km-convex"), 102)).metrics
    assert any(taken)  # the rule acted
    assert m.braking_holds == sum(taken) and len(taken) == len(held)
    for hold, g in held:
        assert np.all(g[1:] <= hold + 1e-9)
    assert abs(m.stop_error_m) <= 0.3, f"stop error {m.stop_error_m:+.3f} m"
    assert m.failed_solves == 0 and m.both_applied_s == 0.0 and m.max_overspeed_mps <= 0.0
    assert m.force_reversals <= 10, m.force_reversals


@pytest.mark.slow
def test_a_held_plan_is_drivable_in_closed_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """``short-2km-convex`` seed 102 (a run of its campaign whose re-plans hold their final
    braking 7 times). A held problem may solve only by opening its relaxation, as seed
    2484's did (its first 2 m interval taking 78 s, rho v_bar = 447); such a plan does not
    replace the first (``holds_up``): short of the last 10 m (where the stop's own slack
    opens the relaxation) no plan the run takes opens it by more than a few hundredths
    (0.018). A closed-loop run of about 25 s, with ``-m slow``."""
    gaps: list[tuple[float, float]] = []
    extract = cf.ConvexFormulation._extract

    def recording(self: cf.ConvexFormulation, x: Any, t0: float, s0: float, *args: Any) -> Any:
        plan, gap = extract(self, x, t0, s0, *args)
        gaps.append((s0, gap))
        return plan, gap

    monkeypatch.setattr(cf.ConvexFormulation, "_extract", recording)
    m = run(seeded(load_scenario("short-2km-convex"), 102)).metrics
    assert m.braking_holds > 0  # held plans were taken
    before_the_stop = [g for s0, g in gaps if s0 < 1990.0]
    assert len(before_the_stop) > 100 and max(before_the_stop) < 0.1, max(before_the_stop)
    assert m.failed_solves == 0 and m.both_applied_s == 0.0 and m.max_overspeed_mps <= 0.0
    assert abs(m.stop_error_m) <= 0.5, f"stop error {m.stop_error_m:+.3f} m"
