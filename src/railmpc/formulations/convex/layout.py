"""The named columns of one convex re-solve (its variable layout).

Columns 0 and 1 hold the arrival window's lateness and earliness slacks. Then, per
interval k of the sub-problem, a group of ``n_per`` columns: the node speed v_k, the
inverse speed rho_k, the control gamma_k = rho_k F_k / m and, with an energy term, its
epigraph e_k; then the final node speed. With a rate limit the node forces g_0..g_n
follow, then (with a braking reserve) one slack per node force; without a rate limit,
three per interval instead (on gamma, and on its kinetic-energy cone: within the reserve,
beyond B_max). Then (with the energy cones) the stop cone's slack, then four slacks per
passing point still ahead (its lateness, earliness, speed above its maximum, below its
minimum). Nothing outside the convex formulation indexes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, TypeVar

import numpy as np
from numpy.typing import NDArray

IntArray = NDArray[np.int64]
K = TypeVar("K", int, IntArray)  # a column index, or an array of them


@dataclass(frozen=True)
class Columns:
    n_per: int  # columns per interval group (3, or 4 with the energy epigraph)
    n_int: int  # intervals
    ng: int = 0  # node forces (rate-limited plans)
    nr: int = 0  # braking-reserve slacks, one per node force (three per interval without a rate limit)
    nstop: int = 0  # the stop cone's slack
    npass: int = 0  # passing points ahead (four slacks each)

    LATE: ClassVar[int] = 0
    EARLY: ClassVar[int] = 1
    FIRST: ClassVar[int] = 2  # the first interval group

    def v(self, k: K) -> K:
        """The speed at node k (k = n_int: the final node)."""
        return self.FIRST + self.n_per * k

    def rho(self, k: K) -> K:
        return self.FIRST + 1 + self.n_per * k

    def gamma(self, k: K) -> K:
        return self.FIRST + 2 + self.n_per * k

    @property
    def ncols(self) -> int:
        """The interval groups, the final speed and the window's slacks."""
        return self.FIRST + self.n_per * self.n_int + 1

    @property
    def nx(self) -> int:
        return self.ncols + self.ng + self.nr + self.nstop + 4 * self.npass

    @property
    def speeds(self) -> slice:
        return slice(self.FIRST, self.ncols, self.n_per)

    @property
    def rhos(self) -> slice:
        return slice(self.FIRST + 1, self.ncols - 1, self.n_per)

    @property
    def gammas(self) -> slice:
        return slice(self.FIRST + 2, self.ncols - 1, self.n_per)

    @property
    def node_forces(self) -> slice:
        return slice(self.ncols, self.ncols + self.ng)

    @property
    def reserves(self) -> slice:
        return slice(self.ncols + self.ng, self.ncols + self.ng + self.nr)

    def cone_slacks(self, k: K) -> tuple[K, K]:
        """A piecewise-constant plan's reserve-cone slacks of interval k (within the
        reserve, beyond B_max); its gamma slack is ``reserves.start + k``."""
        c = self.ncols + self.ng + self.n_int + k
        return c, c + self.n_int

    @property
    def stop_slack(self) -> int:
        return self.ncols + self.ng + self.nr

    @property
    def all_passing_slacks(self) -> slice:
        start = self.stop_slack + self.nstop
        return slice(start, start + 4 * self.npass)

    def passing_slacks(self, i: int) -> tuple[int, int, int, int]:
        """Passing point i's (late, early, over its maximum speed, under its minimum)."""
        c = self.all_passing_slacks.start + 4 * i
        return c, c + 1, c + 2, c + 3
