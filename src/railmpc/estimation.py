"""State and mass estimation: an extended Kalman filter on (s, v[, mass ratio]).

The filter runs beside the controller. After each command it predicts the state over
one control period with the same actuator model and RK4 integrator as the plant and
the predictor (its own mirror of the delay lines, fed the commands as issued). At each
measurement it corrects with the noisy position and speed. With ``estimate_mass`` the
state also holds r = m_true / m_model; the acceleration is
``(F - R(v)) / (r m) - g sin(alpha)``. For a constant parameter an extended Kalman filter
is recursive (nonlinear) least squares on all the measurements so far; the small
random-walk variance on r (``mass_drift``) is its forgetting factor. Position, which
integrates the acceleration, makes the mass observable within the first acceleration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from railmpc.dynamics import Actuators, KinematicState, StepMonitor, fast_model, integrate
from railmpc.plant import Command, Measurement
from railmpc.track import Track
from railmpc.train import Train

FloatArray = NDArray[np.float64]

PLANNING_MARGIN_CAP = 0.01  # the largest margin on the planning mass, as a share of the nominal mass


@dataclass(frozen=True)
class KalmanSettings:
    """Args:
    position_var_m2, speed_var_m2ps2: the sensors' noise variances (R).
    accel_var_m2ps4: variance of the unmodelled acceleration, held over a period (Q).
    estimate_mass: also estimate the mass.
    mass_drift: variance of the mass ratio's random walk per period (forgetting).
    mass_var0: initial variance of the mass ratio (0.1^2: the mass known to about 10 %).
    planning_sigmas: the planner uses the mass estimate plus this many of its standard
        deviations (:attr:`KalmanEstimator.planning_mass_kg`).
    """

    position_var_m2: float = 0.1
    speed_var_m2ps2: float = 0.1
    accel_var_m2ps4: float = 0.1**2 / 3.0
    estimate_mass: bool = False
    mass_drift: float = 1e-9
    mass_var0: float = 0.01
    planning_sigmas: float = 0.0


class KalmanEstimator:
    """Extended Kalman filter of the train's position, speed and (optionally) mass.

    Args:
        model: the controller's model of the train (its mass is the nominal one).
        track: the track.
        period_s, substeps: the control period and RK4 sub-steps (as the plant's).
        settings: noise model and options.
        start_m: where the train starts at t = 0.
        start_v: its speed then (0: at rest, as every trip starts).
    """

    def __init__(
        self,
        model: Train,
        track: Track,
        period_s: float,
        substeps: int,
        settings: KalmanSettings,
        start_m: float,
        start_v: float = 0.0,
    ) -> None:
        self.settings = settings
        self.period_s = period_s
        self.h_max = period_s / substeps
        self.m0 = model.mass_kg
        self._fm = fast_model(model, track)
        self._model = model
        self.actuators = Actuators.for_train(model)
        n = 3 if settings.estimate_mass else 2
        self.x = np.zeros(n)
        self.x[0], self.x[1] = start_m, start_v
        if settings.estimate_mass:
            self.x[2] = 1.0
        speed_var = 1e-6 if start_v == 0.0 else settings.speed_var_m2ps2
        self.P = np.diag([settings.position_var_m2, speed_var, settings.mass_var0][:n])
        moving = start_v > 0.0
        self._state = KinematicState(0.0, start_m, start_v, moving=moving, departed=moving)
        self.log: list[tuple[float, float, float, float]] = []  # t, s, v, mass

    @property
    def mass_kg(self) -> float:
        """The current estimate of the mass [kg] (the model's without mass estimation)."""
        return self.m0 * (float(self.x[2]) if self.settings.estimate_mass else 1.0)

    @property
    def mass_sigma_kg(self) -> float:
        """The standard deviation of the mass estimate [kg] (0 without mass estimation)."""
        return self.m0 * float(np.sqrt(self.P[2, 2])) if self.settings.estimate_mass else 0.0

    @property
    def planning_mass_kg(self) -> float:
        """The mass the planner uses [kg]: the estimate plus ``planning_sigmas`` standard
        deviations. Braking a train heavier than planned runs it past the stop, which
        no later re-plan can undo once the braking is at its limit; braking one lighter
        than planned stops it short of its plan, which the re-plans make up by braking
        less. So the planner errs on the heavy side, by the estimate's own uncertainty,
        at most ``PLANNING_MARGIN_CAP`` of the nominal mass (early in the trip the
        uncertainty is the prior's 10 %, and a plan for a train 20 % heavier is no plan
        for this one)."""
        margin = min(self.settings.planning_sigmas * self.mass_sigma_kg, PLANNING_MARGIN_CAP * self.m0)
        return self.mass_kg + margin

    def update(self, y: Measurement) -> Measurement:
        """Correct with measurement ``y``; the estimate at ``y.t`` (a NaN or lost reading:
        the prediction alone, its covariance uncorrected)."""
        st = self.settings
        if not (math.isfinite(y.s) and math.isfinite(y.v)):
            s, v = float(self.x[0]), float(self.x[1])
            self._state = KinematicState(y.t, s, v, v > 0, self._state.departed or v > 0)
            self.log.append((y.t, s, v, self.mass_kg))
            return Measurement(y.t, s, v)
        H = np.zeros((2, self.x.size))
        H[0, 0] = H[1, 1] = 1.0
        R = np.diag([st.position_var_m2, st.speed_var_m2ps2])
        innov = np.array([y.s, y.v]) - self.x[:2]
        S = H @ self.P @ H.T + R
        K = self.P @ H.T @ np.linalg.inv(S)
        self.x = self.x + K @ innov
        # Joseph form: stays symmetric positive definite
        ikh = np.eye(self.x.size) - K @ H
        self.P = ikh @ self.P @ ikh.T + K @ R @ K.T
        self.x[1] = max(self.x[1], 0.0)  # trains do not roll back
        if st.estimate_mass:
            self.x[2] = float(np.clip(self.x[2], 0.5, 2.0))
        self._state = KinematicState(
            y.t, float(self.x[0]), float(self.x[1]), moving=self.x[1] > 0, departed=self._state.departed
        )
        self._state.departed = self._state.departed or self._state.moving
        self.log.append((y.t, float(self.x[0]), float(self.x[1]), self.mass_kg))
        return Measurement(y.t, float(self.x[0]), float(self.x[1]))

    def record(self, t: float, command: Command) -> None:
        """``command`` was issued at ``t``: predict the state over the period."""
        st, T = self.settings, self.period_s
        r = float(self.x[2]) if st.estimate_mass else 1.0
        self._fm.set_mass(self.m0 * r)
        self.actuators.issue(t, max(command.traction_n, 0.0), max(command.braking_n, 0.0))
        state = self._state.copy()
        v_start = state.v
        moving_start = state.moving
        mon = StepMonitor()
        integrate(self._fm, state, self.actuators, T, self.h_max, mon)
        f_net = (mon.traction_impulse - mon.braking_impulse) / T  # mean applied force [N]
        n = self.x.size
        A = np.eye(n)
        A[0, 1] = T
        moving = moving_start or state.moving
        if moving:
            tr = self._model
            v_mid = 0.5 * (v_start + state.v)
            m = self.m0 * r
            dadv = -(tr.davis_b_n_per_mps + 2.0 * tr.davis_c_n_per_mps2 * v_mid) / m
            A[1, 1] = 1.0 + T * dadv
            A[0, 1] = T + 0.5 * T * T * dadv
            if st.estimate_mass:
                drag = tr.davis_a_n + tr.davis_b_n_per_mps * v_mid + tr.davis_c_n_per_mps2 * v_mid**2
                dadr = -(f_net - drag) / (m * r)
                A[1, 2] = T * dadr
                A[0, 2] = 0.5 * T * T * dadr
        else:
            A[0, 1] = 0.0
        q = st.accel_var_m2ps4
        Q = np.zeros((n, n))
        if moving:
            Q[:2, :2] = q * np.array([[T**4 / 4, T**3 / 2], [T**3 / 2, T**2]])
        if st.estimate_mass:
            Q[2, 2] = st.mass_drift
        self.P = A @ self.P @ A.T + Q
        self.x[0], self.x[1] = state.s, state.v
        self._state = state
