"""Time-domain train dynamics: actuator delay lines and the RK4 integrator.

The same code moves the simulated "real" train (:mod:`railmpc.plant`) and the
controller's model in the predictor (:mod:`railmpc.predictor`), so a predictor
with a perfect model reproduces the plant exactly.

Physics (thesis Eq. 3.1.4.1, physically consistent reading, see
``docs/thesis-interpretation.md``)::

    m (1 + rho_rot) dv/dt = min(F_trk, F_max(v)) - min(F_brk, B(v)) - C(v) + F_grade(s)

with the constant Davis term acting only while the train moves (static friction
holds a train at rest unless the forward force exceeds it) and no rolling back.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field

from railmpc.track import GRAVITY_MPS2, Track
from railmpc.train import EnvelopeKind, Train


@dataclass
class Channel:
    """One actuator: a pure delay line followed by an optional rate limiter.

    A command issued at ``t`` reaches the actuator input at ``t + delay_s`` and holds
    until the next one arrives (zero-order hold). Before the first command the input
    is zero (the thesis's buffer "filled with zeros").
    """

    delay_s: float
    rate_limit: float | None = None
    target: float = 0.0  # actuator input now
    applied: float = 0.0  # actuator output now (after the rate limiter)
    queue: deque[tuple[float, float]] = field(default_factory=deque)

    def issue(self, t: float, value: float) -> None:
        self.queue.append((t + self.delay_s, value))

    def next_arrival(self) -> float:
        return self.queue[0][0] if self.queue else math.inf

    def pull(self, t: float) -> None:
        """Take every command whose arrival time is ``<= t`` (with a tolerance)."""
        while self.queue and self.queue[0][0] <= t + 1e-9:
            self.target = self.queue.popleft()[1]

    def slew(self, dt: float) -> float:
        """Move the output toward the input over ``dt``; return the output's exact time-mean
        over the step (a linear ramp, then flat once the input is reached)."""
        old = self.applied
        if self.rate_limit is None or old == self.target:
            self.applied = self.target
            return self.target
        gap = self.target - old
        reach = abs(gap) / self.rate_limit  # time to reach the input
        if reach >= dt:
            self.applied = old + math.copysign(self.rate_limit * dt, gap)
            return 0.5 * (old + self.applied)
        self.applied = self.target
        return ((old + self.target) * 0.5 * reach + self.target * (dt - reach)) / dt

    def pending(self) -> list[tuple[float, float]]:
        """Commands issued but not yet acting, as (arrival time, value)."""
        return list(self.queue)

    def input_at(self, t: float) -> float:
        """The actuator input at ``t`` from the commands already issued (the last one to
        arrive by then; the input now if none does)."""
        val = self.target
        for arrival, value in self.queue:
            if arrival <= t:
                val = value
        return val

    def copy(self) -> Channel:
        return Channel(self.delay_s, self.rate_limit, self.target, self.applied, deque(self.queue))

    def busy(self, above: float = 0.0) -> bool:
        """The output, the input or a command on its way is above ``above``."""
        return self.applied > above or self.target > above or any(v > above for _, v in self.queue)

    def delay_for(self, value: float, other: Channel | None = None) -> float:
        """The delay a command of ``value`` issued now would have."""
        return self.delay_s

    def arrival_delay(self, t: float, value: float, other: Channel | None = None) -> float:
        """How long after ``t`` a command of ``value`` issued then would act."""
        return self.delay_for(value, other)


@dataclass
class ModeChannel(Channel):
    """A braking channel whose delay depends on the mode it switches from (metro interface
    standards: the brake builds up within ``delay_s`` from coasting, within
    ``from_traction_s`` in total when traction must be cut off first).

    A braking episode starts with a non-zero command after a zero one; it takes the
    long delay if traction is then applied, commanded or still on its way to the
    actuator (``other``, the traction channel, as :meth:`issue_after` is told), and keeps
    that delay until the command returns to zero (its release included). Arrivals never
    overtake each other (a command issued later arrives no earlier).
    """

    from_traction_s: float = 0.0
    episode_delay_s: float = 0.0  # the delay of the episode under way
    last_issued: float = 0.0

    def delay_for(self, value: float, other: Channel | None = None) -> float:
        if self.last_issued > 0.0:
            return self.episode_delay_s
        if value <= 0.0:
            return self.delay_s
        traction_on = other is not None and other.busy()
        return self.from_traction_s if traction_on else self.delay_s

    def arrival_delay(self, t: float, value: float, other: Channel | None = None) -> float:
        """Its delay, or longer behind a command of a slower episode still on its way."""
        last = self.queue[-1][0] - t if self.queue else 0.0
        return max(self.delay_for(value, other), last)

    def issue_after(self, t: float, value: float, other: Channel) -> None:
        """Issue ``value`` at ``t``; ``other`` is the traction channel as it is before this
        period's traction command (a traction command issued with this one is cut, not on)."""
        delay = self.delay_for(value, other)
        if value > 0.0 and self.last_issued <= 0.0:
            self.episode_delay_s = delay
        arrival = t + delay
        if self.queue:
            arrival = max(arrival, self.queue[-1][0])
        self.queue.append((arrival, value))
        self.last_issued = value

    def issue(self, t: float, value: float) -> None:
        self.issue_after(t, value, Channel(0.0))

    def copy(self) -> ModeChannel:
        return ModeChannel(
            self.delay_s,
            self.rate_limit,
            self.target,
            self.applied,
            deque(self.queue),
            self.from_traction_s,
            self.episode_delay_s,
            self.last_issued,
        )


@dataclass
class Actuators:
    """The traction and braking channels of one train (forces in N, both >= 0)."""

    traction: Channel
    braking: Channel

    @classmethod
    def for_train(cls, train: Train) -> Actuators:
        braking: Channel = Channel(train.braking_delay_s, train.braking_rate_limit_n_per_s)
        if train.braking_delay_from_traction_s is not None:
            braking = ModeChannel(
                train.braking_delay_s,
                train.braking_rate_limit_n_per_s,
                from_traction_s=train.braking_delay_from_traction_s,
            )
        return cls(Channel(train.traction_delay_s, train.traction_rate_limit_n_per_s), braking)

    def issue(self, t: float, traction_n: float, braking_n: float) -> None:
        if isinstance(self.braking, ModeChannel):
            self.braking.issue_after(t, braking_n, self.traction)  # the traction before this command
        else:
            self.braking.issue(t, braking_n)
        self.traction.issue(t, traction_n)

    def copy(self) -> Actuators:
        return Actuators(self.traction.copy(), self.braking.copy())

    def substeps(self, t0: float, duration: float, h_max: float) -> list[tuple[float, float]]:
        """Split ``[t0, t0 + duration]`` into sub-steps (start, length) that end at every
        command arrival, each at most ``h_max`` long."""
        t_end = t0 + duration
        lo, hi = t0 + 1e-9, t_end - 1e-9
        cuts = [a for ch in (self.traction, self.braking) for a, _ in ch.queue if lo < a < hi]
        edges = [t0, *sorted(set(cuts)), t_end]
        steps: list[tuple[float, float]] = []
        for a, b in itertools.pairwise(edges):
            n = max(1, math.ceil((b - a) / h_max - 1e-9))
            h = (b - a) / n
            steps.extend((a + i * h, h) for i in range(n))
        return steps


@dataclass
class KinematicState:
    """Where the train is: time [s], position [m], speed [m/s], and its motion flags."""

    t: float
    s: float
    v: float
    moving: bool = False
    departed: bool = False
    stopped_at_s: float | None = None  # the instant the train last came to rest

    def copy(self) -> KinematicState:
        return KinematicState(self.t, self.s, self.v, self.moving, self.departed, self.stopped_at_s)


@dataclass
class StepMonitor:
    """Integrals and extremes the plant accumulates while it integrates."""

    energy_j: float = 0.0  # ∫ F_trk_applied · v dt
    regenerated_j: float = 0.0  # ∫ F_regen · v dt: the electric brake's share of the braking work
    both_applied_s: float = 0.0
    max_overspeed_mps: float = -math.inf
    traction_impulse: float = 0.0  # ∫ F_trk dt over the current period
    braking_impulse: float = 0.0


class ForceModel:
    """The train's forces on its track, evaluated on floats: the envelope, the blended
    brake, the Davis resistance, the grade and the speed limits. The plant, the predictor,
    the estimator, the guard and the creep integrate it (:func:`integrate`); it is the
    same physics as the vectorised :class:`railmpc.train.Train` and the nonconvex
    problem's CasADi expressions (:class:`railmpc.formulations.nonconvex.model.NlpModel`),
    and ``tests/test_force_model.py`` checks that they agree."""

    def __init__(self, train: Train, track: Track) -> None:
        self.train = train
        self.rot = 1.0 + train.rotating_mass_factor
        self.m = train.mass_kg * self.rot  # the inertial mass
        self.brk_cap = train.max_braking_force_n
        self.regen_cap = train.regen_max_force_n
        self.regen_power = train.regen_power_w
        self.pn = train.pneumatic_max_force_n
        self.a, self.b, self.c = train.davis_a_n, train.davis_b_n_per_mps, train.davis_c_n_per_mps2
        self.extra_force_n = 0.0  # a disturbance force [N] (process noise), held by the caller
        env = train.traction
        # the envelope's kind as flags: an enum member's lookup costs as much as the rest of
        # max_traction, which the integrator evaluates at every RK4 stage
        self._constant = env.kind is EnvelopeKind.CONSTANT
        self._quadratic = env.kind is EnvelopeKind.QUADRATIC
        self._table = env.kind is EnvelopeKind.TABLE
        self._field_weakening = env.kind is EnvelopeKind.FIELD_WEAKENING
        self.cap = env.max_force_n
        self.power = env.power_w or 0.0
        self.fw = (env.field_weakening_speed_mps or 0.0) * self.power
        self.coef = env.coefficients or (0.0, 0.0, 0.0)
        self.env = env
        self.g_starts = list(track.gradient.starts_m)
        self._sines = list(track.gradient.values)
        self.g_forces = [-train.mass_kg * GRAVITY_MPS2 * x for x in self._sines]
        self.l_starts = list(track.speed_limit.starts_m)
        self.l_values = list(track.speed_limit.values)

    def set_mass(self, mass_kg: float) -> None:
        """Use ``mass_kg`` (the static mass) from now on (an estimated mass); the inertia and
        the grade forces scale with it."""
        self.m = mass_kg * self.rot
        self.g_forces = [-mass_kg * GRAVITY_MPS2 * x for x in self._sines]

    def max_traction(self, v: float) -> float:
        cap = self.cap
        if self._constant:
            return cap
        if self._quadratic:
            r0, rv, rv2 = self.coef
            return min(cap, max(r0 + rv * v + rv2 * v * v, 0.0))
        if self._table:
            return float(self.env.max_force(v))
        out = cap if v <= 0 else min(cap, self.power / v)
        if self._field_weakening and v * v > 0.0:  # (v * v underflows below 1e-154)
            out = min(out, self.fw / (v * v))
        return out

    def regen_limit(self, v: float) -> float:
        if self.regen_cap is None:
            return 0.0
        if self.regen_power is not None and v > 0 and self.regen_power < self.regen_cap * v:
            return self.regen_power / v
        return self.regen_cap

    def max_braking(self, v: float) -> float:
        if self.regen_cap is None:
            return self.brk_cap
        return min(self.brk_cap, self.regen_limit(v) + self.pn)

    def grade(self, s: float) -> float:
        i = bisect.bisect_right(self.g_starts, s) - 1
        return self.g_forces[max(i, 0)]

    def limit(self, s: float) -> float:
        i = bisect.bisect_right(self.l_starts, s) - 1
        return self.l_values[max(i, 0)]

    def overspeed(self, s0: float, v0: float, s1: float, v1: float) -> float:
        """The most the speed exceeds the limit over a step from (s0, v0) to (s1, v1), the
        speed taken linear in position: at both ends and at every change of limit between,
        against the lower limit on either side of it. (Comparing the step's higher speed with
        its lowest limit overstated a train that slows through the start of a restriction by
        up to a step's change of speed, 0.03-0.05 m/s.)"""
        over = max(v0 - self.limit(s0), v1 - self.limit(s1))
        starts, values = self.l_starts, self.l_values
        i = bisect.bisect_right(starts, s0)
        while i < len(starts) and starts[i] <= s1:
            x = starts[i]
            vx = v0 + (v1 - v0) * (x - s0) / (s1 - s0) if s1 > s0 else max(v0, v1)
            over = max(over, vx - min(values[i], values[i - 1] if i > 0 else math.inf))
            i += 1
        return over

    def accel(self, s: float, v: float, f_trk: float, f_brk: float) -> tuple[float, float]:
        """(acceleration [m/s^2], applied traction [N]) of a moving train."""
        trk = min(f_trk, self.max_traction(v)) if f_trk > 0 else 0.0
        brk = min(f_brk, self.max_braking(v)) if f_brk > 0 else f_brk  # (the limit is never negative)
        drag = self.a + self.b * v + self.c * v * v
        return (trk - brk - drag + self.grade(s) + self.extra_force_n) / self.m, trk


def integrate(
    model: ForceModel,
    state: KinematicState,
    actuators: Actuators,
    duration: float,
    h_max: float,
    monitor: StepMonitor | None = None,
) -> None:
    """Advance ``state`` (in place) by ``duration`` seconds under the actuators' commands.

    RK4 on (s, v) per sub-step with the actuator outputs held over the sub-step and the
    traction envelope evaluated at every stage. A train whose speed would turn negative
    stops where it reaches zero (constant deceleration over that sub-step) and stays at
    rest until the forward force beats static friction.
    """
    trk_ch, brk_ch = actuators.traction, actuators.braking
    accel = model.accel
    for t_start, h in actuators.substeps(state.t, duration, h_max):
        trk_ch.pull(t_start)
        brk_ch.pull(t_start)
        f_trk, f_brk = trk_ch.slew(h), brk_ch.slew(h)  # held at their means over the sub-step
        s, v = state.s, state.v
        if not state.moving:
            forward = (min(f_trk, model.max_traction(0.0)) if f_trk > 0 else 0.0) - f_brk
            if forward + model.grade(s) + model.extra_force_n > model.a:
                state.moving = True
                state.departed = True
        if state.moving:
            half = 0.5 * h
            k1v, p1 = accel(s, v, f_trk, f_brk)
            v1 = v + half * k1v  # the stages' speeds
            k2v, p2 = accel(s + half * v, v1, f_trk, f_brk)
            v2 = v + half * k2v
            k3v, p3 = accel(s + half * v1, v2, f_trk, f_brk)
            v3 = v + h * k3v
            k4v, p4 = accel(s + h * v2, v3, f_trk, f_brk)
            v_new = v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
            s_new = s + h / 6.0 * (v + 2 * v1 + 2 * v2 + v3)
            if v_new <= 0.0:
                frac = v / (v - v_new) if v > v_new else 0.0
                s_new = s + 0.5 * v * frac * h
                v_new = 0.0
                state.moving = False
                state.stopped_at_s = t_start + frac * h
            if monitor is not None:
                power = (p1 * v + 2 * p2 * v1 + 2 * p3 * v2 + p4 * v3) / 6.0
                monitor.energy_j += max(power, 0.0) * h
                if model.regen_cap is not None and f_brk > 0:
                    vm = 0.5 * (v + v_new)
                    monitor.regenerated_j += min(f_brk, model.regen_limit(vm)) * vm * h
                monitor.traction_impulse += p1 * h
        else:
            s_new, v_new = s, 0.0
            if monitor is not None and f_trk > 0:
                monitor.traction_impulse += min(f_trk, model.max_traction(0.0)) * h
        if monitor is not None:
            monitor.braking_impulse += min(f_brk, model.max_braking(v)) * h
            if f_trk > 1e-9 and f_brk > 1e-9:
                monitor.both_applied_s += h
            monitor.max_overspeed_mps = max(monitor.max_overspeed_mps, model.overspeed(s, v, s_new, v_new))
        state.s, state.v, state.t = s_new, v_new, t_start + h


def fast_model(train: Train, track: Track) -> ForceModel:
    """The scalar force model of ``train`` on ``track`` used by :func:`integrate`."""
    return ForceModel(train, track)


def actuator_steps(actuators: Actuators, t0: float, duration: float, h_max: float) -> Iterator[tuple[float, float]]:
    """Move the actuators' inputs and rate limiters over ``[t0, t0 + duration]`` exactly as
    :func:`integrate` does, without integrating any motion (the controller's mirror),
    yielding each sub-step's (start, length) once the actuators have moved over it."""
    for t_start, h in actuators.substeps(t0, duration, h_max):
        for ch in (actuators.traction, actuators.braking):
            ch.pull(t_start)
            ch.slew(h)
        yield t_start, h


def advance_actuators(actuators: Actuators, t0: float, duration: float, h_max: float) -> None:
    """:func:`actuator_steps` run to the end."""
    for _ in actuator_steps(actuators, t0, duration, h_max):
        pass
