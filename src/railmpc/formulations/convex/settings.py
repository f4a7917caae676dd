"""The convex problem's settings and weights."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from railmpc.formulations.base import PassingPoint
from railmpc.formulations.convex.window import CommittedWindow

# the cost of the stop cone's slack per N/kg of braking it stands for, in units of the
# lateness weight: far above the braking reserve (LAST_RESERVE_WEIGHT on both node forces
# of the interval), so that the plan spends all of its braking before it plans a stop it
# cannot make
STOP_SLACK_WEIGHT = 100.0
# braking beyond the reserve in the interval into the stop costs this much more than
# before it: a plan that finds itself short corrects early, where a small correction is
# enough, instead of at the end, where the same error takes much more braking
LAST_RESERVE_WEIGHT = 10.0
# the cost of a piecewise-constant plan's braking beyond B_max (its reserve cones' second
# slack) per m/s, in units of the lateness weight: above LAST_RESERVE_WEIGHT, so that even
# into the stop the plan spends its reserve first, and low enough for Clarabel's fast path
# (no equilibration), which at 100 calls such re-solves infeasible
BEYOND_LIMIT_WEIGHT = 20.0
# an interval whose |rho v_bar - 1| exceeds this has an open relaxation: its force is taken
# from the energy balance of its planned speeds (ConvexFormulation._extract)
RELAXATION_OPEN = 1e-4
# a plan solved again with its final braking held is taken only if its relaxation opens by
# no more than this, or than the first plan's (release.holds_up): held solves that end
# "almost solved" open it by up to a few 1e-4, held braking that cannot reach the stop
# "solves" by opening one interval by hundreds
HELD_RELAXATION_TOL = 1e-2


class EnergyTerm(StrEnum):
    TRACTION = "traction"  # w_e sum gamma^+ ds        (thesis Eq. 5.2.1.1)
    REGENERATIVE = "regenerative"  # w_e sum max(gamma, sigma gamma) ds  (thesis Eq. 4.1.2.14)


@dataclass(frozen=True)
class ConvexSettings:
    """Args:
    w_rho: weight on sum(rho) (time); the thesis uses 1000.
    w_e: weight on the energy term.
    energy_term: which energy term.
    regen_factor: sigma in [0, 1), the recovered share of braking (regenerative term).
    arrival_min_s, arrival_max_s: the arrival window [s].
    lateness_weight: cost per second outside the window (the window is soft, so a late
        train still gets a plan, with its lateness reported); None = automatic (1000 times
        the largest marginal value of a second).
    smoothing: weight of sum (gamma_{k+1} - gamma_k)^2 against the normalised objective.
        The midpoint scheme leaves node speeds free to alternate (odd-even mode) at no
        cost where traction is positive; a small weight picks the smooth plan among
        equally good ones, a larger one trades optimality for smoother control.
    tol: Clarabel's gap and feasibility tolerances.
    time_limit_s: Clarabel's time limit per solve (None = no limit).
    rate_limit_n_per_s: if set, the plan's force moves at most this much per second
        between neighbouring intervals and away from the force applied at the start
        (sequential linearisation, see ``ConvexFormulation.solve``).
    rate_iterations: at most this many solves per re-plan to make the linearisation
        consistent (a re-plan after a consistent one normally needs one).
    secant_widen: a traction piece counts as binding where the last plan's speed lies in
        its window widened by this factor (``ConvexFormulation._secant_rows``).
    secant_halfwidth: relative half-width of the speed window of the secant of 1/v.
    speed_margin_mps: the plan's node speeds keep this far below the limits (between nodes,
        and where the plant runs ahead of the plan, the train may be faster than at the nodes).
    node_smoothing: weight of sum (g_{k+1} - g_k)^2 over the node forces per unit mass of
        a rate-limited plan (``ConvexFormulation._node_smoothing``). The dynamics see only
        interval means, and the first node force is the one applied, so node forces that
        alternate about a steady force cost nothing wherever the speed limit fixes the
        means; the weight must pay for the small speed dip that lets the plan settle instead.
    braking_reserve: braking beyond (1 - reserve) B_max costs a slack (weighted like
        lateness) per node force of a rate-limited plan, per interval of a piecewise-constant
        one: the plan keeps that share in hand for the re-plans (see
        ``NonconvexSettings.braking_reserve``).
    energy_cone_slack: the kinetic-energy cones of the braking intervals (``rows.py``) let
        a plan lose speed as if it braked this share of B_max harder than its forces say.
        Where the relaxation is tight a cone (the energy balance with tangents at the last
        plan) and the momentum form say nearly the same and are active together: a
        degenerate optimum, which Clarabel reaches only to reduced accuracy (with 0, 88 of
        the 119 re-plans of ``short-2km-convex`` seed 3, some run to its 200 iterations;
        with 1e-3, 6). Slack by this share, a cone binds only where a plan would open the
        relaxation to brake harder than that.
    passing: passing points (each at a node): their time windows are soft like the
        arrival's, their speed bounds soft at ``PASSING_SPEED_WEIGHT``.
    node_power_limits: keep a constant-power limit (traction, electric brake) at both
        nodes of every interval (``power.py``); False: at the interval's mean speed only,
        through the envelope pieces (thesis Eq. 5.2.1.17).
    window: unequal delays: the longer-delay channel's committed window (``window.py``),
        and the plan is a :class:`~railmpc.formulations.base.TimePlan` read channel by
        channel; None: equal delays (both channels act together).
    """

    w_rho: float = 1000.0
    w_e: float = 0.0
    energy_term: EnergyTerm = EnergyTerm.TRACTION
    regen_factor: float = 0.0
    arrival_min_s: float = 0.0
    arrival_max_s: float = float("inf")
    lateness_weight: float | None = None
    smoothing: float = 1e-2
    tol: float = 1e-8
    time_limit_s: float | None = None
    rate_limit_n_per_s: float | None = None
    rate_iterations: int = 4
    secant_widen: float = 1.1
    node_smoothing: float = 1e-2
    braking_reserve: float = 0.0
    energy_cone_slack: float = 1e-3
    secant_halfwidth: float = 0.05
    speed_margin_mps: float = 0.0
    passing: tuple[PassingPoint, ...] = ()
    node_power_limits: bool = True
    window: CommittedWindow | None = None
