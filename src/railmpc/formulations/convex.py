"""The convex position-domain EMPC of thesis Eq. (5.2.1) / Appendix A, solved by Clarabel.

Discretisation (the "midpoint" form, see ``docs/thesis-interpretation.md``): speeds
``v_k`` live on the nodes, the inverse speed ``rho_k``, the control ``gamma_k = rho_k F_k / m``
and the energy epigraph ``e_k`` live on the intervals, and every interval term uses the
mean node speed ``v_bar_k = (v_k + v_{k+1}) / 2``::

    v_{k+1} - v_k = ds_k [gamma_k - (A/m - g_k) rho_k - B/m - (C/m) v_bar_k]   (5.2.1.9)
    t_{k+1} - t_k = ds_k rho_k                                                  (5.2.1.8)
    || (2, v_bar_k - rho_k) ||_2 <= v_bar_k + rho_k   (rho_k v_bar_k >= 1)      (5.2.1.10)
    -B_max rho_k <= gamma_k <= U rho_k,  gamma_k <= a_j rho_k + b_j + c_j v_bar_k (5.2.1.15-17)

With ``rho_k v_bar_k = 1`` the first line is the exact kinetic-energy balance
``(v_{k+1}^2 - v_k^2)/2 = ds_k (F_k - C(v_bar_k) + m g_k)/m`` and the second is the exact
travel time of a constant-force interval. Because only ``v_bar`` enters the cone, the
nodes at the two stops may hold ``v = 0`` exactly: the v = 0 singularity of the thesis
form never arises (an interval with both ends at rest is infeasible and is never built).

The sparse problem for the whole node grid is assembled once. Each re-solve takes the
trailing block of the intervals still ahead and rebuilds only the first interval, whose
start is the predicted node q (thesis: "prepended with an additional node s[q]").
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from enum import StrEnum

import clarabel
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from railmpc.formulations.base import Plan, PlanRequest, SolveResult, SolveStatus
from railmpc.formulations.envelope_fit import EnvelopeFit, braking_envelope
from railmpc.track import Track
from railmpc.train import Train

FloatArray = NDArray[np.float64]

# the cost of the stop cone's slack per N/kg of braking it stands for, in units of the
# lateness weight: far above the braking reserve (LAST_RESERVE_WEIGHT on both node forces
# of the interval), so that the plan spends all of its braking before it plans a stop it
# cannot make
STOP_SLACK_WEIGHT = 100.0
# braking beyond the reserve in the interval into the stop costs this much more than
# before it: a plan that finds itself short corrects early, where a small correction is
# enough, instead of at the end, where the same error takes much more braking
LAST_RESERVE_WEIGHT = 10.0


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
        a rate-limited plan (``ConvexFormulation._node_smoothing``).
    braking_reserve: with a rate limit, braking beyond (1 - reserve) B_max costs a slack
        per node (weighted like lateness): the plan keeps that share in hand for the
        re-plans (see ``NonconvexSettings.braking_reserve``).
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
    node_smoothing: float = 1e-4
    braking_reserve: float = 0.0
    secant_halfwidth: float = 0.05
    speed_margin_mps: float = 0.0


@dataclass
class _Block:
    """One cone block of the template: CSR rows grouped by interval, and its rhs."""

    A: sp.csr_matrix
    b: FloatArray
    row_start: NDArray[np.int64]  # first row of each interval (len N + 1)


class ConvexFormulation:
    """Eq. (5.2.1) on a fixed node grid, re-solved from any predicted state.

    Args:
        model: the controller's model of the train.
        track: the track.
        nodes_m: position nodes, strictly increasing, from the origin to the stop.
        envelope: the convex inner description of the traction envelope.
        settings: weights, window and solver options.
    """

    def __init__(
        self,
        model: Train,
        track: Track,
        nodes_m: FloatArray,
        envelope: EnvelopeFit,
        settings: ConvexSettings,
    ) -> None:
        nodes = np.asarray(nodes_m, dtype=float)
        if nodes.ndim != 1 or nodes.size < 2 or np.any(np.diff(nodes) <= 0):
            raise ValueError("nodes_m must be strictly increasing with at least two nodes")
        self.model = model
        self.track = track
        self.nodes = nodes
        self.settings = settings
        self.envelope = envelope
        m = model.inertial_mass_kg  # everything below is per unit of the inertial mass
        self._m = m
        self._ca = model.davis_a_n / m
        self._cb = model.davis_b_n_per_mps / m
        self._cc = model.davis_c_n_per_mps2 / m
        self._bmax = model.max_braking_force_n / m
        self._cap = envelope.cap_n / m
        self._pieces = [(p.a / m, p.b / m, p.c / m) for p in envelope.pieces]
        # a power-limited electric brake R(v) >= a + b v + c v^2 per fitted piece; where it
        # limits the braking: -gamma <= (a + F_pn) rho + b + c v_bar
        self.braking_fit = braking_envelope(model, envelope.v_top_mps, len(envelope.pieces) or 3)
        pn = model.pneumatic_max_force_n
        self._bpieces = (
            [((p.a + pn) / m, p.b / m, p.c / m) for p in self.braking_fit.pieces]
            if self.braking_fit is not None and model.braking_speed_dependent(envelope.v_top_mps)
            else []
        )
        self._use_e = settings.w_e != 0.0
        self.n_per = 4 if self._use_e else 3
        self.ds_ref = float((nodes[-1] - nodes[0]) / (nodes.size - 1))
        ds = np.diff(nodes)
        grade = track.mean_grade_force(nodes[:-1], nodes[1:], 1.0) * model.gravity_share
        self._ds, self._grade = ds, grade
        # speed limit at a node: the lowest limit on the intervals either side of it
        lo = np.concatenate(([nodes[0]], nodes[:-1]))
        hi = np.concatenate((nodes[1:], [nodes[-1]]))
        self._vmax = track.speed_limit.minimum(lo, hi) - settings.speed_margin_mps
        if envelope.fitted or self._bpieces:  # fitted pieces hold up to v_top only (beyond it they may grow)
            self._vmax = np.minimum(self._vmax, envelope.v_top_mps)
        # objective scale: keeps Clarabel's cost vector O(1)
        self._late_w = (
            settings.lateness_weight
            if settings.lateness_weight is not None
            else 1e3 * (settings.w_rho / self.ds_ref + abs(settings.w_e) * max(self._cap, 1e-6))
        )
        self._qscale = 1.0 / max(settings.w_rho / self.ds_ref, abs(settings.w_e) * self._cap, 1e-12)
        n_int = nodes.size - 1
        cols = self.n_per * np.arange(n_int)
        last = np.arange(n_int) == n_int - 1  # the stop: v_N = 0
        self._Z, self._N, self._S = self._blocks(cols, ds, grade, self._vmax[:-1], first=False, rest_end=last)
        self._q_template = self._cost(ds)
        self._P_template = self._smoothing_matrix(n_int)
        self._clarabel_settings = self._make_settings()
        self._robust_settings = self._make_settings(robust=True)
        # inverse speeds of the last plan per template interval: the linearisation point of
        # the rate limits (NaN until a plan exists)
        self._rho_hat = np.full(n_int, np.nan)
        self._vbar_hat = np.full(n_int, np.nan)  # and their mean speeds (secant rows)
        self._fbar_hat = np.full(n_int, np.nan)  # and mean forces per unit mass (rate limits)
        self._vnode_hat = np.full(n_int + 1, np.nan)  # and node speeds (rate limits)
        self._stop_cone = True  # the energy cones (off only to compare with the bare form)
        self._stop_hat: tuple[float, float] | None = None  # last plan's (v, f) into the stop
        w = settings.secant_widen
        # (a, b, c, lo, hi, sign): sign +1 a traction piece, -1 a braking piece (-gamma <= ...)
        self._secants = [(p.a / m, p.b / m, p.c / m, p.lo / w, p.hi * w, 1.0) for p in envelope.pieces if p.a > 0.0]
        if self._bpieces and self.braking_fit is not None:
            self._secants += [
                (a, b, c, p.lo / w, p.hi * w, -1.0)
                for (a, b, c), p in zip(self._bpieces, self.braking_fit.pieces, strict=True)
                if a > 0.0
            ]
        self._sequential = settings.rate_limit_n_per_s is not None or bool(self._secants)

    def set_mass(self, mass_kg: float) -> None:
        """Plan with this mass from now on (an online estimate). The per-unit-mass
        template is rebuilt when the mass moved by more than 0.05 %; the linearisation
        state of the last plan is kept (its forces rescaled)."""
        m_old = self.model.mass_kg
        if abs(mass_kg / m_old - 1.0) <= 5e-4:
            return
        keep = (self._rho_hat, self._vbar_hat, self._fbar_hat * (m_old / mass_kg), self._stop_hat, self._vnode_hat)
        self.__init__(replace(self.model, mass_kg=mass_kg), self.track, self.nodes, self.envelope, self.settings)  # type: ignore[misc]
        self._rho_hat, self._vbar_hat, self._fbar_hat, stop, self._vnode_hat = keep
        self._stop_hat = None if stop is None else (stop[0], stop[1] * m_old / mass_kg)

    # ------------------------------------------------------------------ assembly
    def _blocks(
        self,
        cols: NDArray[np.int64],
        ds: FloatArray,
        grade: FloatArray,
        vmax: FloatArray,
        first: bool,
        rest_start: NDArray[np.bool_] | None = None,
        rest_end: NDArray[np.bool_] | None = None,
    ) -> tuple[_Block, _Block, _Block]:
        """COO -> CSR rows for the intervals whose groups start at ``cols``.

        Each interval k references its own group (v_k, rho_k, gamma_k[, e_k]) and the next
        node's speed at ``cols[k] + n_per``. With ``first`` the node speed v_k is fixed by
        an initial-condition row instead of carrying speed-limit rows.
        """
        n = cols.size
        npr = self.n_per
        v0, rho, gam, e, v1 = cols, cols + 1, cols + 2, cols + 3, cols + npr
        half_c = 0.5 * self._cc * ds
        ncols = int(cols[-1]) + npr + 1
        # --- equalities: dynamics (and the terminal condition for the full template)
        # An interval with one end at rest has the exact mean resistance
        # A + (2/3) B v_moving + (C/2) v_moving^2, still linear after dividing by v_bar:
        # B/m -> (4/3) B/m and (C/m) v_bar -> (C/m) v_moving.
        c_v1 = 1.0 + half_c
        c_v0 = -(1.0 - half_c)
        rhs = -ds * self._cb
        if rest_start is not None:
            c_v1 = np.where(rest_start, 1.0 + 2 * half_c, c_v1)
            rhs = np.where(rest_start, rhs * 4.0 / 3.0, rhs)
        if rest_end is not None:
            c_v0 = np.where(rest_end, -(1.0 - 2 * half_c), c_v0)
            rhs = np.where(rest_end, rhs * 4.0 / 3.0, rhs)
        zr, zc, zv, zb = [], [], [], []
        k = np.arange(n)
        zr += [k, k, k, k]
        zc += [v1, v0, gam, rho]
        zv += [np.broadcast_to(c_v1, (n,)), np.broadcast_to(c_v0, (n,)), -ds, ds * (self._ca - grade)]
        zb.append(rhs)
        nz = n
        if not first:
            zr.append(np.array([n]))
            zc.append(np.array([ncols - 1]))
            zv.append(np.array([1.0]))
            zb.append(np.array([0.0]))
            nz = n + 1
        Z = self._csr(zr, zc, zv, nz, ncols, np.concatenate(zb), rows_per=1, n=n)
        # --- inequalities A x <= b, grouped by interval
        groups: list[tuple[list[NDArray[np.int64]], list[FloatArray], FloatArray]] = []
        one = np.ones(n)
        groups.append(([rho, gam], [-self._bmax * one, -one], np.zeros(n)))  # brake limit
        groups.append(([rho, gam], [-self._cap * one, one], np.zeros(n)))  # traction cap
        for a, b, c in self._pieces:  # traction envelope pieces
            groups.append(([rho, gam, v0, v1], [-a * one, one, -0.5 * c * one, -0.5 * c * one], b * one))
        for a, b, c in self._bpieces:  # braking envelope pieces (power-limited electric brake)
            groups.append(([rho, gam, v0, v1], [-a * one, -one, -0.5 * c * one, -0.5 * c * one], b * one))
        if self._use_e:
            sigma = self.settings.regen_factor if self.settings.energy_term is EnergyTerm.REGENERATIVE else 0.0
            groups.append(([gam, e], [one, -one], np.zeros(n)))  # e >= gamma
            if sigma > 0:
                groups.append(([gam, e], [sigma * one, -one], np.zeros(n)))  # e >= sigma gamma
            else:
                groups.append(([e], [-one], np.zeros(n)))  # e >= 0
        if not first:
            groups.append(([v0], [one], vmax))  # v_k <= vmax_k
            groups.append(([v0], [-one], np.zeros(n)))  # v_k >= 0
        per = len(groups)
        nr, nc, nv, nb = [], [], [], np.empty(n * per)
        for g, (gc, gv, gb) in enumerate(groups):
            rows = k * per + g
            for c_, v_ in zip(gc, gv, strict=True):
                nr.append(rows)
                nc.append(c_)
                nv.append(v_)
            nb[k * per + g] = gb
        N = self._csr(nr, nc, nv, n * per, ncols, nb, rows_per=per, n=n)
        # --- second-order cones (v_bar + rho, 2, v_bar - rho), 3 rows per interval
        sr = [3 * k, 3 * k, 3 * k, 3 * k + 2, 3 * k + 2, 3 * k + 2]
        sc = [v0, v1, rho, v0, v1, rho]
        sv = [-0.5 * one, -0.5 * one, -one, -0.5 * one, -0.5 * one, one]
        sb = np.zeros(3 * n)
        sb[3 * k + 1] = 2.0
        S = self._csr(sr, sc, sv, 3 * n, ncols, sb, rows_per=3, n=n)
        return Z, N, S

    @staticmethod
    def _csr(
        rows: list[NDArray[np.int64]],
        cols: list[NDArray[np.int64]],
        vals: list[FloatArray],
        nrows: int,
        ncols: int,
        b: FloatArray,
        rows_per: int,
        n: int,
    ) -> _Block:
        A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(nrows, ncols))
        A.sort_indices()
        return _Block(A, b, rows_per * np.arange(n + 1))

    def _cost(self, ds: FloatArray) -> FloatArray:
        n = ds.size
        q = np.zeros(self.n_per * n + 1)
        q[1 : self.n_per * n : self.n_per] = self.settings.w_rho * ds / self.ds_ref
        if self._use_e:
            q[3 : self.n_per * n : self.n_per] = self.settings.w_e * ds
        return q * self._qscale

    def _smoothing_matrix(self, n: int) -> sp.csc_matrix:
        """Upper-triangular P of (1/2) x'Px = smoothing * sum_k (gamma_{k+1} - gamma_k)^2."""
        size = self.n_per * n + 1
        return _difference_penalty(self.n_per * np.arange(n) + 2, self.settings.smoothing, size)

    def _make_settings(self, robust: bool = False) -> clarabel.DefaultSettings:
        """Clarabel settings. The fast path turns off equilibration and iterative refinement:
        the problem is already scaled per unit mass with an O(1) cost vector, and on the
        thesis problems this halves the solve time at the same optimum (objective within
        1e-8 of the CVXPY reference, benchmarks/convex_resolve.py). ``robust`` restores
        Clarabel's defaults for the retry of a solve that did not converge."""
        st = clarabel.DefaultSettings()
        st.verbose = False
        tol = self.settings.tol
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = tol
        if not robust:
            st.equilibrate_enable = False
            st.iterative_refinement_enable = False
        if self.settings.time_limit_s is not None:
            st.time_limit = float(self.settings.time_limit_s)
        return st

    # --------------------------------------------------------------------- solve
    def solve(self, request: PlanRequest) -> SolveResult:
        """Plan from the request's predicted state to the stop, a rate-limited plan from the
        signed force the actuators apply then (the traction output capped at the envelope
        at that speed: the train exerts no more, whatever its channel is at)."""
        r = request
        trk = min(r.traction_applied_n, float(self.model.traction.max_force(np.array([r.v_mps]))[0]))
        return self._solve(r.t_s, r.s_m, r.v_mps, trk - r.braking_applied_n)

    def _solve(self, t0: float, s0: float, v0: float, start_force_n: float) -> SolveResult:
        """Plan from the (predicted) state (t0 [s], s0 [m], v0 [m/s]) to the stop.

        ``start_force_n`` is the signed force the actuators apply at ``t0`` (traction > 0);
        it matters only with a rate limit (:meth:`_foh_rows`). Rate limits and secant rows
        (:meth:`_secant_rows`) are linearised at the previous plan; a first plan, or one
        whose inverse speeds moved more than 5 % from the linearisation point, is solved
        again from its own (at most ``rate_iterations`` solves).
        """
        wall0 = time.perf_counter()
        nodes = self.nodes
        min_gap = 0.02 * self.ds_ref
        k0 = int(np.searchsorted(nodes, s0 + min_gap, side="right"))
        if k0 >= nodes.size and v0 > 1e-6 and nodes[-1] - s0 > 0.01:
            k0 = nodes.size - 1  # still rolling into the stop: plan the last short interval
        if k0 >= nodes.size or (k0 == nodes.size - 1 and v0 <= 1e-6 and nodes[-1] - s0 < min_gap):
            return SolveResult(SolveStatus.NOTHING_TO_PLAN, None, time.perf_counter() - wall0, 0.0, 0, 0.0, np.nan)
        ds0 = np.array([nodes[k0] - s0])
        g0 = self.track.mean_grade_force(np.array([s0]), np.array([nodes[k0]]), 1.0) * self.model.gravity_share
        npr = self.n_per
        # fresh first interval at columns 2.. (0, 1: lateness and earliness slacks)
        fZ, fN, fS = self._blocks(
            np.array([2]),
            ds0,
            g0,
            np.zeros(1),
            first=True,
            rest_start=np.array([v0 <= 0.0]),
            rest_end=np.array([k0 == nodes.size - 1]),
        )
        shift = npr * k0 - (2 + npr)  # template column -> sub-problem column
        ncols = 2 + npr + (self.n_per * (nodes.size - 1) + 1 - npr * k0)
        ds_tail = self._ds[k0:]
        ds_all = np.concatenate((ds0, ds_tail))
        n_int = ds_all.size
        rate = self.settings.rate_limit_n_per_s
        # with a rate limit, the node forces g_0..g_n follow the columns of the template
        ng = n_int + 1 if rate is not None else 0
        # and, with a braking reserve, one slack per node force beyond (1 - reserve) B_max
        nr = ng if self.settings.braking_reserve > 0 else 0
        # and one slack on the kinetic-energy cone of the interval into the stop
        nstop = 1 if rate is not None and self._stop_cone else 0
        nx = ncols + ng + nr + nstop
        tail = [self._tail(blk, k0, shift, nx) for blk in (self._Z, self._N, self._S)]
        # initial condition v_q = v0
        init = sp.csr_matrix(([1.0], ([0], [2])), shape=(1, nx))
        # duration of each interval per unit rho (ds, the last one corrected: see
        # _stop_time_factor)
        kappa = self._stop_time_factor()
        dt_per_rho = ds_all.copy()
        dt_per_rho[-1] *= kappa
        # arrival window over all rho: t0 + sum ds rho - late <= t_max ; >= t_min - early
        rho_cols = np.concatenate(([3], 3 + npr * np.arange(1, ds_tail.size + 1)))
        win = sp.csr_matrix(
            (
                np.concatenate((dt_per_rho, [-1.0], -dt_per_rho, [-1.0], [-1.0], [-1.0])),
                (
                    np.concatenate((np.zeros(ds_all.size), [0], np.ones(ds_all.size), [1], [2], [3])).astype(int),
                    np.concatenate((rho_cols, [0], rho_cols, [1], [0], [1])).astype(int),
                ),
            ),
            shape=(4, nx),
        )
        s = self.settings
        win_b = np.array([s.arrival_max_s - t0, -(s.arrival_min_s - t0), 0.0, 0.0])
        if not np.isfinite(s.arrival_max_s):  # no limit: a bound far beyond any trip (1e9 made Clarabel
            win_b[0] = 1e6  # report a feasible problem infeasible)
        pad = lambda blk: sp.csr_matrix((blk.A.data, blk.A.indices, blk.A.indptr), shape=(blk.A.shape[0], nx))  # noqa: E731
        eq_A = [init, pad(fZ), tail[0][0]]
        eq_b = [np.array([v0]), fZ.b, tail[0][1]]
        in_A = [win, pad(fN), tail[1][0]]
        in_b = [win_b, fN.b, tail[1][1]]
        soc_A = [pad(fS), tail[2][0]]  # stacked once, with the rest, in each solve below
        soc_b = [fS.b, tail[2][1]]
        n_soc = (fS.A.shape[0] + tail[2][0].shape[0]) // 3
        grades = np.concatenate((g0, self._grade[k0:]))  # per interval of the sub-problem
        if nstop:
            stop_A, stop_b = self._stop_energy_cone(float(ds_all[-1]), float(grades[-1]), n_int, ncols, nx)
            soc_A.append(stop_A)
            soc_b.append(stop_b)
            n_soc += 1
            in_A.append(sp.csr_matrix(([-1.0], ([0], [nx - 1])), shape=(1, nx)))  # sigma >= 0
            in_b.append(np.zeros(1))
        stop_w = STOP_SLACK_WEIGHT * self._late_w * self._qscale / (2.0 * max(float(ds_all[-1]), 0.1 * self.ds_ref))
        q = np.concatenate(
            (
                [self._late_w * self._qscale, self._late_w * self._qscale],
                self._cost(ds0)[:npr],
                self._q_template[npr * k0 :],
                np.zeros(ng),
                np.full(nr, self._late_w * self._qscale),
                # sigma / (2 ds) is the braking it stands for (per unit mass); ds is floored
                # (a few centimetres from the stop the weight would wreck the scaling:
                # Clarabel then reports the problem infeasible)
                np.full(nstop, stop_w),
            )
        )
        q[rho_cols[-1]] *= kappa
        if nr:  # braking beyond the reserve costs more into the stop: correct early
            q[ncols + ng + nr - 2 : ncols + ng + nr] *= LAST_RESERVE_WEIGHT
        P = self._sub_P(k0, nx)
        if ng:  # the node forces: the same smoothing (against their own odd-even mode)
            P = P + self._node_smoothing(ncols, ng, nx)
        rho_hat = np.concatenate((self._rho_hat[k0 - 1 : k0], self._rho_hat[k0:]))
        vbar_hat = np.concatenate((self._vbar_hat[k0 - 1 : k0], self._vbar_hat[k0:]))
        fbar_hat = np.concatenate((self._fbar_hat[k0 - 1 : k0], self._fbar_hat[k0:]))
        vnode_hat = np.concatenate(([v0], self._vnode_hat[k0:]))
        solver_time, iterations = 0.0, 0
        retried = False
        for _ in range(max(1, s.rate_iterations) if self._sequential else 1):
            lin = self._sequential and bool(np.all(np.isfinite(rho_hat)))
            e_A, e_b, i_A, i_b = list(eq_A), list(eq_b), list(in_A), list(in_b)
            if rate is not None:
                hat = (rho_hat, fbar_hat, vnode_hat) if lin else None
                foh = self._foh_rows(ds_all, hat, rate, start_force_n, ncols, nx)
                e_A.append(foh[0])
                e_b.append(foh[1])
                i_A.append(foh[2])
                i_b.append(foh[3])
            s_A, s_b, n_s = list(soc_A), list(soc_b), n_soc
            if lin and nstop:
                br = self._braking_energy_cones(ds_all, grades, fbar_hat, vnode_hat, ncols, nx)
                if br is not None:
                    s_A.append(br[0])
                    s_b.append(br[1])
                    n_s += br[0].shape[0] // 3
            if lin and self._secants:
                sec_A, sec_b = self._secant_rows(vbar_hat, nx)
                i_A.append(sec_A)
                i_b.append(sec_b)

            A = sp.vstack(e_A + i_A + s_A, format="csc")
            b = np.concatenate(e_b + i_b + s_b)
            n_eq = sum(a.shape[0] for a in e_A)
            n_in = sum(a.shape[0] for a in i_A)
            cones = [clarabel.ZeroConeT(n_eq), clarabel.NonnegativeConeT(n_in)] + [clarabel.SecondOrderConeT(3)] * n_s
            sol = clarabel.DefaultSolver(P, q, A, b, cones, self._clarabel_settings).solve()
            status = _status(sol.status)
            solver_time += float(sol.solve_time)
            iterations += int(sol.iterations)
            if status is SolveStatus.FAILED:  # numerical trouble on the fast path: retry robustly
                sol = clarabel.DefaultSolver(P, q, A, b, cones, self._robust_settings).solve()
                status = _status(sol.status)
                solver_time += float(sol.solve_time)
                iterations += int(sol.iterations)
            if status not in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE) and lin and not retried:
                # the last plan may be a poor linearisation point (the train left it):
                # solve once from scratch (no linearised rows), then re-linearise
                retried = True
                rho_hat = np.full_like(rho_hat, np.nan)
                continue
            if status not in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE) or not self._sequential:
                break
            x = np.asarray(sol.x)
            rho = x[3 : 2 + npr * n_int : npr]
            v = x[2 : 3 + npr * n_int : npr]
            vbar = 0.5 * (v[:-1] + v[1:])
            fbar_hat = x[4 : 2 + npr * n_int : npr] / rho
            vnode_hat = v
            # consistent: inverse speeds within 5 % of the linearisation point, and speeds
            # inside the windows of the secants they were given
            done = lin and float(np.max(np.abs(rho / rho_hat - 1.0))) <= 0.05
            if done and self._secants:
                v_moved = float(np.max(np.abs(vbar / np.maximum(vbar_hat, 1e-6) - 1.0)))
                done = v_moved <= s.secant_halfwidth
            rho_hat, vbar_hat = rho, vbar
            if done:
                break
        wall = time.perf_counter() - wall0
        if status not in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE):
            return SolveResult(status, None, wall, solver_time, iterations, np.nan, np.nan)
        x = np.asarray(sol.x)
        if self._sequential:  # the next re-plan linearises at this plan
            self._rho_hat[k0:], self._rho_hat[k0 - 1] = rho_hat[1:], rho_hat[0]
            self._vbar_hat[k0:], self._vbar_hat[k0 - 1] = vbar_hat[1:], vbar_hat[0]
            self._fbar_hat[k0:], self._fbar_hat[k0 - 1] = fbar_hat[1:], fbar_hat[0]
            self._vnode_hat[k0:] = vnode_hat[1:]
        node_force = None if rate is None else x[ncols : ncols + ng] * self._m
        plan, gap = self._extract(x[:ncols], t0, s0, k0, ds_all, dt_per_rho, node_force)
        self._stop_hat = (float(plan.v_mps[-2]), float(plan.force_n[-1]) / self._m)
        return SolveResult(status, plan, wall, solver_time, iterations, float(sol.obj_val) / self._qscale, gap)

    def _secant_rows(self, vbar_hat: FloatArray, ncols: int) -> tuple[sp.csr_matrix, FloatArray]:
        """Rows ``A x <= b``: the binding traction pieces in secant form.

        The piece form ``gamma <= a rho + b + c v_bar`` grows with ``rho``: where the
        relaxation ``rho >= 1/v_bar`` is not tight, the plan can buy traction it does not
        have by inflating ``rho`` (field weakening, 3 pieces: relaxation gaps of 0.5 and a
        plan 10 % faster than the train can run). Each interval whose last-plan speed
        ``v_hat`` lies in a piece's (widened) window also gets that piece with ``rho``
        replaced by the secant ``l`` of ``1/v`` over ``v_hat (1 -+ eps)``: ``l >= 1/v`` there
        (so the true envelope is kept, short of a relative ``eps^2``) and ``l`` does not
        grow with ``rho``. Outside ``v_hat (1 -+ eps)`` the secant form is stricter than the
        piece, so a plan whose speeds moved is solved again from its own speeds.
        """
        npr = self.n_per
        eps = self.settings.secant_halfwidth
        vh = np.maximum(vbar_hat, 1e-6)
        p0 = 1.0 / (vh * (1.0 - eps)) + 1.0 / (vh * (1.0 + eps))
        p1 = -1.0 / (vh**2 * (1.0 - eps**2))
        rows, cols, vals, rhs = [], [], [], []
        r = 0
        for a, b, c, lo, hi, sign in self._secants:
            idx = np.flatnonzero((vbar_hat >= lo) & (vbar_hat <= hi))
            if idx.size == 0:
                continue
            k_v = 0.5 * (-a * p1[idx] - c)
            rr = r + np.arange(idx.size)
            rows += [rr, rr, rr]
            cols += [4 + npr * idx, 2 + npr * idx, 2 + npr * (idx + 1)]
            vals += [sign * np.ones(idx.size), k_v, k_v]
            rhs.append(a * p0[idx] + b)
            r += idx.size
        if r == 0:
            return sp.csr_matrix((0, ncols)), np.zeros(0)
        A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(r, ncols))
        return A, np.concatenate(rhs)

    def _foh_rows(
        self,
        ds: FloatArray,
        hat: tuple[FloatArray, FloatArray, FloatArray] | None,
        rate: float,
        f_start: float,
        ncols: int,
        nx: int,
    ) -> tuple[sp.csr_matrix, FloatArray, sp.csr_matrix, FloatArray]:
        """Rows of the rate-limited (first-order-hold) force: ``(A_eq, b_eq, A_in, b_in)``.

        A rate-limited actuator cannot hold a force per interval and jump between them, so
        the force is linear in time between node values g_k (per unit mass, columns
        ``ncols..``): g_0 = the applied force; |g_{k+1} - g_k| <= (mu/m) ds_k rho_k (exact:
        linear in rho); -B_max <= g_k <= U; and the interval's impulse per metre
        gamma_k = rho_k f_k, f_k the ramp's distance-mean (weights from the last plan's node
        speeds), linearised at the last plan's (rho_hat_k, f_hat_k):
        gamma_k = rho_hat_k f_k + f_hat_k (rho_k - rho_hat_k), so the impulse grows with
        the interval's duration (with rho frozen, a first interval from rest is
        infeasible: the train could never get going). Without ``hat`` the g are only tied
        to the bounds and the rate limit, and the caller solves again from the plan.
        """
        n = ds.size
        m = self._m
        g = ncols + np.arange(n + 1)
        rho = 3 + self.n_per * np.arange(n)
        k = np.arange(n)
        # equalities: gamma_k - rho_hat_k f_k - f_hat_k (rho_k - rho_hat_k) = 0
        er: list[NDArray[np.int64]] = []
        ec: list[NDArray[np.int64]] = []
        ev: list[FloatArray] = []
        eb = [np.zeros(0)]
        n_eq = 0
        if hat is not None:
            rho_hat, f_hat, v_hat = hat
            # the dynamics need the distance-mean force, which weights the faster end of the
            # interval more: with v linear over it, (g_k (2 v_k + v_k+1) + g_k+1 (v_k + 2 v_k+1))
            # / (3 (v_k + v_k+1)); the time mean (1/2, 1/2) overstated the braking while
            # it ramps up (0.2-0.6 m past the stop)
            w_a = _distance_mean_weights(v_hat)
            gam = 4 + self.n_per * k
            er += [k, k, k, k]
            ec += [gam, g[:-1], g[1:], rho]
            ev += [np.ones(n), -w_a * rho_hat, -(1.0 - w_a) * rho_hat, -f_hat]
            eb.append(-f_hat * rho_hat)
            n_eq += n
        # the last interval ends at rest: there most of the distance is run in its first
        # moments, so a force ramp's time mean (what the dynamics use) is far from its
        # distance mean (what stops the train); hold the force constant over it (exact).
        # When it is the only interval left, that force need not start at the applied one
        # (the actuator reaches it early in the interval; the start rows are dropped below)
        er.append(np.array([n_eq, n_eq]))
        ec.append(g[-2:])
        ev.append(np.array([1.0, -1.0]))
        eb.append(np.zeros(1))
        n_eq += 1
        if n_eq:
            A_eq = sp.csr_matrix((np.concatenate(ev), (np.concatenate(er), np.concatenate(ec))), shape=(n_eq, nx))
        else:
            A_eq = sp.csr_matrix((0, nx))
        # inequalities: +-(g_{k+1} - g_k) - (mu/m) ds_k rho_k <= 0 ; g_k <= U ; -g_k <= B ;
        # f_s - delta <= g_0 <= f_s: a traction force the train applies may lie above the
        # fitted (inner) envelope by up to the fit's gap delta, so the plan may start that
        # much lower rather than be infeasible
        mu = rate / m
        fs = f_start / m
        delta = self.envelope.worst_gap_n / m if fs > 0.0 else 0.0
        r0 = 4 * n + 2
        nodes = np.arange(n + 1)
        ir = [2 * k, 2 * k, 2 * k, 2 * k + 1, 2 * k + 1, 2 * k + 1, 2 * n + nodes, 3 * n + 1 + nodes]
        ir += [np.array([r0, r0 + 1])]
        ic = [g[1:], g[:-1], rho, g[1:], g[:-1], rho, g, g, g[:1].repeat(2)]
        iv = [np.ones(n), -np.ones(n), -mu * ds, -np.ones(n), np.ones(n), -mu * ds, np.ones(n + 1), -np.ones(n + 1)]
        iv += [np.array([1.0, -1.0])]
        ib = np.concatenate(
            (np.zeros(2 * n), np.full(n + 1, self._cap), np.full(n + 1, self._bmax), [fs + 1e-9, -(fs - delta) + 1e-9])
        )
        A_in = sp.csr_matrix((np.concatenate(iv), (np.concatenate(ir), np.concatenate(ic))), shape=(r0 + 2, nx))
        if n == 1:  # the last interval alone: a constant force, not tied to the applied one
            A_in, ib = A_in[:r0], ib[:r0]
        reserve = self.settings.braking_reserve
        if reserve > 0:  # -g_k - (1 - reserve) B - r_k <= 0 ; -r_k <= 0 (slack columns after g)
            r = ncols + (n + 1) + nodes
            rr = np.concatenate((nodes, nodes, n + 1 + nodes))
            rc = np.concatenate((g, r, r))
            rv = np.concatenate((-np.ones(n + 1), -np.ones(n + 1), -np.ones(n + 1)))
            A_res = sp.csr_matrix((rv, (rr, rc)), shape=(2 * (n + 1), nx))
            b_res = np.concatenate((np.full(n + 1, (1.0 - reserve) * self._bmax), np.zeros(n + 1)))
            A_in = sp.vstack([A_in, A_res], format="csr")
            ib = np.concatenate((ib, b_res))
        return A_eq, np.concatenate(eb), A_in, ib

    def _stop_energy_cone(
        self, ds: float, grade: float, n_int: int, ncols: int, nx: int
    ) -> tuple[sp.csr_matrix, FloatArray]:
        """The kinetic-energy balance of the interval into the stop, as one cone (3 rows).

        The momentum form of the dynamics couples the impulse to the interval's duration
        (gamma = rho f, linearised), so a plan may lengthen the last interval (open the
        relaxation, rho v_bar > 1) to brake harder than B_max allows. A train 1 % heavier
        than its model then planned to stop with braking in reserve until it was too late
        (0.79 m past the stop, relaxation gap 2.2). This interval ends at rest under a
        constant force f (per unit mass), and its energy balance is convex in (v, f):

            v^2 / 2 <= ds (a - f) + (2/3) ds b v + (ds c / 2) v^2 + sigma / 2

        with the interval's exact mean resistance a + (2/3) b v + (c/2) v^2 (a = A/m - grade,
        b = B/m, c = C/m) and a slack sigma >= 0 (weighted far above the braking reserve)
        that keeps the problem feasible when not even B_max stops the train in time: the
        plan then brakes at B_max. With alpha = 1 - ds c and beta = (4/3) ds b it reads
        w^2 <= z, w = sqrt(alpha) (v - beta / (2 alpha)), z = 2 ds (a - f) + beta^2 / (4 alpha)
        + sigma, the cone (z + 1, 2 w, z - 1).
        """
        # alpha > 0 unless an interval is longer than m/C (~1000 m on the thesis train);
        # the floor only keeps such a grid from producing NaN
        alpha = max(1.0 - ds * self._cc, 1e-6)
        beta = (4.0 / 3.0) * ds * self._cb
        z0 = 2.0 * ds * (self._ca - grade) + beta**2 / (4.0 * alpha)
        v_col = 2 + self.n_per * (n_int - 1)  # speed entering the last interval
        f_col = ncols + n_int  # its (constant) force: the last node force
        sig = nx - 1
        ra = np.sqrt(alpha)
        # Clarabel: b - A x in the cone
        A = sp.csr_matrix(
            (
                [2.0 * ds, -1.0, -2.0 * ra, 2.0 * ds, -1.0],
                ([0, 0, 1, 2, 2], [f_col, sig, v_col, f_col, sig]),
            ),
            shape=(3, nx),
        )
        b = np.array([z0 + 1.0, -beta / ra, z0 - 1.0])
        return A, b

    def _braking_energy_cones(
        self,
        ds: FloatArray,
        grade: FloatArray,
        f_hat: FloatArray,
        v_hat: FloatArray,
        ncols: int,
        nx: int,
    ) -> tuple[sp.csr_matrix, FloatArray] | None:
        """Kinetic-energy cones of the braking intervals before the last (3 rows each).

        As on the interval into the stop (:meth:`_stop_energy_cone`), the momentum form
        lets a plan whose braking is at its limit open the relaxation to brake harder than
        the train can: the re-plan two intervals from the stop found the train 0.1 m/s
        faster than its plan had it, too fast for B_max to stop it. The energy balance of
        an interval, v_k+1^2 = v_k^2 + 2 ds (f_k - r_k), with f_k the distance-mean force
        and r_k = (A/m - grade) + (B/m) v_bar + (C/m) v_bar^2, is not convex, but the
        side that forbids the cheat, v_k+1^2 >= v_k^2 + 2 ds (f_k - r_k), has a convex
        inner approximation: the convex terms on its right replaced by their tangents at
        the last plan (v_hat), which only ever understate them:

            v_k^2 <= 2 v_hat_k+1 v_k+1 - v_hat_k+1^2 - 2 ds f_k
                     + 2 ds (a + b v_bar + c (2 v_bar_hat v_bar - v_bar_hat^2))

        It is added where the last plan brakes (f_hat < 0): elsewhere the limits do not
        bind in that direction. The stop cone's slack sigma relaxes these cones too, so
        that a poor linearisation point never makes the re-plan infeasible.
        """
        n = ds.size
        ks = np.flatnonzero(f_hat[: n - 1] < 0.0)
        if ks.size == 0:
            return None
        w_a = _distance_mean_weights(v_hat)
        npr = self.n_per
        rows, cols, vals = [], [], []
        b = np.empty(3 * ks.size)
        for j, k in enumerate(ks):
            d = float(ds[k])
            v1h = float(v_hat[k + 1])
            vbh = 0.5 * (float(v_hat[k]) + v1h)
            a = self._ca - float(grade[k])
            # z = c0 + cv0 v_k + cv1 v_k+1 + cg0 g_k + cg1 g_k+1
            lin_vbar = 2.0 * d * (self._cb + 2.0 * self._cc * vbh)  # per unit v_bar
            c0 = -(v1h**2) + 2.0 * d * a - 2.0 * d * self._cc * vbh**2
            cv0 = 0.5 * lin_vbar
            cv1 = 2.0 * v1h + 0.5 * lin_vbar
            cg0 = -2.0 * d * float(w_a[k])
            cg1 = -2.0 * d * (1.0 - float(w_a[k]))
            vk, vk1, gk, gk1 = 2 + npr * k, 2 + npr * (k + 1), ncols + k, ncols + k + 1
            r0 = 3 * j
            # Clarabel: b - A x = (z + 1, 2 v_k, z - 1)
            for r, off in ((r0, 1.0), (r0 + 2, -1.0)):  # + sigma: the stop cone's slack
                rows += [r] * 5
                cols += [vk, vk1, gk, gk1, nx - 1]
                vals += [-cv0, -cv1, -cg0, -cg1, -1.0]
                b[r] = c0 + off
            rows.append(r0 + 1)
            cols.append(vk)
            vals.append(-2.0)
            b[r0 + 1] = 0.0
        A = sp.csr_matrix((vals, (rows, cols)), shape=(3 * ks.size, nx))
        return A, b

    def reset_stop_time_factor(self) -> None:
        """Forget the last plan's entry into the stop (kappa = 1 until the next plan)."""
        self._stop_hat = None

    def _stop_time_factor(self) -> float:
        """kappa: the true duration of the last interval, which ends at rest, over the
        plan's ``ds rho`` (``2 ds / v`` at ``rho v_bar = 1``), at the last plan's entry
        speed v and force f. ``2 ds / v`` is exact for a constant deceleration; the
        resistance falls with speed, so a train coasting or braking gently to rest takes
        longer (coasting in from 2.4 m/s on the thesis train: 21.7 s, not 20.5 s), and
        without the factor the plan arrives that much late. 1 without a last plan."""
        if self._stop_hat is None:
            return 1.0
        v1, f = self._stop_hat
        if v1 <= 1e-3:
            return 1.0
        x, w = _GAUSS_32
        v = 0.5 * v1 * (x + 1.0)
        decel = self._ca - self._grade[-1] + self._cb * v + self._cc * v**2 - f
        if np.any(decel <= 1e-9):
            return 1.0
        t_true = 0.5 * v1 * float(np.sum(w / decel))
        dist = 0.5 * v1 * float(np.sum(w * v / decel))
        return t_true * v1 / (2.0 * dist)

    def _node_smoothing(self, ncols: int, ng: int, nx: int) -> sp.csc_matrix:
        """Upper-triangular P of node_smoothing * sum_k (g_{k+1} - g_k)^2 over the node
        forces: they enter the dynamics only through interval means, so alternating node
        values cost nothing but make the actuators chatter between traction and braking."""
        return _difference_penalty(ncols + np.arange(ng), self.settings.node_smoothing, nx)

    def _sub_P(self, k0: int, ncols: int) -> sp.csc_matrix:
        """The smoothing term over [fresh first interval, template intervals k0..]."""
        c = self.n_per * k0
        tail = self._P_template[c:, c:].tocoo()
        off = 2 + self.n_per
        w = 2.0 * self.settings.smoothing
        n_tail = self.nodes.size - 1 - k0
        rows = [tail.row + off]
        cols = [tail.col + off]
        vals = [tail.data]
        if n_tail > 0:  # the fresh gamma (column 4) and its neighbour, the template's gamma_k0
            g0 = off + 2
            rows.append(np.array([4, 4, g0]))
            cols.append(np.array([4, g0, g0]))
            # gamma_k0 keeps the template's diagonal (it trades neighbour k0-1 for the fresh
            # gamma) unless k0 == 0, where it was an end of the chain and gains a neighbour
            vals.append(np.array([w, -w, w if k0 == 0 else 0.0]))
        return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(ncols, ncols))

    def _tail(self, blk: _Block, k0: int, shift: int, ncols: int) -> tuple[sp.csr_matrix, FloatArray]:
        r0 = int(blk.row_start[k0])
        A = blk.A
        lo = A.indptr[r0]
        indptr = A.indptr[r0:] - lo
        sub = sp.csr_matrix((A.data[lo:], A.indices[lo:] - shift, indptr), shape=(A.shape[0] - r0, ncols))
        return sub, blk.b[r0:]

    def _extract(
        self,
        x: FloatArray,
        t0: float,
        s0: float,
        k0: int,
        ds: FloatArray,
        dt_per_rho: FloatArray,
        node_force_n: FloatArray | None,
    ) -> tuple[Plan, float]:
        npr = self.n_per
        n = ds.size
        body = x[2:]
        v = np.concatenate((body[0 : npr * n : npr], [body[npr * n]]))
        rho = body[1 : npr * n : npr]
        gam = body[2 : npr * n : npr]
        s_nodes = np.concatenate(([s0], self.nodes[k0:]))
        vbar = 0.5 * (v[:-1] + v[1:])
        gap = float(np.max(np.abs(rho * vbar - 1.0)))
        t_nodes = t0 + np.concatenate(([0.0], np.cumsum(dt_per_rho * rho)))
        force = self._m * gam / rho
        return Plan(s_nodes, t_nodes, np.maximum(v, 0.0), force, float(x[0]), node_force_n), gap


