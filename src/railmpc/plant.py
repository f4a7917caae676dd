"""The simulated "real" train: true parameters, delay lines, ZOH commands, integration."""

from __future__ import annotations

import math
from dataclasses import dataclass

from railmpc.dynamics import Actuators, KinematicState, StepMonitor, fast_model, integrate
from railmpc.events import EventKind, Events
from railmpc.streams import Stream, rng
from railmpc.track import Track
from railmpc.train import Train


@dataclass(frozen=True)
class Command:
    """Forces requested for the next control period [N], both >= 0."""

    traction_n: float
    braking_n: float

    def slewed(self, last: Command, max_step_n: float, exclusive: bool) -> Command:
        """This command moved at most ``max_step_n`` per channel away from ``last``.

        With ``exclusive`` (equal delays: commands issued together act together), a channel
        engages only once the other is released and was off the period before. With unequal delays
        commands issued together act at different times, so both may be non-zero.
        """
        trk = min(max(self.traction_n, last.traction_n - max_step_n), last.traction_n + max_step_n)
        brk = min(max(self.braking_n, last.braking_n - max_step_n), last.braking_n + max_step_n)
        if exclusive:
            # a channel engages only once the other's actuator is off at the start of the
            # period (a rate-limited actuator still ramps down through the period it is
            # released in); a channel still on ramps down first (cutting it at once, the
            # actuator would still ramp it down after the other had engaged), and of two
            # engaging together braking goes first
            if brk > 0.0 and last.traction_n > 0.0:
                brk = 0.0
            if trk > 0.0 and (brk > 0.0 or last.braking_n > 0.0):
                trk = 0.0
        return Command(trk, brk)


ON_N = 1e-9  # a channel whose output is above this is applied (the plant's monitor's test)


class Interlock:
    """Traction and braking are never applied together, whatever the controller, the safe
    stop or the guard ask for: the last thing a command passes before the delay lines.

    A command is admitted if, issued now and followed by nothing but zero commands, it
    never has both actuator outputs on within one integration sub-step. The admitted
    sequence keeps that true at every period (a zero command changes nothing that the
    previous check did not already assume), so whatever follows can always be refused
    safely. Of a command that is not admitted it keeps the braking if that alone is
    admitted, else the traction, else neither. The check rolls a copy of the delay lines
    and rate limiters forward (:meth:`Actuators.substeps`, exactly as the plant moves them)
    only while the other channel is busy; otherwise it costs nothing.
    """

    def __init__(self, period_s: float, h_max: float) -> None:
        self.period_s, self.h_max = period_s, h_max
        self.events = Events()  # the commands it changed

    @property
    def cut(self) -> int:
        return len(self.events)

    def _overlaps(self, actuators: Actuators, t: float, cmd: Command) -> bool:
        if not (cmd.traction_n > ON_N or actuators.traction.busy(ON_N)) or not (
            cmd.braking_n > ON_N or actuators.braking.busy(ON_N)
        ):
            return False  # one channel stays off for good: nothing can overlap
        acts = actuators.copy()
        acts.issue(t, cmd.traction_n, cmd.braking_n)
        trk, brk = acts.traction, acts.braking
        tk = t
        for _ in range(1_000_000):
            for t_sub, h in acts.substeps(tk, self.period_s, self.h_max):
                trk.pull(t_sub)
                brk.pull(t_sub)
                f_trk, f_brk = trk.slew(h), brk.slew(h)  # both move, whatever the first shows
                if f_trk > ON_N and f_brk > ON_N:
                    return True
            tk += self.period_s
            if not trk.busy(ON_N) or not brk.busy(ON_N):
                return False
            acts.issue(tk, 0.0, 0.0)
        return True  # (never reached: zero commands drain both lines)

    def admit(self, actuators: Actuators, t: float, cmd: Command) -> Command:
        """The command that may go to ``actuators`` at ``t`` in place of ``cmd``."""
        if not self._overlaps(actuators, t, cmd):
            return cmd
        for alone in (Command(0.0, cmd.braking_n), Command(cmd.traction_n, 0.0)):
            if max(alone.traction_n, alone.braking_n) > ON_N and not self._overlaps(actuators, t, alone):
                self.events.add(t, EventKind.INTERLOCK_CUT)
                return alone
        self.events.add(t, EventKind.INTERLOCK_CUT)
        return Command(0.0, 0.0)


@dataclass(frozen=True)
class Measurement:
    """What the sensors report: time [s], position [m], speed [m/s]."""

    t: float
    s: float
    v: float


