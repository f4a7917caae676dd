"""The simulated "real" train: true parameters, delay lines, ZOH commands, integration."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from railmpc.dynamics import Actuators, KinematicState, StepMonitor, fast_model, integrate
from railmpc.track import Track
from railmpc.train import Train

LOSS_STREAM = 4  # spawn key of the lost-reading draws in the seed (0, 1: sensor, process; 3: faults)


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
        sensor, process = np.random.SeedSequence(0 if disturbance is None else disturbance.seed).spawn(2)
        self._sensor_rng = np.random.default_rng(sensor)
        self._process_rng = np.random.default_rng(process)
        seed = 0 if disturbance is None else disturbance.seed
        self._loss_rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(LOSS_STREAM,)))
        self.train = train
        self.track = track
        self.period_s = period_s
        self.h_max = period_s / substeps
        self._model = fast_model(train, track)
        self.state = KinematicState(0.0, start_m, 0.0)
        self.actuators = Actuators.for_train(train)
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
        """Issue ``command`` now and integrate one control period."""
        st, mon = self.state, self.monitor
        t0, s0, v0 = st.t, st.s, st.v
        self.actuators.issue(t0, max(command.traction_n, 0.0), max(command.braking_n, 0.0))
        mon.traction_impulse = mon.braking_impulse = 0.0
        d = self.disturbance
        if d is not None and d.accel_bound_mps2 > 0:
            a = self._process_rng.uniform(-d.accel_bound_mps2, d.accel_bound_mps2)
            self._model.extra_force_n = self.train.inertial_mass_kg * a
        integrate(self._model, st, self.actuators, self.period_s, self.h_max, mon)
        T = self.period_s
        return PeriodRecord(t0, s0, v0, (st.v - v0) / T, mon.traction_impulse / T, mon.braking_impulse / T)

    @property
    def at_rest_after_departure(self) -> bool:
        """True once the train has moved and come to rest again."""
        return self.state.departed and not self.state.moving
