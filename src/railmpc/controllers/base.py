"""What Algorithm 1 and Algorithm 2 share around their re-plans.

Both take the measurement through the optional estimator, decide whether a re-plan is
due (a node or milepost passed, the final approach, or no plan yet), tell the predictor
and the estimator every command issued, plan with the estimated mass, creep on to the
stop after stopping short of it (:mod:`railmpc.controllers.creep`), and report when the
trip is over. Each controller supplies where its plan ends, its plan's nodes, its
prediction horizon and its next trigger position.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Protocol

import numpy as np

from railmpc.controllers.creep import (
    CREEP_ACCEL_MPS2,
    ESTIMATE_WAIT_S,
    MAX_CREEPS,
    MIN_CREEP_M,
    REST_WAIT_S,
    SETTLE_S,
    STOP_WINDOW_M,
    STUCK_S,
    WINDOW_SIGMAS,
    CreepPlan,
    plan_creep,
)
from railmpc.controllers.fallback import (
    PLAN_POSITION_TOL_M,
    PLAN_SPEED_TOL_MPS,
    RETRY_S,
    FaultInjector,
    SafeStop,
)
from railmpc.controllers.final_approach import FinalApproach, left_plan
from railmpc.dynamics import KinematicState
from railmpc.formulations.base import NO_PLAN, SolveStatus
from railmpc.plant import Command, Measurement
from railmpc.records import SolveRecord

if TYPE_CHECKING:
    from railmpc.estimation import KalmanEstimator
    from railmpc.predictor import Predictor


FINISH_GRACE_S = 2.0  # the trip is over this long after the plan ends [s]


class _PlansWithMass(Protocol):
    def set_mass(self, mass_kg: float) -> None: ...


class ReplanningController:
    """Base of both controllers. They set ``predictor``, ``formulation``, ``estimator``,
    ``final_approach``, ``plan_over``, and ``_next_trigger`` (the position of the next
    node or milepost, updated by their ``_replan``)."""

    predictor: Predictor
    formulation: _PlansWithMass
    estimator: KalmanEstimator | None
    final_approach: FinalApproach
    plan_over: bool
    _next_trigger: float = -np.inf
    _t_last: float = -np.inf
    _last: Command
    period_s: float
    hold_brake_n: float
    rate_limit: float | None
    creeps: int = 0  # creeps started after stopping short
    _creep: CreepPlan | None = None
    _creep_accel: float = CREEP_ACCEL_MPS2  # the creep's acceleration (doubled after one that did not move)
    _creep_gain: float = 1.0  # how far the last creep went, per metre predicted
    _creep_failed: bool = False  # no creep reaches the stop: stay where the train is
    _rest_since: float = np.inf  # since when the train reads at rest
    _rest_s: list[float]  # the positions read since then
    _t_over: float = np.inf  # when the plan was first over
    _moved: bool = False  # the train has been seen running (faster than 1 m/s)
    _y_last: Measurement | None = None
    solves: list[SolveRecord]
    # --- failing re-solves (controllers.fallback); set by the builder
    faults: FaultInjector | None = None
    safe_stop: SafeStop | None = None
    _fails_in_row: int = 0  # re-solves that gave no plan since the last that did
    _in_fallback: bool = False
    _next_retry: float = -np.inf
    fallback_events: int = 0  # times the safe stop took over
    measurements_lost: int = 0  # NaN or missing readings, bridged by the model
    origin_m: float = 0.0  # where the trip starts
    _pending: tuple[float, Command] | None = None  # the command issued last, not yet followed

    # --- supplied by the controller
    def _plan_end_s(self) -> float | None:
        """When the current plan ends (None: no plan)."""
        raise NotImplementedError

    def _plan_nodes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The current plan's (t, s, v) nodes (None: no plan)."""
        raise NotImplementedError

    @property
    def _prediction_horizon_s(self) -> float:
        raise NotImplementedError

    @property
    def _reach_s(self) -> float:
        """How long a command issued now takes to act (the prediction horizon, unless a
        controller says otherwise)."""
        return self._prediction_horizon_s

    def _replan(self, y: Measurement) -> None:
        raise NotImplementedError

    @property
    def _channel_horizons(self) -> tuple[float, float]:
        """How long a traction and a braking command issued now take to act."""
        return self._prediction_horizon_s, self._prediction_horizon_s

    # --- shared
    @property
    def in_fallback(self) -> bool:
        """The safe stop drove the last step."""
        return self._in_fallback

    @property
    def estimates(self) -> list[tuple[float, float, float, float]]:
        """The estimator's (t, s, v, mass) at each step (empty without one)."""
        return [] if self.estimator is None else self.estimator.log

    @property
    def finished(self) -> bool:
        """Nothing left to plan, or the plan is over, and no creep under way or to come:
        the train is held where it is."""
        if self._creeping(self._t_last):
            return False
        end = self._plan_end_s()
        over = end is not None and self._t_last >= end + FINISH_GRACE_S
        normal = self.plan_over or over
        if not self._may_creep():
            return normal
        if self._rest_since < np.inf:
            # at rest: decide on the estimate once it has settled
            settled = self._t_last - self._rest_since >= SETTLE_S - 1e-9
            return normal and settled and not self._short_at_rest()
        # not seen at rest. A raw sensor's noisy speed never reads so: do not wait long. An
        # estimate does once the train rests, and the plan may be over seconds before
        # that (its end predicted a delay ahead): waiting only 3 s ended a run 0.45 m
        # short, just as the train stopped and before its estimate read at rest
        wait = REST_WAIT_S if self.estimator is None else ESTIMATE_WAIT_S
        return normal and self._t_last - self._t_over >= wait - 1e-9

    @property
    def creep_failed(self) -> bool:
        """The train rests short of the stop and no creep will take it there: none planned
        reaches it, or the creeps ran out."""
        if self._creep_failed:
            return True
        at_rest = self._rest_since < np.inf and self._y_last is not None
        return self.creeps >= MAX_CREEPS and at_rest and self._short_at_rest()

    # --- creeping on after stopping short
    def _may_creep(self) -> bool:
        """A creep is possible: a delay-aware controller, a train that has run, and creeps
        left."""
        fa = self.final_approach
        return fa.enabled and (fa.final or self._moved) and self.creeps < MAX_CREEPS and not self._creep_failed

    def _rest_position(self) -> float:
        """Where the train rests: the estimate, or the mean of the raw readings since it
        came to rest (at rest the position is constant, so a raw sensor's noise averages
        out; an estimator has averaged it already)."""
        assert self._y_last is not None
        return self._y_last.s if self.estimator is not None else float(np.mean(self._rest_s))

    def _rest_sd(self) -> float:
        """The standard deviation of :meth:`_rest_position`: the estimator's own (its model
        lets the train drift under process noise, so at rest it overstates it), or that of
        the mean of the raw readings (nan with fewer than two)."""
        if self.estimator is not None:
            return math.sqrt(float(self.estimator.P[0, 0]))
        n = len(self._rest_s)
        return float(np.std(self._rest_s, ddof=1)) / math.sqrt(n) if n >= 2 else math.nan

    def _short_at_rest(self) -> bool:
        """Short enough of the stop to creep on: more than the platform-door window less
        two standard deviations of the rest position (where the train may well be outside
        the window), and at least 0.1 m; with no spread known yet, the stop tolerance."""
        fa = self.final_approach
        sd = self._rest_sd()
        limit = fa.stop_tolerance_m if math.isnan(sd) else max(STOP_WINDOW_M - WINDOW_SIGMAS * sd, MIN_CREEP_M)
        return fa.destination_m - self._rest_position() > limit

    def _track_rest(self, y: Measurement) -> None:
        """Since when the train reads at rest (and its readings since), and when the plan
        was first over."""
        self._moved = self._moved or y.v > 1.0
        if y.v <= 0.05 and not self._creeping(y.t):  # a rest counts from the creep's end
            if self._rest_since == np.inf:
                self._rest_since, self._rest_s = y.t, []
            self._rest_s.append(y.s)
        else:
            self._rest_since = np.inf
        if self._t_over == np.inf and self._plan_done(y.t):
            self._t_over = y.t

    def _plan_done(self, t: float) -> bool:
        """Nothing left to plan, or the plan has ended by ``t``."""
        end = self._plan_end_s()
        return self.plan_over or (end is not None and t >= end)

    def _creeping(self, t: float) -> bool:
        return self._creep is not None and t < self._creep.end_s

    def _consider_creep(self, y: Measurement) -> None:
        """Plan a creep once the train has rested ``SETTLE_S`` short of the stop with no
        plan to move it (the plan is over, or the last re-plan failed: a position-domain
        plan cannot start and end at rest within one interval), or ``STUCK_S`` whatever
        its plan says."""
        if not self._may_creep() or self._creeping(y.t) or self._rest_since == np.inf or not self._short_at_rest():
            return
        rested = y.t - self._rest_since
        failed = bool(self.solves) and self.solves[-1].status in NO_PLAN
        stuck = self._plan_done(y.t) or failed
        if not ((stuck and rested >= SETTLE_S - 1e-9) or rested >= STUCK_S - 1e-9):
            return
        s_rest = self._rest_position()
        dest = self.final_approach.destination_m
        prev = self._creep
        if prev is not None and prev.predicted_m - prev.start_m > 0.05:
            # the last creep went this share of the way the model predicted (a resistance
            # the model underrates, say): aim this one as much further; if it did not
            # move the train at all, pull twice as hard
            predicted = prev.predicted_m - prev.start_m
            gain = (s_rest - prev.start_m) / predicted
            # trusted as far as the two rest positions behind it are: with a noisy sensor a
            # 0.3 m creep measured a third of its prediction, the next aimed three times as
            # far and ended 0.73 m past the stop (sd of the difference: sqrt(2) rest sd)
            sd = self._rest_sd()
            noise = 3.0 * math.sqrt(2.0) * (0.0 if math.isnan(sd) else sd)
            trust = predicted**2 / (predicted**2 + noise**2)
            if gain < 0.1 and trust > 0.9:
                self._creep_accel *= 2.0
            else:
                self._creep_gain = float(np.clip(1.0 + trust * (gain - 1.0), 0.25, 4.0))
        plan = plan_creep(
            self.predictor,
            y.t,
            s_rest,
            s_rest + (dest - s_rest) / self._creep_gain,
            self._last,
            self.period_s,
            self.rate_limit,
            self.hold_brake_n,
            self._creep_accel,
        )
        self._rest_since = np.inf  # a new rest is looked for after the creep
        if plan is None:
            self._creep_failed = True
            return
        self._creep = plan
        self.creeps += 1
        self.plan_over = True  # after the creep: hold the train

    def _creep_command(self, t: float) -> Command | None:
        """The creep's command at ``t``, slewed as the creep was planned (None: no creep
        under way)."""
        if not self._creeping(t):
            return None
        assert self._creep is not None
        return self._creep.issued(t, self._last, self.rate_limit)

    def _observe(self, y: Measurement) -> Measurement:
        """Take measurement ``y`` (through the estimator), re-plan if due; the state the
        controller works from."""
        self._flush()
        self._t_last = y.t
        if not (math.isfinite(y.s) and math.isfinite(y.v)):
            # a lost or NaN reading: the estimator predicts without a correction; without one,
            # the last state is rolled over the last period with the commands issued
            self.measurements_lost += 1
            if self.estimator is None:
                y = self._dead_reckoned(y.t)
        if self.estimator is not None:
            y = self.estimator.update(y)
        self._y_last = y
        fa = self.final_approach
        if fa.done(y):
            self.plan_over = True
        self._track_rest(y)
        self._consider_creep(y)
        if self._creeping(y.t):
            return y
        has_plan = self._plan_end_s() is not None
        due = y.s >= self._next_trigger or fa.due(y, self._off_plan_in_reach) or fa.retry(y, has_plan)
        retry = self._in_fallback and y.t >= self._next_retry - 1e-9
        if (due or retry) and not self.plan_over:
            if retry:
                self._next_retry = y.t + RETRY_S
            self._replan(y)
        return y

    def _dead_reckoned(self, t: float) -> Measurement:
        """The state at ``t`` rolled on from the last one used (the origin at rest before any)."""
        prev = self._y_last  # (still the last period's: this one's is being made)
        if prev is None:  # no reading yet: the train waits at the origin
            return Measurement(t, self.origin_m, 0.0)
        st = self.predictor.roll_last_period(prev)
        return Measurement(t, st.s, st.v)

    # --- failing re-solves
    def _injected_fault(self, y: Measurement, pred: KinematicState) -> bool:
        """Whether fault injection makes this re-solve fail (recorded as it would be)."""
        kind = None if self.faults is None else self.faults.draw()
        if kind is None:
            return False
        assert self.faults is not None
        status = SolveStatus.TIMEOUT if kind == "timeout" else SolveStatus.FAILED
        spent = self.faults.budget_s if kind == "timeout" else 0.0
        self.solves.append(SolveRecord(y.t, y.s, pred.t, pred.s, pred.v, status, spent, 0, math.nan, 0, True))
        self._solved(False)
        return True

    def _solved(self, ok: bool) -> None:
        """A re-solve gave a plan (``ok``) or none."""
        self._fails_in_row = 0 if ok else self._fails_in_row + 1

    def _plan_valid(self, y: Measurement) -> bool:
        """A plan still covers the rest of the trip: the commands issued now act before it
        ends, and the state predicted for then is near it."""
        nodes, end = self._plan_nodes(), self._plan_end_s()
        if nodes is None or end is None or y.t + self._reach_s >= end:
            return False
        pred = self.predictor.predict(y, self._prediction_horizon_s)
        t, s, v = nodes
        return (
            abs(pred.s - float(np.interp(pred.t, t, s))) <= PLAN_POSITION_TOL_M
            and abs(pred.v - float(np.interp(pred.t, t, v))) <= PLAN_SPEED_TOL_MPS
        )

    def _fallback_command(self, y: Measurement) -> Command | None:
        """The safe stop's command when the re-solves have failed and no valid plan is left
        (None: the plan drives)."""
        if self.safe_stop is None or self.plan_over or self._fails_in_row == 0 or self._creeping(y.t):
            self._in_fallback = False
            return None
        if self._plan_valid(y):
            self._in_fallback = False
            return None
        h_trk, h_brk = self._channel_horizons
        pred = self.predictor.predict(y, h_brk)
        at_trk = pred if h_trk == h_brk else self.predictor.predict(y, h_trk)
        if self.safe_stop.stop_m - pred.s < 0.3 and pred.v < 0.3:  # at the stop: hold, as a plan would
            self._in_fallback = False
            if y.v <= 0.05:  # and at rest there: nothing is left to plan
                self.plan_over = True
            return None
        if not self._in_fallback:
            self.fallback_events += 1
            self._next_retry = y.t + RETRY_S
        self._in_fallback = True
        return self.safe_stop.command(at_trk, pred)

    def _issued(self, t: float, cmd: Command) -> None:
        """``cmd`` was issued at ``t``: the predictor and the estimator follow it at the next
        step (or what :meth:`applied` says went out instead)."""
        self._flush()
        self._pending = (t, cmd)

    def applied(self, cmd: Command) -> None:
        """What went to the actuators instead of the last command (the overspeed guard
        overrode it): the predictor, the estimator and the rate limits follow this one."""
        if self._pending is not None:
            self._pending = (self._pending[0], cmd)
        self._last = cmd

    def _flush(self) -> None:
        """The predictor and the estimator follow the command last issued."""
        if self._pending is None:
            return
        t, cmd = self._pending
        self._pending = None
        self.predictor.record(t, cmd)
        if self.estimator is not None:
            self.estimator.record(t, cmd)

    def _use_estimated_mass(self) -> None:
        """Before a re-plan: predict with the estimated mass and plan with the planning
        mass (the estimate plus a margin of its uncertainty), if the mass is estimated."""
        if self.estimator is not None and self.estimator.settings.estimate_mass:
            self.predictor.set_mass(self.estimator.planning_mass_kg)
            self.formulation.set_mass(self.estimator.planning_mass_kg)

    def _off_plan_in_reach(self, y: Measurement) -> bool:
        """Off the plan, and a command issued now still acts before the plan ends (in the
        last delay before the stop a re-plan can change nothing)."""
        end = self._plan_end_s()
        if end is not None and y.t + self._reach_s >= end:
            return False
        return self._off_plan(y)

    def _off_plan(self, y: Measurement) -> bool:
        """Whether the state the predictor expects when a command issued now acts has
        left the current plan by more than 1 cm or 1 cm/s."""
        nodes = self._plan_nodes()
        if nodes is None:
            return True
        return left_plan(self.predictor.predict(y, self._prediction_horizon_s), *nodes)
