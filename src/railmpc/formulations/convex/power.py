"""The power limits at both nodes of every interval, linearised at the last plan.

The envelope pieces bound an interval's force at its mean speed v_bar (thesis Eq.
5.2.1.17). A force held constant over an interval must also be one the train can exert at
the interval's faster node: under a power limit P, ``F v_j <= P`` for j = k, k + 1. With
``gamma = rho F / m`` and ``rho v_bar >= 1`` (the cone), the row

    gamma_k <= h_j(v_k, v_k+1) = (P / m) / (v_bar_k v_j)

is sufficient (``F = m gamma / rho <= P / (rho v_bar v_j) <= P / v_j``) and exact where the
relaxation is tight. ``h_j`` is convex on the positive speeds, so its tangent plane at the
last plan's node speeds lies under it: the row with the tangent keeps the limit at any
speeds and is exact at the last plan's. A rate-limited plan holds a force per node, g_j,
and its row is the tangent of the convex ``(P / m) / v_j`` in v_j.

Below the knee speed ``P / F_max`` the force limit binds instead. A tangent point there
is moved up to the knee (the node speeds scaled together): the 1-D tangent at the knee
lies above ``F_max`` at every lower speed, and on the 2-D form the row is only built where
the last plan's node speed is at least ``MIN_KNEE_SHARE`` of the knee (at half the knee
the tangent meets the force cap; below, it would cut under it). The electric brake's
power limit ``P_reg`` is kept the same way, with the pneumatic brake's ``F_pn`` beside it:
``-gamma <= (F_pn / m) rho + tangent``, ``-g_j <= F_pn / m + tangent``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from railmpc.formulations.convex.layout import Columns
from railmpc.train import EnvelopeKind, Train

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# an interval's row for node j is built where the last plan's speed there is at least this
# share of the knee speed (see the module docstring)
MIN_KNEE_SHARE = 0.6
# a plan asking this much past a power limit where it had no row is solved again with one
POWER_EXCESS_TOL = 1e-3


@dataclass(frozen=True)
class PowerLimit:
    """One power limit per unit of inertial mass: ``sign F v <= power`` above ``knee_mps``,
    with ``beside`` (a force per unit mass the limit does not cover) added."""

    sign: float  # +1 traction, -1 the electric brake
    power: float  # P / m [W/kg]
    knee_mps: float  # P / F_max
    beside: float  # the pneumatic brake F_pn / m beside the electric one; 0 for traction


def power_limits(model: Train, braking_pieces: bool) -> tuple[PowerLimit, ...]:
    """The model's node power limits: its traction if the envelope is constant-power, its
    electric brake if that brake's power limit shapes the braking limit (``braking_pieces``:
    the template fitted braking pieces for it)."""
    m = model.inertial_mass_kg
    env = model.traction
    out = []
    if env.kind is EnvelopeKind.CONSTANT_POWER and env.power_w is not None and env.power_w > 0:
        out.append(PowerLimit(1.0, env.power_w / m, env.power_w / env.max_force_n, 0.0))
    p_reg, f_reg = model.regen_power_w, model.regen_max_force_n
    if braking_pieces and p_reg is not None and f_reg is not None and p_reg > 0:
        out.append(PowerLimit(-1.0, p_reg / m, p_reg / f_reg, model.pneumatic_max_force_n / m))
    return tuple(out)


def interval_power_rows(
    limits: tuple[PowerLimit, ...], v_hat: FloatArray, f_hat: FloatArray, cols: Columns
) -> tuple[sp.csr_matrix, FloatArray]:
    """Rows ``A x <= b`` of the power limits at the faster node of each interval of a
    piecewise-constant plan, tangent at the last plan's node speeds ``v_hat`` (the slower
    node's limit is the looser one); a traction limit where that plan does not brake, a
    braking limit where it does not pull (``f_hat``, its force per unit mass; a plan that
    switches there is caught by :func:`power_excess` and solved again)."""
    out = _RowSet()
    known = np.isfinite(v_hat[:-1]) & np.isfinite(v_hat[1:])
    end_faster = v_hat[1:] >= v_hat[:-1]
    for lim in limits:
        acts = np.nan_to_num(f_hat, nan=0.0) * lim.sign >= -1e-9
        for j_is_end in (False, True):
            vj = v_hat[1:] if j_is_end else v_hat[:-1]
            faster = end_faster if j_is_end else ~end_faster
            sel = np.flatnonzero(known & acts & faster & (vj >= MIN_KNEE_SHARE * lim.knee_mps))
            if sel.size == 0:
                continue
            scale = np.maximum(1.0, lim.knee_mps / vj[sel])
            x0, y0 = scale * np.maximum(v_hat[sel], 0.0), scale * np.maximum(v_hat[sel + 1], 0.0)
            j0, o0 = (y0, x0) if j_is_end else (x0, y0)  # this node's speed, the other's
            tot = x0 + y0
            h0 = 2.0 * lim.power / (tot * j0)
            d_j = -2.0 * lim.power * (tot + j0) / (tot**2 * j0**2)
            d_o = -2.0 * lim.power / (tot**2 * j0)
            col_j, col_o = (cols.v(sel + 1), cols.v(sel)) if j_is_end else (cols.v(sel), cols.v(sel + 1))
            # sign gamma - beside rho - d_j v_j - d_o v_o <= h0 - d_j j0 - d_o o0
            one = np.ones(sel.size)
            out.add(
                [cols.gamma(sel), cols.rho(sel), col_j, col_o],
                [lim.sign * one, -lim.beside * one, -d_j, -d_o],
                h0 - d_j * j0 - d_o * o0,
            )
    return out.matrix(cols.nx)


def node_force_power_rows(
    limits: tuple[PowerLimit, ...], v_hat: FloatArray, cols: Columns
) -> tuple[sp.csr_matrix, FloatArray]:
    """Rows ``A x <= b`` of the power limits on a rate-limited plan's node forces g_j,
    ``sign g_j <= beside + 2 p / beta - p v_j / beta^2`` with ``beta`` the last plan's
    speed at node j, at least the knee."""
    out = _RowSet()
    sel = np.flatnonzero(np.isfinite(v_hat[: cols.ng]))
    for lim in limits:
        beta = np.maximum(v_hat[sel], lim.knee_mps)
        out.add(
            [cols.node_forces.start + sel, cols.v(sel)],
            [lim.sign * np.ones(sel.size), lim.power / beta**2],
            lim.beside + 2.0 * lim.power / beta,
        )
    return out.matrix(cols.nx)


def power_excess(limits: tuple[PowerLimit, ...], force: FloatArray, v: FloatArray) -> float:
    """How far a piecewise-constant plan (``force`` per unit mass per interval, node speeds
    ``v``) asks past a power limit at the faster node of any interval, relative to it (0 if
    nowhere)."""
    faster = np.maximum(np.maximum(v[:-1], v[1:]), 1e-6)
    worst = 0.0
    for lim in limits:
        f = np.maximum(lim.sign * force - lim.beside, 0.0)
        over = f * faster / lim.power - 1.0
        worst = max(worst, float(np.max(np.where(faster >= lim.knee_mps, over, 0.0), initial=0.0)))
    return worst


class _RowSet:
    """Rows ``A x <= b`` gathered a block at a time: each block is a set of rows with one
    entry per row in each of its columns."""

    def __init__(self) -> None:
        self.rows: list[IntArray] = []
        self.cols: list[IntArray] = []
        self.vals: list[FloatArray] = []
        self.rhs: list[FloatArray] = []
        self.n = 0

    def add(self, cols: list[IntArray], vals: list[FloatArray], rhs: FloatArray) -> None:
        rr = self.n + np.arange(rhs.size)
        self.rows += [rr] * len(cols)
        self.cols += cols
        self.vals += vals
        self.rhs.append(rhs)
        self.n += rhs.size

    def matrix(self, nx: int) -> tuple[sp.csr_matrix, FloatArray]:
        if self.n == 0:
            return sp.csr_matrix((0, nx)), np.zeros(0)
        data = (np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols)))
        return sp.csr_matrix(data, shape=(self.n, nx)), np.concatenate(self.rhs)
