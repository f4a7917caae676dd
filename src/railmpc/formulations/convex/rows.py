"""The rows a re-solve linearises at the previous plan: the secant form of the binding
traction pieces, the rate-limited (first-order-hold) node forces, and the kinetic-energy
cones of the braking intervals and of the interval into the stop; the learned duration
of the interval into the stop; and the rows of the arrival window and the passing points
over the re-solve's inverse speeds."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from railmpc.formulations.base import PassingPoint
from railmpc.formulations.convex.layout import Columns
from railmpc.formulations.convex.settings import BEYOND_LIMIT_WEIGHT
from railmpc.formulations.convex.template import FloatArray, _Template

# a cone w^2 <= z: (z's constant, z's (columns, coefficients), w's column)
_Cone = tuple[float, tuple[list[int], list[float]], int]


class _Rows(_Template):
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
        lay = Columns(self.n_per, vbar_hat.size)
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
            cols += [lay.gamma(idx), lay.v(idx), lay.v(idx + 1)]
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
        g = ncols + np.arange(n + 1)
        A_eq, b_eq = self._foh_equalities(ds, hat, g, nx)
        A_in, b_in = self._foh_inequalities(ds, rate, f_start, g, ncols, nx)
        return A_eq, b_eq, A_in, b_in

    def _foh_equalities(
        self, ds: FloatArray, hat: tuple[FloatArray, FloatArray, FloatArray] | None, g: NDArray[np.int64], nx: int
    ) -> tuple[sp.csr_matrix, FloatArray]:
        """The impulse of each interval from its node forces, linearised at ``hat``, and a
        constant force over the last interval."""
        n = ds.size
        lay = Columns(self.n_per, n)
        rho = lay.rho(np.arange(n))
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
            gam = lay.gamma(k)
            er += [k, k, k, k]
            ec += [gam, g[:-1], g[1:], rho]
            ev += [np.ones(n), -w_a * rho_hat, -(1.0 - w_a) * rho_hat, -f_hat]
            eb.append(-f_hat * rho_hat)
            n_eq += n
        # the last interval ends at rest: there most of the distance is run in its first
        # moments, so a force ramp's time mean (what the dynamics use) is far from its
        # distance mean (what stops the train); hold the force constant over it (exact).
        # When it is the only interval left, that force need not start at the applied one
        # (the actuator reaches it early in the interval; :meth:`_foh_inequalities` drops
        # the start rows then)
        er.append(np.array([n_eq, n_eq]))
        ec.append(g[-2:])
        ev.append(np.array([1.0, -1.0]))
        eb.append(np.zeros(1))
        n_eq += 1
        if n_eq:
            A_eq = sp.csr_matrix((np.concatenate(ev), (np.concatenate(er), np.concatenate(ec))), shape=(n_eq, nx))
        else:
            A_eq = sp.csr_matrix((0, nx))
        return A_eq, np.concatenate(eb)

    def _foh_inequalities(
        self, ds: FloatArray, rate: float, f_start: float, g: NDArray[np.int64], ncols: int, nx: int
    ) -> tuple[sp.csr_matrix, FloatArray]:
        """The rate limit between node forces, their bounds, the start at the applied force
        and the braking reserve's slacks."""
        n = ds.size
        m = self._m
        k = np.arange(n)
        rho = Columns(self.n_per, n).rho(k)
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
        return A_in, ib

    def _reserve_rows(self, ds: FloatArray, v_ref: FloatArray, cols: Columns) -> tuple[sp.csr_matrix, FloatArray]:
        """A piecewise-constant plan's braking reserve, linear rows of its three slacks per
        interval k, each the speed [m/s] braked off beyond the reserve: -gamma_k -
        (1 - reserve) B rho_k - r_k / ds_k <= 0 (r_k >= 0: braking beyond (1 - reserve) B_max
        per unit mass times the interval's duration ds_k rho_k), and the cone slacks of
        :meth:`_reserve_cones`, 0 <= xi_k <= ds_k reserve B / v_ref_k, 0 <= zeta_k."""
        n = cols.n_int
        k = np.arange(n)
        r = cols.reserves.start + k
        xi, zeta = cols.cone_slacks(k)
        b_soft = (1.0 - self.settings.braking_reserve) * self._bmax
        one = np.ones(n)
        rows = np.concatenate((k, k, k, n + k, 2 * n + k, 3 * n + k, 4 * n + k))
        cs = np.concatenate((cols.gamma(k), cols.rho(k), r, r, xi, xi, zeta))
        vals = np.concatenate((-one, -b_soft * one, -1.0 / ds, -one, -one, one, -one))
        A = sp.csr_matrix((vals, (rows, cs)), shape=(5 * n, cols.nx))
        b = np.concatenate((np.zeros(3 * n), ds * self.settings.braking_reserve * self._bmax / v_ref, np.zeros(n)))
        return A, b

    def _reserve_cones(
        self,
        ds: FloatArray,
        grade: FloatArray,
        brakes: NDArray[np.bool_],
        v_hat: FloatArray,
        v_ref: FloatArray,
        lay: Columns,
    ) -> tuple[sp.csr_matrix, FloatArray] | None:
        """A piecewise-constant plan's kinetic-energy cones of its braking intervals (3
        rows each), which keep its braking reserve.

        Its momentum form bounds the impulse, gamma_k >= -B rho_k, so a plan may open the
        relaxation (rho v_bar > 1) to brake harder than the train can, and a plan at the
        edge of its reserve does that rather than pay for braking beyond it. The energy
        balance of the interval bounds the speed it may lose whatever the force:
        v_k^2 <= v_k+1^2 + 2 ds ((1 - reserve + eps) B + r_k) + 2 v_ref_k (xi_k + zeta_k), with
        the resistance r_k = (A/m - grade) + (B/m) v_bar + (C/m) v_bar^2 and the convex
        terms on the right replaced by their tangents at the last plan (v_hat), which only
        understate them, and eps = ``settings.energy_cone_slack`` (as in
        :meth:`_braking_energy_cones`). xi_k is the speed braked off beyond the reserve
        (kinetic energy per unit mass over 2 v_ref, the last plan's mean speed); zeta_k,
        beyond B_max, costs more (``BEYOND_LIMIT_WEIGHT``) and keeps the plan feasible where
        a poor linearisation point or the train itself leaves no plan that stops in time.
        In the intervals ``brakes`` (the last plan's braking) only.
        """
        ks = np.flatnonzero(brakes)
        if ks.size == 0:
            return None
        b_soft = (1.0 - self.settings.braking_reserve) * self._bmax
        slack = self.settings.energy_cone_slack * self._bmax
        cones: list[_Cone] = []
        for k in ks:
            c0, cv0, cv1 = self._tangent_balance(float(ds[k]), float(grade[k]), float(v_hat[k]), float(v_hat[k + 1]))
            cx = 2.0 * float(v_ref[k])
            xi, zeta = lay.cone_slacks(int(k))
            # z = c0 + 2 ds (1 - reserve + eps) B + cv0 v_k + cv1 v_k+1 + 2 v_ref (xi_k + zeta_k)
            z = ([lay.v(int(k)), lay.v(int(k) + 1), xi, zeta], [cv0, cv1, cx, cx])
            cones.append((c0 + 2.0 * float(ds[k]) * (b_soft + slack), z, lay.v(int(k))))
        return _rotated_cones(cones, lay.nx)

    def _stop_energy_cone(self, ds: float, grade: float, lay: Columns) -> tuple[sp.csr_matrix, FloatArray]:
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
        n_int, nx = lay.n_int, lay.nx
        v_col = lay.v(n_int - 1)  # speed entering the last interval
        f_col = lay.ncols + n_int  # its (constant) force: the last node force
        sig = lay.stop_slack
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
        lay: Columns,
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
                     + 2 ds eps B_max

        with eps = ``settings.energy_cone_slack``, so that the cone is not active where
        the relaxation is tight. It is added where the last plan brakes (f_hat < 0):
        elsewhere the limits do not bind in that direction. The stop cone's slack sigma
        relaxes these cones too, so that a poor linearisation point never makes the re-plan
        infeasible.
        """
        n = ds.size
        ks = np.flatnonzero(f_hat[: n - 1] < 0.0)
        if ks.size == 0:
            return None
        w_a = _distance_mean_weights(v_hat)
        ncols, sig = lay.ncols, lay.stop_slack
        slack = self.settings.energy_cone_slack * self._bmax
        cones: list[_Cone] = []
        for k in ks:
            d = float(ds[k])
            c0, cv0, cv1 = self._tangent_balance(d, float(grade[k]), float(v_hat[k]), float(v_hat[k + 1]))
            cg0 = -2.0 * d * float(w_a[k])
            cg1 = -2.0 * d * (1.0 - float(w_a[k]))
            # z = c0 + cv0 v_k + cv1 v_k+1 + cg0 g_k + cg1 g_k+1 + sigma (the stop cone's slack)
            g = ncols + int(k)
            z = ([lay.v(int(k)), lay.v(int(k) + 1), g, g + 1, sig], [cv0, cv1, cg0, cg1, 1.0])
            cones.append((c0 + 2.0 * d * slack, z, lay.v(int(k))))
        return _rotated_cones(cones, lay.nx)

    def _tangent_balance(self, d: float, grade: float, v0_hat: float, v1_hat: float) -> tuple[float, float, float]:
        """The kinetic-energy balance of an interval of length d with its convex terms
        replaced by their tangents at the last plan's node speeds: (c0, cv0, cv1) of
        2 v_hat1 v1 - v_hat1^2 + 2 d (a + b v_bar + c (2 v_bar_hat v_bar - v_bar_hat^2)) =
        c0 + cv0 v0 + cv1 v1, a = A/m - grade."""
        vbh = 0.5 * (v0_hat + v1_hat)
        lin_vbar = 2.0 * d * (self._cb + 2.0 * self._cc * vbh)  # per unit v_bar
        c0 = -(v1_hat**2) + 2.0 * d * (self._ca - grade) - 2.0 * d * self._cc * vbh**2
        return c0, 0.5 * lin_vbar, 2.0 * v1_hat + 0.5 * lin_vbar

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

    def _window_rows(self, t0: float, dt_per_rho: FloatArray, cols: Columns) -> tuple[sp.csr_matrix, FloatArray]:
        """The arrival window over all rho: t0 + sum ds rho - late <= t_max ; >= t_min - early
        (and both slacks >= 0)."""
        n = dt_per_rho.size
        rho = cols.rho(np.arange(n))
        late, early = Columns.LATE, Columns.EARLY
        A = sp.csr_matrix(
            (
                np.concatenate((dt_per_rho, [-1.0], -dt_per_rho, [-1.0], [-1.0], [-1.0])),
                (
                    np.concatenate((np.zeros(n), [0], np.ones(n), [1], [2], [3])).astype(int),
                    np.concatenate((rho, [late], rho, [early], [late], [early])).astype(int),
                ),
            ),
            shape=(4, cols.nx),
        )
        s = self.settings
        b = np.array([s.arrival_max_s - t0, -(s.arrival_min_s - t0), 0.0, 0.0])
        if not np.isfinite(s.arrival_max_s):  # no limit: a bound far beyond any trip (1e9 made Clarabel
            b[0] = 1e6  # report a feasible problem infeasible)
        return A, b

    def _passing_rows(
        self, t0: float, dt_per_rho: FloatArray, cols: Columns, ahead: list[tuple[PassingPoint, int]]
    ) -> tuple[sp.csr_matrix, FloatArray]:
        """Each passing point ahead at its sub-problem node m: t0 + sum_{i<m} ds_i rho_i - late
        <= latest, >= earliest - early; v_m - over <= max speed, v_m + under >= min speed;
        the four slacks >= 0 (an unset bound: a row that cannot bind)."""
        rows: list[int] = []
        cs: list[int] = []
        vals: list[float] = []
        b: list[float] = []
        for i, (pp, m) in enumerate(ahead):
            late, early, over, under = cols.passing_slacks(i)
            rho = cols.rho(np.arange(m))
            r = len(b)
            rows += [r] * m + [r] + [r + 1] * m + [r + 1]
            cs += [*rho, late, *rho, early]
            vals += [*dt_per_rho[:m], -1.0, *(-dt_per_rho[:m]), -1.0]
            latest = pp.latest_s if pp.latest_s is not None else t0 + 1e6
            earliest = pp.earliest_s if pp.earliest_s is not None else 0.0
            b += [latest - t0, -(earliest - t0)]
            rows += [r + 2, r + 2, r + 3, r + 3]
            cs += [cols.v(m), over, cols.v(m), under]
            vals += [1.0, -1.0, -1.0, -1.0]
            b += [pp.max_speed_mps if pp.max_speed_mps is not None else 1e3, -(pp.min_speed_mps or 0.0)]
        r = len(b)
        slacks = np.arange(cols.all_passing_slacks.start, cols.all_passing_slacks.stop)
        rows += list(r + np.arange(slacks.size))
        cs += list(slacks)
        vals += [-1.0] * slacks.size
        b += [0.0] * slacks.size
        A = sp.csr_matrix((vals, (rows, cs)), shape=(len(b), cols.nx))
        return A, np.asarray(b)


_GAUSS_32 = np.polynomial.legendre.leggauss(32)  # nodes and weights on [-1, 1]


def _rotated_cones(cones: list[_Cone], nx: int) -> tuple[sp.csr_matrix, FloatArray]:
    """The rows of the cones w^2 <= z, each given as (z's constant, z's (columns,
    coefficients), w's column), in Clarabel's form b - A x = (z + 1, 2 w, z - 1)."""
    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []
    b = np.zeros(3 * len(cones))
    for j, (z0, (zc, zv), w) in enumerate(cones):
        for r, off in ((3 * j, 1.0), (3 * j + 2, -1.0)):
            rows += [r] * len(zc)
            cols += zc
            vals += [-v for v in zv]
            b[r] = z0 + off
        rows.append(3 * j + 1)
        cols.append(w)
        vals.append(-2.0)
    return sp.csr_matrix((vals, (rows, cols)), shape=(3 * len(cones), nx)), b


def reserve_speeds(vbar_hat: FloatArray) -> FloatArray:
    """The speeds that turn a reserve cone's kinetic energy into speed braked off: the last
    plan's mean speeds, at least 1 m/s (1 m/s without a last plan)."""
    return np.maximum(np.nan_to_num(vbar_hat, nan=1.0), 1.0)


def reserve_brakes(f_hat: FloatArray, v_hat: FloatArray) -> NDArray[np.bool_]:
    """The intervals given a reserve cone: where the last plan brakes (none without one)."""
    return np.asarray((np.nan_to_num(f_hat, nan=0.0) < 0.0) & bool(np.all(np.isfinite(v_hat))))


def reserve_cost(brakes: NDArray[np.bool_], late: float, nr: int) -> FloatArray:
    """The cost of a piecewise-constant plan's reserve slacks (``nr``: none, or three per
    interval), per metre per second braked off: like lateness (``late``), beyond B_max
    ``BEYOND_LIMIT_WEIGHT`` times that; gamma's slack costs nothing in the intervals
    ``brakes``, where a cone bounds the braking instead."""
    if not nr:
        return np.zeros(0)
    one = np.ones(brakes.size)
    return late * np.concatenate((np.where(brakes, 0.0, 1.0), one, BEYOND_LIMIT_WEIGHT * one))


def _distance_mean_weights(v_hat: FloatArray) -> FloatArray:
    """The weight of each interval's first node force in the distance-mean of a force
    ramp linear in time, with the speed linear over the interval (node speeds ``v_hat``):
    (g_k (2 v_k + v_k+1) + g_k+1 (v_k + 2 v_k+1)) / (3 (v_k + v_k+1))."""
    va, vb = np.maximum(v_hat[:-1], 0.0), np.maximum(v_hat[1:], 0.0)
    tot = va + vb
    w_a = np.where(tot > 1e-6, (2.0 * va + vb) / (3.0 * np.maximum(tot, 1e-12)), 0.5)
    return np.where(np.isfinite(w_a), w_a, 0.5)
