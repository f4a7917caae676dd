"""The nonconvex time / tau-domain EMPC of thesis Eq. (7.2.1), solved by IPOPT via CasADi.

After prediction over the shorter delay, the horizon has two regions (thesis Fig. 7.1):

* a **time region** of ``n_cc`` fixed steps of T_S, in which the longer-delay channel is
  fixed to the commands already in its buffer and only the shorter-delay channel is free
  (zero-order hold; trapezoidal dynamics, thesis Eqs. 8.2.1.1-2);
* a **tau region** on [0, 1] with the free trip-time scale h: N intervals of h*dtau,
  first-order hold on the force, trapezoidal dynamics (Eqs. 8.2.1.3-4).

Traction and braking never act together. In the tau region the plan has a single signed
force F (traction F > 0, braking F < 0), split after solving. The prototype found this
the fastest and most reliable coupling; the exact complementarity u_trk u_brk = 0
stalled IPOPT for up to 74 s in that prototype. In the time
region the free channel's upper bound is 0 wherever the buffered command of the other
channel is non-zero, so exclusivity is exact there too.

Resistance uses a static-friction form ``A tanh(v / 0.05)`` so that a train at rest is
not pulled backwards by the model. Grade and speed limits are smooth steps of position.
The NLP is built once per size (number of tau intervals); a problem with fewer intervals
than its size is solved with the spare intervals collapsed to zero length at the start
of the tau region. Every re-solve is warm-started from the previous solution shifted in
time (primal warm start).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from railmpc.delays import ChannelName
from railmpc.formulations.base import SOLVED, PassingPoint, PlanRequest, SolveResult, SolveStatus, TimePlan
from railmpc.formulations.nonconvex.build import Solver, build_nlp, ipopt_status
from railmpc.formulations.nonconvex.knots import tau_knots
from railmpc.formulations.nonconvex.model import NlpModel
from railmpc.formulations.nonconvex.settings import SIZE_TIERS, EnergyAt, FloatArray, NonconvexSettings
from railmpc.track import Track
from railmpc.train import Train


@dataclass
class _Warm:
    t_nodes: FloatArray
    s: FloatArray
    v: FloatArray
    force_t: FloatArray  # knots of the signed force
    force: FloatArray
    h: float
    arrival: float


@dataclass
class NonconvexFormulation:
    """Eq. (7.2.1) for one train, track, stop and delay split.

    Args:
        model: the controller's model of the train.
        track: the track.
        destination_m: the stop [m].
        period_s: T_S [s].
        n_cc: steps of the time region (longer minus shorter delay, in periods).
        free_channel: the channel free in the time region (traction if braking has the
            longer delay, else braking).
        settings: weights, window and solver options.
        min_tau_intervals: the floor on the number of tau intervals. The thesis uses one
            per remaining milepost; near the stop that leaves a handful of first-order-hold
            pieces for the whole braking manoeuvre, too coarse to represent ramp-off /
            ramp-on / hold.
    """

    model: Train
    track: Track
    destination_m: float
    period_s: float
    n_cc: int
    free_channel: ChannelName
    settings: NonconvexSettings
    _solvers: dict[tuple[int, int], Solver] = field(default_factory=dict)
    _warm: _Warm | None = None
    mass_ratio: float = 1.0  # planning mass / model mass (set_mass)
    origin_m: float = 0.0  # where the section starts (the grade and limits before it are left out)
    min_tau_intervals: int = 25
    # the NLP works per kilogram of inertia (O(1) forces for IPOPT): forces in and out are
    # scaled by 1 / _m and _m
    _tr: Train = field(init=False)
    _m: float = field(init=False)
    _nm: NlpModel = field(init=False)

    def __post_init__(self) -> None:
        self.free_channel = ChannelName(self.free_channel)
        self._tr = self.model.per_unit_mass()
        self._m = self.model.inertial_mass_kg
        self._nm = NlpModel(self._tr, self.track, self.origin_m, self.destination_m, self.settings)

    def set_mass(self, mass_kg: float) -> None:
        """Plan with this mass from now on (an online estimate): a parameter of the NLP."""
        self.mass_ratio = mass_kg / self.model.mass_kg

    def prepare(self, n_needed: int, n_pass: int = 0) -> Solver:
        """The NLP for at least ``n_needed`` tau intervals and ``n_pass`` passing points
        (built on first use, per size tier)."""
        tier = _tier(n_needed)
        if (tier, n_pass) not in self._solvers:
            self._solvers[tier, n_pass] = build_nlp(
                self._nm, self.n_cc, self.period_s, self.free_channel, self._m, tier, n_pass
            )
        return self._solvers[tier, n_pass]

    def prepare_run(self, request: PlanRequest) -> None:
        """Build the NLP of every size the re-solves from ``request`` to the stop can meet
        (every size tier from the floor to the request's, for each number of passing points
        still ahead), so that no re-solve builds one against its deadline."""
        n_all = len(self.settings.passing)
        top = max(request.intervals_ahead, self.min_tau_intervals, 2, 3 * (n_all + 1))
        for n_pass in range(n_all + 1):
            low = _tier(max(self.min_tau_intervals, 2, 3 * (n_pass + 1)))
            for tier in sorted({t for t in SIZE_TIERS if low <= t <= _tier(top)} | {low}):
                self.prepare(tier, n_pass)

    @property
    def _mu(self) -> float | None:
        return self._tr.command_rate_limit_n_per_s

    # --------------------------------------------------------------------- solve
    def solve(self, request: PlanRequest) -> SolveResult:
        """Plan from the request's predicted state: over ``max(intervals_ahead,
        min_tau_intervals)`` tau intervals, the slower channel's commands still on their
        way fixed over the time region, the free channel's rate limit from its last
        command, a rate-limited plan from the actuator outputs."""
        r = request
        n_tau = max(r.intervals_ahead, self.min_tau_intervals)
        fixed = self._committed(r) if self.n_cc else np.zeros(0)
        last = r.last_command
        last_free = last.traction_n if self.free_channel is ChannelName.TRACTION else last.braking_n
        start = (r.traction_applied_n, r.braking_applied_n)
        return self._solve(r.t_s, r.s_m, r.v_mps, n_tau, fixed, last_free, start, r.deadline_s)

    def _committed(self, request: PlanRequest) -> FloatArray:
        """The slower channel's commands acting over the time region (each period's value
        at its middle), from the delay lines as issued."""
        acts = request.committed
        out = np.zeros(self.n_cc)
        if acts is None:
            return out
        ch = acts.braking if self.free_channel is ChannelName.TRACTION else acts.traction
        for j in range(self.n_cc):
            out[j] = ch.input_at(request.t_s + (j + 0.5) * self.period_s)
        return out

    def _solve(
        self,
        t0: float,
        s0: float,
        v0: float,
        n_tau: int,
        fixed: FloatArray,
        last_free: float,
        start_applied: tuple[float, float],
        deadline_s: float | None = None,
    ) -> SolveResult:
        """Plan from (t0 [s], s0 [m], v0 [m/s]) over ``n_tau`` tau intervals; ``fixed``: the
        slower channel's commands over the time region [N]; ``last_free``: the free
        channel's last command [N]; ``start_applied``: the actuator outputs at t0 [N];
        ``deadline_s``: the wall time it may take from now [s] (None: no limit)."""
        wall0 = time.perf_counter()
        k = 1.0 / self._m  # forces per kilogram of inertia inside the NLP
        fixed = np.asarray(fixed, dtype=float) * k
        last_free *= k
        start_applied = (start_applied[0] * k, start_applied[1] * k)
        if self.destination_m - s0 < 0.05:  # at (or predicted past) the stop: hold the brake
            return SolveResult(SolveStatus.NOTHING_TO_PLAN, None, 0.0, 0.0, 0, math.nan)
        # passing points beyond the time region (one reached within it is passed on commands
        # already issued)
        reach = self._reach(s0, v0)
        ahead = [pp for pp in self.settings.passing if reach < pp.position_m < self.destination_m - 1.0]
        n_tau = max(n_tau, 2, 3 * (len(ahead) + 1))
        sol = self.prepare(n_tau, len(ahead))
        # the actuators cannot deliver more than the envelope at the start speed
        cap0 = float(self._tr.max_traction(max(v0, 0.0))) * (1.0 - 1e-9)
        start_applied = (min(start_applied[0], cap0), start_applied[1])
        N = sol.n_tau
        dtau = np.zeros(N)
        dtau[N - n_tau :] = 1.0 / n_tau
        st = self.settings
        t_max = st.arrival_max_s if math.isfinite(st.arrival_max_s) else t0 + 1e6
        phase = _phases(N, n_tau, s0, self.destination_m, ahead)
        first, end = self.n_cc + 1, self.n_cc + 1 + N - n_tau  # the collapsed intervals' nodes: copies of node n_cc
        relief = np.zeros(self.n_cc + N + 1)
        if self._starts_over_limit(s0, v0, reach):
            relief[first:end] = 1e3
        copies = np.zeros(self.n_cc + N + 1)  # those past n_cc + 1 share its slack
        copies[first + 1 : end] = 1.0
        p = sol.pack(
            relief=relief,
            copies=copies,
            t_pred=t0,
            fixed=fixed,
            last_free=last_free,
            dtau=dtau,
            t_min=st.arrival_min_s,
            t_max=t_max,
            start_trk=start_applied[0],
            start_brk=start_applied[1],
            ratio=self.mass_ratio,
            **_passing_params(ahead, phase, self.n_cc, t0),
        )
        lbx, ubx, x0 = self._bounds_and_guess(sol, t0, s0, v0, fixed, dtau, ahead, phase)
        duals = {"lam_x0": sol.duals[0], "lam_g0": sol.duals[1]} if sol.duals is not None else {}
        sol.wall_stop.at = math.inf if deadline_s is None else wall0 + deadline_s
        try:
            res = sol.solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=sol.lbg, ubg=sol.ubg, **duals)
        except RuntimeError:  # IPOPT refused the problem (e.g. an evaluation error)
            wall = time.perf_counter() - wall0
            return SolveResult(SolveStatus.FAILED, None, wall, wall, 0, math.nan)
        finally:
            sol.wall_stop.at = math.inf
        stats = sol.solver.stats()
        wall = time.perf_counter() - wall0
        iters = int(stats.get("iter_count", 0))
        status, budget = ipopt_status(stats.get("return_status", ""))
        if status not in SOLVED:
            return SolveResult(status, None, wall, wall, iters, math.nan, budget_exceeded=budget)
        if self.settings.dual_warm_start:
            sol.duals = (res["lam_x"], res["lam_g"])
        xo = np.asarray(res["x"]).ravel()
        if ahead:  # the phases' shares spread over their intervals
            dtau = phase @ xo[sol.layout["lam"]]
        plan = self._plan(sol, xo, t0, fixed, dtau, start_applied)
        return SolveResult(status, plan, wall, wall, iters, float(res["f"]))

    def _reach(self, s0: float, v0: float) -> float:
        """How far the train gets over the time region [m] (at its start speed, 1 m beyond)."""
        return s0 + max(v0, 0.0) * self.n_cc * self.period_s + 1.0

    def _starts_over_limit(self, s0: float, v0: float, reach: float) -> bool:
        """True if the train starts above the plans' limit (less the margin) it meets before
        ``reach``: then the committed nodes' speeds, which the collapsed tau nodes copy, may
        exceed it."""
        return v0 > self._lowest_limit(s0, reach) - self.settings.speed_margin_mps

    def _lowest_limit(self, s0: float, reach: float) -> float:
        """The lowest speed limit [m/s] between ``s0`` and ``reach``."""
        return float(self.track.speed_limit.minimum(np.array([s0]), np.array([reach]))[0])

    def _near_a_limit(self, s0: float, v0: float, longest_interval_s: float) -> bool:
        """Whether the speed slacks are free: the train is within 0.5 m/s of the lowest limit
        (less the margin) it meets over the time region and then 10 s or, if longer, twice the
        guess's longest tau interval (the first of non-zero length may be that long, and a
        lower limit it meets holds from its committed start). Free everywhere, the slacks
        moved a planner's energy by 0.6 %."""
        after = max(10.0, 2.0 * longest_interval_s)
        reach = s0 + v0 * (self.n_cc * self.period_s + after)
        return v0 >= self._lowest_limit(s0, reach) - self.settings.speed_margin_mps - 0.5

    def _bounds_and_guess(
        self,
        sol: Solver,
        t0: float,
        s0: float,
        v0: float,
        fixed: FloatArray,
        dtau: FloatArray,
        ahead: list[PassingPoint],
        phase: FloatArray,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        L, nx = sol.layout, sol.nx
        n_cc, T, N = self.n_cc, self.period_s, sol.n_tau
        tr = self._tr
        lbx, ubx = np.full(nx, -np.inf), np.full(nx, np.inf)
        lbx[L["h"]], ubx[L["h"]] = 1e-3, 1e5
        lbx[L["s"]], ubx[L["s"]] = s0, self.destination_m + 1e3
        lbx[L["v"]], ubx[L["v"]] = 0.0, np.inf
        sS, vS = L["s"].start, L["v"].start
        lbx[sS] = ubx[sS] = s0
        lbx[vS] = ubx[vS] = v0
        lbx[L["v"].stop - 1] = ubx[L["v"].stop - 1] = self.settings.final_speed_mps
        cap = tr.traction.max_force_n
        if n_cc:
            hi = cap if self.free_channel is ChannelName.TRACTION else tr.max_braking_force_n
            ub_u = np.where(np.asarray(fixed) > 1e-9, 0.0, hi)  # never both channels at once
            lbx[L["u"]], ubx[L["u"]] = 0.0, ub_u
        lbx[L["F"]], ubx[L["F"]] = -tr.max_braking_force_n, cap
        lbx[L["e"]] = 0.0 if self.settings.energy_at is not EnergyAt.PANTOGRAPH else -np.inf
        lbx[L["d"]] = 0.0
        lbx[L["late"]] = lbx[L["early"]] = lbx[L["over"]] = lbx[L["under"]] = lbx[L["vover"]] = 0.0
        lbx[L["res"]] = 0.0
        lbx[L["rres"]] = 0.0
        lbx[L["pp_slack"]] = 0.0
        lbx[L["comfort"]] = 0.0
        lbx[L["lam"]], ubx[L["lam"]] = 1e-4, 1.0
        # --- initial guess: the previous plan shifted in time, or a trapezoid profile
        t_nodes = np.concatenate((t0 + T * np.arange(n_cc + 1), np.zeros(N)))
        w = self._warm
        x0 = np.zeros(nx)
        if w is not None and w.arrival > t0 + n_cc * T + 1.0:
            h = w.arrival - (t0 + n_cc * T)
        else:
            h = max(1.5 * (self.destination_m - s0) / max(v0, 5.0) + 20.0, 10.0)
            w = None
        tq = t0 + n_cc * T
        if ahead:  # each phase's share: from the last plan's passing times, else by distance
            lam = _guess_shares(ahead, s0, self.destination_m, tq, h, w)
            x0[L["lam"]] = lam
            dtau = phase @ lam
        t_nodes[n_cc + 1 :] = tq + h * np.cumsum(dtau)
        x0[L["h"]] = h
        if not self._near_a_limit(s0, v0, h * float(np.max(dtau))):
            ubx[L["vover"]] = 0.0  # IPOPT drops them
        if w is not None:
            x0[L["s"]] = np.interp(t_nodes, w.t_nodes, w.s)
            x0[L["v"]] = np.interp(t_nodes, w.t_nodes, w.v)
            x0[L["F"]] = np.interp(t_nodes[n_cc:], w.force_t, w.force)
        else:
            frac = (t_nodes - t0) / max(t_nodes[-1] - t0, 1e-9)
            x0[L["s"]] = s0 + (self.destination_m - s0) * frac
            vpk = 1.5 * (self.destination_m - s0) / h
            x0[L["v"]] = np.minimum(vpk, np.minimum(v0 + 1.0 * (t_nodes - t0), 1.0 * (t_nodes[-1] - t_nodes)))
            x0[L["F"]] = 0.0
        x0[sS], x0[vS] = s0, v0
        x0[L["s"].stop - 1], x0[L["v"].stop - 1] = self.destination_m, self.settings.final_speed_mps
        if n_cc:
            x0[L["u"]] = (
                np.clip(x0[L["F"]][0], 0, None) * (ubx[L["u"]] > 0)
                if self.free_channel is ChannelName.TRACTION
                else 0.0
            )
        x0[L["e"]] = np.maximum(x0[L["F"]] * x0[L["v"]][n_cc:], 0.0) if L["e"].stop > L["e"].start else x0[L["e"]]
        return lbx, ubx, x0

    @property
    def first_order_hold(self) -> bool:
        """True when the actuators are rate-limited: the applied force ramps linearly from
        one command to the next, reaching each at the end of its period."""
        return self._mu is not None

    def _plan(
        self,
        sol: Solver,
        xo: FloatArray,
        t0: float,
        fixed: FloatArray,
        dtau: FloatArray,
        start_applied: tuple[float, float],
    ) -> TimePlan:
        L = sol.layout
        n_cc, T = self.n_cc, self.period_s
        h = float(xo[L["h"]][0])
        s, v, F = xo[L["s"]], xo[L["v"]], xo[L["F"]]
        u = xo[L["u"]]
        tq = t0 + n_cc * T
        t_tau = tq + h * np.concatenate(([0.0], np.cumsum(dtau)))
        t_nodes = np.concatenate((t0 + T * np.arange(n_cc), t_tau))
        # knots: ZOH steps in the time region (a jump at each step), then FOH in tau
        kt: list[float] = []
        ktrk: list[float] = []
        kbrk: list[float] = []
        foh = self.first_order_hold
        if foh:
            kt, ktrk, kbrk = [t0], [start_applied[0]], [start_applied[1]]
        for j in range(n_cc):
            trk = u[j] if self.free_channel is ChannelName.TRACTION else fixed[j]
            brk = fixed[j] if self.free_channel is ChannelName.TRACTION else u[j]
            if foh:  # the applied force reaches each command at the end of its period
                kt.append(t0 + (j + 1) * T)
                ktrk.append(trk)
                kbrk.append(brk)
            else:  # held over the period
                kt += [t0 + j * T, t0 + (j + 1) * T]
                ktrk += [trk, trk]
                kbrk += [brk, brk]
        real = dtau > 0
        tk, fk = tau_knots(t_tau, F, real, continuous=bool(foh and kt))
        kt += list(tk)
        ktrk += list(np.maximum(fk, 0.0))
        kbrk += list(np.maximum(-fk, 0.0))
        # the warm start (and the plan's nodes): tau node 0 and the end of every real
        # interval; without rate limits tau node 0 carries the force the first real interval
        # starts from (a rate limit holds one force over collapsed intervals)
        keep = np.concatenate(([True], real))
        force = F[keep]
        if not foh and real.any():
            force[0] = F[int(np.argmax(real))]
        self._warm = _Warm(
            t_nodes=t_nodes[np.concatenate((np.ones(n_cc, bool), keep))],
            s=s[np.concatenate((np.ones(n_cc, bool), keep))],
            v=v[np.concatenate((np.ones(n_cc, bool), keep))],
            force_t=t_tau[keep],
            force=force,
            h=h,
            arrival=float(t_tau[-1]),
        )
        late = float(xo[L["late"]][0])
        m = self._m  # back to newtons
        return TimePlan(
            np.asarray(kt),
            m * np.asarray(ktrk),
            m * np.asarray(kbrk),
            self._warm.t_nodes,
            self._warm.s,
            self._warm.v,
            late,
        )

    def reset_warm_start(self) -> None:
        self._warm = None

    def warm_state(self) -> object:
        """The primal warm start, and each problem's multipliers (dual warm start)."""
        return (self._warm, {key: sol.duals for key, sol in self._solvers.items()})

    def restore_warm_state(self, state: object) -> None:
        warm, duals = cast(tuple[_Warm | None, dict[tuple[int, int], tuple[Any, Any] | None]], state)
        self._warm = warm
        for key, d in duals.items():
            if key in self._solvers:  # (a problem built elsewhere is built here when needed)
                self._solvers[key].duals = d

    def set_initial_guess(self, t_s: FloatArray, s_m: FloatArray, v_mps: FloatArray) -> None:
        """Start the next solve from this (t, s, v) trajectory with zero force (an open-loop
        plan's guess, e.g. the max-effort envelope slowed down to the running time)."""
        t, s, v = (np.asarray(x, dtype=float) for x in (t_s, s_m, v_mps))
        self._warm = _Warm(t, s, v, t, np.zeros(t.size), float(t[-1] - t[0]), float(t[-1]))


def _phases(N: int, n_tau: int, s0: float, stop_m: float, ahead: list[PassingPoint]) -> FloatArray:
    """Each tau interval's share of its phase (N x phases; the spare intervals, collapsed at
    the start, in none): the ``n_tau`` active intervals split over the phases by distance,
    at least three each."""
    n_ph = len(ahead) + 1
    out = np.zeros((N, n_ph))
    if not ahead:
        out[N - n_tau :, 0] = 1.0 / n_tau
        return out
    bounds = [s0, *(pp.position_m for pp in ahead), stop_m]
    dist = np.diff(bounds)
    counts = np.maximum(3, np.round(n_tau * dist / dist.sum()).astype(int))
    counts[int(np.argmax(counts))] += n_tau - int(counts.sum())
    k = N - n_tau
    for p, c in enumerate(counts):
        out[k : k + c, p] = 1.0 / c
        k += c
    return out


def _passing_params(ahead: list[PassingPoint], phase: FloatArray, n_cc: int, t0: float) -> dict[str, FloatArray]:
    """The passing points' parameters: the phases, each point's node (the last of its
    phase), position, window and bounds (unset: bounds that cannot bind)."""
    N = phase.shape[0]
    if not ahead:
        return {}
    n_nodes = n_cc + N + 1
    node = np.zeros((len(ahead), n_nodes))
    for i in range(len(ahead)):
        last = int(np.flatnonzero(phase[:, i] > 0)[-1])  # the phase's last interval
        node[i, n_cc + last + 1] = 1.0
    return {
        "phase": phase.T.ravel(),  # phase-major: CasADi's reshape is column-major
        "pp_node": node.ravel(),
        "pp_pos": np.array([pp.position_m for pp in ahead]),
        "pp_tmin": np.array([pp.earliest_s if pp.earliest_s is not None else t0 - 1e6 for pp in ahead]),
        "pp_tmax": np.array([pp.latest_s if pp.latest_s is not None else t0 + 1e6 for pp in ahead]),
        "pp_vmin": np.array([pp.min_speed_mps or 0.0 for pp in ahead]),
        "pp_vmax": np.array([pp.max_speed_mps if pp.max_speed_mps is not None else 1e3 for pp in ahead]),
    }


def _guess_shares(
    ahead: list[PassingPoint], s0: float, stop_m: float, tq: float, h: float, warm: _Warm | None
) -> FloatArray:
    """A first guess of each phase's share of h: when the last plan passed each point, or
    shares of the distance."""
    pos = np.array([pp.position_m for pp in ahead])
    if warm is not None and np.all(np.diff(warm.s) >= 0) and warm.s[-1] > pos[-1]:
        t_at = np.interp(pos, warm.s, warm.t_nodes)
        ends = np.concatenate((np.clip(t_at - tq, 0.0, h), [h]))
    else:
        ends = h * (np.concatenate((pos, [stop_m])) - s0) / max(stop_m - s0, 1e-9)
    lam = np.maximum(np.diff(np.concatenate(([0.0], ends))) / h, 1e-3)
    return lam / lam.sum()


def _tier(n_needed: int) -> int:
    """The size tier a problem of ``n_needed`` tau intervals is built at."""
    return next((t for t in SIZE_TIERS if t >= n_needed), n_needed)
