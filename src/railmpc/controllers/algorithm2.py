"""Algorithm 2 of the thesis: EMPC for unequal traction and braking delays.

At every milepost the controller predicts the state over the *shorter* delay (both
buffers known), takes the longer-delay channel's buffered commands as fixed over the
time region, and re-solves the nonconvex problem (:mod:`railmpc.formulations.nonconvex`).
Every T_S it issues each channel's plan value at ``t + that channel's delay`` (the value
at the middle of the period in which the command will act, or at its end when the
actuators are rate-limited and ramp to each command). In ``ignore`` mode the delays are
unknown to it: the plan starts at the measured state, with no time region, and both
channels are read at ``t``. With mode-dependent delays the braking delay of a command
issued now is that of the mode the train is in, and the formulation chooses its problem
by it (:class:`railmpc.formulations.nonconvex.ByBrakingMode`).

It is the :class:`~railmpc.controllers.empc.EmpcController` with the nonconvex
formulation, a channel reader and a non-exclusive rate limit (the plant's interlock keeps
the outputs apart).
"""

from __future__ import annotations

import numpy as np

from railmpc.controllers.empc import EmpcController
from railmpc.controllers.fallback import FaultInjector
from railmpc.controllers.filters.rate_limit import RateLimit
from railmpc.controllers.filters.safe_stop import SafeStopFilter
from railmpc.controllers.final_approach import FinalApproach
from railmpc.controllers.latency import NO_LATENCY, ComputeLatency
from railmpc.controllers.readers import ChannelReader
from railmpc.delays import DelayMode
from railmpc.estimation import KalmanEstimator
from railmpc.formulations.nonconvex import ByBrakingMode, NonconvexFormulation
from railmpc.predictor import Predictor


def algorithm2(
    formulation: NonconvexFormulation | ByBrakingMode,
    predictor: Predictor,
    mileposts_m: np.ndarray,
    period_s: float,
    mode: DelayMode,
    hold_brake_n: float,
    stop_m: float,
    estimator: KalmanEstimator | None = None,
    safe_stop: SafeStopFilter | None = None,
    faults: FaultInjector | None = None,
    final_replan_s: float = 0.25,
    stop_tolerance_m: float = 0.25,
    latency: ComputeLatency = NO_LATENCY,
) -> EmpcController:
    """Args:
    formulation: the nonconvex problem (its time region and free channel match the delays).
    predictor: with the controller's model; its actuator mirror holds both buffers.
    mileposts_m: positions at which it re-plans (the thesis uses 201 over the trip).
    period_s: T_S [s].
    mode: compensate or ignore.
    hold_brake_n: braking [N] once the plan is over.
    stop_m: the stop (the plans may end short of it: ``aim_short_m``).
    estimator, safe_stop, faults: see :class:`EmpcController`.
    final_replan_s, stop_tolerance_m: the final approach (:class:`FinalApproach`).
    latency: the computing latency and deadline of a re-plan (:class:`ComputeLatency`).
    """
    blind = mode is DelayMode.IGNORE
    mu = formulation.model.command_rate_limit_n_per_s
    return EmpcController(
        formulation,
        predictor,
        ChannelReader(period_s, hold_brake_n, mu, formulation.first_order_hold),
        mileposts_m,
        period_s,
        hold_brake_n,
        FinalApproach(stop_m, final_replan_s, stop_tolerance_m, not blind),
        blind,
        estimator=estimator,
        rate_limit=None if mu is None else RateLimit(mu, period_s, exclusive=False),
        safe_stop=safe_stop,
        faults=faults,
        latency=latency,
    )
