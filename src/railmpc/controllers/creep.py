"""Creeping up to the stop after stopping short (the "jog" of ATO systems).

With a 2.8 s braking delay and braking ramped at 0.2 N/s, the last re-plan that can
still change where the train stops is made some 5 s before it stops, from an estimate
whose speed error (about 0.03 m/s with the thesis's sensors) alone moves the stop by
0.15 m. So the stops spread by about 0.2 m whatever the planner does, and 10-20 % of
them ended more than 0.3 m from the mark (docs/robustness.md). A train past the mark
must stay there (it does not reverse), but one short of it can creep on, as metro ATO
systems do when a train stops short of the platform-door window.

Once the train has read at rest (a speed of at most :data:`REST_RAW_MPS` read, or
:data:`REST_ESTIMATED_MPS` estimated) for :data:`SETTLE_S` (the estimate of its position
then rests on many measurements) short of the stop by more than the platform-door
window :data:`STOP_WINDOW_M` less :data:`WINDOW_SIGMAS` standard deviations of that
estimate (at least :data:`MIN_CREEP_M`), the controller plans a creep from the
estimate, with its own model and the commands already in the delay lines: release the
holding brake; once it will be off, traction at the resistance at rest plus
:data:`CREEP_ACCEL_MPS2` for tau seconds; then a service brake of
:data:`CREEP_DECEL_MPS2`. The rest position grows with tau, and tau is the root of
(predicted rest position - stop), found with Brent's method on the same
period-by-period integration the predictor uses. At most :data:`MAX_CREEPS` per trip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from scipy.optimize import brentq

from railmpc.dynamics import KinematicState, StepMonitor, actuator_steps, integrate
from railmpc.plant import Command
from railmpc.predictor import Predictor

CREEP_ACCEL_MPS2 = 0.1  # the creep's traction beyond the resistance at rest [m/s^2]
CREEP_DECEL_MPS2 = 0.3  # its braking once the traction is off [m/s^2]
REST_RAW_MPS = 0.05  # a raw speed reading at most this: the train reads at rest [m/s]
# the same for an estimated speed. At rest the estimate reads at most 0.011 m/s (thesis
# sensors, Kalman), and a train crawling at 0.04-0.1 m/s on its plan's last traction reads
# 0.03-0.05: counted at rest, a creep planned from rest on top of that crawl overshot the
# stop by 0.67 m
REST_ESTIMATED_MPS = 0.02
SETTLE_S = 2.0  # at rest this long before the trip ends or a creep is planned [s]
REST_WAIT_S = 3.0  # raw sensor: a plan over this long with the train never read at rest: the trip ends [s]
ESTIMATE_WAIT_S = 30.0  # the same with an estimator, whose speed does read at rest once the train is [s]
STUCK_S = 5.0  # at rest this long short of the stop, a creep is planned whatever the plan [s]
MAX_CREEPS = 5  # per trip
STOP_WINDOW_M = 0.3  # the platform-door window: a stop farther short than this is a miss [m]
WINDOW_SIGMAS = 2.0  # a creep unless the rest position is this many sd inside the window
MIN_CREEP_M = 0.1  # never creep for less [m]
HORIZON_S = 180.0  # the longest creep [s]
TAU_MAX_S = 60.0  # the longest traction of a creep [s]


@dataclass(frozen=True)
class CreepPlan:
    """A creep issued from ``t0_s``: nothing for ``wait_periods`` (the holding brake
    releases), traction ``traction_n`` for ``tau_s`` (the last period's share of it), then
    braking ``braking_n``. ``end_s``: when the model comes to rest with the brake on;
    ``predicted_m``: where."""

    t0_s: float
    start_m: float
    period_s: float
    wait_periods: int
    traction_n: float
    tau_s: float
    braking_n: float
    end_s: float
    predicted_m: float

    def command(self, t: float) -> Command:
        """The (unslewed) command to issue at ``t``."""
        k = round((t - self.t0_s) / self.period_s) - self.wait_periods
        if k < 0:
            return Command(0.0, 0.0)
        full = math.floor(self.tau_s / self.period_s + 1e-12)
        if k < full:
            return Command(self.traction_n, 0.0)
        frac = self.tau_s / self.period_s - full
        if k == full and frac > 1e-12:
            return Command(self.traction_n * frac, 0.0)
        return Command(0.0, self.braking_n)

    def issued(self, t: float, last: Command, rate_limit_n_per_s: float | None) -> Command:
        """The command issued at ``t`` after ``last``: :meth:`command`, slewed at the rate
        limit (the way the creep is planned and the way it is issued)."""
        cmd = self.command(t)
        if rate_limit_n_per_s is None:
            return cmd
        return cmd.slewed(last, rate_limit_n_per_s * self.period_s, exclusive=True)


def _braking_off_s(predictor: Predictor, t0_s: float, period_s: float, rate: float) -> float:
    """When the braking actuator is off for good if no more braking is issued from
    ``t0_s`` on (``t0_s`` if it is off and nothing is pending), by the predictor's mirror
    of the delay lines."""
    acts = predictor.actuators.copy()
    brk = acts.braking
    pending = max((a for a, v in brk.pending() if v > 0), default=t0_s)
    end = max(pending, t0_s) + max(brk.applied, *(v for _, v in brk.pending()), 0.0) / rate + period_s
    k = 0
    while t0_s + k * period_s < end:
        acts.issue(t0_s + k * period_s, 0.0, 0.0)
        k += 1
    off = t0_s if brk.applied <= 1e-9 else math.inf
    for t_sub, h in actuator_steps(acts, t0_s, end - t0_s + brk.delay_s, predictor.h_max):
        if brk.applied > 1e-9:
            off = math.inf
        elif off == math.inf:
            off = t_sub + h
    return off if math.isfinite(off) else end


def plan_creep(
    predictor: Predictor,
    t0_s: float,
    s0_m: float,
    target_m: float,
    last: Command,
    period_s: float,
    rate_limit_n_per_s: float | None,
    max_braking_n: float,
    accel_mps2: float = CREEP_ACCEL_MPS2,
) -> CreepPlan | None:
    """The creep from rest at ``s0_m`` (time ``t0_s``) to ``target_m``, the last issued
    command being ``last``, with a traction of the resistance at rest plus ``accel_mps2``
    times the mass; None if no creep within :data:`TAU_MAX_S` of traction reaches
    it (the train cannot creep, e.g. uphill beyond its traction) or the one that does
    would break a speed limit."""
    model, train = predictor.fast, predictor.model
    T = period_s
    force_at_rest = model.a - model.grade(s0_m)  # resistance at rest, less a downhill pull
    f_max = model.max_traction(0.0)
    traction = min(max(force_at_rest, 0.0) + model.m * accel_mps2, f_max)
    braking = min(model.m * CREEP_DECEL_MPS2, max_braking_n)
    if traction <= force_at_rest:
        return None
    rate = rate_limit_n_per_s if rate_limit_n_per_s is not None else math.inf
    # the braking in the delay lines (the holding brake, or a re-plan's last pulses) ramps
    # off after it arrives: traction may be issued once it acts after that
    off = _braking_off_s(predictor, t0_s, T, rate) - t0_s - train.traction_delay_s
    wait = max(math.ceil(off / T - 1e-9) + 1, 0) if off > -T else 0

    def simulate(tau: float) -> tuple[CreepPlan, float]:
        """The creep with traction for ``tau``, and its worst overspeed [m/s]."""
        plan = CreepPlan(t0_s, s0_m, T, wait, traction, tau, braking, math.nan, math.nan)
        mon = StepMonitor()
        acts = predictor.actuators.copy()
        state = KinematicState(t0_s, s0_m, 0.0, moving=False, departed=True)
        prev, t = last, t0_s
        brake_from = t0_s + (wait + math.ceil(tau / T) + 1) * T
        settle = brake_from + train.braking_delay_s + braking / rate + T
        while t < t0_s + HORIZON_S:
            cmd = prev = plan.issued(t, prev, rate_limit_n_per_s)
            acts.issue(t, cmd.traction_n, cmd.braking_n)
            integrate(model, state, acts, T, predictor.h_max, mon)
            t += T
            if t >= settle and not state.moving:
                break
        return CreepPlan(t0_s, s0_m, T, wait, traction, tau, braking, t, state.s), mon.max_overspeed_mps

    def miss(tau: float) -> float:
        return simulate(tau)[0].predicted_m - target_m

    lo, hi = 0.0, T
    while miss(hi) < 0.0:
        lo, hi = hi, 2.0 * hi
        if hi > TAU_MAX_S:
            return None
    tau = brentq(miss, lo, hi, xtol=1e-4)
    plan, overspeed = simulate(tau)
    return plan if overspeed <= 0.0 else None
