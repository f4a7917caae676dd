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

import math
import time
from dataclasses import dataclass, replace
from typing import Any, cast

import clarabel
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from railmpc.formulations.base import (
    PASSING_SPEED_WEIGHT,
    PASSING_TIME_WEIGHT,
    SOLVED,
    Plan,
    PlanRequest,
    SolveResult,
    SolveStatus,
    TimePlan,
)
from railmpc.formulations.convex.approach import WindowRollout, into_stop, lead_with
from railmpc.formulations.convex.clarabel_solve import Deadline, clarabel_solve
from railmpc.formulations.convex.layout import Columns
from railmpc.formulations.convex.power import (
    POWER_EXCESS_TOL,
    interval_power_rows,
    node_force_power_rows,
    power_excess,
)
from railmpc.formulations.convex.release import hold_rows, holds_up, relaxation_slack, releases
from railmpc.formulations.convex.rows import _Rows, reserve_brakes, reserve_cost, reserve_speeds
from railmpc.formulations.convex.settings import (
    HELD_RELAXATION_TOL,
    LAST_RESERVE_WEIGHT,
    RELAXATION_OPEN,
    STOP_SLACK_WEIGHT,
)
from railmpc.formulations.convex.template import FloatArray
from railmpc.formulations.convex.window import (
    CommittedOutput,
    committed_output,
    committed_window_rows,
    time_plan,
    window_of,
    without_solver_zeros,
)

_Hats = tuple[FloatArray, FloatArray, FloatArray, FloatArray]  # rho, v_bar, f_bar per interval; v per node
_Iterated = tuple[SolveStatus, Any, float, int, _Hats]  # status, solution, solver time, iterations, hats


@dataclass
class _SubProblem:
    """One re-solve's rows (as blocks to stack), cost and linearisation point."""

    cols: Columns
    ds: FloatArray  # interval lengths
    grades: FloatArray  # grade force per unit mass, per interval
    dt_per_rho: FloatArray  # interval durations per unit rho
    eq_A: list[sp.csr_matrix]
    eq_b: list[FloatArray]
    in_A: list[sp.csr_matrix]
    in_b: list[FloatArray]
    soc_A: list[sp.csr_matrix]
    soc_b: list[FloatArray]
    n_soc: int
    q: FloatArray
    P: sp.csc_matrix
    hats: _Hats  # the last plan's values, the linearisation point
    # a piecewise-constant plan's reserve: the intervals given a cone, and the speeds that
    # turn their kinetic energy into speed braked off (empty without the reserve's slacks)
    brakes: NDArray[np.bool_]
    v_ref: FloatArray
    hold: float | None = None  # node forces held at or below this (release.py; None: not held)