_GAUSS_32 = np.polynomial.legendre.leggauss(32)  # nodes and weights on [-1, 1]


def _distance_mean_weights(v_hat: FloatArray) -> FloatArray:
    """The weight of each interval's first node force in the distance-mean of a force
    ramp linear in time, with the speed linear over the interval (node speeds ``v_hat``):
    (g_k (2 v_k + v_k+1) + g_k+1 (v_k + 2 v_k+1)) / (3 (v_k + v_k+1))."""
    va, vb = np.maximum(v_hat[:-1], 0.0), np.maximum(v_hat[1:], 0.0)
    tot = va + vb
    w_a = np.where(tot > 1e-6, (2.0 * va + vb) / (3.0 * np.maximum(tot, 1e-12)), 0.5)
    return np.where(np.isfinite(w_a), w_a, 0.5)


def _difference_penalty(cols: NDArray[np.int64], weight: float, size: int) -> sp.csc_matrix:
    """Upper-triangular P (size x size) of (1/2) x'Px = weight * sum_k (x[c_{k+1}] - x[c_k])^2
    over the columns ``cols``."""
    w = 2.0 * weight
    n = cols.size
    diag = np.full(n, 2.0 * w)
    diag[0] = diag[-1] = w
    rows = np.concatenate((cols, cols[:-1]))
    cc = np.concatenate((cols, cols[1:]))
    vals = np.concatenate((diag, np.full(n - 1, -w)))
    return sp.csc_matrix((vals, (rows, cc)), shape=(size, size))


def _status(st: object) -> SolveStatus:
    name = str(st)
    if name.endswith("AlmostSolved"):
        return SolveStatus.INACCURATE
    if name.endswith("Solved"):
        return SolveStatus.OPTIMAL
    if "Infeasible" in name:
        return SolveStatus.INFEASIBLE
    return SolveStatus.FAILED
