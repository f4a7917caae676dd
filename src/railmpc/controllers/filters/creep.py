"""Creeping on to the stop after stopping short, as a command filter: it watches the
train come to rest, decides when a creep is due (:mod:`railmpc.controllers.creep` plans
it), drives the train while the creep runs, and says when the trip is over."""

from __future__ import annotations

import math

import numpy as np

from railmpc.controllers.creep import (
    CREEP_ACCEL_MPS2,
    ESTIMATE_WAIT_S,
    MAX_CREEPS,
    MIN_CREEP_M,
    REST_ESTIMATED_MPS,
    REST_RAW_MPS,
    REST_WAIT_S,
    SETTLE_S,
    STOP_WINDOW_M,
    STUCK_S,
    WINDOW_SIGMAS,
    CreepPlan,
    plan_creep,
)
from railmpc.controllers.final_approach import FinalApproach
from railmpc.estimation import KalmanEstimator
from railmpc.events import EventKind, Events
from railmpc.plant import Command, Measurement
from railmpc.predictor import Predictor


class CreepFilter:
    """Args:
    final_approach: the controller's final approach (the stop, and whether it is delay-aware).
    estimator: the controller's estimator (None: raw readings).
    period_s: T_S [s].
    rate_limit_n_per_s: the actuators' command rate limit (None: none).
    hold_brake_n: the braking that holds the train [N].
    """

    def __init__(
        self,
        final_approach: FinalApproach,
        estimator: KalmanEstimator | None,
        period_s: float,
        rate_limit_n_per_s: float | None,
        hold_brake_n: float,
    ) -> None:
        self.final_approach = final_approach
        self.estimator = estimator
        self.period_s = period_s
        self.rate_limit = rate_limit_n_per_s
        self.hold_brake_n = hold_brake_n
        self.creeps = 0  # creeps started after stopping short
        self.plan: CreepPlan | None = None
        self._accel = CREEP_ACCEL_MPS2  # the creep's acceleration (doubled after one that did not move)
        self._gain = 1.0  # how far the last creep went, per metre predicted
        self._failed = False  # no creep reaches the stop: stay where the train is
        self._rest_since = np.inf  # since when the train reads at rest
        self._rest_s: list[float] = []  # the positions read since then
        self.t_over = np.inf  # when the plan was first over
        self._moved = False  # the train has been seen running (faster than 1 m/s)
        self._y: Measurement | None = None  # the last (estimated) reading
        self.events = Events()

    # --- state
    def may_creep(self) -> bool:
        """A creep is possible: a delay-aware controller, a train that has run, and creeps
        left."""
        fa = self.final_approach
        return fa.enabled and (fa.final or self._moved) and self.creeps < MAX_CREEPS and not self._failed

    def creeping(self, t: float) -> bool:
        return self.plan is not None and t < self.plan.end_s

    def at_rest(self) -> bool:
        return self._rest_since < np.inf

    def settled(self, t: float) -> bool:
        return t - self._rest_since >= SETTLE_S - 1e-9

    def _rest_position(self) -> float:
        """Where the train rests: the estimate, or the mean of the raw readings since it
        came to rest (at rest the position is constant, so a raw sensor's noise averages
        out; an estimator has averaged it already)."""
        assert self._y is not None
        return self._y.s if self.estimator is not None else float(np.mean(self._rest_s))

    def _rest_sd(self) -> float:
        """The standard deviation of :meth:`_rest_position`: the estimator's own (its model
        lets the train drift under process noise, so at rest it overstates it), or that of
        the mean of the raw readings (nan with fewer than two)."""
        if self.estimator is not None:
            return math.sqrt(float(self.estimator.P[0, 0]))
        n = len(self._rest_s)
        return float(np.std(self._rest_s, ddof=1)) / math.sqrt(n) if n >= 2 else math.nan

    def short_at_rest(self) -> bool:
        """Short enough of the stop to creep on: more than the platform-door window less
        two standard deviations of the rest position (where the train may well be outside
        the window), and at least 0.1 m; with no spread known yet, the stop tolerance."""
        fa = self.final_approach
        sd = self._rest_sd()
        limit = fa.stop_tolerance_m if math.isnan(sd) else max(STOP_WINDOW_M - WINDOW_SIGMAS * sd, MIN_CREEP_M)
        return fa.destination_m - self._rest_position() > limit

    @property
    def failed(self) -> bool:
        """The train rests short of the stop and no creep will take it there: none planned
        reaches it, or the creeps ran out."""
        if self._failed:
            return True
        at_rest = self.at_rest() and self._y is not None
        return self.creeps >= MAX_CREEPS and at_rest and self.short_at_rest()

    def finished(self, t_last: float, plan_finished: bool) -> bool:
        """Whether the trip is over, given that the plan is (``plan_finished``): not while
        a creep runs or may yet be planned."""
        if self.creeping(t_last):
            return False
        if not self.may_creep():
            return plan_finished
        if self.at_rest():
            # at rest: decide on the estimate once it has settled
            return plan_finished and self.settled(t_last) and not self.short_at_rest()
        # not seen at rest. A raw sensor's noisy speed never reads so: do not wait long. An
        # estimate does once the train rests, and the plan may be over seconds before
        # that (its end predicted a delay ahead): waiting only 3 s ended a run 0.45 m
        # short, just as the train stopped and before its estimate read at rest
        wait = REST_WAIT_S if self.estimator is None else ESTIMATE_WAIT_S
        return plan_finished and t_last - self.t_over >= wait - 1e-9

    # --- each step
    def track_rest(self, y: Measurement, plan_done: bool) -> None:
        """Since when the train reads at rest (and its readings since), and when the plan
        was first over (``plan_done``: nothing left to plan, or the plan has ended)."""
        self._y = y
        self._moved = self._moved or y.v > 1.0
        rest_mps = REST_RAW_MPS if self.estimator is None else REST_ESTIMATED_MPS
        if y.v <= rest_mps and not self.creeping(y.t):  # a rest counts from the creep's end
            if self._rest_since == np.inf:
                self._rest_since, self._rest_s = y.t, []
            self._rest_s.append(y.s)
        else:
            self._rest_since = np.inf
        if self.t_over == np.inf and plan_done:
            self.t_over = y.t

    def consider(self, y: Measurement, predictor: Predictor, last: Command, stuck: bool) -> bool:
        """Plan a creep once the train has rested ``SETTLE_S`` short of the stop with no
        plan to move it (``stuck``: the plan is over, or the last re-plan failed: a
        position-domain plan cannot start and end at rest within one interval), or
        ``STUCK_S`` whatever its plan says. True if one was planned (after it the train is
        held)."""
        if not self.may_creep() or self.creeping(y.t) or not self.at_rest() or not self.short_at_rest():
            return False
        rested = y.t - self._rest_since
        if not ((stuck and rested >= SETTLE_S - 1e-9) or rested >= STUCK_S - 1e-9):
            return False
        s_rest = self._rest_position()
        dest = self.final_approach.destination_m
        self._learn_from_last()
        plan = plan_creep(
            predictor,
            y.t,
            s_rest,
            s_rest + (dest - s_rest) / self._gain,
            last,
            self.period_s,
            self.rate_limit,
            self.hold_brake_n,
            self._accel,
        )
        self._rest_since = np.inf  # a new rest is looked for after the creep
        if plan is None:
            self._failed = True
            self.events.add(y.t, EventKind.CREEP_FAILED)
            return False
        self.plan = plan
        self.creeps += 1
        self.events.add(y.t, EventKind.CREEP)
        return True

    def _learn_from_last(self) -> None:
        """The last creep went this share of the way the model predicted (a resistance the
        model underrates, say): aim this one as much further; if it did not move the train
        at all, pull twice as hard. A creep that the rest positions say went backwards did
        not: a train creeps forwards, and the estimate of a train at rest was still settling
        (the creeps aimed on such a measurement ended up to 0.6 m past the mark); nothing
        is learnt from it."""
        prev = self.plan
        if prev is None or prev.predicted_m - prev.start_m <= 0.05:
            return
        predicted = prev.predicted_m - prev.start_m
        gain = (self._rest_position() - prev.start_m) / predicted
        # trusted as far as the two rest positions behind it are: with a noisy sensor a
        # 0.3 m creep measured a third of its prediction, the next aimed three times as
        # far and ended 0.73 m past the stop (sd of the difference: sqrt(2) rest sd)
        sd = self._rest_sd()
        noise = 3.0 * math.sqrt(2.0) * (0.0 if math.isnan(sd) else sd)
        trust = predicted**2 / (predicted**2 + noise**2)
        if gain < 0.1 and trust > 0.9:
            self._accel *= 2.0
        elif gain > 0.0:
            self._gain = float(np.clip(1.0 + trust * (gain - 1.0), 0.25, 4.0))

    def apply(self, t: float, cmd: Command, last: Command) -> Command:
        """The creep's command at ``t`` while it runs, slewed as it was planned; ``cmd``
        otherwise."""
        if not self.creeping(t):
            return cmd
        assert self.plan is not None
        return self.plan.issued(t, last, self.rate_limit)
