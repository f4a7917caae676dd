"""Convex inner description of the traction envelope for the position-domain SOCP.

In the SOCP the traction bound enters as ``gamma <= a rho + b + c v_bar`` (thesis
Eq. 5.2.1.17), which with ``rho = 1 / v_bar`` reads ``F <= a + b v + c v^2``: any
quadratic in v gives a *linear* constraint. A curve that is not itself a quadratic is
bounded from below by ``min{U, q_1(v), ..., q_K(v)}``. Each piece q_i is fitted by a
linear program: under the true curve on its own speed window (the windows cover the
speeds from the knee, where the curve leaves U, to ``v_top``), as high as possible
there, and penalised for cutting under the curve elsewhere. The minimum is then a
valid lower bound on ``[0, v_top]`` (checked on a fine grid): the plan never asks for
more traction than the train has at those speeds.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from railmpc.train import EnvelopeKind, TractionEnvelope, Train


@dataclass(frozen=True)
class QuadraticPiece:
    """``F_max(v) >= a + b v + c v^2`` [N] on the piece's speed window ``[lo, hi]``.

    In the SOCP the piece reads ``gamma <= a rho + b + c v_bar``; the window tells the
    SOCP where the piece binds (its secant rows, ``ConvexFormulation._secant_rows``).
    """

    a: float
    b: float
    c: float
    lo: float = 0.0  # window [m/s]
    hi: float = np.inf

    def __call__(self, v: np.ndarray) -> np.ndarray:
        return self.a + self.b * v + self.c * v**2


@dataclass(frozen=True)
class EnvelopeFit:
    cap_n: float  # U: the constant cap, always a constraint of its own
    pieces: tuple[QuadraticPiece, ...]
    v_top_mps: float  # pieces lie under the curve on [0, v_top]
    worst_gap_n: float  # max of (true curve - fitted curve) on [0, v_top]
    fitted: bool = False  # pieces fitted on [0, v_top] only (else exact at every speed)

    def max_force(self, v: np.ndarray) -> np.ndarray:
        out = np.full_like(np.asarray(v, dtype=float), self.cap_n)
        for p in self.pieces:
            out = np.minimum(out, p(np.asarray(v, dtype=float)))
        return out


def braking_envelope(train: Train, v_top_mps: float, n_pieces: int = 3) -> EnvelopeFit | None:
    """The convex inner description of a power-limited electric brake ``min(F_reg, P_reg / v)``
    on ``[0, v_top_mps]`` (the braking limit is these pieces plus the pneumatic brake
    ``F_pn``, under the cap ``max_braking_force_n``, a constraint of its own); None if the
    electric brake's force limit holds at every speed up to ``v_top``."""
    if train.regen_max_force_n is None or train.regen_power_w is None:
        return None
    if train.regen_power_w >= train.regen_max_force_n * v_top_mps:
        return None
    electric = TractionEnvelope(EnvelopeKind.CONSTANT_POWER, train.regen_max_force_n, power_w=train.regen_power_w)
    return fit_envelope(electric, v_top_mps, n_pieces)


@functools.lru_cache(maxsize=64)
def fit_envelope(env: TractionEnvelope, v_top_mps: float, n_pieces: int = 3) -> EnvelopeFit:
    """Fit the convex inner description of ``env`` valid on ``[0, v_top_mps]``."""
    cap = env.max_force_n
    if env.kind is EnvelopeKind.CONSTANT:
        return EnvelopeFit(cap, (), v_top_mps, 0.0)
    if env.kind is EnvelopeKind.QUADRATIC:
        assert env.coefficients is not None
        r0, rv, rv2 = env.coefficients
        return EnvelopeFit(cap, (QuadraticPiece(r0, rv, rv2),), v_top_mps, 0.0)
    grid = np.linspace(0.0, v_top_mps, 400)
    true = env.max_force(grid)
    below_cap = grid[true < cap - 1e-9]
    if below_cap.size == 0:  # the curve never drops below the cap in range
        return EnvelopeFit(cap, (), v_top_mps, 0.0)
    # the curve leaves U somewhere in the grid cell before its first point below U
    v_knee = max(float(below_cap[0]) - float(grid[1] - grid[0]), 0.0)
    edges = np.linspace(v_knee, v_top_mps, n_pieces + 1)
    basis = np.stack([np.ones_like(grid), grid, grid**2], axis=1)
    active = grid >= v_knee  # below the knee the cap U is the binding constraint
    pieces: list[QuadraticPiece] = []
    for i, (lo, hi) in enumerate(itertools.pairwise(edges)):
        # piece i must lie under the curve on its own window (so min over pieces is valid:
        # the windows cover [v_knee, v_top]) and should not cut below it elsewhere
        window = active & (grid >= lo - 1e-12) & (grid <= hi + 1e-12)
        if i == n_pieces - 1:
            window |= grid > v_top_mps  # (empty; the last window ends at v_top)
        outside = active & ~window
        n_out = int(outside.sum())
        # variables: a, b, c, shortfall >= 0 at each outside grid point
        cost = np.concatenate((-basis[window].sum(axis=0), 50.0 * np.ones(n_out)))
        a_ub = [np.hstack((basis[window], np.zeros((int(window.sum()), n_out))))]
        b_ub = [true[window]]
        if n_out:
            a_ub.append(np.hstack((-basis[outside], -np.eye(n_out))))
            b_ub.append(-true[outside])
        res = linprog(
            cost,
            A_ub=np.vstack(a_ub),
            b_ub=np.concatenate(b_ub),
            bounds=[(None, None)] * 3 + [(0, None)] * n_out,
            method="highs",
        )
        if res.status != 0:
            raise RuntimeError(f"traction envelope fit failed on [{lo:.2f}, {hi:.2f}] m/s")
        a, b, c = (float(x) for x in res.x[:3])
        # the LP holds on the grid; lower the piece by whatever it exceeds the curve by
        # on a 20x finer grid of its window, so the bound holds between grid points too
        fine = np.linspace(max(lo, v_knee), hi, 20 * max(int(window.sum()), 2))
        excess = float(np.max(a + b * fine + c * fine**2 - env.max_force(fine)))
        # (and by a margin of 1e-12 N, scaled up for trains above 1 kN; the closed loop is
        # sensitive to it: a margin of 1e-7 of the cap moved TP2 min-time-short-equalize's stop
        # by 0.9 m, so the thesis's per-kilogram trains keep 1e-12)
        pieces.append(QuadraticPiece(a - max(excess, 0.0) - 1e-12 * max(cap / 1e3, 1.0), b, c, float(lo), float(hi)))
    fit = EnvelopeFit(cap, tuple(pieces), v_top_mps, 0.0)
    fine = np.linspace(0.0, v_top_mps, 20 * grid.size)
    gap = env.max_force(fine) - fit.max_force(fine)
    if np.any(gap < -1e-8 * max(cap, 1.0)):  # (relative: a 214 kN curve, 8 pieces: -3e-4 N between grid points)
        raise RuntimeError("traction envelope fit is not a lower bound (internal error)")
    return EnvelopeFit(cap, tuple(pieces), v_top_mps, float(np.max(gap)), fitted=True)
