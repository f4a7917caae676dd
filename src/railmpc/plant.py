"""The simulated "real" train: true parameters, delay lines, ZOH commands, integration."""

from __future__ import annotations

from dataclasses import dataclass

from railmpc.dynamics import Actuators, KinematicState, StepMonitor, fast_model, integrate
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
            # released in)
            if brk > 0.0 and (trk > 0.0 or last.traction_n > 0.0):
                brk = 0.0
            if trk > 0.0 and (brk > 0.0 or last.braking_n > 0.0):
                trk = 0.0
        return Command(trk, brk)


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
    """

    def __init__(self, train: Train, track: Track, period_s: float, substeps: int, start_m: float = 0.0) -> None:
        if period_s <= 0 or substeps < 1:
            raise ValueError("period_s must be > 0 and substeps >= 1")
        self.train = train
        self.track = track
        self.period_s = period_s
        self.h_max = period_s / substeps
        self._model = fast_model(train, track)
        self.state = KinematicState(0.0, start_m, 0.0)
        self.actuators = Actuators.for_train(train)
        self.monitor = StepMonitor()

    def measure(self) -> Measurement:
        st = self.state
        return Measurement(st.t, st.s, st.v)

    def advance(self, command: Command) -> PeriodRecord:
        """Issue ``command`` now and integrate one control period."""
        st, mon = self.state, self.monitor
        t0, s0, v0 = st.t, st.s, st.v
        self.actuators.issue(t0, max(command.traction_n, 0.0), max(command.braking_n, 0.0))
        mon.traction_impulse = mon.braking_impulse = 0.0
        integrate(self._model, st, self.actuators, self.period_s, self.h_max, mon)
        T = self.period_s
        return PeriodRecord(t0, s0, v0, (st.v - v0) / T, mon.traction_impulse / T, mon.braking_impulse / T)

    @property
    def at_rest_after_departure(self) -> bool:
        """True once the train has moved and come to rest again."""
        return self.state.departed and not self.state.moving
