"""Plan readers: the command to issue now, read from a plan at the times it will act.

A command issued at ``t`` acts on traction at ``t + d_trk`` and on braking at
``t + d_brk``. :class:`IntervalReader` reads a position-domain plan (Algorithm 1,
equal delays): the time-mean of its force over the period the command acts in, or,
with rate-limited actuators, the plan's node force at the end of that period (the
actuator ramps to each command). :class:`ChannelReader` reads a time-domain plan
(Algorithm 2) channel by channel, each at its own delay.
"""

from __future__ import annotations

import math
from typing import Protocol

from railmpc.delays import ChannelName
from railmpc.formulations.base import Plan, TimePlan
from railmpc.plant import Command

TRACTION, BRAKING = ChannelName.TRACTION, ChannelName.BRAKING
OFF_SHARE_OF_RAMP = 0.5  # a plan's force under this share of one period's ramp counts as off


class PlanReader(Protocol):
    def command(self, plan: Plan | TimePlan, t: float, d_trk: float, d_brk: float) -> Command: ...


class IntervalReader:
    """Args:
    period_s: T_S [s].
    hold_brake_n: braking [N] past the plan's end (holding the train).
    rate_limit_n_per_s: the actuators' rate limit (None: they jump to each command).
    comfort_stop: past the plan's end, brake with the plan's last braking force (none if
        it ends coasting) instead of ``hold_brake_n``: a train a little behind its plan
        then comes to rest within its comfort deceleration, not under the holding brake
        (which the controller issues once the train rests at the stop).
    """

    def __init__(
        self, period_s: float, hold_brake_n: float, rate_limit_n_per_s: float | None, comfort_stop: bool = False
    ) -> None:
        self.period_s = period_s
        self.hold_brake_n = hold_brake_n
        self.rate_limit = rate_limit_n_per_s
        self.comfort_stop = comfort_stop

    def command(self, plan: Plan | TimePlan, t: float, d_trk: float, d_brk: float) -> Command:
        assert isinstance(plan, Plan)
        tau = t + d_trk  # both channels act together
        after = min(plan.last_force_n, 0.0) if self.comfort_stop else -self.hold_brake_n
        T = self.period_s
        if self.rate_limit is None:
            force = plan.mean_force(tau, tau + T, after_end_n=after)
            return Command(max(force, 0.0), max(-force, 0.0))
        # a rate-limited actuator ramps to its command over the period the command acts in,
        # so each command is the plan's force at the end of that period
        force = plan.ramp_force(tau + T, after_end_n=after)
        end = tau + T + force / self.rate_limit + 2 * T if force > 0.0 else -math.inf
        if force > 0.0 and plan.ramp_force(end, after_end_n=after) <= 0.0:
            # on the plan's final traction ramp-down (traction would be off within the time
            # the ramp takes), traction runs one period early, so braking may start in the
            # period the plan starts it in instead of a period late (the channels never
            # overlap: braking waits for traction to be off), which could not be made up
            # with the ramp at its limit
            force = max(min(force, plan.ramp_force(tau + 2 * T, after_end_n=after)), 0.0)
        return Command(max(force, 0.0), max(-force, 0.0))


class ChannelReader:
    """Args:
    period_s: T_S [s].
    hold_brake_n: braking [N] once the plan is over.
    rate_limit_n_per_s: the actuators' rate limit (None: they jump to each command).
    first_order_hold: the actuators ramp to each command over its period (rate-limited);
        otherwise each command is held over its period.
    off_share: a channel's planned force under this share of one period's ramp counts as
        off (an interior-point plan's tails); 0 for plans whose channels end exactly (the
        convex controller's, whose ramps through zero have a knot there).
    """

    def __init__(
        self,
        period_s: float,
        hold_brake_n: float,
        rate_limit_n_per_s: float | None,
        first_order_hold: bool,
        off_share: float = OFF_SHARE_OF_RAMP,
    ) -> None:
        self.period_s = period_s
        self.hold_brake_n = hold_brake_n
        self.rate_limit = rate_limit_n_per_s
        self.first_order_hold = first_order_hold
        self.off_share = off_share

    def command(self, plan: Plan | TimePlan, t: float, d_trk: float, d_brk: float) -> Command:
        assert isinstance(plan, TimePlan)
        T = self.period_s
        # a held command is read at the middle of the period it acts in; a rate-limited
        # actuator reaches its command at the end of that period
        lead = T if self.first_order_hold else 0.5 * T
        trk = plan.sample(t + d_trk + lead, TRACTION)
        brk = plan.sample(t + d_brk + lead, BRAKING)
        if self.first_order_hold:
            mu = self.rate_limit or math.inf
            # a force the actuator sheds in a fraction of a period counts as off: an
            # interior-point plan's channel tails off over a tau interval far below the rate
            # limit (e.g. 1.6e-3 N against 1.25 N), and braking that waited for such a tail
            # to end would start a tau interval late
            off = self.off_share * mu * T
            # on the plan's final traction ramp-down (traction would be off within the time
            # the ramp takes), traction runs one period early (see IntervalReader): braking
            # can then start when the plan starts it without the two ramps overlapping in
            # that period (without it the min-time runs had both on together for 0.05-0.07 s)
            t_a = t + d_trk + T
            if trk > 0.0 and plan.sample(t_a + trk / mu + 2 * T, TRACTION) <= off:
                trk = min(trk, plan.sample(t_a + T, TRACTION))
                trk = 0.0 if trk <= off else trk
            # a rate-limited actuator ramps over the period its command acts in: start a
            # channel only once the other is off at the start of that period, so the two
            # ramps never overlap where the plan's force crosses zero
            t_b = t + d_brk
            trk_then = min(plan.sample(t_b, TRACTION), plan.sample(t_b + T, TRACTION))
            if brk > 0.0 and trk_then > off:
                brk = 0.0
            if trk > 0.0 and plan.sample(t + d_trk, BRAKING) > 0.0:
                trk = 0.0
        if t + d_brk + lead >= plan.end_s:
            brk = self.hold_brake_n  # past the plan: hold the train
        return Command(max(trk, 0.0), max(brk, 0.0))
