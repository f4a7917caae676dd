"""When to re-plan beyond the thesis's node/milepost trigger, and when a trip is done.

Both controllers re-plan when the train passes a node (Algorithm 1) or milepost
(Algorithm 2). Once the plan (made from the state predicted a delay ahead) is the
final interval alone, that would leave it open loop, and a train that stopped short
would never reach another trigger. So from then on they also re-plan on time, every
0.25 s, whenever the predicted state has left the plan by 1 cm or 1 cm/s, and as long
as a command issued now still acts before the plan ends. Once the train is (nearly) at
rest within a tolerance of the stop, the trip is done: with noisy sensors a train would
otherwise creep to and fro. The delay-blind baseline keeps the thesis's trigger alone.
And a controller without any plan yet (its departure solve failed) tries again every
0.25 s rather than waiting at rest for a trigger it never reaches.

The final approach once started only when the train itself passed the last node but
one, a delay after its plan had become the last interval: a train 1 % heavier than its
model then ran 2.5 s on a stale plan and reached the braking limit too late.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from railmpc.dynamics import KinematicState
from railmpc.plant import Measurement

OFF_PLAN_M = 0.01  # position off the plan that triggers a final-approach re-plan [m]
OFF_PLAN_MPS = 0.01  # and speed [m/s]


def left_plan(pred: KinematicState, t_s: np.ndarray, s_m: np.ndarray, v_mps: np.ndarray) -> bool:
    """Whether the predicted state ``pred`` is more than 1 cm or 1 cm/s off the plan's
    nodes (``t_s``, ``s_m``, ``v_mps``) at its time."""
    s_plan = float(np.interp(pred.t, t_s, s_m))
    v_plan = float(np.interp(pred.t, t_s, v_mps))
    return abs(pred.s - s_plan) > OFF_PLAN_M or abs(pred.v - v_plan) > OFF_PLAN_MPS


@dataclass
class FinalApproach:
    """Args:
    destination_m: the stop [m].
    replan_s: in the final interval, re-plan at most this often [s] when off the plan.
    stop_tolerance_m: at rest (<= 0.05 m/s) this close to the stop, the trip is done.
    enabled: False for the delay-blind baseline.
    """

    destination_m: float
    replan_s: float = 1.0
    stop_tolerance_m: float = 0.25
    enabled: bool = True
    final: bool = False  # past the last trigger but one
    last_replan_t: float = field(default=-np.inf)

    def done(self, y: Measurement) -> bool:
        """The train rests within the stop tolerance (in the final interval)."""
        return self.final and y.v <= 0.05 and abs(self.destination_m - y.s) <= self.stop_tolerance_m

    def due(self, y: Measurement, off_plan: Callable[[Measurement], bool]) -> bool:
        """A time-triggered re-plan is due: final interval, long enough since the last
        one, and the train has left its plan (``off_plan`` is only asked then)."""
        return self.final and y.t - self.last_replan_t >= self.replan_s and off_plan(y)

    def retry(self, y: Measurement, has_plan: bool) -> bool:
        """No plan yet (the departure solve failed or ran out of budget): try again every
        ``replan_s`` instead of waiting for a trigger a train at rest never reaches."""
        return not has_plan and y.t - self.last_replan_t >= self.replan_s

    def replanned(self, t: float, triggers_ahead: int) -> None:
        """A re-plan at ``t`` with ``triggers_ahead`` nodes/mileposts still ahead."""
        self.last_replan_t = t
        self.final = self.enabled and triggers_ahead <= 1
