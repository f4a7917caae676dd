"""Delay compensation by model-based prediction (thesis Algorithm 1, steps 1-2).

The predictor keeps a mirror of the train's actuators (delay lines and rate limiters),
fed with every command the controller issues. From a measured (t, s, v) it rolls the
controller's model of the train forward over the commands still in the buffers, to the
time at which a command issued now will start to act.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from railmpc.dynamics import Actuators, ForceModel, KinematicState, advance_actuators, fast_model, integrate
from railmpc.plant import Command, Measurement
from railmpc.track import Track
from railmpc.train import Train


class Predictor:
    """Args:
    model: the controller's model of the train (its delays are the assumed delays).
    track: the track.
    period_s: T_S [s]; the prediction is integrated period by period on the same grid
        as the plant, so a perfect model predicts the plant exactly.
    substeps: RK4 sub-steps per period (as the plant's).
    """

    def __init__(self, model: Train, track: Track, period_s: float, substeps: int) -> None:
        self.period_s = period_s
        self.h_max = period_s / substeps
        self.model = model
        self._model = fast_model(model, track)
        self.actuators = Actuators.for_train(model)
        self.predicted_actuators = self.actuators  # the actuators at the end of the last prediction
        # the delay lines once the last prediction's upcoming commands were issued (the
        # actuators now without any)
        self.committed_actuators = self.actuators
        self._before_last: tuple[Actuators, Command] | None = None  # the actuators then, the command

    @property
    def fast(self) -> ForceModel:
        """The model the predictor integrates (with the mass it was last given)."""
        return self._model

    def set_mass(self, mass_kg: float) -> None:
        """Predict with this mass from now on (an online estimate)."""
        self._model.set_mass(mass_kg)

    def record(self, t: float, command: Command) -> None:
        """Tell the predictor that ``command`` was issued at ``t`` for one period."""
        self._before_last = (self.actuators.copy(), command)
        self.actuators.issue(t, max(command.traction_n, 0.0), max(command.braking_n, 0.0))
        advance_actuators(self.actuators, t, self.period_s, self.h_max)

    def roll_last_period(self, y: Measurement) -> KinematicState:
        """The state ``y`` (at the time of the last recorded command) rolled over that
        command's period: a dead-reckoned stand-in for a lost reading."""
        state = KinematicState(y.t, y.s, max(y.v, 0.0), moving=y.v > 0.0, departed=y.v > 0.0)
        if self._before_last is None:
            return state
        acts, cmd = self._before_last
        acts = acts.copy()
        acts.issue(y.t, max(cmd.traction_n, 0.0), max(cmd.braking_n, 0.0))
        integrate(self._model, state, acts, self.period_s, self.h_max)
        return state

    def predict(self, y: Measurement, horizon_s: float, upcoming: Sequence[Command] = ()) -> KinematicState:
        """State of the model ``horizon_s`` seconds after the measurement ``y``, or, with
        ``upcoming`` commands (issued one per period from ``y.t`` on, not yet recorded), that
        long after the last of their periods.

        A zero horizon and no upcoming commands return the measurement itself (the identity).
        """
        state = KinematicState(y.t, y.s, max(y.v, 0.0), moving=y.v > 0.0, departed=y.v > 0.0)
        self.predicted_actuators = self.committed_actuators = self.actuators
        if horizon_s <= 0.0 and not upcoming:
            return state
        acts = self.actuators.copy()
        for i, cmd in enumerate(upcoming):
            acts.issue(y.t + i * self.period_s, max(cmd.traction_n, 0.0), max(cmd.braking_n, 0.0))
            integrate(self._model, state, acts, self.period_s, self.h_max)
        if upcoming:
            self.committed_actuators = acts.copy()
        self.predicted_actuators = acts
        full = math.floor(horizon_s / self.period_s + 1e-9)
        for _ in range(full):
            integrate(self._model, state, acts, self.period_s, self.h_max)
        rest = horizon_s - full * self.period_s
        if rest > 1e-9:
            integrate(self._model, state, acts, rest, self.h_max)
        return state
