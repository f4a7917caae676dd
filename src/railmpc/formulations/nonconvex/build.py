"""The NLP of thesis Eq. (7.2.1) for one size: variables, parameters, constraints and
objective, built once with CasADi and handed to IPOPT. Its layouts of variables and of
parameters are named (:class:`Solver`); nothing outside this module indexes them."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from railmpc.delays import ChannelName
from railmpc.formulations.base import PASSING_SPEED_WEIGHT, PASSING_TIME_WEIGHT, SolveStatus
from railmpc.formulations.nonconvex.model import NlpModel
from railmpc.formulations.nonconvex.settings import FloatArray

NO_WALL_LIMIT_S = 1e20  # IPOPT's own default for max_wall_time: no limit
# IPOPT started at the last solution's primal and dual point: a small barrier parameter
# and small pushes off the bounds keep it near that point
DUAL_WARM_START_OPTIONS: dict[str, Any] = {
    "ipopt.warm_start_init_point": "yes",
    "ipopt.mu_init": 1e-4,
    "ipopt.warm_start_bound_push": 1e-6,
    "ipopt.warm_start_mult_bound_push": 1e-6,
    "ipopt.warm_start_slack_bound_push": 1e-6,
}


class WallStop(ca.Callback):
    """IPOPT's iteration callback that stops the solve once the wall clock passes ``at``
    (a ``time.perf_counter`` reading; infinite: never); the deadline is set per solve,
    unlike IPOPT's ``max_wall_time``. It is called between iterations, so an iteration in
    progress runs to its end: a solve stops one iteration after its deadline at most, and
    under heavy load one iteration has taken seconds (docs/benchmarks.md)."""

    def __init__(self, nx: int, ng: int, n_p: int) -> None:
        ca.Callback.__init__(self)
        self._sizes = {"x": nx, "lam_x": nx, "g": ng, "lam_g": ng, "lam_p": n_p, "f": 1}
        self.at = math.inf
        self.construct("wall_stop", {})

    def get_n_in(self) -> int:
        return int(ca.nlpsol_n_out())

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return str(ca.nlpsol_out(i))

    def get_name_out(self, i: int) -> str:
        return "stop"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._sizes[ca.nlpsol_out(i)], 1)

    def eval(self, arg: Sequence[ca.DM]) -> list[float]:
        return [1.0 if time.perf_counter() > self.at else 0.0]


def ipopt_status(return_status: str) -> tuple[SolveStatus, bool]:
    """The re-solve status of IPOPT's ``return_status``, and whether a time limit (the
    deadline's callback or IPOPT's own) stopped it."""
    if return_status == "Solve_Succeeded":
        return SolveStatus.OPTIMAL, False
    if return_status == "Solved_To_Acceptable_Level":
        return SolveStatus.INACCURATE, False
    if "Infeasible" in return_status:
        return SolveStatus.INFEASIBLE, False
    if return_status == "User_Requested_Stop":  # stopped at its deadline (WallStop)
        return SolveStatus.TIMEOUT, True
    return SolveStatus.FAILED, return_status in ("Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded")


def named_layout(sizes: dict[str, int]) -> tuple[dict[str, slice], int]:
    """Consecutive named slices of the given sizes, and their total size."""
    layout: dict[str, slice] = {}
    off = 0
    for name, n in sizes.items():
        layout[name] = slice(off, off + n)
        off += n
    return layout, off


@dataclass
class Solver:
    """One built NLP: its IPOPT instance, the named layouts of its variables and its
    parameters, and the bounds of its constraints (equalities first, then ``<= 0``)."""

    n_tau: int
    n_pass: int
    solver: ca.Function
    layout: dict[str, slice]  # variables
    params: dict[str, slice]  # parameters
    nx: int
    ng: int
    lbg: FloatArray
    ubg: FloatArray
    # stops a solve at its deadline (``wall_stop.at``, set per solve)
    wall_stop: WallStop = field(repr=False)
    # the multipliers of its last solution (lam_x, lam_g): a dual warm start for the next
    duals: tuple[Any, Any] | None = None

    def pack(self, **values: Any) -> FloatArray:
        """The parameter vector of ``values`` by name (each a number or an array of its size;
        parameters of size 0 may be left out)."""
        p = np.zeros(max(s.stop for s in self.params.values()))
        for name, where in self.params.items():
            if where.stop > where.start or name in values:
                p[where] = values[name]
        return p


def build_nlp(
    nm: NlpModel, n_cc: int, period_s: float, free_channel: ChannelName, m: float, n_tau: int, n_pass: int = 0
) -> Solver:
    """The NLP with ``n_tau`` tau intervals after a time region of ``n_cc`` periods of
    ``period_s``; ``free_channel`` is free in the time region; ``m`` the inertial mass (the
    objective's energy and control terms are per kilogram inside); ``n_pass`` passing
    points ahead."""
    b = _Nlp(nm, n_cc, period_s, free_channel, m, n_tau, n_pass)
    b.time_region()
    b.tau_region()
    b.passing_points()
    b.speed_limits()
    b.comfort_limits()
    b.energy()
    b.rate_limits()
    b.control_change()
    b.window_and_stop()
    return b.solver()


def parameter_sizes(n_cc: int, n_tau: int, n_pass: int) -> dict[str, int]:
    """The named parameters of an NLP with ``n_cc`` time-region steps, ``n_tau`` tau
    intervals and ``n_pass`` passing points, and their sizes."""
    n_nodes = n_cc + n_tau + 1
    return {
        "t_pred": 1,  # when the plan starts (the predicted state's time)
        "fixed": n_cc,  # the slower channel's commands over the time region
        "last_free": 1,  # the free channel's last command
        "dtau": n_tau,  # the tau intervals' shares of h (0: collapsed)
        "t_min": 1,
        "t_max": 1,
        "start_trk": 1,  # the actuator outputs at t_pred
        "start_brk": 1,
        "ratio": 1,  # planning mass / model mass
        # per node: how far its speed limit is relaxed (the collapsed tau intervals' nodes
        # copy the committed first tau node: with a train predicted over a limit, hard
        # limits there would make the problem infeasible)
        "relief": n_nodes,
        # per node: 1 for a collapsed tau interval's node beyond node n_cc + 1 (a copy of the
        # time region's last node), which shares node n_cc + 1's speed slack
        "copies": n_nodes,
        # passing points: each tau interval's share of its phase (phase-major), each
        # point's node (one-hot over the nodes), position, time window and speed bounds
        "phase": (n_pass + 1) * n_tau if n_pass else 0,
        "pp_node": n_pass * n_nodes,
        "pp_pos": n_pass,
        "pp_tmin": n_pass,
        "pp_tmax": n_pass,
        "pp_vmin": n_pass,
        "pp_vmax": n_pass,
    }


class _Nlp:
    """The pieces of one NLP as they are added: constraints ``eq`` (= 0) and ``ineq`` (<= 0)."""

    def __init__(
        self, nm: NlpModel, n_cc: int, period_s: float, free_channel: ChannelName, m: float, n_tau: int, n_pass: int
    ):
        self.nm, self.n_cc, self.T, self.m, self.n_tau, self.n_pass = nm, n_cc, period_s, m, n_tau, n_pass
        self.free_traction = free_channel is ChannelName.TRACTION
        self.n_nodes = n_nodes = n_cc + n_tau + 1
        st = self.st = nm.settings
        self.use_e, self.use_d = st.w_e != 0.0, st.w_dctrl != 0.0
        sizes = {
            "h": 1,
            "s": n_nodes,
            "v": n_nodes,
            "u": n_cc,
            "F": n_tau + 1,
            "e": (n_tau + 1) if self.use_e else 0,
            "d": (n_tau + n_cc) if self.use_d else 0,
            "late": 1,
            "early": 1,
            "over": 1,  # overshoot of the stop, when stopping on it is impossible
            "under": 1,  # and stopping short, when the committed braking is too much
            "vover": (n_cc + 2) if nm.limits_bind else 0,
            "res": (n_tau + 1) if st.braking_reserve > 0 else 0,
            "rres": n_tau if st.braking_rate_reserve > 0 and nm.mu is not None else 0,
            # with passing points the tau region is one phase per passing point and one to
            # the stop: lam_p is phase p's share of h, and each point's lateness, earliness,
            # speed over its maximum and under its minimum are slacks
            "lam": (n_pass + 1) if n_pass else 0,
            "pp_slack": 4 * n_pass,
            # how far the plan's acceleration exceeds the comfort limits [m/s^2]: zero unless
            # the committed commands leave no comfortable plan
            "comfort": 1 if nm.tr.max_acceleration_mps2 is not None or nm.tr.max_deceleration_mps2 is not None else 0,
        }
        self.layout, self.nx = named_layout(sizes)
        x = self.x = ca.SX.sym("x", self.nx)
        L = self.layout
        self.h = x[L["h"]][0]
        self.s, self.v, self.u, self.F = x[L["s"]], x[L["v"]], x[L["u"]], x[L["F"]]
        self.params, n_p = named_layout(parameter_sizes(n_cc, n_tau, n_pass))
        self.p = p = ca.SX.sym("p", n_p)
        self.par = {name: p[where] for name, where in self.params.items()}
        # how far the committed nodes (the time region and the first tau node) exceed their
        # limits (less the margin): zero unless the train starts above them (noise, a model
        # error, a stale plan); as hard limits they made every such re-solve infeasible, and
        # the stale plan ran the train 0.14 m/s over a limit. The collapsed tau intervals'
        # nodes are committed too (copies of the time region's last node); those beyond node
        # n_cc + 1 (``copies``) share its slack: the first interval of non-zero length starts
        # at the last of them, and a lower limit that interval meets holds from its start
        # (speed_limits). The nodes beyond stay hard: with slacks there too, the plans bought
        # their way through a restriction at 0.6 m/s over
        self.slack = x[L["vover"]] if nm.limits_bind else ca.SX.zeros(n_cc + 2)
        copies = self.par["copies"][n_cc + 2 :] * self.slack[n_cc + 1]
        self.vover = ca.vertcat(self.slack, copies)
        # the tau intervals' shares of h: parameters, or with passing points the phase shares
        # (variables) spread over each phase's intervals
        self.dtau: Any = self.par["dtau"]
        if n_pass:
            lam, share = x[L["lam"]], ca.reshape(self.par["phase"], n_tau, n_pass + 1)
            self.dtau = ca.mtimes(share, lam)
        self.foh = nm.mu is not None  # rate-limited actuators ramp between commands
        self.sign = 1.0 if self.free_traction else -1.0
        self.eq: list[ca.SX] = []
        self.ineq: list[ca.SX] = []
        self.energy_expr: Any = 0
        self.net_time: list[ca.SX] = []
        self.dctrl: Any = 0
        self.arrival: Any = 0

    def time_region(self) -> None:
        """ZOH (instant actuators) or FOH (rate-limited actuators reach each command at the
        end of its period, ramping from the previous one) over the time region."""
        nm, s, v, u, T = self.nm, self.s, self.v, self.u, self.T
        fixed, ratio = self.par["fixed"], self.par["ratio"][0]
        start_trk, start_brk = self.par["start_trk"][0], self.par["start_brk"][0]
        prev_net, prev_trk = start_trk - start_brk, start_trk
        for j in range(self.n_cc):
            fj = self.sign * u[j] + (-fixed[j] if self.free_traction else fixed[j])
            trk = u[j] if self.free_traction else fixed[j]
            self.net_time.append(fj)
            f0, trk0 = (prev_net, prev_trk) if self.foh else (fj, trk)
            self.eq.append(s[j + 1] - s[j] - 0.5 * (v[j] + v[j + 1]) * T)
            self.eq.append(
                v[j + 1]
                - v[j]
                - 0.5 * (nm.accel(v[j], s[j], f0, ratio, True) + nm.accel(v[j + 1], s[j + 1], fj, ratio, True)) * T
            )
            for vv in (v[j + 1],) if self.foh else (v[j], v[j + 1]):
                self.ineq += nm.traction_cons(u[j], vv) if self.free_traction else nm.braking_cons(u[j], vv)
            self.energy_expr = self.energy_expr + 0.5 * (trk0 * v[j] + trk * v[j + 1]) * T
            prev_net, prev_trk = fj, trk

    def tau_region(self) -> None:
        """First-order hold on the signed force over the tau intervals."""
        nm, s, v, F, h, n_cc = self.nm, self.s, self.v, self.F, self.h, self.n_cc
        dtau, ratio = self.dtau, self.par["ratio"][0]
        mean = nm.interval_grade
        for k in range(self.n_tau):
            j = n_cc + k
            dt = h * dtau[k]
            g = nm.mean_grade(s[j], s[j + 1]) if mean else None
            self.eq.append(s[j + 1] - s[j] - 0.5 * (v[j] + v[j + 1]) * dt)
            self.eq.append(
                v[j + 1]
                - v[j]
                - 0.5
                * (
                    nm.accel(v[j], s[j], F[k], ratio, grade_n=g)
                    + nm.accel(v[j + 1], s[j + 1], F[k + 1], ratio, grade_n=g)
                )
                * dt
            )
        for k in range(self.n_tau + 1):
            self.ineq += nm.traction_cons(F[k], v[n_cc + k])
            self.ineq += nm.braking_cons(-F[k], v[n_cc + k])

    def passing_points(self) -> None:
        """Each passing point at the end of its phase: the node the parameters name is at its
        position; its time (soft window) and speed (soft bounds) there."""
        if not self.n_pass:
            return
        x, L, P, n = self.x, self.layout, self.par, self.n_nodes
        lam, slack = x[L["lam"]], x[L["pp_slack"]]
        self.eq.append(ca.sum1(lam) - 1.0)
        t_q = P["t_pred"][0] + self.n_cc * self.T
        for i in range(self.n_pass):
            sel = P["pp_node"][i * n : (i + 1) * n]
            late, early, over, under = (slack[4 * i + j] for j in range(4))
            t_i = t_q + self.h * ca.sum1(lam[: i + 1])
            self.eq.append(ca.dot(sel, self.s) - P["pp_pos"][i])
            v_i = ca.dot(sel, self.v)
            self.ineq += [
                t_i - late - P["pp_tmax"][i],
                P["pp_tmin"][i] - t_i - early,
                v_i - over - P["pp_vmax"][i],
                P["pp_vmin"][i] - v_i - under,
            ]

    def speed_limits(self) -> None:
        nm, s, v, vover, relief = self.nm, self.s, self.v, self.vover, self.par["relief"]
        lim = [nm.limit(s[j]) - self.st.speed_margin_mps for j in range(self.n_nodes)]
        for j in range(1, self.n_nodes):
            self.ineq.append(v[j] - lim[j] - vover[j] - relief[j])
            if nm.limit_changes:
                # the train crosses a change of limit somewhere inside an interval: both of
                # its node speeds keep both nodes' limits (a lower limit ahead holds from the
                # interval's start, a higher one only from its end). The first tau interval
                # was left out while the limits were hard (its start is committed); the plan
                # then raised the speed 0.8 m/s across it before a limit ended
                # (the interval's start node with its own slack: a committed node over a
                # lower limit ahead is a fact the plan cannot change)
                self.ineq += [
                    v[j - 1] - lim[j] - vover[j - 1] - relief[j - 1],
                    v[j] - lim[j - 1] - vover[j] - relief[j],
                ]

    def comfort_limits(self) -> None:
        """The comfort limits on the train's acceleration, resistance and grade included, at
        every node where a force acts (the force is linear in time between tau nodes, so a
        bound on the mean of an interval would let the nodes swing from full traction to
        full braking): ``-(d_max + c) <= a <= a_max + c``, ``c >= 0`` a slack priced as a
        metre past the stop (committed commands may leave no comfortable plan)."""
        nm, tr, v, s, L = self.nm, self.nm.tr, self.v, self.s, self.layout
        if not self.x[L["comfort"]].numel():
            return
        c, ratio = self.x[L["comfort"]][0], self.par["ratio"][0]

        def accel(j: int, f: ca.SX) -> ca.SX:
            return nm.accel(v[j], s[j], f, ratio, moving=True)

        acc = [accel(j + i, f) for j, f in enumerate(self.net_time) for i in (0, 1)]
        acc += [accel(self.n_cc + k, self.F[k]) for k in range(self.n_tau + 1)]
        for a in acc:
            if tr.max_acceleration_mps2 is not None:
                self.ineq.append(a - tr.max_acceleration_mps2 - c)
            if tr.max_deceleration_mps2 is not None:
                self.ineq.append(-a - tr.max_deceleration_mps2 - c)

    def energy(self) -> None:
        if not self.use_e:
            return
        e, F, v, n_cc, dtau = self.x[self.layout["e"]], self.F, self.v, self.n_cc, self.dtau
        for k in range(self.n_tau + 1):
            self.ineq += self.nm.energy_cons(F[k], v[n_cc + k], e[k])
        for k in range(self.n_tau):
            self.energy_expr = self.energy_expr + 0.5 * (e[k] + e[k + 1]) * self.h * dtau[k]

    def rate_limits(self) -> None:
        """The rate limits on the issued command sequences."""
        mu = self.nm.mu
        if mu is None:
            return
        u, F, T, h, dtau = self.u, self.F, self.T, self.h, self.dtau
        last_free = self.par["last_free"][0]
        if self.n_cc > 0:
            self.ineq += [u[0] - last_free - mu * T, last_free - u[0] - mu * T]
            for j in range(self.n_cc - 1):
                self.ineq += [u[j + 1] - u[j] - mu * T, u[j] - u[j + 1] - mu * T]
        # the tau region starts from the actuators' output at its first node
        start = self.par["start_trk"][0] - self.par["start_brk"][0]
        self.eq.append(F[0] - (self.net_time[-1] if self.n_cc > 0 else start))
        for k in range(self.n_tau):
            self.ineq += [F[k + 1] - F[k] - mu * h * dtau[k], F[k] - F[k + 1] - mu * h * dtau[k]]

    def control_change(self) -> None:
        """The change in control |dF/dt| (thesis Eq. 7.2.1.30)."""
        if not self.use_d:
            return
        d, u, F, T, h, dtau, n_cc = (
            self.x[self.layout["d"]],
            self.u,
            self.F,
            self.T,
            self.h,
            self.dtau,
            self.n_cc,
        )
        sign = self.sign
        for j in range(n_cc):
            nxt = u[j + 1] if j + 1 < n_cc else sign * (F[0] - (self.net_time[j] - sign * u[j]))
            self.ineq += [(nxt - u[j]) - d[j] * T, (u[j] - nxt) - d[j] * T]
        for k in range(self.n_tau):
            self.ineq += [(F[k + 1] - F[k]) - d[n_cc + k] * h * dtau[k], (F[k] - F[k + 1]) - d[n_cc + k] * h * dtau[k]]
        self.dctrl = ca.sum1(d)

    def window_and_stop(self) -> None:
        """The arrival window (soft), the stop (soft beyond what is possible) and the braking
        reserves (slacks)."""
        x, L, F, st, mu = self.x, self.layout, self.F, self.st, self.nm.mu
        late, early = x[L["late"]][0], x[L["early"]][0]
        self.arrival = self.par["t_pred"][0] + self.n_cc * self.T + self.h
        self.ineq += [self.arrival - late - self.par["t_max"][0], self.par["t_min"][0] - self.arrival - early]
        self.eq.append(self.s[self.n_nodes - 1] - self.nm.destination_m - x[L["over"]][0] + x[L["under"]][0])
        res = x[L["res"]]
        if st.braking_reserve > 0:  # braking beyond (1 - reserve) B_max goes into the slack
            b_soft = (1.0 - st.braking_reserve) * self.nm.tr.max_braking_force_n
            self.ineq += [-F[k] - b_soft - res[k] for k in range(self.n_tau + 1)]
        rres = x[L["rres"]]
        if rres.numel() > 0:  # braking rising faster than (1 - reserve) mu goes into the slack
            assert mu is not None
            eps = 1e-3 * self.nm.tr.max_braking_force_n
            brk = [0.5 * (ca.sqrt(F[k] * F[k] + eps * eps) - F[k]) for k in range(self.n_tau + 1)]  # smooth max(-F, 0)
            mu_soft = (1.0 - st.braking_rate_reserve) * mu
            dtau = self.dtau
            self.ineq += [brk[k + 1] - brk[k] - mu_soft * self.h * dtau[k] - rres[k] for k in range(self.n_tau)]

    def objective(self) -> Any:
        x, L, st, m = self.x, self.layout, self.st, self.m
        w_late = st.lateness_weight
        if w_late is None:
            w_late = 1e3 * (st.w_t + st.w_e * m * self.nm.tr.traction.max_force_n * 30.0)
        w_over = 1e3 * w_late  # a metre past the stop costs more than any lateness
        obj = (
            st.w_t * self.arrival
            + st.w_e * m * self.energy_expr
            + st.w_dctrl * m * self.dctrl
            + w_late * (x[L["late"]][0] + x[L["early"]][0])
            + w_over * (x[L["over"]][0] + x[L["under"]][0])
            + w_over * ca.sum1(self.slack)  # (10 w_over: IPOPT's gradient scaling lost a stop by 0.3 m)
        )
        if x[L["comfort"]].numel() > 0:
            obj = obj + w_over * ca.sum1(x[L["comfort"]])
        if st.braking_reserve > 0:
            obj = obj + w_late * ca.sum1(x[L["res"]])
        if x[L["rres"]].numel() > 0:
            obj = obj + w_late * ca.sum1(x[L["rres"]])
        if self.n_pass:
            w = ca.DM(([PASSING_TIME_WEIGHT] * 2 + [PASSING_SPEED_WEIGHT] * 2) * self.n_pass)
            obj = obj + w_late * ca.dot(w, x[L["pp_slack"]])
        return obj

    def solver(self) -> Solver:
        st = self.st
        g = ca.vertcat(*self.eq, *self.ineq)
        nlp = {"x": self.x, "p": self.p, "f": self.objective(), "g": g}
        n_eq, n_in = len(self.eq), len(self.ineq)
        stop = WallStop(self.nx, n_eq + n_in, int(self.p.numel()))
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.tol": st.tol,
            "ipopt.acceptable_tol": 1e-4,
            "ipopt.max_iter": st.max_iter,
            "ipopt.max_wall_time": st.budget_s if st.budget_s is not None else NO_WALL_LIMIT_S,
            "ipopt.mu_strategy": "adaptive",
            "ipopt.linear_solver": "mumps",
            "ipopt.warm_start_init_point": "no",
            "iteration_callback": stop,
        }
        if st.dual_warm_start:  # start from the last multipliers, close to the central path
            opts.update(DUAL_WARM_START_OPTIONS)
        opts.update(dict(st.solver_options))
        solver = ca.nlpsol(f"train_nlp_{self.n_tau}_{self.n_pass}", "ipopt", nlp, opts)
        lbg = np.concatenate((np.zeros(n_eq), np.full(n_in, -np.inf)))
        return Solver(
            self.n_tau, self.n_pass, solver, self.layout, self.params, self.nx, n_eq + n_in, lbg, np.zeros(n_eq + n_in),
            stop,
        )  # fmt: skip
