"""The nonconvex problem's settings and constants."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railmpc.formulations.base import PassingPoint

FloatArray = NDArray[np.float64]

STATIC_FRICTION_SPEED_MPS = 0.05
BRAKE_FADE_SPEED_MPS = 0.005  # braking fades out below about this speed (cannot reverse a train)
MANY_CHANGES = 12  # more gradient changes in a section than this: a table look-up, not tanh steps
WORK_GRID_M = 10.0  # the grid of the grade's work spline on such a line
MANY_LIMIT_CHANGES = 60  # (the limit's kinks made IPOPT fail 24 of 216 re-solves on Fribourg-Bern)
SIZE_TIERS = (3, 6, 10, 15, 25, 35, 50, 75, 100, 150, 200, 300, 400, 600, 800, 1200, 1600)


class EnergyAt(StrEnum):
    WHEEL = "wheel"  # the traction work at the wheel
    PANTOGRAPH = "pantograph"  # traction / eta_trk, regeneration credited at eta_reg


@dataclass(frozen=True)
class NonconvexSettings:
    """Args:
    w_t: weight on the arrival time [1/s] (thesis w_t).
    w_e: weight on the traction energy at the wheel [1/J] (thesis w_e).
    w_dctrl: weight on sum |dF/dt| over the plan (thesis w_dctrl, Eq. 7.2.1.29-30).
    arrival_min_s, arrival_max_s: the arrival window [s] (soft, as in the convex case).
    lateness_weight: cost per second outside the window; None = 1000 (w_t + w_e * P_max).
    tol: IPOPT's tolerance.
    budget_s: wall-clock limit of one solve [s] (IPOPT max_wall_time); None (the default,
        as the convex formulation's ``time_limit_s``): none, the iteration limit alone, so
        a result does not depend on the machine's load. A caller who must bound a solve's
        wall time sets one (``benchmarks/scaling.py``); the closed loop's real-time mode
        bounds a re-solve by its deadline instead.
    max_iter: IPOPT's iteration limit.
    braking_reserve: a share of the braking limit the plan keeps in hand: braking beyond
        (1 - reserve) B_max costs (a slack per tau node, weighted like lateness), so the
        plan brakes short of the limit and the re-plans can brake harder when noise or a
        model error leaves the train behind its plan. 0: the thesis's hard limit only.
    braking_rate_reserve: the same for the braking rate limit: braking that rises faster
        than (1 - reserve) times the rate limit costs (a slack per tau interval). With a
        slow rate limit a plan's braking is mostly its ramp, so a reserve on the level
        alone leaves the re-plans little to add; one on the ramp lets them brake harder
        from the start of the braking. 0: the rate limit only.
    passing: passing points: the tau region gets a phase to each (its time window soft like
        the arrival's, its speed bounds soft at ``PASSING_SPEED_WEIGHT``).
    dual_warm_start: start IPOPT from the multipliers of the last solution of the same
        problem size too (unshifted: the primal start is shifted in time, the multipliers
        are not), not only from the shifted primal plan.
    solver_options: further CasADi ``nlpsol`` options as (name, value) pairs, over the
        defaults (e.g. ``("ipopt.mu_init", 1e-4)``; ``benchmarks/nonconvex_solvers.py``).
    """

    w_t: float = 1.0
    w_e: float = 0.0
    w_dctrl: float = 0.0
    arrival_min_s: float = 0.0
    arrival_max_s: float = math.inf
    lateness_weight: float | None = None
    tol: float = 1e-6
    budget_s: float | None = None
    max_iter: int = 500
    braking_reserve: float = 0.0
    braking_rate_reserve: float = 0.0
    energy_at: EnergyAt = EnergyAt.WHEEL
    final_speed_mps: float = 0.0
    speed_margin_mps: float = 0.0  # the plans keep this far below every speed limit
    passing: tuple[PassingPoint, ...] = ()
    dual_warm_start: bool = False
    solver_options: tuple[tuple[str, Any], ...] = ()
