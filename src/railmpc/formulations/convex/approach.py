"""Unequal delays in the interval into the stop: the committed braking played out first.

The interval into the stop holds one constant force, the braking to rest, and the
committed window (``window.py``) leaves it free: its one force cannot both follow the
brake's committed output and end at rest on the mark. But the brake applies what was
issued a delay ago for the window's length whatever the plan says, and a plan that takes
its force from the window's start expects to stop where the train does not: on a train
1.4 s / 2.8 s, committed braking 0.3 m/s^2 short of the plan's took it 2.4 m past the stop.

So once the window's end lies in the interval into the stop and braking is committed in
it, the re-plan starts there instead. The model is rolled over the window under the actuators as predicted at the
plan's start, their committed braking and no traction (a train braking into the stop
does not pull: the traction command issued now, which acts at the plan's start, is
zero), :func:`roll_window`; the plan from the state at the window's end is the one
interval to rest whose force the brake commands issued now set; and the rolled-out
states lead it (:func:`lead_with`), so that the controller reads the plan at the times
its channels act, as before.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from railmpc.delays import ChannelName
from railmpc.dynamics import ForceModel, KinematicState, fast_model, integrate
from railmpc.formulations.base import PlanRequest, TimePlan
from railmpc.formulations.convex.window import CommittedWindow
from railmpc.track import Track
from railmpc.train import Train

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class WindowRollout:
    """The model rolled over a committed window, one row per control period from the
    plan's start: time, position, speed and the actuators' outputs (traction, braking)
    [s, m, m/s, N]. It ends early where the train comes to rest (``moving`` False)."""

    t_s: FloatArray
    s_m: FloatArray
    v_mps: FloatArray
    traction_n: FloatArray
    braking_n: FloatArray
    moving: bool

    @property
    def end(self) -> tuple[float, float, float]:
        """The state at its end (t [s], s [m], v [m/s])."""
        return float(self.t_s[-1]), float(self.s_m[-1]), float(self.v_mps[-1])

    @property
    def end_force_n(self) -> float:
        """The signed force the actuators apply at its end (traction > 0)."""
        return float(self.traction_n[-1] - self.braking_n[-1])


def roll_window(
    request: PlanRequest, window: CommittedWindow, model: ForceModel, traction_delay_s: float
) -> WindowRollout | None:
    """The model (``model``) rolled from the request's state over the slow braking
    channel's committed ``window``, its traction command issued now zero (it acts
    ``traction_delay_s`` later, at the plan's start). None where there is no window to
    roll out: the slow channel is traction, or the request has no predicted actuators."""
    if window.slow is not ChannelName.BRAKING or request.actuators_at_start is None:
        return None
    acts = request.actuators_at_start.copy()
    acts.traction.issue(request.t_s - traction_delay_s, 0.0)
    v0 = max(request.v_mps, 0.0)
    state = KinematicState(request.t_s, request.s_m, v0, moving=v0 > 0.0, departed=True)
    h_max = window.period_s / window.substeps
    rows = [(state.t, state.s, state.v, acts.traction.applied, acts.braking.applied)]
    for _ in range(window.periods):
        if not state.moving:
            break
        integrate(model, state, acts, window.period_s, h_max)
        rows.append((state.t, state.s, state.v, acts.traction.applied, acts.braking.applied))
    t, s, v, trk, brk = (np.array(col) for col in zip(*rows, strict=True))
    return WindowRollout(t, s, v, trk, brk, state.moving)


def into_stop(
    request: PlanRequest, window: CommittedWindow, model: Train, track: Track, last_entry_m: float
) -> WindowRollout | None:
    """The ``model`` rolled over the committed ``window`` where braking is committed in it
    and its end lies in the interval into the stop (from ``last_entry_m``) or the train
    comes to rest in it; else None. With no braking committed the train is coasting or
    pulling into the stop (a minimum-energy approach), the traction over the window is the
    plan's to choose, and the interval into the stop keeps its free force."""
    left, v, lead = last_entry_m - request.s_m, max(request.v_mps, 0.0), window.length_s
    if left > lead * (v + lead):  # out of reach over the window (below 2 m/s^2 of pull)
        return None
    roll = roll_window(request, window, fast_model(model, track), model.traction_delay_s)
    if roll is None or not np.any(roll.braking_n > 0.0) or (roll.moving and roll.end[1] < last_entry_m):
        return None
    return roll


def lead_with(roll: WindowRollout, plan: TimePlan) -> TimePlan:
    """``plan`` (from the rollout's end) led by the rollout: its states, no traction and
    the committed braking (read by no channel: a brake command issued now acts after it)."""
    knots_t = np.concatenate((roll.t_s, plan.knots_t))
    traction = np.concatenate((np.zeros(roll.t_s.size), plan.traction_n))
    braking = np.concatenate((roll.braking_n, plan.braking_n))
    t_nodes = np.concatenate((roll.t_s[:-1], plan.t_nodes))
    s = np.concatenate((roll.s_m[:-1], plan.s_m))
    v = np.concatenate((roll.v_mps[:-1], plan.v_mps))
    return TimePlan(knots_t, traction, braking, t_nodes, s, v, plan.planned_lateness_s)