@dataclass(frozen=True)
class PeriodRecord:
    """What happened at the plant during one control period (means over the period)."""

    t_start: float
    s_start: float
    v_start: float
    acceleration_mps2: float
    traction_applied_n: float
    braking_applied_n: float
    command: Command  # what went to the delay lines (the interlock's output)


@dataclass(frozen=True)
class Disturbance:
    """What the real world adds (thesis Sec. 8.2.4): Gaussian sensor noise on position and
    speed, and a uniform random acceleration, held over each control period and applied
    as the force ``true inertial mass * a``. ``seed`` makes a run reproducible; the sensor and the
    process draw from independent streams of it.
    """

    position_var_m2: float = 0.0
    speed_var_m2ps2: float = 0.0
    accel_bound_mps2: float = 0.0
    seed: int = 0
    loss_rate: float = 0.0  # share of readings lost: the sensor reports NaN
    section: int | None = None  # the journey section this run is (its own streams), or None

    @property
    def any(self) -> bool:
        return self.position_var_m2 > 0 or self.speed_var_m2ps2 > 0 or self.accel_bound_mps2 > 0 or self.loss_rate > 0


class Plant:
    """The true train on the track.

    Commands are issued every ``period_s`` and held over the period (zero-order hold);
    each channel delays them by its own delay. The state is integrated with RK4 at
    ``substeps`` sub-steps per period (and at every command arrival).

    Args:
        train: the true train (may differ from the controller's model).
        track: the track.
        period_s: T_S, the control period [s].
        substeps: RK4 sub-steps per period.
        start_m: the starting position [m]; the train starts at rest at t = 0.
        disturbance: sensor and process noise (None: an exact sensor, no process noise).
    """

    def __init__(
        self,
        train: Train,
        track: Track,
        period_s: float,
        substeps: int,
        start_m: float = 0.0,
        disturbance: Disturbance | None = None,
    ) -> None:
        if period_s <= 0 or substeps < 1:
            raise ValueError("period_s must be > 0 and substeps >= 1")
        self.disturbance = disturbance if disturbance is not None and disturbance.any else None
        seed = 0 if disturbance is None else disturbance.seed
        section = None if disturbance is None else disturbance.section
        self._sensor_rng = rng(seed, Stream.SENSOR, section)
        self._process_rng = rng(seed, Stream.PROCESS, section)
        self._loss_rng = rng(seed, Stream.LOSS, section)
        self.train = train
        self.track = track
        self.period_s = period_s
        self.h_max = period_s / substeps
        self._model = fast_model(train, track)
        self.state = KinematicState(0.0, start_m, 0.0)
        self.actuators = Actuators.for_train(train)
        self.interlock = Interlock(period_s, self.h_max)
        self.monitor = StepMonitor()

    def measure(self) -> Measurement:
        """What the sensors report now (the true state plus sensor noise)."""
        st = self.state
        d = self.disturbance
        if d is None:
            return Measurement(st.t, st.s, st.v)
        if d.loss_rate > 0 and self._loss_rng.random() < d.loss_rate:
            return Measurement(st.t, math.nan, math.nan)
        ns, nv = self._sensor_rng.standard_normal(2)
        return Measurement(st.t, st.s + math.sqrt(d.position_var_m2) * ns, st.v + math.sqrt(d.speed_var_m2ps2) * nv)

    def advance(self, command: Command) -> PeriodRecord:
        """Issue ``command`` now, as far as the interlock admits it (the record says what
        went out), and integrate one control period."""
        st, mon = self.state, self.monitor
        t0, s0, v0 = st.t, st.s, st.v
        command = Command(max(command.traction_n, 0.0), max(command.braking_n, 0.0))
        command = self.interlock.admit(self.actuators, t0, command)
        self.actuators.issue(t0, command.traction_n, command.braking_n)
        mon.traction_impulse = mon.braking_impulse = 0.0
        d = self.disturbance
        if d is not None and d.accel_bound_mps2 > 0:
            a = self._process_rng.uniform(-d.accel_bound_mps2, d.accel_bound_mps2)
            self._model.extra_force_n = self.train.inertial_mass_kg * a
        integrate(self._model, st, self.actuators, self.period_s, self.h_max, mon)
        T = self.period_s
        return PeriodRecord(t0, s0, v0, (st.v - v0) / T, mon.traction_impulse / T, mon.braking_impulse / T, command)

    @property
    def at_rest_after_departure(self) -> bool:
        """True once the train has moved and come to rest again."""
        return self.state.departed and not self.state.moving