class ConvexFormulation(_Rows):
    """Eq. (5.2.1) on a fixed node grid, re-solved from any predicted state.

    Args:
        model: the controller's model of the train.
        track: the track.
        nodes_m: position nodes, strictly increasing, from the origin to the stop.
        envelope: the convex inner description of the traction envelope.
        settings: weights, window and solver options.
    """

    def solve(self, request: PlanRequest) -> SolveResult:
        """Plan from the request's predicted state to the stop, a rate-limited plan from the
        signed force the actuators apply then (the traction output capped at the envelope
        at that speed: the train exerts no more, whatever its channel is at)."""
        r = request
        wall0 = time.perf_counter()
        until = math.inf if r.deadline_s is None else wall0 + r.deadline_s
        deadline = Deadline(until, self.settings.time_limit_s)
        window = None if self.settings.window is None else window_of(self.settings.window, r, self.model)
        roll = None if window is None else into_stop(r, window, self.model, self.track, float(self.nodes[-2]))
        if roll is not None:  # the plan starts where the committed braking ends (approach.py)
            return self._solve_after(roll, deadline, wall0)
        trk = min(r.traction_applied_n, float(self.model.traction.max_force(np.array([r.v_mps]))[0]))
        knots = None if window is None else committed_output(r, window, self.settings.rate_limit_n_per_s is not None)
        return self._solve(r.t_s, r.s_m, r.v_mps, trk - r.braking_applied_n, deadline, knots)

    def _solve_after(self, roll: WindowRollout, deadline: Deadline, wall0: float) -> SolveResult:
        """The plan from the rollout's end, led by the rollout; nothing to plan where the
        committed braking brings the train to rest (the creep takes it on from there)."""
        if not roll.moving:
            return SolveResult(SolveStatus.NOTHING_TO_PLAN, None, time.perf_counter() - wall0, 0.0, 0, np.nan)
        res = self._solve(*roll.end, roll.end_force_n, deadline)
        plan = lead_with(roll, res.plan) if isinstance(res.plan, TimePlan) else None
        return replace(res, plan=plan, solve_time_s=time.perf_counter() - wall0)

    @property
    def _both_settings(self) -> tuple[clarabel.DefaultSettings, clarabel.DefaultSettings]:
        """Clarabel's fast settings and the robust ones for a retry."""
        return self._clarabel_settings, self._robust_settings

    def prepare_run(self, request: PlanRequest) -> None:
        """Nothing to build: the template is built with the formulation."""

    def warm_state(self) -> object:
        """The last plan's linearisation point: its inverse speeds, mean speeds and forces,
        node speeds and entry into the stop."""
        hats = (self._rho_hat, self._vbar_hat, self._fbar_hat, self._vnode_hat)
        return (*(a.copy() for a in hats), self._stop_hat)

    def restore_warm_state(self, state: object) -> None:
        hats = cast(tuple[FloatArray, FloatArray, FloatArray, FloatArray, tuple[float, float] | None], state)
        rho, vbar, fbar, vnode, self._stop_hat = hats
        self._rho_hat, self._vbar_hat, self._fbar_hat, self._vnode_hat = (np.array(a) for a in (rho, vbar, fbar, vnode))

    def _solve(
        self,
        t0: float,
        s0: float,
        v0: float,
        start_force_n: float,
        deadline: Deadline,
        knots: CommittedOutput | None = None,
    ) -> SolveResult:
        """Plan from the (predicted) state (t0 [s], s0 [m], v0 [m/s]) to the stop.

        ``start_force_n`` is the signed force the actuators apply at ``t0`` (traction > 0);
        it matters only with a rate limit (:meth:`_foh_rows`). Rate limits and secant rows
        (:meth:`_secant_rows`) are linearised at the previous plan; a first plan, or one
        whose inverse speeds moved more than 5 % from the linearisation point, is solved
        again from its own (at most ``rate_iterations`` solves; when a later one fails, the
        last linearised plan stands). No Clarabel solve starts
        past ``deadline``, and each is given the time left. ``knots``: with unequal delays,
        the slow channel's output over its committed window (:func:`committed_output`).
        """
        wall0 = time.perf_counter()
        k0 = self._first_template_node(s0, v0)
        if k0 is None:
            return SolveResult(SolveStatus.NOTHING_TO_PLAN, None, time.perf_counter() - wall0, 0.0, 0, 0.0, np.nan)
        sub = self._sub_problem(t0, s0, v0, k0)
        status, sol, solver_time, iterations, hats = self._iterate(sub, start_force_n, deadline, t0, knots)
        solved = status in SOLVED
        held_braking = False
        if solved and releases(sub.cols, np.asarray(sol.x), sub.hats[2][1:], self.settings.braking_reserve, self._bmax):
            held = self._iterate(replace(sub, hold=start_force_n / self._m), start_force_n, deadline, t0, knots)
            solver_time, iterations = solver_time + held[2], iterations + held[3]
            if held[0] in SOLVED and holds_up(sub.cols, np.asarray(sol.x), np.asarray(held[1].x), HELD_RELAXATION_TOL):
                status, sol, hats, held_braking = held[0], held[1], held[4], True
        wall = time.perf_counter() - wall0
        if status not in SOLVED:
            timeout = status is SolveStatus.TIMEOUT
            return SolveResult(status, None, wall, solver_time, iterations, np.nan, np.nan, budget_exceeded=timeout)
        x = np.asarray(sol.x)
        if self._keeps_hats:  # the next re-plan linearises at this plan
            rho_hat, vbar_hat, fbar_hat, vnode_hat = hats
            self._rho_hat[k0:], self._vbar_hat[k0:], self._fbar_hat[k0:] = rho_hat[1:], vbar_hat[1:], fbar_hat[1:]
            if k0 > 0:  # the first interval lies in template interval k0 - 1 (before node 0: in none)
                self._rho_hat[k0 - 1], self._vbar_hat[k0 - 1] = rho_hat[0], vbar_hat[0]
                self._fbar_hat[k0 - 1] = fbar_hat[0]
            self._vnode_hat[k0:] = vnode_hat[1:]
        cols = sub.cols
        node_force = None if not cols.ng else x[cols.node_forces] * self._m
        plan, gap = self._extract(x[: cols.ncols], t0, s0, k0, sub.ds, sub.dt_per_rho, node_force, sub.grades)
        self._stop_hat = (float(plan.v_mps[-2]), float(plan.force_n[-1]) / self._m)
        out = plan if self.settings.window is None else time_plan(plan)
        objective = float(sol.obj_val) / self._qscale
        return SolveResult(status, out, wall, solver_time, iterations, objective, gap, braking_held=held_braking)

    def _first_template_node(self, s0: float, v0: float) -> int | None:
        """The first template node ahead of ``s0`` (the sub-problem's second node); None
        if nothing is left to plan: at the stop, or at rest in the interval into it (an
        interval with both ends at rest has no plan; the creep takes the train on)."""
        nodes = self.nodes
        min_gap = 0.02 * self.ds_ref
        k0 = int(np.searchsorted(nodes, s0 + min_gap, side="right"))
        if k0 >= nodes.size and v0 > 1e-6 and nodes[-1] - s0 > 0.01:
            k0 = nodes.size - 1  # still rolling into the stop: plan the last short interval
        if k0 >= nodes.size or (k0 == nodes.size - 1 and v0 <= 1e-6):
            return None
        return k0

    def _sub_problem(self, t0: float, s0: float, v0: float, k0: int) -> _SubProblem:
        """The rows, cost and linearisation point of the re-solve from (t0, s0, v0): a fresh
        first interval from ``s0`` to node ``k0``, then the template's intervals ahead."""
        nodes, npr = self.nodes, self.n_per
        ds0 = np.array([nodes[k0] - s0])
        g0 = self.track.mean_grade_force(np.array([s0]), np.array([nodes[k0]]), 1.0) * self.model.gravity_share
        # fresh first interval at the first group's columns (before them: the window's slacks)
        fZ, fN, fS = self._blocks(
            np.array([Columns.FIRST]),
            ds0,
            g0,
            np.zeros(1),
            first=True,
            rest_start=np.array([v0 <= 0.0]),
            rest_end=np.array([k0 == nodes.size - 1]),
        )
        ds_all = np.concatenate((ds0, self._ds[k0:]))
        n_int = ds_all.size
        rate = self.settings.rate_limit_n_per_s
        ng = n_int + 1 if rate is not None else 0
        ahead = [(pp, j - k0 + 1) for pp, j in zip(self.settings.passing, self._passing_nodes, strict=True) if j >= k0]
        cols = Columns(
            n_per=npr,
            n_int=n_int,
            ng=ng,
            nr=(ng or 3 * n_int) if self.settings.braking_reserve > 0 else 0,
            nstop=1 if rate is not None and self._stop_cone else 0,
            npass=len(ahead),
        )
        nx = cols.nx
        shift = npr * k0 - (Columns.FIRST + npr)  # template column -> sub-problem column
        tail = [self._tail(blk, k0, shift, nx) for blk in (self._Z, self._N, self._S)]
        # duration of each interval per unit rho (ds, the last one corrected: see
        # _stop_time_factor)
        kappa = self._stop_time_factor()
        dt_per_rho = ds_all.copy()
        dt_per_rho[-1] *= kappa
        pad = lambda blk: sp.csr_matrix((blk.A.data, blk.A.indices, blk.A.indptr), shape=(blk.A.shape[0], nx))  # noqa: E731
        init = sp.csr_matrix(([1.0], ([0], [cols.v(0)])), shape=(1, nx))  # v_q = v0
        win_A, win_b = self._window_rows(t0, dt_per_rho, cols)
        if ahead:
            pass_A, pass_b = self._passing_rows(t0, dt_per_rho, cols, ahead)
            win_A, win_b = sp.vstack([win_A, pass_A], format="csr"), np.concatenate((win_b, pass_b))
        P = self._sub_P(k0, nx)
        if ng:  # the node forces: the same smoothing (against their own odd-even mode)
            P = P + self._node_smoothing(cols.ncols, ng, nx)
        hats = self._sub_hats(v0, k0)
        cones = bool(cols.nr and not ng)  # a piecewise-constant plan's reserve
        brakes = reserve_brakes(hats[2], hats[3]) if cones else np.zeros(0, dtype=bool)
        v_ref = reserve_speeds(hats[1]) if cones else np.zeros(0)
        sub = _SubProblem(
            cols=cols,
            ds=ds_all,
            grades=np.concatenate((g0, self._grade[k0:])),
            dt_per_rho=dt_per_rho,
            eq_A=[init, pad(fZ), tail[0][0]],
            eq_b=[np.array([v0]), fZ.b, tail[0][1]],
            in_A=[win_A, pad(fN), tail[1][0]],
            in_b=[win_b, fN.b, tail[1][1]],
            soc_A=[pad(fS), tail[2][0]],
            soc_b=[fS.b, tail[2][1]],
            n_soc=(fS.A.shape[0] + tail[2][0].shape[0]) // 3,
            q=self._sub_cost(ds0, k0, ds_all, kappa, cols, brakes),
            P=P,
            hats=hats,
            brakes=brakes,
            v_ref=v_ref,
        )
        if cones:
            res_A, res_b = self._reserve_rows(ds_all, v_ref, cols)
            sub.in_A.append(res_A)
            sub.in_b.append(res_b)
        if cols.nstop:
            stop_A, stop_b = self._stop_energy_cone(float(ds_all[-1]), float(sub.grades[-1]), cols)
            sub.soc_A.append(stop_A)
            sub.soc_b.append(stop_b)
            sub.n_soc += 1
            sub.in_A.append(sp.csr_matrix(([-1.0], ([0], [cols.stop_slack])), shape=(1, nx)))  # sigma >= 0
            sub.in_b.append(np.zeros(1))
        return sub

    def _sub_cost(
        self, ds0: FloatArray, k0: int, ds_all: FloatArray, kappa: float, cols: Columns, brakes: NDArray[np.bool_]
    ) -> FloatArray:
        """The linear cost of the sub-problem's columns (``brakes``: the intervals given a
        piecewise-constant plan's reserve cones)."""
        npr = self.n_per
        late = self._late_w * self._qscale
        stop_w = STOP_SLACK_WEIGHT * self._late_w * self._qscale / (2.0 * max(float(ds_all[-1]), 0.1 * self.ds_ref))
        q = np.concatenate(
            (
                [late, late],
                self._cost(ds0)[:npr],
                self._q_template[npr * k0 :],
                np.zeros(cols.ng),
                np.full(cols.nr, late) if cols.ng else reserve_cost(brakes, late, cols.nr),
                # sigma / (2 ds) is the braking it stands for (per unit mass); ds is floored
                # (a few centimetres from the stop the weight would wreck the scaling:
                # Clarabel then reports the problem infeasible)
                np.full(cols.nstop, stop_w),
                np.tile([PASSING_TIME_WEIGHT * late] * 2 + [PASSING_SPEED_WEIGHT * late] * 2, cols.npass),
            )
        )
        q[cols.rho(cols.n_int - 1)] *= kappa
        if cols.nr:  # braking beyond the reserve costs more into the stop: correct early
            last = [cols.ng - 2, cols.ng - 1] if cols.ng else [cols.n_int - 1, 2 * cols.n_int - 1]
            q[cols.reserves.start + np.array(last)] *= LAST_RESERVE_WEIGHT
        return q

    def _iterate(
        self,
        sub: _SubProblem,
        start_force_n: float,
        deadline: Deadline,
        t0: float,
        knots: CommittedOutput | None,
    ) -> _Iterated:
        """Solve, re-linearised at its own plan until consistent (sequential rows only; when a
        later solve fails, the last linearised plan stands): (status, Clarabel's solution,
        time in the solver, iterations, the plan's hats).
        ``knots``: the slow channel's committed output (unequal delays), tied to the plan
        from the first linearised solve on."""
        s, cols = self.settings, sub.cols
        rho_hat, vbar_hat, fbar_hat, vnode_hat = sub.hats
        solver_time, iterations = 0.0, 0
        retried = False
        last: tuple[SolveStatus, Any, _Hats] | None = None  # the last linearised solve's plan, its hats
        for _ in range(max(1, s.rate_iterations) if self._sequential else 1):
            lin = self._sequential and bool(np.all(np.isfinite(rho_hat)))
            hats = (rho_hat, vbar_hat, fbar_hat, vnode_hat)
            e_A, e_b, i_A, i_b = self._linear_rows(sub, hats, lin, start_force_n, t0, knots)
            s_A, s_b, n_s = self._cones(sub, hats, lin)
            # the reserve's slacks keep a piecewise-constant re-solve feasible but for a hard
            # speed limit, and without equilibration Clarabel can call such problems primal
            # or dual infeasible: a verdict of infeasibility is retried too
            doubt = bool(cols.nr and not cols.ng)
            stacked, blocks = (e_A + i_A + s_A, e_b + i_b + s_b), (e_A, i_A, n_s)
            solved = clarabel_solve(sub.P, sub.q, stacked, blocks, self._both_settings, deadline, doubt)
            status, sol, spent, iters = solved
            solver_time += spent
            iterations += iters
            if status not in (*SOLVED, SolveStatus.TIMEOUT) and lin and not retried:
                # the last plan may be a poor linearisation point (the train left it):
                # solve once from scratch (no linearised rows), then re-linearise
                retried = True
                rho_hat = np.full_like(rho_hat, np.nan)
                continue
            if status not in SOLVED:
                break
            x = np.asarray(sol.x)
            rho, v = x[cols.rhos], x[cols.speeds]
            vbar = 0.5 * (v[:-1] + v[1:])
            fbar_hat = x[cols.gammas] / rho
            vnode_hat = v
            if not self._sequential:
                rho_hat, vbar_hat = rho, vbar
                break
            # consistent: inverse speeds within 5 % of the linearisation point, and speeds
            # inside the windows of the secants they were given
            done = lin and float(np.max(np.abs(rho / rho_hat - 1.0))) <= 0.05
            if done and (self._secants or self._power_limits):
                v_moved = float(np.max(np.abs(vbar / np.maximum(vbar_hat, 1e-6) - 1.0)))
                done = v_moved <= s.secant_halfwidth
            if done and self._power_limits and not cols.ng:  # no row where the plan switched
                done = power_excess(self._power_limits, fbar_hat, v) <= POWER_EXCESS_TOL
            rho_hat, vbar_hat = rho, vbar
            if lin:  # (a solve from scratch lacks the linearised rows: not a plan to stand)
                last = (status, sol, (rho_hat, vbar_hat, fbar_hat, vnode_hat))
            if done:
                break
        if status not in (*SOLVED, SolveStatus.TIMEOUT) and last is not None:
            # a later linearisation failed (and its solve from scratch): the last linearised
            # plan is one that ran out of solves before it was consistent, taken all the same
            status, sol, (rho_hat, vbar_hat, fbar_hat, vnode_hat) = last
        return status, sol, solver_time, iterations, (rho_hat, vbar_hat, fbar_hat, vnode_hat)

    def _linear_rows(
        self,
        sub: _SubProblem,
        hats: _Hats,
        lin: bool,
        start_force_n: float,
        t0: float,
        knots: CommittedOutput | None,
    ) -> tuple[list[sp.csr_matrix], list[FloatArray], list[sp.csr_matrix], list[FloatArray]]:
        """The sub-problem's equalities and inequalities with the rows linearised at
        ``hats`` (``lin``: there is a last plan to linearise at)."""
        s, cols, nx = self.settings, sub.cols, sub.cols.nx
        rho_hat, vbar_hat, fbar_hat, vnode_hat = hats
        e_A, e_b, i_A, i_b = list(sub.eq_A), list(sub.eq_b), list(sub.in_A), list(sub.in_b)
        if s.rate_limit_n_per_s is not None:
            hat = (rho_hat, fbar_hat, vnode_hat) if lin else None
            A_eq, b_eq, A_in, b_in = self._foh_rows(sub.ds, hat, s.rate_limit_n_per_s, start_force_n, cols.ncols, nx)
            e_A.append(A_eq)
            e_b.append(b_eq)
            i_A.append(A_in)
            i_b.append(b_in)
        if sub.hold is not None:
            h_A, h_b = hold_rows(cols, sub.hold)
            i_A.append(h_A)
            i_b.append(h_b)
        if lin and knots is not None:
            w_A, w_b = committed_window_rows(
                knots, t0, sub.dt_per_rho, rho_hat, cols, self._m, self._bmax, s.rate_limit_n_per_s
            )
            i_A.append(w_A)
            i_b.append(w_b)
        if lin and self._secants:
            sec_A, sec_b = self._secant_rows(vbar_hat, nx)
            i_A.append(sec_A)
            i_b.append(sec_b)
        if lin and self._power_limits:
            if cols.ng:
                pw_A, pw_b = node_force_power_rows(self._power_limits, vnode_hat, cols)
            else:
                pw_A, pw_b = interval_power_rows(self._power_limits, vnode_hat, fbar_hat, cols)
            i_A.append(pw_A)
            i_b.append(pw_b)
        return e_A, e_b, i_A, i_b

    def _cones(self, sub: _SubProblem, hats: _Hats, lin: bool) -> tuple[list[sp.csr_matrix], list[FloatArray], int]:
        """The sub-problem's second-order cones, with those linearised at ``hats``."""
        cols = sub.cols
        _, _, fbar_hat, vnode_hat = hats
        s_A, s_b, n_s = list(sub.soc_A), list(sub.soc_b), sub.n_soc
        extra = []
        if lin and cols.nstop:
            extra.append(self._braking_energy_cones(sub.ds, sub.grades, fbar_hat, vnode_hat, cols))
        if sub.brakes.any():
            extra.append(self._reserve_cones(sub.ds, sub.grades, sub.brakes, vnode_hat, sub.v_ref, cols))
        for cone in extra:
            if cone is not None:
                s_A.append(cone[0])
                s_b.append(cone[1])
                n_s += cone[0].shape[0] // 3
        return s_A, s_b, n_s

    def _extract(
        self,
        x: FloatArray,
        t0: float,
        s0: float,
        k0: int,
        ds: FloatArray,
        dt_per_rho: FloatArray,
        node_force_n: FloatArray | None,
        grades: FloatArray,
    ) -> tuple[Plan, float]:
        """The plan of the solution ``x``, and its relaxation gap max |rho v_bar - 1|. Its
        forces at the solver's zero are exactly zero (:func:`without_solver_zeros`), so that
        a reader, the interlock and the plant see a channel that is off as off.

        An interval's force is m gamma / rho while the relaxation is tight. Where it is open
        (rho v_bar > 1), the momentum form lets gamma exceed what the force can do over the
        interval's true duration ds / v_bar, and m gamma / rho understates the braking the
        planned speeds need. There the force is the one that changes the speed as planned
        over the distance: multiplying the dynamics by v_bar,
        F / m = (v_k+1^2 - v_k^2) / (2 ds) + resistance = gamma v_bar - (A/m - grade)(rho v_bar
        - 1), down to -B_max. Braking intervals only: a minimum-energy plan opens the
        relaxation where it pulls too, and its pull is not what this corrects.
        """
        cols = Columns(self.n_per, ds.size)
        v, rho, gam = x[cols.speeds], x[cols.rhos], x[cols.gammas]
        s_nodes = np.concatenate(([s0], self.nodes[k0:]))
        vbar = 0.5 * (v[:-1] + v[1:])
        slack = relaxation_slack(cols, x)
        gap = float(np.max(np.abs(slack)))
        t_nodes = t0 + np.concatenate(([0.0], np.cumsum(dt_per_rho * rho)))
        force = self._m * gam / rho
        open_ = (slack > RELAXATION_OPEN) & (vbar > 1e-6) & (gam < 0.0)
        if np.any(open_):
            honest = np.maximum(self._m * (gam * vbar - (self._ca - grades) * slack), -self._bmax * self._m)
            force = np.where(open_, np.minimum(honest, force), force)
        if node_force_n is not None:
            node_force_n = without_solver_zeros(node_force_n)
        plan = Plan(s_nodes, t_nodes, np.maximum(v, 0.0), without_solver_zeros(force), float(x[0]), node_force_n)
        return plan, gap
