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
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from railmpc.delays import ChannelName
from railmpc.formulations.base import PlanRequest, SolveResult, SolveStatus, TimePlan
from railmpc.track import GRAVITY_MPS2, Track
from railmpc.train import EnvelopeKind, Train

FloatArray = NDArray[np.float64]

STATIC_FRICTION_SPEED_MPS = 0.05
BRAKE_FADE_SPEED_MPS = 0.005  # braking fades out below about this speed (cannot reverse a train)
MANY_CHANGES = 12  # more gradient changes in a section than this: a table look-up, not tanh steps
MANY_LIMIT_CHANGES = 60  # (the limit's kinks made IPOPT fail 24 of 216 re-solves on Fribourg-Bern)
SIZE_TIERS = (3, 6, 10, 15, 25, 35, 50, 75, 100, 150, 200, 300, 400, 600, 800, 1200, 1600)


@dataclass(frozen=True)
class NonconvexSettings:
    """Args:
    w_t: weight on the arrival time [1/s] (thesis w_t).
    w_e: weight on the traction energy at the wheel [1/J] (thesis w_e).
    w_dctrl: weight on sum |dF/dt| over the plan (thesis w_dctrl, Eq. 7.2.1.29-30).
    arrival_min_s, arrival_max_s: the arrival window [s] (soft, as in the convex case).
    lateness_weight: cost per second outside the window; None = 1000 (w_t + w_e * P_max).
    tol: IPOPT's tolerance.
    budget_s: wall-clock limit of one solve [s] (IPOPT max_wall_time).
    max_iter: IPOPT's iteration limit.
    braking_reserve: a share of the braking limit the plan keeps in hand: braking beyond
        (1 - reserve) B_max costs (a slack per tau node, weighted like lateness), so the
        plan brakes short of the limit and the re-plans can brake harder when noise or a
        model error leaves the train behind its plan. 0: the thesis's hard limit only.
    braking_rate_reserve: the same for the braking rate limit: braking that rises faster
        than (1 - reserve) times the rate limit costs (a slack per tau interval). With a
        slow rate limit a plan's braking is mostly its ramp, so a reserve on the level
        alone leaves the re-plans little to add; one on the ramp lets them brake harder
        from the start of the braking. 0: the rate limit only.
    """

    w_t: float = 1.0
    w_e: float = 0.0
    w_dctrl: float = 0.0
    arrival_min_s: float = 0.0
    arrival_max_s: float = math.inf
    lateness_weight: float | None = None
    tol: float = 1e-6
    budget_s: float = 2.0
    max_iter: int = 500
    braking_reserve: float = 0.0
    braking_rate_reserve: float = 0.0
    energy_at: str = "wheel"  # "pantograph": traction / eta_trk, regeneration credited at eta_reg
    final_speed_mps: float = 0.0
    speed_margin_mps: float = 0.0  # the plans keep this far below every speed limit


