"""The template of the convex problem: the sparse rows of the whole node grid, assembled
once per mass, in three cone blocks with rows grouped by interval (equalities, linear
inequalities, second-order cones). A re-solve takes the trailing rows of the intervals
ahead (:meth:`_Template._tail`) and builds fresh rows for its first interval only."""

from __future__ import annotations

from dataclasses import dataclass, replace

import clarabel
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from railmpc.formulations.convex.power import power_limits
from railmpc.formulations.convex.settings import ConvexSettings, EnergyTerm
from railmpc.formulations.envelope_fit import EnvelopeFit, braking_envelope
from railmpc.track import Track
from railmpc.train import Train

FloatArray = NDArray[np.float64]


@dataclass
class _Block:
    """One cone block of the template: CSR rows grouped by interval, and its rhs."""

    A: sp.csr_matrix
    b: FloatArray
    row_start: NDArray[np.int64]  # first row of each interval (len N + 1)


class _Template:
    """The node grid, the model per unit of its inertial mass, and the template rows."""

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
        self._passing_nodes = [_node_at(nodes, pp.position_m) for pp in settings.passing]
        self._assemble()
        n_int = nodes.size - 1
        # inverse speeds of the last plan per template interval: the linearisation point of
        # the rate limits (NaN until a plan exists)
        self._rho_hat = np.full(n_int, np.nan)
        self._vbar_hat = np.full(n_int, np.nan)  # and their mean speeds (secant rows)
        self._fbar_hat = np.full(n_int, np.nan)  # and mean forces per unit mass (rate limits)
        self._vnode_hat = np.full(n_int + 1, np.nan)  # and node speeds (rate limits)
        self._stop_cone = True  # the energy cones (off only to compare with the bare form)
        self._stop_hat: tuple[float, float] | None = None  # last plan's (v, f) into the stop

    def _assemble(self) -> None:
        """Everything that depends on the model's mass: the coefficients per unit of the
        inertial mass and the template built from them."""
        model, track, nodes, settings, envelope = self.model, self.track, self.nodes, self.settings, self.envelope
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
        # the power limits kept at both nodes of every interval (power.py)
        self._power_limits = power_limits(model, bool(self._bpieces)) if settings.node_power_limits else ()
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
        w = settings.secant_widen
        # (a, b, c, lo, hi, sign): sign +1 a traction piece, -1 a braking piece (-gamma <= ...)
        self._secants = [(p.a / m, p.b / m, p.c / m, p.lo / w, p.hi * w, 1.0) for p in envelope.pieces if p.a > 0.0]
        if self._bpieces and self.braking_fit is not None:
            self._secants += [
                (a, b, c, p.lo / w, p.hi * w, -1.0)
                for (a, b, c), p in zip(self._bpieces, self.braking_fit.pieces, strict=True)
                if a > 0.0
            ]
        self._sequential = (
            settings.rate_limit_n_per_s is not None
            or bool(self._secants or self._power_limits)
            or settings.window is not None
        )
        # a piecewise-constant plan's reserve cones linearise at the last plan too
        self._keeps_hats = self._sequential or settings.braking_reserve > 0

    def set_mass(self, mass_kg: float) -> None:
        """Plan with this mass from now on (an online estimate). The per-unit-mass
        template is rebuilt when the mass moved by more than 0.05 %; the linearisation
        state of the last plan is kept (its forces rescaled)."""
        m_old = self.model.mass_kg
        if abs(mass_kg / m_old - 1.0) <= 5e-4:
            return
        self.model = replace(self.model, mass_kg=mass_kg)
        self._assemble()
        self._fbar_hat = self._fbar_hat * (m_old / mass_kg)
        if self._stop_hat is not None:
            self._stop_hat = (self._stop_hat[0], self._stop_hat[1] * m_old / mass_kg)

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
        """COO -> CSR rows for the intervals whose groups start at ``cols``: the
        equalities, the inequalities ``A x <= b`` and the second-order cones.

        Each interval k references its own group (v_k, rho_k, gamma_k[, e_k]) and the next
        node's speed at ``cols[k] + n_per``. With ``first`` the node speed v_k is fixed by
        an initial-condition row instead of carrying speed-limit rows.
        """
        ncols = int(cols[-1]) + self.n_per + 1
        Z = self._dynamics_rows(cols, ds, grade, first, rest_start, rest_end, ncols)
        N = self._limit_rows(cols, ds, vmax, first, ncols)
        # second-order cones (v_bar + rho, 2, v_bar - rho), 3 rows per interval
        n = cols.size
        v0, rho, v1 = cols, cols + 1, cols + self.n_per
        k, one = np.arange(n), np.ones(n)
        sr = [3 * k, 3 * k, 3 * k, 3 * k + 2, 3 * k + 2, 3 * k + 2]
        sc = [v0, v1, rho, v0, v1, rho]
        sv = [-0.5 * one, -0.5 * one, -one, -0.5 * one, -0.5 * one, one]
        sb = np.zeros(3 * n)
        sb[3 * k + 1] = 2.0
        S = self._csr(sr, sc, sv, 3 * n, ncols, sb, rows_per=3, n=n)
        return Z, N, S

    def _dynamics_rows(
        self,
        cols: NDArray[np.int64],
        ds: FloatArray,
        grade: FloatArray,
        first: bool,
        rest_start: NDArray[np.bool_] | None,
        rest_end: NDArray[np.bool_] | None,
        ncols: int,
    ) -> _Block:
        """The equalities: the dynamics (and the terminal condition for the full template).

        An interval with one end at rest has the exact mean resistance
        A + (2/3) B v_moving + (C/2) v_moving^2, still linear after dividing by v_bar:
        B/m -> (4/3) B/m and (C/m) v_bar -> (C/m) v_moving.
        """
        n = cols.size
        v0, rho, gam, v1 = cols, cols + 1, cols + 2, cols + self.n_per
        half_c = 0.5 * self._cc * ds
        c_v1 = 1.0 + half_c
        c_v0 = -(1.0 - half_c)
        rhs = -ds * self._cb
        if rest_start is not None:
            c_v1 = np.where(rest_start, 1.0 + 2 * half_c, c_v1)
            rhs = np.where(rest_start, rhs * 4.0 / 3.0, rhs)
        if rest_end is not None:
            c_v0 = np.where(rest_end, -(1.0 - 2 * half_c), c_v0)
            rhs = np.where(rest_end, rhs * 4.0 / 3.0, rhs)
        k = np.arange(n)
        zr = [k, k, k, k]
        zc = [v1, v0, gam, rho]
        zv = [np.broadcast_to(c_v1, (n,)), np.broadcast_to(c_v0, (n,)), -ds, ds * (self._ca - grade)]
        zb = [rhs]
        nz = n
        if not first:
            zr.append(np.array([n]))
            zc.append(np.array([ncols - 1]))
            zv.append(np.array([1.0]))
            zb.append(np.array([0.0]))
            nz = n + 1
        return self._csr(zr, zc, zv, nz, ncols, np.concatenate(zb), rows_per=1, n=n)

    def _limit_rows(self, cols: NDArray[np.int64], ds: FloatArray, vmax: FloatArray, first: bool, ncols: int) -> _Block:
        """The inequalities ``A x <= b``, grouped by interval: braking and traction limits,
        the envelope pieces, the energy epigraph, (not for a first interval, whose speed is
        the predicted one) the speed limits, and the comfort limits on the acceleration:
        ``v_{k+1} - v_k = ds rho a`` by the dynamics, so ``-d_max <= a <= a_max`` is
        ``-d_max ds rho <= v_{k+1} - v_k <= a_max ds rho``, linear."""
        n = cols.size
        v0, rho, gam, e, v1 = cols, cols + 1, cols + 2, cols + 3, cols + self.n_per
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
        if self.model.max_acceleration_mps2 is not None:
            groups.append(([v1, v0, rho], [one, -one, -self.model.max_acceleration_mps2 * ds], np.zeros(n)))
        if self.model.max_deceleration_mps2 is not None:
            groups.append(([v0, v1, rho], [one, -one, -self.model.max_deceleration_mps2 * ds], np.zeros(n)))
        per = len(groups)
        k = np.arange(n)
        nr, nc, nv, nb = [], [], [], np.empty(n * per)
        for g, (gc, gv, gb) in enumerate(groups):
            rows = k * per + g
            for c_, v_ in zip(gc, gv, strict=True):
                nr.append(rows)
                nc.append(c_)
                nv.append(v_)
            nb[k * per + g] = gb
        return self._csr(nr, nc, nv, n * per, ncols, nb, rows_per=per, n=n)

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

    def _sub_hats(self, v0: float, k0: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The last plan over the re-solve's intervals: the fresh first interval takes the
        hats of the template interval it lies in (none when the train stands before the
        first node)."""
        first = (lambda h: h[k0 - 1 : k0]) if k0 > 0 else (lambda h: np.full(1, np.nan))
        return (
            np.concatenate((first(self._rho_hat), self._rho_hat[k0:])),
            np.concatenate((first(self._vbar_hat), self._vbar_hat[k0:])),
            np.concatenate((first(self._fbar_hat), self._fbar_hat[k0:])),
            np.concatenate(([v0], self._vnode_hat[k0:])),
        )

    def _tail(self, blk: _Block, k0: int, shift: int, ncols: int) -> tuple[sp.csr_matrix, FloatArray]:
        r0 = int(blk.row_start[k0])
        A = blk.A
        lo = A.indptr[r0]
        indptr = A.indptr[r0:] - lo
        sub = sp.csr_matrix((A.data[lo:], A.indices[lo:] - shift, indptr), shape=(A.shape[0] - r0, ncols))
        return sub, blk.b[r0:]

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


def grid_through(nodes_m: FloatArray, points_m: list[float]) -> FloatArray:
    """``nodes_m`` with a node at each of ``points_m`` (inside them): the nearest interior node
    moved there, or a node added where that one already holds a point."""
    nodes = np.asarray(nodes_m, dtype=float).copy()
    held: set[int] = set()
    for x in sorted(points_m):
        j = int(np.argmin(np.abs(nodes[1:-1] - x))) + 1 if nodes.size > 2 else -1
        if j > 0 and j not in held and nodes[j - 1] < x < nodes[j + 1]:
            nodes[j] = x
        else:
            nodes = np.sort(np.append(nodes, x))
            j = int(np.searchsorted(nodes, x))
            held = {k + 1 if k >= j else k for k in held}
        held.add(j)
    return nodes


def _node_at(nodes: FloatArray, x: float) -> int:
    j = int(np.argmin(np.abs(nodes - x)))
    if abs(nodes[j] - x) > 1e-6 or not 0 < j < nodes.size - 1:
        raise ValueError(f"the passing point at {x:g} m is not an interior node of the grid (grid_through)")
    return j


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
