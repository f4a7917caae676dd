"""The convex problem written naively in CVXPY, equation by equation.

An independent formulation of :mod:`railmpc.formulations.convex` (same mathematics, no
shared assembly code), rebuilt from scratch at every call. It is the reference the
tests compare the direct Clarabel solve against, and the baseline the benchmark times
the direct solve against. Requires the ``test`` extra (cvxpy).
"""

from __future__ import annotations

import time

import cvxpy as cp
import numpy as np

from railmpc.formulations.convex import ConvexSettings, EnergyTerm
from railmpc.formulations.envelope_fit import EnvelopeFit
from railmpc.track import Track
from railmpc.train import Train


def solve_cvxpy(
    model: Train,
    track: Track,
    nodes_m: np.ndarray,
    envelope: EnvelopeFit,
    settings: ConvexSettings,
    t0: float,
    s0: float,
    v0: float,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, float]:
    """Build and solve the problem from (t0, s0, v0); return (objective, s, t, v, wall time).

    The objective is in the units of :class:`ConvexFormulation`'s ``SolveResult.objective``.
    """
    wall = time.perf_counter()
    nodes = np.asarray(nodes_m, dtype=float)
    min_gap = 0.02 * (nodes[-1] - nodes[0]) / (nodes.size - 1)
    ahead = nodes[nodes > s0 + min_gap]
    s = np.concatenate(([s0], ahead))
    ds = np.diff(s)
    n = ds.size
    m = model.mass_kg
    A, B, C = model.davis_a_n / m, model.davis_b_n_per_mps / m, model.davis_c_n_per_mps2 / m
    g = track.mean_grade_force(s[:-1], s[1:], 1.0)
    vlim = track.speed_limit.minimum(np.concatenate(([s[0]], s[:-1])), np.concatenate((s[1:], [s[-1]])))
    ds_ref = (nodes[-1] - nodes[0]) / (nodes.size - 1)

    v = cp.Variable(n + 1)
    rho = cp.Variable(n)
    gam = cp.Variable(n)
    late = cp.Variable(nonneg=True)
    early = cp.Variable(nonneg=True)
    vbar = (v[:-1] + v[1:]) / 2
    cons = [v[0] == v0, v[n] == 0, v[1:n] >= 0, v[1:n] <= vlim[1:n]]
    # mean resistance over each interval: B + C v_bar, and exactly (4/3) B + C v_moving when
    # one end is at rest (the stop, and the start when departing from rest)
    b_coef, w0, w1 = np.ones(n), np.full(n, 0.5), np.full(n, 0.5)
    b_coef[-1], w0[-1], w1[-1] = 4.0 / 3.0, 1.0, 0.0
    if v0 <= 0.0:
        b_coef[0], w0[0], w1[0] = 4.0 / 3.0, 0.0, 1.0
    drag = B * b_coef + C * (cp.multiply(w0, v[:-1]) + cp.multiply(w1, v[1:]))
    cons.append(v[1:] - v[:-1] == cp.multiply(ds, gam - cp.multiply(A - g, rho) - drag))
    cons += [
        cp.SOC(vbar + rho, cp.vstack([2 * np.ones(n), vbar - rho])),
        gam >= -(model.max_braking_force_n / m) * rho,
        gam <= (envelope.cap_n / m) * rho,
    ]
    for p in envelope.pieces:
        cons.append(gam <= (p.a / m) * rho + p.b / m + (p.c / m) * vbar)
    arrival = t0 + ds @ rho
    cons += [arrival - late <= settings.arrival_max_s, arrival + early >= settings.arrival_min_s]
    late_w = 1e3 * (settings.w_rho / ds_ref + abs(settings.w_e) * envelope.cap_n / m)
    if settings.lateness_weight is not None:
        late_w = settings.lateness_weight
    cost = settings.w_rho * (ds @ rho) / ds_ref + late_w * (late + early)
    if settings.w_e != 0.0:
        if settings.energy_term is EnergyTerm.REGENERATIVE and settings.regen_factor > 0:
            energy = cp.maximum(gam, settings.regen_factor * gam)
        else:
            energy = cp.pos(gam)
        cost = cost + settings.w_e * (ds @ energy)
    # the smoothing term is defined against the normalised objective (see ConvexSettings)
    scale = max(settings.w_rho / ds_ref, abs(settings.w_e) * envelope.cap_n / m, 1e-12)
    if settings.smoothing > 0 and n > 1:
        cost = cost + settings.smoothing * scale * cp.sum_squares(cp.diff(gam))
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver=cp.CLARABEL)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        raise RuntimeError(f"cvxpy reference: {prob.status}")
    t = t0 + np.concatenate(([0.0], np.cumsum(ds * rho.value)))
    return float(prob.value), s, t, np.asarray(v.value), time.perf_counter() - wall
