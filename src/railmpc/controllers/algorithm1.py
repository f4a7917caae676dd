"""Algorithm 1 of the thesis: equal-delay EMPC with model-based delay compensation.

At every position node the train passes, the controller predicts the state at which a
command issued now will act (the predictor rolls the model over the commands still in
the delay buffers), re-solves the position-domain problem from that state, and then,
every control period T_S, issues the plan's force at ``t + delay`` (the time-mean of
the plan over the period the command will act; with rate-limited actuators the plan's
node force at its end). In ``ignore`` mode the predictor is off: the plan starts at the
measured state and is read at ``t``, as a controller that does not know about the delay
would. In ``equalize`` mode the shorter channel is padded to the longer delay, which the
controller's model then has on both channels.

It is the :class:`~railmpc.controllers.empc.EmpcController` with the convex formulation,
an interval reader and an exclusive rate limit.
"""

from __future__ import annotations

import numpy as np

from railmpc.controllers.empc import EmpcController
from railmpc.controllers.fallback import FaultInjector
from railmpc.controllers.filters.padding import Padding
from railmpc.controllers.filters.rate_limit import RateLimit
from railmpc.controllers.filters.safe_stop import SafeStopFilter
from railmpc.controllers.final_approach import FinalApproach
from railmpc.controllers.latency import NO_LATENCY, ComputeLatency
from railmpc.controllers.readers import ChannelReader, IntervalReader, PlanReader
from railmpc.delays import DelayMode
from railmpc.estimation import KalmanEstimator
from railmpc.formulations.base import Formulation
from railmpc.predictor import Predictor


def algorithm1(
    formulation: Formulation,
    predictor: Predictor,
    nodes_m: np.ndarray,
    period_s: float,
    mode: DelayMode,
    hold_brake_n: float,
    stop_m: float,
    rate_limit_n_per_s: float | None = None,
    estimator: KalmanEstimator | None = None,
    safe_stop: SafeStopFilter | None = None,
    faults: FaultInjector | None = None,
    padding: Padding | None = None,
    final_replan_s: float = 0.25,
    stop_tolerance_m: float = 0.25,
    latency: ComputeLatency = NO_LATENCY,
    by_channel: bool = False,
) -> EmpcController:
    """Args:
    formulation: the convex problem on ``nodes_m``.
    predictor: the delay compensator, with the controller's model of the train (with
        ``equalize``, both its delays are the longer one).
    nodes_m: the position nodes at which it re-plans.
    period_s: T_S [s].
    mode: compensate the delay, ignore it, or equalise the two.
    hold_brake_n: braking force [N] issued once the plan is over (holding the train).
    stop_m: the stop (the plans may end short of it: ``aim_short_m``).
    rate_limit_n_per_s: if set, the actuators are rate-limited: the plan (made with the
        same limit) is read as a ramp, and each channel's issued command moves at most this
        much per second (a safety net; the predictor sees the commands as issued).
    estimator, safe_stop, faults, padding: see :class:`EmpcController`.
    final_replan_s, stop_tolerance_m: the final approach (:class:`FinalApproach`).
    latency: the computing latency and deadline of a re-plan (:class:`ComputeLatency`).
    by_channel: unequal delays compensated: the plan is a time plan, each channel read at
        its own delay (:class:`ChannelReader`), and the rate limit is not exclusive (the
        plant's interlock keeps the outputs apart, as for Algorithm 2).
    """
    blind = mode is DelayMode.IGNORE
    comfort_stop = predictor.model.max_deceleration_mps2 is not None  # it comes to rest within it
    reader: PlanReader = (
        ChannelReader(period_s, hold_brake_n, rate_limit_n_per_s, rate_limit_n_per_s is not None, off_share=0.0)
        if by_channel
        else IntervalReader(period_s, hold_brake_n, rate_limit_n_per_s, comfort_stop)
    )
    exclusive = not by_channel
    return EmpcController(
        formulation,
        predictor,
        reader,
        nodes_m,
        period_s,
        hold_brake_n,
        FinalApproach(stop_m, final_replan_s, stop_tolerance_m, not blind),
        blind,
        estimator=estimator,
        rate_limit=None if rate_limit_n_per_s is None else RateLimit(rate_limit_n_per_s, period_s, exclusive),
        safe_stop=safe_stop,
        faults=faults,
        padding=padding,
        comfort_stop=comfort_stop,
        latency=latency,
    )
