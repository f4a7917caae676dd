"""An overspeed guard in the spirit of ATP, between the controller and the plant.

Every control period it takes the controller's command and asks: if this command goes
out now and full service braking follows from the next period on, does the train stay
within every speed limit, the one it is under and every lower one ahead? If not, it sends
the mildest command that does: traction cut, then graded service braking, then full. It
answers from its own state estimate (its own Kalman filter on the raw readings when the
sensors are noisy, two of its standard deviations added to the speed), its own mirrors of
the delay lines (fed the commands that actually reach the plant) and worst-case
assumptions: the disturbance bound pushes the train on, and the mass may be heavier than
the model's by the margin it is given. The delays may be anywhere from the model's to
``1 + delay_margin`` times them: it keeps one mirror with each and clears a command only
if it is safe from both, the commands in flight included (a braking that builds up late
brakes less than the model's, a released one may still be on in the longer mirror). It
shares no state with the controller; the loop tells the controller what went out.

The plans keep :func:`plan_margin_mps` under the limits, so that a train on its plan is
outside the guard's band and the guard acts only when the limit is really threatened.

The check is cheap where the train is far from any limit (a bound on the speed it could
reach before the brake acts), and a short roll-out of its model otherwise.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from railmpc.dynamics import KinematicState, ModeChannel, integrate
from railmpc.estimation import KalmanEstimator, KalmanSettings
from railmpc.events import EventKind, Events
from railmpc.history import CommandHistory
from railmpc.plant import Command, Measurement
from railmpc.predictor import Predictor
from railmpc.track import GRAVITY_MPS2, Track
from railmpc.train import Train

# an intervention ends once the command is safe with this much more speed: enough not to
# chatter at the edge of the check, small because the guard holds each intervention until
# the train has lost that much and the controller then catches up (0.3 m/s made 25
# interventions on a noisy 31 km run and cost 16.8 % more energy; 0.05 m/s, 2 and 0.5 %)
RELEASE_MPS = 0.05
BRAKE_GRADES = (0.25, 0.5, 0.75)  # the shares of full service braking it tries before full


@dataclass(frozen=True)
class GuardSettings:
    """Args:
    delay_margin: the delays may be up to the model's times ``1 + delay_margin``.
    mass_margin: the braking it counts on is that of a train ``1 + mass_margin`` heavier.
    tolerance_mps: it keeps the speed this far under every limit (what its estimate and
        model may be off by).
    accel_bound_mps2: an unmodelled acceleration that may push the train on [m/s^2].
    sigmas: standard deviations of its speed estimate added to it (noisy sensors).
    sensor_position_var_m2, sensor_speed_var_m2ps2: the sensors' variances (0: exact
        readings, no filter).
    process_accel_bound_mps2: the bound of the zero-mean acceleration noise (its filter's Q).
    """

    delay_margin: float = 0.0
    mass_margin: float = 0.0
    tolerance_mps: float = 0.05
    accel_bound_mps2: float = 0.0
    sigmas: float = 2.0
    sensor_position_var_m2: float = 0.0
    sensor_speed_var_m2ps2: float = 0.0
    process_accel_bound_mps2: float = 0.0  # the zero-mean noise its filter allows for


NOISE_SIGMAS = 3.0  # the plans keep this many more of its standard deviations below its band


def steady_speed_sigma(settings: GuardSettings, period_s: float) -> float:
    """The standard deviation of the guard's speed estimate in steady motion [m/s]: the
    steady state of its Kalman filter on the constant-speed model (its own filter drops to
    it within seconds of the start; 0 with exact readings)."""
    if settings.sensor_position_var_m2 <= 0 and settings.sensor_speed_var_m2ps2 <= 0:
        return 0.0
    T = period_s
    q = max(settings.process_accel_bound_mps2**2 / 3.0, 1e-6)
    A = np.array([[1.0, T], [0.0, 1.0]])
    Q = q * np.array([[T**4 / 4, T**3 / 2], [T**3 / 2, T**2]])
    R = np.diag([max(settings.sensor_position_var_m2, 1e-6), max(settings.sensor_speed_var_m2ps2, 1e-6)])
    prior = scipy.linalg.solve_discrete_are(A.T, np.eye(2), Q, R)
    post = prior - prior @ np.linalg.solve(prior + R, prior)
    return math.sqrt(max(float(post[1, 1]), 0.0))


def plan_margin_mps(settings: GuardSettings, period_s: float) -> float:
    """How far under every limit the plans must keep for the guard to leave a train on its
    plan alone: its tolerance, the standard deviations it adds to its estimate, and
    :data:`NOISE_SIGMAS` more for the estimate's own error (with thesis noise 0.205 m/s at
    the default tolerance; with a smaller margin it braked a noisy convex run 3 times in
    200 s, and the catching up cost 22 % more energy than the run without it)."""
    return settings.tolerance_mps + (settings.sigmas + NOISE_SIGMAS) * steady_speed_sigma(settings, period_s)


class OverspeedGuard:
    """Args:
    model: the train as the guard knows it (the controller's model).
    track: the track (the limits the head of the train sees).
    period_s, substeps: the control period and the RK4 sub-steps.
    settings: its margins.
    origin_m: where the train starts.
    """

    def __init__(
        self, model: Train, track: Track, period_s: float, substeps: int, settings: GuardSettings, origin_m: float
    ) -> None:
        self.settings = settings
        slow = model
        # its roll-outs brake a heavier train (with the model's mass, a train 15 % heavier
        # than it ran 0.2 m/s over a limit under an intervention that came too late)
        heavy = slow.with_mass_factor(1.0 + settings.mass_margin)
        self.model, self.track, self.period_s = slow, track, period_s
        # its mirrors of the delay lines: the model's delays (its best guess of what acts
        # now, and the state a lost reading is rolled on from) and, with a delay margin, the
        # longest delays it allows for
        self.predictor = Predictor(heavy, track, period_s, substeps)
        self.mirrors = [self.predictor]
        if settings.delay_margin > 0.0:
            late = heavy.with_delay_factors(1.0 + settings.delay_margin, 1.0 + settings.delay_margin)
            self.mirrors.append(Predictor(late, track, period_s, substeps))
        self.estimator: KalmanEstimator | None = None
        if settings.sensor_position_var_m2 > 0 or settings.sensor_speed_var_m2ps2 > 0:
            ks = KalmanSettings(
                position_var_m2=max(settings.sensor_position_var_m2, 1e-6),
                speed_var_m2ps2=max(settings.sensor_speed_var_m2ps2, 1e-6),
                accel_var_m2ps4=max(settings.process_accel_bound_mps2**2 / 3.0, 1e-6),
            )
            self.estimator = KalmanEstimator(slow, track, period_s, substeps, ks, origin_m)
        self.origin_m = origin_m
        self._y_prev: Measurement | None = None
        self.brake_n = model.safety_braking_cap_n
        mu = model.braking_rate_limit_n_per_s
        # from a brake command to full braking, less its delay: the ramp, a period of hold
        self._ramp_s = (self.brake_n / mu if mu else 0.0) + 2 * period_s
        # the steepest descent's pull, and the weakest deceleration anywhere (for how far ahead to look)
        self._downhill = GRAVITY_MPS2 * slow.gravity_share * max(-float(np.min(track.gradient.values)), 0.0)
        v_top = max(track.max_limit_mps, 1.0)
        b_top = float(np.min(slow.safety_braking(np.linspace(0.0, v_top, 20)))) / slow.inertial_mass_kg
        self._b_min = max(b_top / (1.0 + settings.mass_margin) - self._downhill - settings.accel_bound_mps2, 0.05)
        self.events = Events()  # its distinct interventions
        self._read = 0  # the entries of the command history it has followed
        self.active: list[bool] = []  # per period: the guard overrode the command
        self.checks = 0  # roll-outs made (the cheap bound did not clear the command)

    # --- the state it works from
    def _state(self, y: Measurement) -> tuple[float, float, float]:
        """(t, s, v) to check from: the filter's estimate with its margin, the reading, or
        the last state rolled on when the reading is lost."""
        if self.estimator is not None:
            est = self.estimator.update(y)
            sd = math.sqrt(max(float(self.estimator.P[1, 1]), 0.0))
            return est.t, est.s, est.v + self.settings.sigmas * sd
        if math.isfinite(y.s) and math.isfinite(y.v):
            self._y_prev = y
            return y.t, y.s, y.v
        if self._y_prev is None:
            return y.t, self.origin_m, 0.0
        st = self.predictor.roll_last_period(self._y_prev)
        self._y_prev = Measurement(y.t, st.s, st.v)
        return y.t, st.s, st.v

    # --- what braking can do
    def _lowest_limit(self, a: float, b: float) -> float:
        """The lowest limit on [a, b]."""
        fm = self.predictor.fast
        i = max(bisect.bisect_right(fm.l_starts, a) - 1, 0)
        j = max(bisect.bisect_right(fm.l_starts, b) - 1, 0)
        return min(fm.l_values[i : j + 1])

    def _within(self, s0: float, v0: float, s1: float, v1: float) -> bool:
        """The speed, linear in position from (s0, v0) to (s1, v1), stays ``tolerance_mps``
        under every limit on the way (the plant's own check,
        :meth:`railmpc.dynamics.ForceModel.overspeed`: a check of the higher end speed
        against the lowest limit on the way made the guard brake a minimum-time plan's
        approach to a restriction early)."""
        return self.predictor.fast.overspeed(s0, v0, s1, v1) <= -self.settings.tolerance_mps

    def _braked(self, s: float, v: float) -> bool:
        """From (s, v) with the brake fully on, every limit holds: the one here and every
        lower one ahead. The braking is the train's limit at each speed for a train
        ``mass_margin`` heavier, gravity and resistance are the model's and the disturbance
        pushes on (leaving the resistance out, the guard braked 1.5 s before a minimum-time
        plan did in a run without any error)."""
        st, fm = self.settings, self.predictor.fast  # the heavier train's forces
        dt = 0.05
        for _ in range(20000):
            reach = v * v / (2.0 * self._b_min) + 1.0
            if v <= self._lowest_limit(s, s + reach) - st.tolerance_mps:
                return True  # below every limit it could still meet
            a = fm.accel(s, v, 0.0, math.inf)[0] + st.accel_bound_mps2
            if a >= 0.0:
                return False  # it cannot slow down here
            v1 = max(v + a * dt, 0.0)
            s1 = s + 0.5 * (v + v1) * dt
            if not self._within(s, v, s1, v1):
                return False
            s, v = s1, v1
        return False

    def _horizon_s(self, mirror: Predictor, t: float, cmd: Command) -> float:
        """How long a roll-out from ``mirror`` runs: until full braking, issued one period
        after ``cmd``, has built up and held a period. Its delay is the braking channel's own
        (:meth:`railmpc.dynamics.Channel.delay_for`), the long one of a mode-dependent brake
        when traction is on, queued or asked for then."""
        if not isinstance(mirror.actuators.braking, ModeChannel):
            delay = mirror.actuators.braking.delay_s  # one delay: nothing to roll on
        else:
            acts = mirror.actuators.copy()
            acts.issue(t, cmd.traction_n, cmd.braking_n)
            delay = acts.braking.delay_for(self.brake_n, acts.traction)
        return delay + self._ramp_s + self.period_s

    def _safe(self, t: float, s: float, v: float, cmd: Command) -> bool:
        """``cmd`` now and full braking from the next period keep the train within the limits,
        whichever of its mirrors' delays the train has."""
        m, st = self.model, self.settings
        horizons = [self._horizon_s(mirror, t, cmd) for mirror in self.mirrors]
        H = max(horizons)
        # the most traction that can act before the brake does: applied, queued or asked for
        pulls = [cmd.traction_n]
        for mirror in self.mirrors:
            trk = mirror.actuators.traction
            pulls += [trk.applied, trk.target, *(f for _, f in trk.queue)]
        f_up = min(max(pulls), float(m.max_traction(np.array([max(v, 0.0)]))[0]))
        a_up = f_up / m.inertial_mass_kg + self._downhill + st.accel_bound_mps2
        v_up = v + a_up * H
        s_up = s + v_up * H
        tol = self.settings.tolerance_mps
        if v_up <= self._lowest_limit(s, s_up + v_up * v_up / (2.0 * self._b_min) + 1.0) - tol:
            return True  # far from every limit: no roll-out needed
        if self._lowest_limit(s, s_up) - tol >= v_up and self._braked(s_up, v_up):
            return True
        self.checks += 1
        return all(self._rolled_out(mirror, h, t, s, v, cmd) for mirror, h in zip(self.mirrors, horizons, strict=True))

    def _rolled_out(self, mirror: Predictor, H: float, t: float, s: float, v: float, cmd: Command) -> bool:
        """From ``mirror``'s delay lines, ``cmd`` now and full braking from the next period
        keep the train within the limits for ``H`` (:meth:`_horizon_s`: until the brake is
        full), and the brake then does."""
        acts = mirror.actuators.copy()
        fm = mirror.fast
        fm.extra_force_n = self.model.inertial_mass_kg * self.settings.accel_bound_mps2  # the disturbance pushes on
        state = KinematicState(t, s, max(v, 0.0), moving=v > 0, departed=v > 0)
        acts.issue(t, cmd.traction_n, cmd.braking_n)
        tk = t
        try:
            while tk < t + H - 1e-9:
                s0, v0 = state.s, state.v
                integrate(fm, state, acts, self.period_s, mirror.h_max)
                tk += self.period_s
                if not self._within(s0, v0, state.s, state.v):
                    return False
                acts.issue(tk, 0.0, self.brake_n)
        finally:
            fm.extra_force_n = 0.0
        return self._braked(state.s, state.v)

    @property
    def interventions(self) -> int:
        return len(self.events)

    def supervise(self, y: Measurement, cmd: Command, history: CommandHistory) -> Command:
        """The command that goes to the plant: ``cmd`` if it keeps every limit, else the
        mildest of: traction off (the controller's braking kept), then service braking at
        a quarter, half and three quarters of full, then full braking, that does."""
        self.follow(history)
        t, s, v = self._state(y)
        # once it has intervened it lets go, and grades its braking, only with some speed in
        # hand, so that it does not chatter at the edge of its check
        held = bool(self.active and self.active[-1])
        v_check = v + (RELEASE_MPS if held else 0.0)
        out = cmd
        if not self._safe(t, s, v_check, cmd):
            out = next((c for c in self._grades(cmd) if self._safe(t, s, v_check, c)), Command(0.0, self.brake_n))
        acted = out != cmd
        if acted and not held:
            self.events.add(y.t, EventKind.GUARD)
        self.active.append(acted)
        return out

    def _grades(self, cmd: Command) -> list[Command]:
        """The interventions milder than full braking, mildest first."""
        out = [Command(0.0, cmd.braking_n)] if cmd.traction_n > 0.0 else []
        for share in BRAKE_GRADES:
            brake = share * self.brake_n
            if brake > cmd.braking_n:
                out.append(Command(0.0, brake))
        return out

    def follow(self, history: CommandHistory) -> None:
        """Its mirror and its filter follow what reached the plant since it last looked."""
        for entry in history.since(self._read):
            for mirror in self.mirrors:
                mirror.record(entry.t_s, entry.sent)
            if self.estimator is not None:
                self.estimator.record(entry.t_s, entry.sent)
        self._read = len(history)
