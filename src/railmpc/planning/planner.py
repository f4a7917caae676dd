"""The open-loop planner: one optimal trajectory per section, no plant and no delays.

Either formulation plans from a speed at one stop to a speed at the next (default: rest to
rest), with the objective

- ``min-time``: the running time;
- ``min-energy``: the energy at the pantograph (traction / eta_trk less eta_reg times the
  electric brake's share of the braking, plus the auxiliaries' power times the running
  time) within a running time;
- ``mixed``: running time [s] + ``energy_weight_s_per_kwh`` * pantograph energy [kWh].

The convex planner is the position-domain SOCP of :mod:`railmpc.formulations.convex` on N
intervals; the nonconvex one is the tau-domain NLP of :mod:`railmpc.formulations.nonconvex`
on N equal time steps (no time region: the plan is not delayed).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from railmpc.delays import ChannelName
from railmpc.formulations.base import SOLVED, PlanRequest, SolveStatus, TimePlan
from railmpc.formulations.nonconvex import EnergyAt, NonconvexFormulation, NonconvexSettings
from railmpc.planning.runtime import max_effort
from railmpc.planning.socp import PassingPoint, plan_socp
from railmpc.track import Track
from railmpc.train import EnvelopeKind, Train, auxiliary_kwh, pantograph_kwh

FloatArray = NDArray[np.float64]

# intervals where a power limit can bind are split until each part changes the envelope's
# speed by at most this share of its mean speed, into at most REFINE_MAX_SPLIT parts
REFINE_REL_DV = 0.02
REFINE_MAX_SPLIT = 16
# and intervals inside which the envelope's speed leaves the profile of v^2 linear between
# the interval's nodes by more than this share, until it would not
REFINE_SHAPE_TOL = 0.002


class Objective(StrEnum):
    MIN_TIME = "min-time"
    MIN_ENERGY = "min-energy"
    MIXED = "mixed"


@dataclass(frozen=True)
class SectionRequest:
    """Args:
    from_m, to_m: the section [m].
    objective: what to minimise.
    running_time_s: min-energy and mixed: the latest arrival after departure [s] (None: no
        limit; min-energy then needs one).
    energy_weight_s_per_kwh: mixed: seconds one kWh at the pantograph is worth.
    v_start_mps, v_end_mps: speeds at the two ends [m/s].
    intervals: N, the position intervals (convex) or time steps (nonconvex).
    passing: passing points between the ends (convex planner only): time windows from the
        departure and speed bounds.
    """

    from_m: float
    to_m: float
    objective: Objective = Objective.MIN_TIME
    running_time_s: float | None = None
    energy_weight_s_per_kwh: float = 0.0
    v_start_mps: float = 0.0
    v_end_mps: float = 0.0
    intervals: int = 300
    passing: tuple[PassingPoint, ...] = ()


@dataclass(frozen=True)
class PlannedSection:
    """One section's optimal trajectory; ``force_n[i]`` acts between nodes i and i + 1
    (convex), or is the force at node i (nonconvex, linear in time between nodes)."""

    request: SectionRequest
    formulation: str
    status: SolveStatus
    s_m: FloatArray
    t_s: FloatArray
    v_mps: FloatArray
    force_n: FloatArray
    energy_j: float  # traction work at the wheel
    regenerated_j: float  # braking work the electric brake takes, at the wheel
    energy_kwh: float  # at the pantograph, auxiliaries included
    build_s: float
    solve_s: float
    relaxation_gap: float  # convex: max |rho v_bar - 1|; NaN for the nonconvex planner
    late_s: float  # planned arrival past the running time (0 if met)
    converged: bool = True  # convex: its outer loop settled (socp.SETTLED_MPS); nonconvex: IPOPT's own verdict
    solves: int = 1  # convex: the SOCPs solved
    auxiliary_kwh: float = 0.0  # the auxiliaries' share of energy_kwh

    @property
    def trip_time_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    @property
    def ok(self) -> bool:
        return self.status in SOLVED


class PlanError(ValueError):
    """The planner could not produce a trajectory (the message says why)."""


def plan_convex(train: Train, track: Track, req: SectionRequest) -> PlannedSection:
    """The SOCP planner of :mod:`railmpc.planning.socp` (delays and rate limits play no part
    in an open-loop plan)."""
    build0 = time.perf_counter()
    model = replace(train, traction_delay_s=0.0, braking_delay_s=0.0)
    nodes = plan_nodes(track, req.from_m, req.to_m, req.intervals, [p.position_m for p in req.passing])
    if req.objective is Objective.MIN_TIME:
        w_t, w_e = 1.0, 1e-9 / 3.6e6  # (a tie-break: no traction and braking at once)
    elif req.objective is Objective.MIN_ENERGY:
        w_t, w_e = 0.0, 1.0 / 3.6e6
    else:
        w_t, w_e = 1.0, req.energy_weight_s_per_kwh / 3.6e6
    w_t += w_e * model.auxiliary_power_w  # the auxiliaries' energy is their power times the time
    limit = req.running_time_s if req.running_time_s is not None else math.inf
    if req.objective is Objective.MIN_TIME:
        limit = math.inf
    # (a coarse envelope is enough for a tangent point)
    env = max_effort(model, track, req.from_m, req.to_m, req.v_start_mps, req.v_end_mps, (req.to_m - req.from_m) / 2000)
    nodes = refine_shape_nodes(env.s_m, env.v_mps, refine_power_nodes(model, env.s_m, env.v_mps, nodes))
    b_hat = np.interp(nodes, env.s_m, env.v_mps) ** 2  # the first tangent points (Davis a1 v, power)
    build_s = time.perf_counter() - build0
    try:
        res = plan_socp(model, track, nodes, req.v_start_mps, req.v_end_mps, w_t, w_e, limit, b_hat, req.passing)
    except ValueError as e:
        raise PlanError(str(e)) from None
    if not res.ok:
        raise PlanError(f"the convex planner failed on {req.from_m:g}-{req.to_m:g} m: Clarabel {res.status}")
    trk = float(np.sum(np.maximum(res.force_n, 0.0) * np.diff(nodes)))
    # the electric brake's share as the train blends it (electric first, up to its force and
    # power limits, trapezoidal between the nodes), not the solver's electric share, which is
    # arbitrary wherever energy has no price (a minimum-time plan reported a third of it)
    brk = np.maximum(-res.force_n, 0.0)
    blended = 0.5 * (model.regenerated(brk, res.v_mps[:-1]) + model.regenerated(brk, res.v_mps[1:]))
    regen = float(np.sum(blended * np.diff(nodes)))
    late = max(0.0, float(res.t_s[-1]) - limit) if math.isfinite(limit) else 0.0
    status = SolveStatus.OPTIMAL if res.status == "Solved" else SolveStatus.INACCURATE
    running = float(res.t_s[-1] - res.t_s[0])
    return PlannedSection(
        req, "convex", status, res.s_m, res.t_s, res.v_mps, res.force_n, trk, regen,
        pantograph_kwh(model, trk, regen, running), build_s, res.solve_s, res.relaxation_gap, late, res.converged,
        res.solves, auxiliary_kwh(model, running),
    )  # fmt: skip


def plan_nodes(
    track: Track, from_m: float, to_m: float, intervals: int, extra_m: list[float] | None = None
) -> FloatArray:
    """``intervals`` equal intervals over [from_m, to_m], each split where a speed limit or
    a gradient changes (so that every interval has one limit and one gradient: the limit
    at a node is then the lower of its two intervals' only at a real change), and at the
    ``extra_m`` positions (passing points)."""
    grid = np.linspace(from_m, to_m, intervals + 1)
    marks = (*track.speed_limit.starts_m, *track.gradient.starts_m, *(extra_m or []))
    cuts = np.unique([x for x in marks if from_m + 0.5 < x < to_m - 0.5])
    cuts = cuts[np.concatenate(([True], np.diff(cuts) > 1e-6))] if cuts.size else cuts
    # drop the grid nodes closer than a tenth of an interval to a cut, one a rounding error
    # away included (no sliver intervals: one of 2e-13 m stalled Clarabel); every cut stays
    gap = 0.1 * (to_m - from_m) / intervals
    inner = grid[1:-1]
    if cuts.size:
        j = np.searchsorted(cuts, inner)
        left, right = cuts[np.maximum(j - 1, 0)], cuts[np.minimum(j, cuts.size - 1)]
        inner = inner[np.minimum(np.abs(inner - left), np.abs(inner - right)) >= gap]
    return np.unique(np.concatenate(([from_m], inner, cuts, [to_m])))


def refine_power_nodes(
    train: Train, s_m: FloatArray, v_mps: FloatArray, nodes: FloatArray, rel_dv: float | None = None
) -> FloatArray:
    """``nodes`` with every interval split in equal parts where a power limit can bind and
    the profile ``(s_m, v_mps)`` (the max-effort envelope) changes speed over it by more
    than ``rel_dv`` (default :data:`REFINE_REL_DV`) of its mean speed: accelerating above
    the traction's knee ``P / F_max``, braking above the electric brake's ``P_reg / F_reg``.
    One force per interval must keep the power at the faster node, so a coarse interval
    there holds the force below what the train gives over the rest of it (0.8 % of the
    energy of a 48.5 km plan at N = 300); split until each part changes speed by at most
    ``rel_dv``, at most :data:`REFINE_MAX_SPLIT` parts."""
    rel_dv = REFINE_REL_DV if rel_dv is None else rel_dv
    v = np.interp(nodes, s_m, v_mps)
    v0, v1 = v[:-1], v[1:]
    env = train.traction
    knee_trk = env.power_w / env.max_force_n if env.kind is EnvelopeKind.CONSTANT_POWER and env.power_w else math.inf
    knee_reg = math.inf
    if train.regen_power_w is not None and train.regen_max_force_n is not None and train.regen_efficiency > 0:
        knee_reg = train.regen_power_w / train.regen_max_force_n
    fast = np.maximum(v0, v1)
    powered = ((v1 > v0) & (fast > knee_trk)) | ((v1 < v0) & (fast > knee_reg))
    rel = np.abs(v1 - v0) / np.maximum(0.5 * (v0 + v1), 0.1)
    return _split(nodes, np.where(powered, np.ceil(rel / rel_dv), 1))


def refine_shape_nodes(s_m: FloatArray, v_mps: FloatArray, nodes: FloatArray, tol: float | None = None) -> FloatArray:
    """``nodes`` with every interval split in equal parts where the profile ``(s_m, v_mps)``
    (the max-effort envelope) leaves, inside the interval, the one a plan can follow there
    (constant acceleration: v^2 linear between the nodes) by more than ``tol`` (default
    :data:`REFINE_SHAPE_TOL`) of its speed: where the envelope reaches a limit, leaves it
    or bends. An interval that holds such a kink made the minimum-time plan lose the
    envelope's time over it (FLIRT Fribourg-Bern: +0.46 % at N = 300). The deviation of a
    linear interpolation falls with the square of the split, so ``sqrt(deviation / tol)``
    parts, at most :data:`REFINE_MAX_SPLIT`."""
    tol = REFINE_SHAPE_TOL if tol is None else tol
    k = np.clip(np.searchsorted(nodes, s_m, side="right") - 1, 0, nodes.size - 2)
    b_nodes = np.interp(nodes, s_m, v_mps**2)
    w = (s_m - nodes[k]) / (nodes[k + 1] - nodes[k])
    v_lin = np.sqrt(np.maximum(b_nodes[k] + w * (b_nodes[k + 1] - b_nodes[k]), 0.0))
    worst = np.zeros(nodes.size - 1)
    np.maximum.at(worst, k, np.abs(v_lin - v_mps) / np.maximum(v_lin, 1.0))
    return _split(nodes, np.ceil(np.sqrt(worst / tol)))


def _split(nodes: FloatArray, parts: FloatArray) -> FloatArray:
    """``nodes`` with interval k split into ``parts[k]`` equal parts (1 to
    :data:`REFINE_MAX_SPLIT`)."""
    n = np.clip(parts, 1, REFINE_MAX_SPLIT).astype(int)
    if np.all(n == 1):
        return nodes
    pieces = [np.linspace(a, b, k + 1)[:-1] for a, b, k in zip(nodes[:-1], nodes[1:], n, strict=True)]
    return np.concatenate((*pieces, nodes[-1:]))


def plan_nonconvex(train: Train, track: Track, req: SectionRequest) -> PlannedSection:
    """The NLP planner on ``req.intervals`` equal time steps, solved by IPOPT from a
    trapezoid guess."""
    build0 = time.perf_counter()
    model = replace(train, traction_delay_s=0.0, braking_delay_s=0.0)
    limit = req.running_time_s if req.running_time_s is not None else math.inf
    if req.objective is Objective.MIN_TIME:
        w_t, w_e = 1.0, 0.0
    elif req.objective is Objective.MIN_ENERGY:
        w_t, w_e = 1e-6, 1.0 / 3.6e6
    else:
        w_t, w_e = 1.0, req.energy_weight_s_per_kwh / 3.6e6
    settings = NonconvexSettings(
        w_t=w_t + w_e * model.auxiliary_power_w,
        w_e=w_e,
        arrival_max_s=limit if req.objective is not Objective.MIN_TIME else math.inf,
        max_iter=3000,  # the solve's only limit: a plan does not depend on the machine's load
        energy_at=EnergyAt.PANTOGRAPH,
        final_speed_mps=req.v_end_mps,
    )
    form = NonconvexFormulation(
        model, track, req.to_m, 1.0, 0, ChannelName.TRACTION, settings, origin_m=req.from_m, min_tau_intervals=2
    )
    form.prepare(req.intervals)  # the build (CasADi graph, IPOPT instance)
    form.set_initial_guess(*_envelope_guess(model, track, req, limit))
    build_s = time.perf_counter() - build0
    res = form.solve(PlanRequest(0.0, req.from_m, req.v_start_mps, intervals_ahead=req.intervals))
    if not res.ok or not isinstance(res.plan, TimePlan):
        raise PlanError(f"the nonconvex planner failed on {req.from_m:g}-{req.to_m:g} m: {res.status.value}")
    p = res.plan
    force = p.traction_n - p.braking_n
    # energies by the trapezoid rule in time over the force knots, speed interpolated
    v_k = np.interp(p.knots_t, p.t_nodes, p.v_mps)
    dt = np.diff(p.knots_t)
    trk_p = np.maximum(force, 0.0) * v_k
    brk = np.maximum(-force, 0.0)
    reg_p = (model.regenerated(brk, v_k) if model.regen_max_force_n else np.zeros_like(brk)) * v_k
    trk = float(np.sum(0.5 * (trk_p[:-1] + trk_p[1:]) * dt))
    regen = float(np.sum(0.5 * (reg_p[:-1] + reg_p[1:]) * dt))
    late = max(0.0, p.arrival_s - limit) if math.isfinite(limit) else 0.0
    f_nodes = np.interp(p.t_nodes, p.knots_t, force)
    running = float(p.t_nodes[-1] - p.t_nodes[0])
    return PlannedSection(
        req, "nonconvex", res.status, p.s_m, p.t_nodes, p.v_mps, f_nodes, trk, regen,
        pantograph_kwh(model, trk, regen, running), build_s, res.solve_time_s, math.nan, late,
        auxiliary_kwh=auxiliary_kwh(model, running),
    )  # fmt: skip


def _envelope_guess(
    train: Train, track: Track, req: SectionRequest, limit: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(t, s, v) of the max-effort envelope capped at the one cruising speed that meets the
    running time (found by bisection): the NLP's first guess, made without the convex
    planner. (The closed loop's trapezoid guess led IPOPT to plans 170 s late on a 48.5 km
    run; the envelope slowed down uniformly, to a local optimum 4 % above the convex one on
    a long climb.)"""
    env = max_effort(train, track, req.from_m, req.to_m, req.v_start_mps, req.v_end_mps, (req.to_m - req.from_m) / 2000)
    ds = np.diff(env.s_m)

    def times(v: FloatArray) -> FloatArray:
        return np.concatenate(([0.0], np.cumsum(2.0 * ds / np.maximum(v[:-1] + v[1:], 1e-6))))

    v = env.v_mps
    if math.isfinite(limit) and limit > env.running_time_s:
        lo, hi = 0.05, float(env.v_mps.max())
        for _ in range(60):
            cap = 0.5 * (lo + hi)
            if times(np.minimum(env.v_mps, cap))[-1] > limit:
                lo = cap
            else:
                hi = cap
        v = np.minimum(env.v_mps, hi)
    return times(v), env.s_m, v


def plan(train: Train, track: Track, req: SectionRequest, formulation: str = "convex") -> PlannedSection:
    """Plan one section with the ``formulation`` ("convex" or "nonconvex")."""
    if req.to_m <= req.from_m:
        raise PlanError(f"a section must run forwards ({req.from_m:g} -> {req.to_m:g} m)")
    if req.passing and formulation != "convex":
        raise PlanError("passing points (time windows, speed bounds) are honoured by the convex planner only")
    if req.objective is Objective.MIN_ENERGY and req.running_time_s is None:
        raise PlanError("minimum energy needs a running time (the energy falls as the running time grows)")
    if formulation == "convex":
        return plan_convex(train, track, req)
    if formulation == "nonconvex":
        return plan_nonconvex(train, track, req)
    raise PlanError(f"unknown formulation {formulation!r} (convex or nonconvex)")
