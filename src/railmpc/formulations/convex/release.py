"""A rate-limited plan does not release its final braking to brake beyond the reserve later.

A plan starts from the force the actuators apply when a command issued now first acts.
Where that is braking, the optimum may ramp it off and brake harder further on: lateness
is priced against the braking reserve's slack, and the time a later brake saves can pay
for braking beyond the reserve into the stop. But a released brake takes the braking
delay and its ramp to come back, and the reserve is what the next re-plans have in hand
for the model's errors; spent on time, it is gone when an error shows.

So a re-plan in the final brake (the last plan braked over every interval ahead) whose
plan releases the braking applied at its start (its second node force above its first)
and brakes beyond the reserve is solved again with every node force after the first at
or below the braking at the start (:func:`hold_rows`). If that has no solution (the
stop needs less braking than is applied), or has one only where the relaxation opens
further than the first plan's and a tolerance (:func:`holds_up`; an interval that takes
longer than its speeds allow can "gain" the speed the held braking takes away), the first
plan stands.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from railmpc.formulations.convex.layout import Columns
from railmpc.formulations.convex.template import FloatArray
from railmpc.formulations.convex.window import OFF_SHARE


def releases(cols: Columns, x: FloatArray, last_forces: FloatArray, reserve: float, bmax: float) -> bool:
    """Whether the re-solve's solution ``x`` (columns ``cols``) is a rate-limited plan in the
    final brake (``last_forces``: the last plan's forces over the intervals ahead) that
    releases the braking applied at its start and brakes beyond the ``reserve`` later
    (``bmax``: the braking limit; forces per unit mass)."""
    if not (cols.ng and cols.n_int >= 2 and reserve > 0.0) or not in_final_brake(last_forces):
        return False
    return releases_into_reserve(x[cols.node_forces], (1.0 - reserve) * bmax, OFF_SHARE * bmax)


def in_final_brake(last_forces: FloatArray) -> bool:
    """Whether the last plan's forces over the intervals ahead (per unit mass) brake on every one."""
    return last_forces.size > 0 and bool(np.all(np.isfinite(last_forces))) and bool(np.all(last_forces < 0.0))


def releases_into_reserve(node_forces: FloatArray, soft_braking: float, tol: float) -> bool:
    """Whether a plan's ``node_forces`` (signed, per unit mass; the first is the applied
    force) release the braking applied at the start and, further on, brake beyond
    ``soft_braking`` (the braking the reserve leaves), each by more than ``tol``."""
    g = node_forces
    if g.size < 3 or g[0] >= -tol:
        return False
    return bool(g[1] > g[0] + tol) and float(np.min(g)) < -soft_braking - tol


def relaxation_slack(cols: Columns, x: FloatArray) -> FloatArray:
    """rho_k v_bar_k - 1 per interval of the solution ``x``: 0 where the interval's inverse
    speed is the one its node speeds give, > 0 where the relaxation is open."""
    v, rho = x[cols.speeds], x[cols.rhos]
    return rho * (0.5 * (v[:-1] + v[1:])) - 1.0


def relaxation_gap(cols: Columns, x: FloatArray) -> float:
    """The solution's largest |rho v_bar - 1| over its intervals (:func:`relaxation_slack`)."""
    return float(np.max(np.abs(relaxation_slack(cols, x))))


def holds_up(cols: Columns, first: FloatArray, held: FloatArray, open_tol: float) -> bool:
    """Whether the held solution ``held`` may replace the ``first``: its relaxation opens no
    further than the first's, or than ``open_tol``."""
    return relaxation_gap(cols, held) <= max(relaxation_gap(cols, first), open_tol)


def hold_rows(cols: Columns, start_force: float) -> tuple[sp.csr_matrix, FloatArray]:
    """Rows ``A x <= b``: every node force after the first at or below ``start_force``
    (signed, per unit mass: at least the braking applied at the start)."""
    k = np.arange(1, cols.ng)
    A = sp.csr_matrix((np.ones(k.size), (np.arange(k.size), cols.node_forces.start + k)), shape=(k.size, cols.nx))
    return A, np.full(k.size, start_force)