@dataclass
class _Solver:
    n_tau: int
    solver: ca.Function
    layout: dict[str, slice]
    nx: int
    ng: int
    lbg: FloatArray
    ubg: FloatArray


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
    _solvers: dict[int, _Solver] = field(default_factory=dict)
    _warm: _Warm | None = None
    mass_ratio: float = 1.0  # planning mass / model mass (set_mass)
    origin_m: float = 0.0  # where the section starts (the grade and limits before it are left out)
    min_tau_intervals: int = 25
    # the NLP works per kilogram of inertia (O(1) forces for IPOPT): forces in and out are
    # scaled by 1 / _m and _m
    _tr: Train = field(init=False)
    _m: float = field(init=False)
    _grade_table: ca.Function | None = field(init=False, default=None)
    _limit_table: ca.Function | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.free_channel = ChannelName(self.free_channel)
        self._tr = self.model.per_unit_mass()
        self._m = self.model.inertial_mass_kg

    # --------------------------------------------------------------- model pieces
    def set_mass(self, mass_kg: float) -> None:
        """Plan with this mass from now on (an online estimate): a parameter of the NLP."""
        self.mass_ratio = mass_kg / self.model.mass_kg

    def _accel(self, v: ca.SX, s: ca.SX, f: ca.SX, ratio: ca.SX, fade: bool = False) -> ca.SX:
        """Acceleration; ``ratio`` is the planning mass over the model's (a parameter).

        With ``fade`` (the time region, where braking is committed in the buffer) the
        braking share of the signed force (a smooth min(f, 0)) fades out as v -> 0: like
        friction, braking cannot push a train at rest backwards, so a plan whose committed
        braking outlasts the motion stays feasible (it simply stops). The tau region's
        force is free, and there the fade would only blunt the last braking step.
        """
        tr = self._tr
        drag = tr.davis_a_n * ca.tanh(v / STATIC_FRICTION_SPEED_MPS) + tr.davis_b_n_per_mps * v
        drag = drag + tr.davis_c_n_per_mps2 * v * v
        if fade:
            brk = 0.5 * (f - ca.sqrt(f * f + 1e-6))
            f = f - brk + brk * ca.tanh(v / BRAKE_FADE_SPEED_MPS)
        return (f - drag) / (ratio * tr.inertial_mass_kg) + self._grade(s) / tr.inertial_mass_kg

    def _steps(self, starts: tuple[float, ...], values: list[float]) -> tuple[float, list[tuple[float, float, float]]]:
        """The value at the section's start and the (start, before, after) changes within it:
        changes outside ``[origin_m - 50, destination_m + 50]`` never act on the plan, and
        leaving them out keeps the NLP small on a long line."""
        lo, hi = self.origin_m - 50.0, self.destination_m + 50.0
        first = max(int(np.searchsorted(starts, lo, side="right")) - 1, 0)
        changes = [
            (s, a, b)
            for s, a, b in zip(starts[1:], values, values[1:], strict=False)
            if lo < s < hi and s > starts[first]
        ]
        return values[first], changes

    def _ramps(self, name: str, start_value: float, ramps: list[tuple[float, float, float]]) -> ca.Function:
        """A linear interpolant of ``start_value`` plus linear ramps (centre, width, rise): on a
        line with many changes one table look-up per node replaces a sum of tanh steps
        (116 gradients: the NLP's graph and its build grow with the changes times the nodes)."""
        pts = {self.origin_m - 1e4, self.destination_m + 1e4}
        for c, w, _ in ramps:
            pts |= {c + k * w for k in (-1.5, -1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0, 1.5)}
        grid = np.array(sorted(pts))
        grid = grid[np.concatenate(([True], np.diff(grid) > 1e-6))]
        vals = np.full(grid.size, start_value)
        for c, w, rise in ramps:  # smoothstep ramps, sampled densely enough for a cubic B-spline
            x = np.clip((grid - (c - 0.5 * w)) / w, 0.0, 1.0)
            vals += rise * x * x * (3.0 - 2.0 * x)
        return ca.interpolant(name, "linear", [grid.tolist()], vals.tolist())

    def _grade(self, s: ca.SX) -> ca.SX:
        g = self.track.gradient
        start_value, changes = self._steps(g.starts_m, [-self._tr.mass_kg * GRAVITY_MPS2 * x for x in g.values])
        if len(changes) > MANY_CHANGES:
            if self._grade_table is None:
                self._grade_table = self._ramps("grade", start_value, [(x, 4.0, b - a) for x, a, b in changes])
            return self._grade_table(s)
        out: Any = start_value
        for start, a, b in changes:
            out = out + (b - a) * 0.5 * (1 + ca.tanh((s - start) / 2.0))
        return out

    @property
    def _limits_bind(self) -> bool:
        """True if a speed limit can bind: it changes within the section, or the train can
        reach it (on a limit-free track the slacks only perturbed IPOPT: a thesis-style stop
        moved 0.3 m)."""
        if self._limit_changes:
            return True
        tr = self._tr
        top = tr.balancing_speed(v_cap=float(self.track.max_limit_mps) + 1.0)
        push = tr.traction.max_force_n / tr.inertial_mass_kg + GRAVITY_MPS2 * max(-min(self.track.gradient.values), 0.0)
        top = min(top, math.sqrt(2.0 * push * max(self.destination_m - self.origin_m, 0.0)))  # from rest, at most
        return float(min(self.track.speed_limit.values)) - self.settings.speed_margin_mps <= top

    @property
    def _limit_changes(self) -> bool:
        """True if a speed limit changes within the section."""
        return bool(self._steps(self.track.speed_limit.starts_m, list(self.track.speed_limit.values))[1])

    def _limit(self, s: ca.SX) -> ca.SX:
        """Smooth speed limit, shifted so that a lower limit holds from its start."""
        lim = self.track.speed_limit
        start_value, changes = self._steps(lim.starts_m, list(lim.values))
        if len(changes) > MANY_LIMIT_CHANGES:  # the same steps as ramps 6 m wide, centred as below
            if self._limit_table is None:
                ramps = [(x + (-6.0 if b < a else 6.0), 6.0, b - a) for x, a, b in changes]
                self._limit_table = self._ramps("limit", start_value, ramps)
            return self._limit_table(s)
        out: Any = start_value
        for start, a, b in changes:
            shift = -6.0 if b < a else 6.0  # reach the lower value before the change
            out = out + (b - a) * 0.5 * (1 + ca.tanh((s - start - shift) / 1.5))
        return out

    def _traction_cons(self, f: ca.SX, v: ca.SX) -> list[ca.SX]:
        """Expressions that must be <= 0 for traction f at speed v (f may be negative)."""
        env = self._tr.traction
        out: list[ca.SX] = []
        if env.kind in (EnvelopeKind.CONSTANT_POWER, EnvelopeKind.FIELD_WEAKENING):
            assert env.power_w is not None
            out.append(f * v - env.power_w)
            if env.kind is EnvelopeKind.FIELD_WEAKENING:
                assert env.field_weakening_speed_mps is not None
                out.append(f * v * v - env.field_weakening_speed_mps * env.power_w)
        elif env.kind is EnvelopeKind.QUADRATIC:
            assert env.coefficients is not None
            r0, rv, rv2 = env.coefficients
            out.append(f - (r0 + rv * v + rv2 * v * v))
        elif env.kind is EnvelopeKind.TABLE:
            assert env.speeds_mps is not None and env.forces_n is not None
            table = ca.interpolant("env", "linear", [list(env.speeds_mps)], list(env.forces_n))
            out.append(f - table(v))
        return out

    def _braking_cons(self, brk: ca.SX, v: ca.SX) -> list[ca.SX]:
        """Expressions that must be <= 0 for a braking force ``brk`` >= 0 (or any signed
        force's negative) at speed v: the electric brake's power limit, the pneumatic brake
        on top (the cap is a bound of its own)."""
        tr = self._tr
        if not tr.braking_speed_dependent(float(self.track.max_limit_mps)):
            return []
        assert tr.regen_power_w is not None
        return [(brk - tr.pneumatic_max_force_n) * v - tr.regen_power_w]

    def _energy_cons(self, f: ca.SX, v: ca.SX, e: ca.SX) -> list[ca.SX]:
        """Expressions <= 0 making ``e`` the power drawn: at the wheel ``e >= f v`` (and
        ``e >= 0`` by its bound); at the pantograph ``e >= f v / eta_trk``, ``e >= eta_reg f v``
        and ``e >= -eta_reg R(v) v``, R the electric brake's limit (credit up to it)."""
        tr = self._tr
        if self.settings.energy_at != "pantograph":
            return [f * v - e]
        out = [f * v / tr.traction_efficiency - e]
        if tr.regen_max_force_n is None or tr.regen_efficiency == 0.0:
            return [*out, -e]
        eta = tr.regen_efficiency
        out += [eta * f * v - e, -eta * tr.regen_max_force_n * v - e]
        if tr.regen_power_w is not None:
            out.append(-eta * tr.regen_power_w - e)
        return out

    @property
    def _mu(self) -> float | None:
        return self._tr.command_rate_limit_n_per_s

    # --------------------------------------------------------------------- build
    def _build(self, n_tau: int) -> _Solver:
        n_cc, T = self.n_cc, self.period_s
        n_nodes = n_cc + n_tau + 1
        st = self.settings
        use_e, use_d = st.w_e != 0.0, st.w_dctrl != 0.0
        sizes = {
            "h": 1,
            "s": n_nodes,
            "v": n_nodes,
            "u": n_cc,
            "F": n_tau + 1,
            "e": (n_tau + 1) if use_e else 0,
            "d": (n_tau + n_cc) if use_d else 0,
            "late": 1,
            "early": 1,
            "over": 1,
            "under": 1,
            "vover": (n_cc + 2) if self._limits_bind else 0,
            "res": (n_tau + 1) if st.braking_reserve > 0 else 0,
            "rres": n_tau if st.braking_rate_reserve > 0 and self._mu is not None else 0,
        }
        layout: dict[str, slice] = {}
        off = 0
        for name, n in sizes.items():
            layout[name] = slice(off, off + n)
            off += n
        x = ca.SX.sym("x", off)
        h = x[layout["h"]][0]
        s, v, u, F = x[layout["s"]], x[layout["v"]], x[layout["u"]], x[layout["F"]]
        e, d = x[layout["e"]], x[layout["d"]]
        late, early = x[layout["late"]][0], x[layout["early"]][0]
        over = x[layout["over"]][0]  # overshoot of the stop, when stopping on it is impossible
        under = x[layout["under"]][0]  # and stopping short, when the committed braking is too much
        # how far the committed nodes (the time region and the first tau node) exceed their
        # limits (less the margin): zero unless the train starts above them (noise, a model
        # error, a stale plan); as hard limits they made every such re-solve infeasible, and
        # the stale plan ran the train 0.14 m/s over a limit. The nodes beyond stay hard: with
        # slacks there too, the plans bought their way through a restriction at 0.6 m/s over
        slack = x[layout["vover"]] if self._limits_bind else ca.SX.zeros(n_cc + 2)
        vover = ca.vertcat(slack, ca.SX.zeros(max(n_nodes - n_cc - 2, 0)))
        # parameters: t_pred, fixed other-channel commands (n_cc), last free command,
        # dtau (n_tau), t_min, t_max, actuator outputs at t_pred (traction, braking)
        p = ca.SX.sym("p", 1 + n_cc + 1 + n_tau + 2 + 2 + 1)
        t_pred, fixed = p[0], p[1 : 1 + n_cc]
        last_free = p[1 + n_cc]
        dtau = p[2 + n_cc : 2 + n_cc + n_tau]
        t_min, t_max = p[2 + n_cc + n_tau], p[3 + n_cc + n_tau]
        start_trk, start_brk = p[4 + n_cc + n_tau], p[5 + n_cc + n_tau]  # actuator outputs at t_pred
        ratio = p[6 + n_cc + n_tau]  # planning mass / model mass
        foh = self._mu is not None  # rate-limited actuators ramp between commands
        sign = 1.0 if self.free_channel is ChannelName.TRACTION else -1.0
        eq: list[ca.SX] = []
        ineq: list[ca.SX] = []  # <= 0
        energy: Any = 0
        # --- time region: ZOH (instant actuators) or FOH (rate-limited actuators reach each
        # command at the end of its period, ramping from the previous one)
        net_time = []
        prev_net, prev_trk = start_trk - start_brk, start_trk
        for j in range(n_cc):
            fj = sign * u[j] + (-fixed[j] if self.free_channel is ChannelName.TRACTION else fixed[j])
            trk = u[j] if self.free_channel is ChannelName.TRACTION else fixed[j]
            net_time.append(fj)
            f0, trk0 = (prev_net, prev_trk) if foh else (fj, trk)
            eq.append(s[j + 1] - s[j] - 0.5 * (v[j] + v[j + 1]) * T)
            eq.append(
                v[j + 1]
                - v[j]
                - 0.5
                * (self._accel(v[j], s[j], f0, ratio, True) + self._accel(v[j + 1], s[j + 1], fj, ratio, True))
                * T
            )
            for vv in (v[j + 1],) if foh else (v[j], v[j + 1]):
                if self.free_channel is ChannelName.TRACTION:
                    ineq += self._traction_cons(u[j], vv)
                else:
                    ineq += self._braking_cons(u[j], vv)
            energy = energy + 0.5 * (trk0 * v[j] + trk * v[j + 1]) * T
            prev_net, prev_trk = fj, trk
        # --- tau region (FOH)
        for k in range(n_tau):
            j = n_cc + k
            dt = h * dtau[k]
            eq.append(s[j + 1] - s[j] - 0.5 * (v[j] + v[j + 1]) * dt)
            eq.append(
                v[j + 1]
                - v[j]
                - 0.5 * (self._accel(v[j], s[j], F[k], ratio) + self._accel(v[j + 1], s[j + 1], F[k + 1], ratio)) * dt
            )
        for k in range(n_tau + 1):
            ineq += self._traction_cons(F[k], v[n_cc + k])
            ineq += self._braking_cons(-F[k], v[n_cc + k])
        margin = st.speed_margin_mps
        lim = [self._limit(s[j]) - margin for j in range(n_nodes)]
        for j in range(1, n_nodes):
            ineq.append(v[j] - lim[j] - vover[j])
            if self._limit_changes:
                # the train crosses a change of limit somewhere inside an interval: both of
                # its node speeds keep both nodes' limits (a lower limit ahead holds from the
                # interval's start, a higher one only from its end). The first tau interval
                # was left out while the limits were hard (its start is committed); the plan
                # then raised the speed 0.8 m/s across it before a limit ended
                ineq += [v[j - 1] - lim[j] - vover[j], v[j] - lim[j - 1] - vover[j]]
        if use_e:
            for k in range(n_tau + 1):
                ineq += self._energy_cons(F[k], v[n_cc + k], e[k])
            for k in range(n_tau):
                energy = energy + 0.5 * (e[k] + e[k + 1]) * h * dtau[k]
        # --- rate limits on the issued command sequences
        mu = self._mu
        if mu is not None:
            if n_cc > 0:
                ineq += [u[0] - last_free - mu * T, last_free - u[0] - mu * T]
                for j in range(n_cc - 1):
                    ineq += [u[j + 1] - u[j] - mu * T, u[j] - u[j + 1] - mu * T]
            # the tau region starts from the actuators' output at its first node
            eq.append(F[0] - (net_time[-1] if n_cc > 0 else start_trk - start_brk))
            for k in range(n_tau):
                ineq += [F[k + 1] - F[k] - mu * h * dtau[k], F[k] - F[k + 1] - mu * h * dtau[k]]
        # --- change in control |dF/dt| (thesis Eq. 7.2.1.30)
        dctrl: Any = 0
        if use_d:
            for j in range(n_cc):
                nxt = u[j + 1] if j + 1 < n_cc else sign * (F[0] - (net_time[j] - sign * u[j]))
                ineq += [(nxt - u[j]) - d[j] * T, (u[j] - nxt) - d[j] * T]
            for k in range(n_tau):
                ineq += [(F[k + 1] - F[k]) - d[n_cc + k] * h * dtau[k], (F[k] - F[k + 1]) - d[n_cc + k] * h * dtau[k]]
            dctrl = ca.sum1(d)
        arrival = t_pred + n_cc * T + h
        ineq += [arrival - late - t_max, t_min - arrival - early]
        eq.append(s[n_nodes - 1] - self.destination_m - over + under)
        res = x[layout["res"]]
        if st.braking_reserve > 0:  # braking beyond (1 - reserve) B_max goes into the slack
            b_soft = (1.0 - st.braking_reserve) * self._tr.max_braking_force_n
            ineq += [-F[k] - b_soft - res[k] for k in range(n_tau + 1)]
        rres = x[layout["rres"]]
        if rres.numel() > 0:  # braking rising faster than (1 - reserve) mu goes into the slack
            assert mu is not None
            eps = 1e-3 * self._tr.max_braking_force_n
            brk = [0.5 * (ca.sqrt(F[k] * F[k] + eps * eps) - F[k]) for k in range(n_tau + 1)]  # smooth max(-F, 0)
            mu_soft = (1.0 - st.braking_rate_reserve) * mu
            ineq += [brk[k + 1] - brk[k] - mu_soft * h * dtau[k] - rres[k] for k in range(n_tau)]
        w_late = st.lateness_weight
        if w_late is None:
            w_late = 1e3 * (st.w_t + st.w_e * self._m * self._tr.traction.max_force_n * 30.0)
        w_over = 1e3 * w_late  # a metre past the stop costs more than any lateness
        obj = (
            st.w_t * arrival
            + st.w_e * self._m * energy
            + st.w_dctrl * self._m * dctrl
            + w_late * (late + early)
            + w_over * (over + under)
            + w_over * ca.sum1(slack)  # (10 w_over: IPOPT's gradient scaling lost a stop by 0.3 m)
        )
        if st.braking_reserve > 0:
            obj = obj + w_late * ca.sum1(res)
        if rres.numel() > 0:
            obj = obj + w_late * ca.sum1(rres)
        g = ca.vertcat(*eq, *ineq)
        nlp = {"x": x, "p": p, "f": obj, "g": g}
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.tol": st.tol,
            "ipopt.acceptable_tol": 1e-4,
            "ipopt.max_iter": st.max_iter,
            "ipopt.max_wall_time": st.budget_s,
            "ipopt.mu_strategy": "adaptive",
            "ipopt.linear_solver": "mumps",
            "ipopt.warm_start_init_point": "no",
        }
        solver = ca.nlpsol(f"train_nlp_{n_tau}", "ipopt", nlp, opts)
        lbg = np.concatenate((np.zeros(len(eq)), np.full(len(ineq), -np.inf)))
        ubg = np.zeros(len(eq) + len(ineq))
        return _Solver(n_tau, solver, layout, off, len(eq) + len(ineq), lbg, ubg)

    def _solver_for(self, n_needed: int) -> _Solver:
        tier = next((t for t in SIZE_TIERS if t >= n_needed), n_needed)
        if tier not in self._solvers:
            self._solvers[tier] = self._build(tier)
        return self._solvers[tier]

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
        return self._solve(r.t_s, r.s_m, r.v_mps, n_tau, fixed, last_free, start)

    def _committed(self, request: PlanRequest) -> FloatArray:
        """The slower channel's commands acting over the time region (each period's value
        at its middle), from the delay lines as issued."""
        acts = request.committed
        out = np.zeros(self.n_cc)
        if acts is None:
            return out
        ch = acts.braking if self.free_channel is ChannelName.TRACTION else acts.traction
        pending = ch.pending()
        for j in range(self.n_cc):
            tj = request.t_s + (j + 0.5) * self.period_s
            val = ch.target
            for arrival, value in pending:
                if arrival <= tj:
                    val = value
            out[j] = val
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
    ) -> SolveResult:
        """Plan from (t0 [s], s0 [m], v0 [m/s]) over ``n_tau`` tau intervals; ``fixed``: the
        slower channel's commands over the time region [N]; ``last_free``: the free
        channel's last command [N]; ``start_applied``: the actuator outputs at t0 [N]."""
        wall0 = time.perf_counter()
        k = 1.0 / self._m  # forces per kilogram of inertia inside the NLP
        fixed = np.asarray(fixed, dtype=float) * k
        last_free *= k
        start_applied = (start_applied[0] * k, start_applied[1] * k)
        if self.destination_m - s0 < 0.05:  # at (or predicted past) the stop: hold the brake
            return SolveResult(SolveStatus.NOTHING_TO_PLAN, None, 0.0, 0.0, 0, math.nan)
        n_tau = max(n_tau, 2)
        sol = self._solver_for(n_tau)
        # the actuators cannot deliver more than the envelope at the start speed
        cap0 = float(self._tr.max_traction(max(v0, 0.0))) * (1.0 - 1e-9)
        start_applied = (min(start_applied[0], cap0), start_applied[1])
        N = sol.n_tau
        dtau = np.zeros(N)
        dtau[N - n_tau :] = 1.0 / n_tau
        st = self.settings
        t_max = st.arrival_max_s if math.isfinite(st.arrival_max_s) else t0 + 1e6
        p = np.concatenate(
            (
                [t0],
                np.asarray(fixed, dtype=float),
                [last_free],
                dtau,
                [st.arrival_min_s, t_max],
                list(start_applied),
                [self.mass_ratio],
            )
        )
        lbx, ubx, x0 = self._bounds_and_guess(sol, t0, s0, v0, fixed, dtau)
        try:
            res = sol.solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=sol.lbg, ubg=sol.ubg)
        except RuntimeError:  # IPOPT refused the problem (e.g. an evaluation error)
            wall = time.perf_counter() - wall0
            return SolveResult(SolveStatus.FAILED, None, wall, wall, 0, math.nan)
        stats = sol.solver.stats()
        wall = time.perf_counter() - wall0
        rs = stats.get("return_status", "")
        iters = int(stats.get("iter_count", 0))
        if rs in ("Solve_Succeeded",):
            status = SolveStatus.OPTIMAL
        elif rs in ("Solved_To_Acceptable_Level",):
            status = SolveStatus.INACCURATE
        elif "Infeasible" in rs:
            status = SolveStatus.INFEASIBLE
        else:
            status = SolveStatus.FAILED
        budget = rs in ("Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded")
        if status not in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE):
            return SolveResult(status, None, wall, wall, iters, math.nan, budget_exceeded=budget)
        xo = np.asarray(res["x"]).ravel()
        plan = self._plan(sol, xo, t0, fixed, dtau, start_applied)
        return SolveResult(status, plan, wall, wall, iters, float(res["f"]))

    def _bounds_and_guess(
        self, sol: _Solver, t0: float, s0: float, v0: float, fixed: FloatArray, dtau: FloatArray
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
        lbx[L["e"]] = 0.0 if self.settings.energy_at != "pantograph" else -np.inf
        lbx[L["d"]] = 0.0
        lbx[L["late"]] = lbx[L["early"]] = lbx[L["over"]] = lbx[L["under"]] = lbx[L["vover"]] = 0.0
        # the speed slacks are free only near a limit (within 0.5 m/s of the lowest one the
        # train meets in the time region and 10 s after it); elsewhere they are fixed at 0 and
        # IPOPT drops them: free everywhere they moved a planner's energy by 0.6 %
        reach = s0 + v0 * (self.n_cc * self.period_s + 10.0)
        low = float(self.track.speed_limit.minimum(np.array([s0]), np.array([reach]))[0])
        if v0 < low - self.settings.speed_margin_mps - 0.5:
            ubx[L["vover"]] = 0.0
        lbx[L["res"]] = 0.0
        lbx[L["rres"]] = 0.0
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
        t_nodes[n_cc + 1 :] = tq + h * np.cumsum(dtau)
        x0[L["h"]] = h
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
        sol: _Solver,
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
        keep = np.concatenate(([True], dtau > 0))  # drop collapsed tau nodes
        if foh and kt:
            keep[0] = False  # tau node 0 is the time region's last knot (continuity)
        tk, fk = t_tau[keep], F[keep]
        if foh:  # the signed force is linear between knots: a knot where it crosses zero
            cross = np.flatnonzero(fk[:-1] * fk[1:] < 0.0)
            tc = tk[cross] + (tk[cross + 1] - tk[cross]) * fk[cross] / (fk[cross] - fk[cross + 1])
            tk = np.insert(tk, cross + 1, tc)
            fk = np.insert(fk, cross + 1, 0.0)
        kt += list(tk)
        ktrk += list(np.maximum(fk, 0.0))
        kbrk += list(np.maximum(-fk, 0.0))
        keep[0] = True
        self._warm = _Warm(
            t_nodes=t_nodes[np.concatenate((np.ones(n_cc, bool), keep))],
            s=s[np.concatenate((np.ones(n_cc, bool), keep))],
            v=v[np.concatenate((np.ones(n_cc, bool), keep))],
            force_t=t_tau[keep],
            force=F[keep],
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

    def set_initial_guess(self, t_s: FloatArray, s_m: FloatArray, v_mps: FloatArray) -> None:
        """Start the next solve from this (t, s, v) trajectory with zero force (an open-loop
        plan's guess, e.g. the max-effort envelope slowed down to the running time)."""
        t, s, v = (np.asarray(x, dtype=float) for x in (t_s, s_m, v_mps))
        self._warm = _Warm(t, s, v, t, np.zeros(t.size), float(t[-1] - t[0]), float(t[-1]))


@dataclass
class ByBrakingMode:
    """Mode-dependent delays: the problem whose time region is the braking delay of the
    mode the train is in, chosen at each re-solve (braking from traction takes longer than
    braking from coasting)."""

    from_coasting: NonconvexFormulation
    from_traction: NonconvexFormulation

    @property
    def model(self) -> Train:
        return self.from_coasting.model

    @property
    def first_order_hold(self) -> bool:
        return self.from_coasting.first_order_hold

    def chosen(self, request: PlanRequest) -> NonconvexFormulation:
        long = request.braking_delay_s > self.from_coasting.model.braking_delay_s + 1e-9
        return self.from_traction if long else self.from_coasting

    def solve(self, request: PlanRequest) -> SolveResult:
        return self.chosen(request).solve(request)

    def set_mass(self, mass_kg: float) -> None:
        self.from_coasting.set_mass(mass_kg)
        self.from_traction.set_mass(mass_kg)
