"""Algorithm 1 of the thesis: equal-delay EMPC with model-based delay compensation.

At every position node the train passes, the controller predicts the state at which a
command issued now will act (the predictor rolls the model over the commands still in
the delay buffers), re-solves the position-domain problem from that state, and then,
every control period T_S, issues the plan's force at ``t + delay`` (the time-mean of
the plan over the period the command will act). In ``ignore`` mode the predictor is
off: the plan starts at the measured state and is read at ``t``, as a controller that
does not know about the delay would.
"""

from __future__ import annotations

import math

import numpy as np

from railmpc.controllers.base import ReplanningController
from railmpc.controllers.final_approach import FinalApproach
from railmpc.delays import DelayMode
from railmpc.dynamics import KinematicState
from railmpc.estimation import KalmanEstimator
from railmpc.formulations.base import Formulation, Plan, SolveStatus
from railmpc.plant import Command, Measurement
from railmpc.predictor import Predictor
from railmpc.records import SolveRecord

__all__ = ["Algorithm1Controller", "DelayMode", "SolveRecord"]


class Algorithm1Controller(ReplanningController):
    """Args:
    formulation: plans from a predicted state to the stop.
    predictor: the delay compensator, with the controller's model of the train.
    delay_s: the (equal) actuation delay the controller assumes [s].
    nodes_m: the position nodes at which it re-plans.
    period_s: T_S [s].
    mode: compensate the delay, or ignore it.
    hold_brake_n: braking force [N] issued once the plan is over (holding the train).
    estimator: if set, plan from its estimate instead of the raw measurement (and, if
        it estimates the mass, with the estimated mass).
    stop_tolerance_m, final_replan_s: the final approach (:class:`FinalApproach`).
    stop_m: the stop, if the plans end short of it (``aim_short_m``; default: where
        they end).
    rate_limit_n_per_s: if set, the actuators are rate-limited: the plan (made with the
        same limit) is read as a ramp, each issued command being the plan's force at the end
        of the period it acts in, and each channel's issued command moves at most this much
        per second (a safety net; the predictor sees the commands as issued).
    """

    formulation: Formulation

    def __init__(
        self,
        formulation: Formulation,
        predictor: Predictor,
        delay_s: float,
        nodes_m: np.ndarray,
        period_s: float,
        mode: DelayMode,
        hold_brake_n: float,
        rate_limit_n_per_s: float | None = None,
        estimator: KalmanEstimator | None = None,
        final_replan_s: float = 0.25,
        stop_tolerance_m: float = 0.25,
        stop_m: float | None = None,
    ) -> None:
        self.estimator = estimator
        self.formulation = formulation
        self.rate_limit = rate_limit_n_per_s
        self._last = Command(0.0, 0.0)
        self.predictor = predictor
        self.delay_s = delay_s
        self.nodes = np.asarray(nodes_m, dtype=float)
        self.origin_m = float(self.nodes[0])
        self.period_s = period_s
        self.mode = mode
        self.final_approach = FinalApproach(
            float(self.nodes[-1]) if stop_m is None else stop_m,
            final_replan_s,
            stop_tolerance_m,
            mode is not DelayMode.IGNORE,
        )
        self.hold_brake_n = hold_brake_n
        self.plan: Plan | None = None
        self.plan_over = False  # nothing left to plan: hold the brake
        self.solves: list[SolveRecord] = []
        self.budget_exceeded = 0  # Clarabel runs without a budget here
        self._next_trigger = -np.inf  # the next node

    @property
    def horizon_s(self) -> float:
        return self.delay_s if self.mode is DelayMode.COMPENSATE else 0.0

    @property
    def _prediction_horizon_s(self) -> float:
        return self.horizon_s

    def _plan_end_s(self) -> float | None:
        return None if self.plan is None else float(self.plan.t_s[-1])

    def _plan_nodes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        p = self.plan
        return None if p is None else (p.t_s, p.s_m, p.v_mps)

    def step(self, y: Measurement) -> Command:
        """The command to issue at the measurement's time."""
        y = self._observe(y)
        tau = y.t + self.horizon_s
        if self.plan is None or self.plan_over:
            force = -self.hold_brake_n
        elif self.rate_limit is not None:
            # a rate-limited actuator ramps to its command over the period the command acts
            # in, so each command is the plan's force at the end of that period
            T = self.period_s
            force = self.plan.ramp_force(tau + T, after_end_n=-self.hold_brake_n)
            end = tau + T + force / self.rate_limit + 2 * T if force > 0.0 else -math.inf
            if force > 0.0 and self.plan.ramp_force(end, after_end_n=-self.hold_brake_n) <= 0.0:
                # on the plan's final traction ramp-down (traction would be off within the
                # time the ramp takes), traction runs one period early, so braking may start
                # in the period the plan starts it in instead of a period late (the channels
                # never overlap: braking waits for traction to be off), which could not be
                # made up with the ramp at its limit
                force = max(min(force, self.plan.ramp_force(tau + 2 * T, after_end_n=-self.hold_brake_n)), 0.0)
        else:
            force = self.plan.mean_force(tau, tau + self.period_s, after_end_n=-self.hold_brake_n)
        cmd = Command(max(force, 0.0), max(-force, 0.0))
        fallback = self._fallback_command(y)
        if fallback is not None:  # no valid plan left: the safe stop drives
            cmd = fallback
        if self.rate_limit is not None:
            cmd = cmd.slewed(self._last, self.rate_limit * self.period_s, exclusive=True)
        creep = self._creep_command(y.t)
        if creep is not None:  # creeping on to the stop after stopping short
            cmd = creep
        self._last = cmd
        self._issued(y.t, cmd)
        return cmd

    def _passed(self, y: Measurement, pred: KinematicState) -> None:
        """A re-plan was made (or tried) at ``y`` from ``pred``: the next node, and the final
        approach once the plan (from the predicted state) is the last interval alone, not
        when the train itself gets there a delay later."""
        ahead = self.nodes[self.nodes > y.s]
        self._next_trigger = float(ahead[0]) if ahead.size else np.inf
        self.final_approach.replanned(y.t, int(np.count_nonzero(self.nodes > pred.s)))

    def _replan(self, y: Measurement) -> None:
        self._use_estimated_mass()
        pred = self.predictor.predict(y, self.horizon_s)
        if self._injected_fault(y, pred):
            self._passed(y, pred)
            return
        if self.mode is DelayMode.COMPENSATE:  # the force the actuators will apply at pred.t
            acts = self.predictor.predicted_actuators
            trk, brk = acts.traction.applied, acts.braking.applied
        else:  # a delay-blind controller believes its last command is applied
            trk, brk = self._last.traction_n, self._last.braking_n
        # the train exerts at most its envelope, whatever the traction channel is at
        trk = min(trk, float(self.predictor.model.traction.max_force(np.array([pred.v]))[0]))
        applied = trk - brk
        res = self.formulation.solve(pred.t, pred.s, pred.v, start_force_n=applied)
        self._passed(y, pred)
        self.solves.append(SolveRecord.of(y, pred, res, 0 if res.plan is None else int(res.plan.s_m.size)))
        self._solved(res.ok or res.status is SolveStatus.NOTHING_TO_PLAN)
        if res.status is SolveStatus.NOTHING_TO_PLAN:
            self.plan_over = True
        elif res.ok:
            self.plan = res.plan
        # on failure the last good plan stays in force (it is read further along in time)
