"""Unequal delays in the convex problem: the longer-delay channel's committed window.

The plan starts where a command issued now first acts, after the shorter delay. The
longer-delay ("slow") channel's commands for the next ``periods`` control periods are
already in its delay line, so over that window its output is known as a function of
time: :func:`committed_output`, from the request's delay lines. In the position domain
a node's time is ``t_k = t0 + sum_{i<k} dt_i rho_i``, linear in the inverse speeds, so
for the nodes (or intervals) the last plan puts inside the window (``t_hat_k < t0 +
window``) the plan's signed force is tied to that output by linear rows
(:func:`committed_window_rows`):

- where the slow channel is on, the force is its output at the node's time, linearised
  at the last plan's time: ``g_k = -sigma (c(t_hat_k) + c'(t_hat_k) (t_k - t_hat_k))``
  (sigma = +1 for a slow brake, -1 for slow traction), and the other channel is off;
- where it is off, only the other channel may act: ``sigma g_k >= 0`` (the brake's
  side of the signed force is closed when braking is the slow channel, traction's when
  traction is);
- the same on the ramp that crosses the window's end, at the window's end.

Each tie holds within a band of half a period's ramp, never on the other channel's side
of zero, and the interval into the stop (one force, the braking to rest) is left free.

Every row is linear in the columns, so the re-solve stays a second-order cone program;
its nonconvexity (which nodes lie in the window, and when) goes into the linearisation
point, which the formulation's sequential re-solves move to the plan itself.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from railmpc.delays import ChannelName
from railmpc.formulations.base import Plan, PlanRequest, TimePlan
from railmpc.formulations.convex.layout import Columns
from railmpc.train import Train

FloatArray = NDArray[np.float64]

# the slow channel counts as off below this share of the braking limit (per unit mass)
OFF_SHARE = 1e-6
_Rows = tuple[list[int], list[int], list[float], list[float]]  # COO rows: row, column, value; and rhs
# the tie of the plan's force to the committed output holds to this share of one period's
# ramp at the rate limit (of 1 % of the braking limit without one)
WINDOW_BAND_SHARE = 0.5


@dataclass(frozen=True)
class CommittedWindow:
    """The longer delay's lead: ``periods`` control periods of ``period_s`` over which the
    ``slow`` channel's commands are already issued; ``substeps``: the RK4 sub-steps per
    period of a rollout over it (as the plant's, ``approach.py``)."""

    periods: int
    period_s: float
    slow: ChannelName
    substeps: int = 4

    @property
    def length_s(self) -> float:
        return self.periods * self.period_s

    @property
    def sigma(self) -> float:
        """The sign that turns the slow channel's output into minus the signed force."""
        return 1.0 if self.slow is ChannelName.BRAKING else -1.0


@dataclass(frozen=True)
class CommittedOutput:
    """The slow channel's output over a committed window, as the knots (``times_s``,
    ``forces_n``) of a piecewise-linear function of time."""

    window: CommittedWindow
    times_s: FloatArray
    forces_n: FloatArray


def window_of(window: CommittedWindow, request: PlanRequest, model: Train) -> CommittedWindow | None:
    """The committed window of ``request``: a slow braking channel's stretches to the
    request's braking delay where that is longer than the ``model``'s (mode-dependent
    delays: braking from traction); None if it is empty."""
    if window.slow is ChannelName.BRAKING:
        lead = request.braking_delay_s - model.traction_delay_s
        window = replace(window, periods=max(window.periods, round(lead / window.period_s)))
    return window if window.periods > 0 else None


def committed_output(request: PlanRequest, window: CommittedWindow, ramps: bool) -> CommittedOutput:
    """The slow channel's output over the window: with ``ramps`` (rate-limited actuators)
    it ramps from its applied output to each command, reaching it at the end of the
    command's period; otherwise each command holds over its period."""
    t0, T, n = request.t_s, window.period_s, window.periods
    slow_braking = window.slow is ChannelName.BRAKING
    applied = request.braking_applied_n if slow_braking else request.traction_applied_n
    commands = np.zeros(n)
    acts = request.committed
    if acts is not None:
        ch = acts.braking if slow_braking else acts.traction
        commands = np.array([ch.input_at(t0 + (j + 0.5) * T) for j in range(n)])
    if ramps:
        return CommittedOutput(window, t0 + T * np.arange(n + 1), np.concatenate(([applied], commands)))
    times = np.repeat(t0 + T * np.arange(n + 1), 2)[1:-1]  # a jump at each period's start
    return CommittedOutput(window, times, np.repeat(commands, 2))


def committed_window_rows(
    committed: CommittedOutput,
    t0: float,
    dt_per_rho: FloatArray,
    rho_hat: FloatArray,
    cols: Columns,
    m: float,
    bmax: float,
    rate_limit_n_per_s: float | None,
) -> tuple[sp.csr_matrix, FloatArray]:
    """``(A, b)``, rows ``A x <= b``: the plan's force on the slow channel's ``committed``
    output over its window (forces per unit mass ``m``; ``bmax`` the braking limit per unit mass),
    linearised at the inverse speeds ``rho_hat``. Each tie holds within a band of
    ``WINDOW_BAND_SHARE`` of one period's ramp at the rate limit (1 % of the braking limit
    without one): a committed ramp at the rate limit and the plan's own rate-limit rows
    leave an exact tie no interior, and the interior-point solver then ends inaccurate.
    A rate-limited plan (node forces) is tied at the nodes after the first (whose force is
    the applied one), a piecewise-constant one per interval (its mean output over the
    interval's time)."""
    window = committed.window
    ramp = rate_limit_n_per_s * window.period_s / m if rate_limit_n_per_s is not None else 1e-2 * bmax
    band = WINDOW_BAND_SHARE * ramp
    sigma, end = window.sigma, t0 + window.length_s
    t_hat = t0 + np.concatenate(([0.0], np.cumsum(dt_per_rho * rho_hat)))
    kt, kf = committed.times_s, committed.forces_n / m
    ineq: _Rows = ([], [], [], [])
    nodes = bool(cols.ng)
    # the interval into the stop holds one force, the plan's braking to rest: the window
    # leaves it free (tied to the committed output too, it made the re-plans of the last
    # metres infeasible: the committed braking and one force cannot both end at rest on
    # the mark)
    for k in range(1, cols.n_int) if nodes else range(cols.n_int - 1):
        if t_hat[k] >= end - 1e-9:
            if nodes:  # the ramp into node k crosses the window's end: its force there
                _window_end(ineq, window, (kt, kf), t_hat, k, cols, bmax, band)
            break
        if nodes:
            c = float(np.interp(t_hat[k], kt, kf))
            force_col = cols.node_forces.start + k
        else:  # the interval's mean output over its planned time
            grid = np.linspace(t_hat[k], min(t_hat[k + 1], end), 9)
            c = float(np.mean(np.interp(grid, kt, kf)))
            force_col = cols.gamma(k)
        # the slow channel's side: closed where it is off (the other channel alone), and
        # where it is on the other channel is off (sigma g <= 0, whatever the band allows)
        on = c > OFF_SHARE * bmax
        _side(ineq, [force_col], [1.0], sigma if on else -sigma)
        if not on:
            continue
        if nodes:  # g_k + sigma c' sum_{i<k} dt_i rho_i = -sigma (c - c' sum dt_i rho_hat_i), within band
            slope = _slope(kt, kf, float(t_hat[k]))
            cs = [force_col, *cols.rho(np.arange(k))]
            vs = [1.0, *(sigma * slope * dt_per_rho[:k])]
            rhs = -sigma * (c - slope * float(t_hat[k] - t0))
        else:  # gamma_k = rho_k F_k with F_k = -sigma c, within band (times rho)
            cs, vs, rhs = [force_col, int(cols.rho(k))], [1.0, sigma * c], 0.0
        _within(ineq, cs, vs, rhs, band, None if nodes else int(cols.rho(k)))
    return _csr(ineq, cols.nx), np.asarray(ineq[3])


def _window_end(
    ineq: _Rows,
    window: CommittedWindow,
    knots: tuple[FloatArray, FloatArray],
    t_hat: FloatArray,
    k: int,
    cols: Columns,
    bmax: float,
    band: float,
) -> None:
    """The force where the ramp from node ``k - 1`` to node ``k`` crosses the window's
    end (weights from the last plan's node times): the slow channel's output there
    (within ``band``), or, where it is off, the other channel's side, so that the ramp
    reaches the slow channel's side only after the window (a node or two can span more
    than the window in time)."""
    end = t_hat[0] + window.length_s
    w = float((end - t_hat[k - 1]) / max(t_hat[k] - t_hat[k - 1], 1e-9))
    c = float(np.interp(end, *knots))
    g = [int(x) for x in cols.node_forces.start + np.array([k - 1, k])]
    on = c > OFF_SHARE * bmax
    _side(ineq, g, [1.0 - w, w], window.sigma if on else -window.sigma)  # as in the window
    if on:
        _within(ineq, g, [1.0 - w, w], -window.sigma * c, band, None)


def _side(ineq: _Rows, cs: list[int], vs: list[float], sign: float) -> None:
    """``sign * sum vs x[cs] <= 0``: the signed force kept on one side of zero."""
    r = len(ineq[3])
    ineq[0].extend([r] * len(cs))
    ineq[1].extend(cs)
    ineq[2].extend([sign * v for v in vs])
    ineq[3].append(0.0)


def _within(ineq: _Rows, cs: list[int], vs: list[float], rhs: float, band: float, scale_col: int | None) -> None:
    """``|sum vs x[cs] - rhs| <= band`` as two rows (``band`` times ``x[scale_col]`` when
    given: a force tied through its impulse ``gamma = rho F``)."""
    for sign in (1.0, -1.0):
        r = len(ineq[3])
        ineq[0].extend([r] * len(cs))
        ineq[1].extend(cs)
        ineq[2].extend([sign * v for v in vs])
        ineq[3].append(sign * rhs + (0.0 if scale_col is not None else band))
        if scale_col is not None:
            ineq[0].append(r)
            ineq[1].append(scale_col)
            ineq[2].append(-band)


def _slope(kt: FloatArray, kf: FloatArray, t: float) -> float:
    """The slope of the piecewise-linear knots at ``t`` (0 on a jump or outside)."""
    i = int(np.searchsorted(kt, t, side="right")) - 1
    if i < 0 or i + 1 >= kt.size or kt[i + 1] <= kt[i]:
        return 0.0
    return float((kf[i + 1] - kf[i]) / (kt[i + 1] - kt[i]))


def _csr(rows: _Rows, nx: int) -> sp.csr_matrix:
    r, c, v, b = rows
    return sp.csr_matrix((v, (r, c)), shape=(len(b), nx))


def without_solver_zeros(f: FloatArray) -> FloatArray:
    """Forces ``f`` with those at the solver's zero set to zero: an interior-point
    solution's channel that is off holds a force at the solver's tolerance (1e-12 of the
    limit), which a reader would take for "on"."""
    return np.where(np.abs(f) <= OFF_SHARE * float(np.max(np.abs(f), initial=0.0)), 0.0, f)


def time_plan(plan: Plan) -> TimePlan:
    """A position-domain plan as a plan in time, read channel by channel: its node forces
    ramp between its node times (rate-limited), or its interval forces hold over each
    interval's time. A channel that is off in ``plan`` is exactly zero there (the convex
    formulation's plans are :func:`without_solver_zeros`)."""
    t = plan.t_s
    if plan.node_force_n is not None:
        kt, f = t, plan.node_force_n
    else:
        kt, f = np.repeat(t, 2)[1:-1], np.repeat(plan.force_n, 2)
    if plan.node_force_n is not None:  # a ramp from traction to braking passes zero between nodes:
        # a knot there, or each channel's own ramp would overlap the other's
        cross = np.flatnonzero(f[:-1] * f[1:] < 0.0)
        share = f[cross] / (f[cross] - f[cross + 1])
        kt = np.insert(kt, cross + 1, kt[cross] + share * (kt[cross + 1] - kt[cross]))
        f = np.insert(f, cross + 1, 0.0)
    return TimePlan(kt, np.maximum(f, 0.0), np.maximum(-f, 0.0), t, plan.s_m, plan.v_mps, plan.planned_lateness_s)
