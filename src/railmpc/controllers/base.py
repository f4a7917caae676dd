"""What Algorithm 1 and Algorithm 2 share around their re-plans.

Both take the measurement through the optional estimator, decide whether a re-plan is
due (a node or milepost passed, the final approach, or no plan yet), tell the predictor
and the estimator every command issued, plan with the estimated mass, and report when
the trip is over. Each controller supplies where its plan ends, its plan's nodes, its
prediction horizon and its next trigger position.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from railmpc.controllers.final_approach import FinalApproach, left_plan
from railmpc.plant import Command, Measurement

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

    # --- shared
    @property
    def estimates(self) -> list[tuple[float, float, float, float]]:
        """The estimator's (t, s, v, mass) at each step (empty without one)."""
        return [] if self.estimator is None else self.estimator.log

    @property
    def finished(self) -> bool:
        """Nothing left to plan, or the plan is over: the train is held where it is."""
        end = self._plan_end_s()
        over = end is not None and self._t_last >= end + FINISH_GRACE_S
        return self.plan_over or over

    def _observe(self, y: Measurement) -> Measurement:
        """Take measurement ``y`` (through the estimator), re-plan if due; the state the
        controller works from."""
        self._t_last = y.t
        if self.estimator is not None:
            y = self.estimator.update(y)
        fa = self.final_approach
        if fa.done(y):
            self.plan_over = True
        has_plan = self._plan_end_s() is not None
        due = y.s >= self._next_trigger or fa.due(y, self._off_plan_in_reach) or fa.retry(y, has_plan)
        if due and not self.plan_over:
            self._replan(y)
        return y

    def _issued(self, t: float, cmd: Command) -> None:
        """``cmd`` was issued at ``t``: the predictor and the estimator follow it."""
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
