"""The EMPC controller: one loop for Algorithms 1 and 2 and their baselines.

Every control period it takes the measurement (through the optional estimator; a lost
reading is bridged by the model), re-plans when a trigger says so (a node or milepost
passed, the final approach, a retry while the safe stop drives), reads the plan at the
times a command issued now will act (a :mod:`plan reader <railmpc.controllers.readers>`),
and passes the command through its filters in order: the safe stop, the rate limit, the
creep. The predictor and the estimator follow each command at the next step, from the
loop's command history (:mod:`railmpc.history`: what went out instead, when the guard or
the interlock changed it); an equalising padding, part of the equalised actuator
the model describes, comes after that.

A re-plan asks the formulation for a plan from the state the predictor expects when a
command issued now first acts (:class:`railmpc.formulations.base.PlanRequest`).
Algorithm 1 is this loop with the convex formulation and an interval reader; Algorithm 2
with the nonconvex formulation and a channel reader (:mod:`railmpc.controllers.algorithm1`,
:mod:`railmpc.controllers.algorithm2`).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from railmpc.controllers.fallback import PLAN_POSITION_TOL_M, PLAN_SPEED_TOL_MPS, FaultInjector, FaultKind
from railmpc.controllers.filters.creep import CreepFilter
from railmpc.controllers.filters.padding import Padding
from railmpc.controllers.filters.rate_limit import RateLimit
from railmpc.controllers.filters.safe_stop import SafeStopFilter
from railmpc.controllers.final_approach import FinalApproach, left_plan
from railmpc.controllers.latency import NO_LATENCY, ComputeLatency, LatencyMode
from railmpc.controllers.readers import PlanReader
from railmpc.controllers.worker import SolveWorker, forking_available
from railmpc.delays import DelaySplit
from railmpc.dynamics import KinematicState
from railmpc.estimation import KalmanEstimator
from railmpc.events import EventKind, Events, merged
from railmpc.formulations.base import NO_PLAN, Formulation, Plan, PlanRequest, SolveResult, SolveStatus, TimePlan
from railmpc.history import CommandHistory
from railmpc.plant import Command, Measurement
from railmpc.predictor import Predictor
from railmpc.records import SolveRecord

FINISH_GRACE_S = 2.0  # the trip is over this long after the plan ends [s]
STOPPED_MPS = 0.05  # a predicted train slower than this is taken to be at rest (FinalApproach.done)


class EmpcController:
    """Args:
    formulation: plans from a predicted state to the stop.
    predictor: the delay compensator, with the controller's model of the train (its delays
        are the delays the controller assumes).
    reader: reads the command to issue from a plan.
    triggers_m: the positions (nodes or mileposts) at which it re-plans.
    period_s: T_S [s].
    hold_brake_n: braking [N] issued once the plan is over (holding the train).
    final_approach: re-plans on time near the stop, and when the trip is done.
    blind: the delay-blind baseline: no prediction, both channels read now, and its last
        command believed applied.
    estimator: if set, plan from its estimate instead of the raw measurement (and, if it
        estimates the mass, with the estimated mass).
    rate_limit: if set, each channel's issued command moves at most this fast.
    safe_stop: if set, drives the train when the re-solves fail and no valid plan is left.
    faults: if set, makes a share of the re-solves fail (fault injection).
    padding: if set, delays the shorter channel to the longer delay (equalising).
    comfort_stop: a re-plan with nothing left to plan while the train is predicted still
        moving leaves the last plan in force (its reader brakes past its end as it ends,
        see ``IntervalReader``) instead of holding the train at once: the holding brake
        then comes when the train rests at the stop, not in its last moments of motion.
    latency: the computing latency a re-plan is charged and its deadline
        (:mod:`railmpc.controllers.latency`); default none. In the real-time mode the
        re-solves run in a worker process, abandoned at their deadlines
        (:mod:`railmpc.controllers.worker`).
    """

    def __init__(
        self,
        formulation: Formulation,
        predictor: Predictor,
        reader: PlanReader,
        triggers_m: np.ndarray,
        period_s: float,
        hold_brake_n: float,
        final_approach: FinalApproach,
        blind: bool,
        estimator: KalmanEstimator | None = None,
        rate_limit: RateLimit | None = None,
        safe_stop: SafeStopFilter | None = None,
        faults: FaultInjector | None = None,
        padding: Padding | None = None,
        comfort_stop: bool = False,
        latency: ComputeLatency = NO_LATENCY,
    ) -> None:
        real_time = latency.mode is LatencyMode.MEASURED and forking_available()
        if latency.mode is LatencyMode.MEASURED and not real_time:
            warnings.warn(
                "compute_latency = 'measured' without fork: the re-solves run in this process, and a deadline "
                "holds only between solver iterations",
                RuntimeWarning,
                stacklevel=2,
            )
        self.formulation: Formulation = SolveWorker(formulation) if real_time else formulation
        self.comfort_stop = comfort_stop
        self.latency = latency
        # a re-plan still computing: (the time its plan takes over, its result, the speed
        # it predicted for its start)
        self._pending: tuple[float, SolveResult, float] | None = None
        self.predictor = predictor
        self.reader = reader
        self.triggers = np.asarray(triggers_m, dtype=float)
        self.origin_m = float(self.triggers[0])
        self.period_s = period_s
        self.hold_brake_n = hold_brake_n
        self.final_approach = final_approach
        self.blind = blind
        split = DelaySplit.of(predictor.model, period_s)
        self.delays = split.blind() if blind else split  # the delays it assumes
        self.estimator = estimator
        self.rate_limit = rate_limit
        self.safe_stop = safe_stop
        self.faults = faults
        self.padding = padding
        mu = None if rate_limit is None else rate_limit.rate_n_per_s
        self.creep = CreepFilter(final_approach, estimator, period_s, mu, hold_brake_n)
        self.plan: Plan | TimePlan | None = None
        self.plan_over = False  # nothing left to plan: hold the brake
        self.solves: list[SolveRecord] = []
        self._events = Events()  # its own: re-solves and readings (the filters keep theirs)
        self.last = Command(0.0, 0.0)  # the last command issued (or what went out instead)
        self._next_trigger = -np.inf
        self._t_last = -np.inf
        self._y_last: Measurement | None = None
        self._issued: tuple[float, Command] | None = None  # the command issued last (before any padding)
        self._read = 0  # the entries of the command history it has followed

    # --- the delays it assumes
    @property
    def traction_delay_s(self) -> float:
        return self.delays.traction_s

    @property
    def braking_delay_s(self) -> float:
        """The delay of a braking command issued now: with mode-dependent delays, that of
        the mode it switches from, or longer while a command of a slower episode is still on
        its way (the predictor's mirror of the delay lines knows)."""
        if self.blind:
            return 0.0
        acts = self.predictor.actuators
        return acts.braking.arrival_delay(self._t_last, 1.0, acts.traction)

    @property
    def prediction_horizon_s(self) -> float:
        """How far ahead it predicts: the shorter delay (both channels' commands are known
        until then)."""
        return self.delays.shorter_s

    @property
    def reach_s(self) -> float:
        """How long until a command issued now acts on both channels (braking, the channel
        that stops the train, only after its own delay)."""
        return max(self.traction_delay_s, self.braking_delay_s)

    # --- what the loop reads
    @property
    def events(self) -> Events:
        parts = [self._events, self.creep.events]
        if self.safe_stop is not None:
            parts.append(self.safe_stop.events)
        return merged(*parts)

    @property
    def in_fallback(self) -> bool:
        """The safe stop drove the last step."""
        return self.safe_stop is not None and self.safe_stop.active

    @property
    def estimates(self) -> list[tuple[float, float, float, float]]:
        """The estimator's (t, s, v, mass) at each step (empty without one)."""
        return [] if self.estimator is None else self.estimator.log

    @property
    def finished(self) -> bool:
        """Nothing left to plan, or the plan is over, and no creep under way or to come:
        the train is held where it is."""
        end = self._plan_end_s()
        over = end is not None and self._t_last >= end + FINISH_GRACE_S
        return self.creep.finished(self._t_last, self.plan_over or over)

    def close(self) -> None:
        """The run is over: a train left short of the stop with no creep to take it there
        is an event; the worker process, if any, is stopped."""
        if self.creep.failed and not self.creep.events.number(EventKind.CREEP_FAILED):
            self.creep.events.add(self._t_last, EventKind.CREEP_FAILED)
        if isinstance(self.formulation, SolveWorker):
            self.formulation.close()

    # --- each period
    def step(self, y: Measurement, history: CommandHistory) -> Command:
        """The command to issue at the measurement's time, ``history`` saying what went out
        so far."""
        self._follow(history)
        y = self._observe(y)
        self._take_pending(y.t)
        cmd = self._read_plan(y.t)
        fallback = self._safe_stop_command(y)
        if fallback is not None:  # no valid plan left: the safe stop drives
            cmd = fallback
        if self.rate_limit is not None:
            cmd = self.rate_limit.apply(cmd, self.last)
        cmd = self.creep.apply(y.t, cmd, self.last)  # creeping on to the stop after stopping short
        self.last = cmd
        self._issued = (y.t, cmd)
        return cmd if self.padding is None else self.padding.apply(cmd)

    def _observe(self, y: Measurement) -> Measurement:
        """Take measurement ``y`` (through the estimator), re-plan if due; the state the
        controller works from."""
        self._t_last = y.t
        if not (math.isfinite(y.s) and math.isfinite(y.v)):
            # a lost or NaN reading: the estimator predicts without a correction; without one,
            # the last state is rolled over the last period with the commands issued
            self._events.add(y.t, EventKind.MEASUREMENT_LOST)
            if self.estimator is None:
                y = self._dead_reckoned(y.t)
        if self.estimator is not None:
            y = self.estimator.update(y)
        self._y_last = y
        fa = self.final_approach
        if fa.done(y):
            self.plan_over = True
        self.creep.track_rest(y, self._plan_done(y.t))
        failed = bool(self.solves) and self.solves[-1].status in NO_PLAN
        if self.creep.consider(y, self.predictor, self.last, self._plan_done(y.t) or failed):
            self.plan_over = True  # after the creep: hold the train
        if self.creep.creeping(y.t):
            return y
        has_plan = self._plan_end_s() is not None
        due = y.s >= self._next_trigger or fa.due(y, self._off_plan_in_reach) or fa.retry(y, has_plan)
        retry = self.safe_stop is not None and self.safe_stop.retry_due(y.t)
        if (due or retry) and not self.plan_over and self._pending is None:
            if retry:
                assert self.safe_stop is not None
                self.safe_stop.retried(y.t)
            self._replan(y)
        return y

    # --- re-plans
    def _replan(self, y: Measurement) -> None:
        self._use_estimated_mass()
        latency = self._charged(y)
        upcoming = self._upcoming(y.t, latency.periods)
        pred = self.predictor.predict(y, self.prediction_horizon_s, upcoming)
        ahead = self.triggers[self.triggers > y.s]
        self._next_trigger = float(ahead[0]) if ahead.size else np.inf
        # the final approach starts once the plan (from the predicted state) is the last
        # interval alone, not when the train itself gets there a delay later
        self.final_approach.replanned(y.t, int(np.count_nonzero(self.triggers > pred.s)))
        if self._injected_fault(y, pred):
            return
        request = self._request(pred, int(ahead.size), upcoming, latency.wall_deadline_s)
        if self.plan is None and self.latency.mode is LatencyMode.MEASURED:
            self.formulation.prepare_run(request)  # the problems of every size the run meets
        res = self.formulation.solve(request)
        if res.budget_exceeded:
            self._events.add(y.t, EventKind.BUDGET_EXCEEDED)
        if res.braking_held:
            self._events.add(y.t, EventKind.BRAKING_HELD)
        overrun = latency.overrun_s(res)
        if overrun > 0.0:  # past its deadline: abandoned, the plan in force goes on
            self._events.add(y.t, EventKind.DEADLINE_MISS)
        elif res.status in NO_PLAN:
            self._events.add(y.t, EventKind.SOLVE_FAILED)
        nodes = 0 if res.plan is None else int(res.plan.nodes[0].size)
        self.solves.append(SolveRecord.of(y, pred, res, nodes, overrun, request.deadline_s))
        if overrun > 0.0:
            self._solved(False)
        elif upcoming:
            self._pending = (y.t + len(upcoming) * self.period_s, res, pred.v)
        else:
            self._take(res, pred.v)

    def _charged(self, y: Measurement) -> ComputeLatency:
        """The latency a re-plan at ``y`` is charged: none for the departure plan (no plan
        yet and the train at rest: it is computed while the train waits at the platform,
        as an ATO unit plans during the dwell), the loop's otherwise."""
        if self.plan is None and y.v <= STOPPED_MPS:
            return NO_LATENCY
        return self.latency

    def _upcoming(self, t: float, periods: int) -> list[Command]:
        """The commands issued over the ``periods`` a re-plan started at ``t`` computes (its
        latency): read from the plan in force as :meth:`step` would (the holding brake
        without one), rate limited; the creep and the safe stop are not foreseen."""
        out: list[Command] = []
        last = self.last
        for i in range(periods):
            ti = t + i * self.period_s
            cmd = self._read_plan(ti)
            if self.rate_limit is not None:
                cmd = self.rate_limit.apply(cmd, last)
            out.append(cmd)
            last = cmd
        return out

    def _read_plan(self, t: float) -> Command:
        """The plan's command for issue at ``t`` (the holding brake without a plan, or once
        it is over)."""
        if self.plan is None or self.plan_over:
            return Command(0.0, self.hold_brake_n)
        return self.reader.command(self.plan, t, self.traction_delay_s, self.braking_delay_s)

    def _take_pending(self, t: float) -> None:
        """The re-plan still computing takes over once its latency has passed."""
        if self._pending is not None and t >= self._pending[0] - 1e-9:
            _, res, v_pred = self._pending
            self._pending = None
            self._take(res, v_pred)

    def _take(self, res: SolveResult, v_pred: float) -> None:
        """A re-solve's result takes over (``v_pred``: the speed it predicted for its
        start): its plan, or nothing left to plan, or (on failure) the last good plan stays
        in force."""
        self._solved(res.ok or res.status is SolveStatus.NOTHING_TO_PLAN)
        if res.status is SolveStatus.NOTHING_TO_PLAN:
            self.plan_over = not (self.comfort_stop and self.plan is not None and v_pred > STOPPED_MPS)
        elif res.ok:
            self.plan = res.plan
        # on failure the last good plan stays in force (it is read further along in time)

    def _request(
        self, pred: KinematicState, intervals_ahead: int, upcoming: list[Command], deadline_s: float | None
    ) -> PlanRequest:
        """The re-plan from ``pred``: the actuators as predicted then, or, for the
        delay-blind baseline, its last command, believed applied (the last of the
        ``upcoming`` ones issued while it computes, if any); ``deadline_s``: its wall-clock
        limit (None: none)."""
        acts = self.predictor.predicted_actuators
        trk, brk = acts.traction.applied, acts.braking.applied
        last = upcoming[-1] if upcoming else self.last
        if self.blind:
            trk, brk = last.traction_n, last.braking_n
        return PlanRequest(
            pred.t,
            pred.s,
            pred.v,
            trk,
            brk,
            last,
            None if self.blind else self.predictor.committed_actuators,
            intervals_ahead,
            self.braking_delay_s,
            deadline_s,
            None if self.blind else self.predictor.predicted_actuators,
        )

    def _injected_fault(self, y: Measurement, pred: KinematicState) -> bool:
        """Whether fault injection makes this re-solve fail (recorded as it would be)."""
        kind = None if self.faults is None else self.faults.draw()
        if kind is None:
            return False
        assert self.faults is not None
        timeout = kind == FaultKind.TIMEOUT
        status = SolveStatus.TIMEOUT if timeout else SolveStatus.FAILED
        spent = self.faults.budget_s if timeout else 0.0
        self.solves.append(SolveRecord(y.t, y.s, pred.t, pred.s, pred.v, status, spent, 0, math.nan, 0, True))
        self._events.add(y.t, EventKind.INJECTED_FAULT)
        self._solved(False)
        return True

    def _solved(self, ok: bool) -> None:
        if self.safe_stop is not None:
            self.safe_stop.solved(ok)

    def _use_estimated_mass(self) -> None:
        """Before a re-plan: predict with the estimated mass and plan with the planning
        mass (the estimate plus a margin of its uncertainty), if the mass is estimated."""
        if self.estimator is not None and self.estimator.settings.estimate_mass:
            self.predictor.set_mass(self.estimator.planning_mass_kg)
            self.formulation.set_mass(self.estimator.planning_mass_kg)

    # --- the plan
    def _plan_end_s(self) -> float | None:
        return None if self.plan is None else self.plan.end_s

    def _plan_done(self, t: float) -> bool:
        """Nothing left to plan, or the plan has ended by ``t``."""
        end = self._plan_end_s()
        return self.plan_over or (end is not None and t >= end)

    def _plan_valid(self, y: Measurement) -> bool:
        """A plan still covers the rest of the trip: the commands issued now act before it
        ends, and the state predicted for then is near it."""
        end = self._plan_end_s()
        if self.plan is None or end is None or y.t + self.reach_s >= end:
            return False
        pred = self.predictor.predict(y, self.prediction_horizon_s)
        t, s, v = self.plan.nodes
        return (
            abs(pred.s - float(np.interp(pred.t, t, s))) <= PLAN_POSITION_TOL_M
            and abs(pred.v - float(np.interp(pred.t, t, v))) <= PLAN_SPEED_TOL_MPS
        )

    def _off_plan_in_reach(self, y: Measurement) -> bool:
        """Off the plan, and a command issued now still acts before the plan ends (in the
        last delay before the stop a re-plan can change nothing)."""
        end = self._plan_end_s()
        if end is not None and y.t + self.reach_s >= end:
            return False
        if self.plan is None:
            return True
        return left_plan(self.predictor.predict(y, self.prediction_horizon_s), *self.plan.nodes)

    def _safe_stop_command(self, y: Measurement) -> Command | None:
        """The safe stop's command when the re-solves have failed and no valid plan is left
        (None: the plan drives)."""
        ss = self.safe_stop
        if ss is None:
            return None
        if not ss.may_act(self.plan_over, self.creep.creeping(y.t)) or self._plan_valid(y):
            ss.idle()
            return None
        cmd = ss.command(y, self.predictor, (self.traction_delay_s, self.braking_delay_s))
        if cmd is None and y.v <= 0.05:  # held at the stop, at rest: nothing is left to plan
            self.plan_over = True
        return cmd

    # --- what the predictor and the estimator follow
    def _follow(self, history: CommandHistory) -> None:
        """The predictor and the estimator follow the command issued last, or what went out
        instead when the guard or the interlock changed it (then the rate limits start from
        that too; with a padding, that is approximate for the padded channel: the model's
        equalised actuator sees it as issued now)."""
        for entry in history.since(self._read):
            if self._issued is None:
                continue
            t, cmd = self._issued
            self._issued = None
            if entry.overridden:
                cmd = self.last = entry.sent
            self.predictor.record(t, cmd)
            if self.estimator is not None:
                self.estimator.record(t, cmd)
        self._read = len(history)

    def _dead_reckoned(self, t: float) -> Measurement:
        """The state at ``t`` rolled on from the last one used (the origin at rest before any)."""
        prev = self._y_last  # (still the last period's: this one's is being made)
        if prev is None:  # no reading yet: the train waits at the origin
            return Measurement(t, self.origin_m, 0.0)
        st = self.predictor.roll_last_period(prev)
        return Measurement(t, st.s, st.v)
