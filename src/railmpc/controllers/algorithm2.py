"""Algorithm 2 of the thesis: EMPC for unequal traction and braking delays.

At every milepost the controller predicts the state over the *shorter* delay (both
buffers known), takes the longer-delay channel's buffered commands as fixed over the
time region, and re-solves the nonconvex problem (:mod:`railmpc.formulations.nonconvex`).
Every T_S it issues each channel's plan value at ``t + that channel's delay`` (the value
at the middle of the period in which the command will act, or at its end when the
actuators are rate-limited and ramp to each command). In ``ignore`` mode the
delays are unknown to it: the plan starts at the measured state, with no time region,
and both channels are read at ``t``.
"""

from __future__ import annotations

import math

import numpy as np

from railmpc.controllers.base import ReplanningController
from railmpc.controllers.final_approach import FinalApproach
from railmpc.delays import DelayMode
from railmpc.estimation import KalmanEstimator
from railmpc.formulations.base import SolveStatus
from railmpc.formulations.nonconvex import NonconvexFormulation, TimePlan
from railmpc.plant import Command, Measurement
from railmpc.predictor import Predictor
from railmpc.records import SolveRecord


class Algorithm2Controller(ReplanningController):
    """Args:
    formulation: the nonconvex problem (its ``n_cc`` and free channel match the delays).
    predictor: with the controller's model; its actuator mirror holds both buffers.
    traction_delay_s, braking_delay_s: the delays the controller assumes [s].
    mileposts_m: positions at which it re-plans (the thesis uses 201 over the trip).
    period_s: T_S [s].
    mode: compensate or ignore.
    hold_brake_n: braking [N] once the plan is over.
    min_tau_intervals: the floor on the number of tau intervals.
    estimator: if set, plan from its estimate instead of the raw measurement (and, if
        it estimates the mass, with the estimated mass).
    stop_tolerance_m, final_replan_s: the final approach (:class:`FinalApproach`).
    stop_m: the stop, if the plans end short of it (``aim_short_m``; default: where
        they end).
    """

    formulation: NonconvexFormulation

    def __init__(
        self,
        formulation: NonconvexFormulation,
        predictor: Predictor,
        traction_delay_s: float,
        braking_delay_s: float,
        mileposts_m: np.ndarray,
        period_s: float,
        mode: DelayMode,
        hold_brake_n: float,
        min_tau_intervals: int = 25,
        estimator: KalmanEstimator | None = None,
        final_replan_s: float = 0.25,
        stop_tolerance_m: float = 0.25,
        stop_m: float | None = None,
    ) -> None:
        self.estimator = estimator
        self.formulation = formulation
        self._from_coasting = formulation
        self.min_tau_intervals = min_tau_intervals
        self.predictor = predictor
        self.mode = mode
        self.final_approach = FinalApproach(
            float(np.asarray(mileposts_m)[-1]) if stop_m is None else stop_m,
            final_replan_s,
            stop_tolerance_m,
            mode is not DelayMode.IGNORE,
        )
        blind = mode is DelayMode.IGNORE
        self.d_trk = 0.0 if blind else traction_delay_s
        self._d_brk = 0.0 if blind else braking_delay_s
        self.d_min = min(self.d_trk, self._d_brk)
        # with mode-dependent delays (the model's braking channel a ModeChannel): the problem
        # for braking from traction (its longer time region), chosen at each re-solve
        self.from_traction: NonconvexFormulation | None = None
        self.mileposts = np.asarray(mileposts_m, dtype=float)
        self.origin_m = float(self.mileposts[0])
        self.period_s = period_s
        self.hold_brake_n = hold_brake_n
        self.plan: TimePlan | None = None
        self.plan_over = False
        self.solves: list[SolveRecord] = []
        self.budget_exceeded = 0
        self._next_trigger = -np.inf  # the next milepost
        self._last = Command(0.0, 0.0)
        self.rate_limit = formulation.model.command_rate_limit_n_per_s

    @property
    def d_brk(self) -> float:
        """The braking delay of a braking command issued now: with mode-dependent delays,
        that of the mode it switches from (the predictor's mirror of the delay lines knows)."""
        if self.mode is DelayMode.IGNORE:
            return 0.0
        acts = self.predictor.actuators
        return acts.braking.delay_for(1.0, acts.traction)

    @property
    def _prediction_horizon_s(self) -> float:
        return self.d_min

    @property
    def _reach_s(self) -> float:
        # braking, the channel that stops the train, acts only after its own delay
        return max(self.d_trk, self.d_brk)

    def _choose_formulation(self) -> None:
        """Before a re-solve: the problem whose time region is the braking delay of the
        mode the train is in (braking from traction takes longer)."""
        if self.from_traction is None:
            return
        long = self.d_brk > self._d_brk + 1e-9
        self.formulation = self.from_traction if long else self._from_coasting

    @property
    def _channel_horizons(self) -> tuple[float, float]:
        return self.d_trk, self.d_brk

    def _plan_end_s(self) -> float | None:
        return None if self.plan is None else float(self.plan.knots_t[-1])

    def _plan_nodes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        p = self.plan
        return None if p is None else (p.t_nodes, p.s_m, p.v_mps)

    def step(self, y: Measurement) -> Command:
        y = self._observe(y)
        if self.plan is None or self.plan_over:
            cmd = Command(0.0, self.hold_brake_n)
        else:
            # a held command is read at the middle of the period it acts in; a rate-limited
            # actuator reaches its command at the end of that period
            lead = self.period_s if self.formulation.first_order_hold else 0.5 * self.period_s
            trk = self.plan.sample(y.t + self.d_trk + lead, "traction")
            brk = self.plan.sample(y.t + self.d_brk + lead, "braking")
            if self.formulation.first_order_hold:
                T = self.period_s
                # on the plan's final traction ramp-down (traction would be off within the
                # time the ramp takes), traction runs one period early (see
                # Algorithm1Controller.step): braking can then start when the plan starts it
                # without the two ramps overlapping in that period (without it the min-time
                # runs had both on together for 0.05-0.07 s)
                t_a, mu = y.t + self.d_trk + T, self.rate_limit or math.inf
                if trk > 0.0 and self.plan.sample(t_a + trk / mu + 2 * T, "traction") <= 0.0:
                    trk = min(trk, self.plan.sample(t_a + T, "traction"))
                # a rate-limited actuator ramps over the period its command acts in: start a
                # channel only once the other is off at the start of that period, so the two
                # ramps never overlap where the plan's force crosses zero
                t_b = y.t + self.d_brk
                trk_then = min(self.plan.sample(t_b, "traction"), self.plan.sample(t_b + T, "traction"))
                if brk > 0.0 and trk_then > 0.0:
                    brk = 0.0
                if trk > 0.0 and self.plan.sample(y.t + self.d_trk, "braking") > 0.0:
                    trk = 0.0
            if y.t + self.d_brk + lead >= self.plan.knots_t[-1]:
                brk = self.hold_brake_n  # past the plan: hold the train
            cmd = Command(max(trk, 0.0), max(brk, 0.0))
        fallback = self._fallback_command(y)
        if fallback is not None:  # no valid plan left: the safe stop drives
            cmd = fallback
        if self.rate_limit is not None:  # a safety net: the plans respect the limits already
            cmd = cmd.slewed(self._last, self.rate_limit * self.period_s, exclusive=False)
        creep = self._creep_command(y.t)
        if creep is not None:  # creeping on to the stop after stopping short
            cmd = creep
        self._issued(y.t, cmd)
        self._last = cmd
        return cmd

    def _fixed_buffer(self, t_pred: float) -> np.ndarray:
        """The longer-delay channel's commands acting over the time region."""
        f = self.formulation
        n_cc, T = f.n_cc, self.period_s
        ch = self.predictor.actuators.braking if f.free_channel == "traction" else self.predictor.actuators.traction
        out = np.zeros(n_cc)
        pending = ch.pending()
        for j in range(n_cc):
            tj = t_pred + (j + 0.5) * T
            val = ch.target
            for arrival, value in pending:
                if arrival <= tj:
                    val = value
            out[j] = val
        return out

    def _replan(self, y: Measurement) -> None:
        self._choose_formulation()
        self._use_estimated_mass()
        pred = self.predictor.predict(y, self.d_min)
        ahead = self.mileposts[self.mileposts > y.s]
        self._next_trigger = float(ahead[0]) if ahead.size else np.inf
        # the final approach starts once the plan (from the predicted state) is the last
        # interval alone, not when the train itself gets there a delay later
        self.final_approach.replanned(y.t, int(np.count_nonzero(self.mileposts > pred.s)))
        if self._injected_fault(y, pred):
            return
        # the thesis uses one tau interval per remaining milepost; near the stop that leaves
        # a handful of first-order-hold pieces for the whole braking manoeuvre, too coarse
        # to represent ramp-off / ramp-on / hold, so the count has a floor
        n_tau = max(int(ahead.size), self.min_tau_intervals)
        f = self.formulation
        fixed = self._fixed_buffer(pred.t) if f.n_cc else np.zeros(0)
        last_free = self._last.traction_n if f.free_channel == "traction" else self._last.braking_n
        acts = self.predictor.predicted_actuators
        start = (acts.traction.applied, acts.braking.applied)
        res = f.solve(pred.t, pred.s, pred.v, n_tau, fixed, last_free, start)
        if res.budget_exceeded:
            self.budget_exceeded += 1
        self.solves.append(SolveRecord.of(y, pred, res, 0 if res.plan is None else int(res.plan.t_nodes.size)))
        self._solved(res.ok or res.status is SolveStatus.NOTHING_TO_PLAN)
        if res.status is SolveStatus.NOTHING_TO_PLAN:
            self.plan_over = True
        elif res.ok:
            self.plan = res.plan
