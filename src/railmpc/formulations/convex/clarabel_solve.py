"""One Clarabel solve of a convex re-plan's stacked rows, within the re-solve's deadline."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import clarabel
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from railmpc.formulations.base import SolveStatus

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Deadline:
    """Args:
    until: the re-solve's deadline, a ``time.perf_counter`` reading (infinite: none).
    own_limit_s: the settings' own time limit of each Clarabel solve [s] (None: none).
    """

    until: float = math.inf
    own_limit_s: float | None = None

    def limit(self, st: clarabel.DefaultSettings) -> bool:
        """Whether there is time left for another Clarabel solve; if so, ``st``'s time
        limit is set to what is left (and to the settings' own limit)."""
        left = self.until - time.perf_counter()
        if left <= 0.0:
            return False
        st.time_limit = min(left, self.own_limit_s if self.own_limit_s is not None else math.inf)
        return True


def clarabel_solve(
    P: sp.csc_matrix,
    q: FloatArray,
    stacked: tuple[list[sp.csr_matrix], list[FloatArray]],
    blocks: tuple[list[sp.csr_matrix], list[sp.csr_matrix], int],
    settings: tuple[clarabel.DefaultSettings, clarabel.DefaultSettings],
    deadline: Deadline,
    retry_infeasible: bool = False,
) -> tuple[SolveStatus, Any, float, int]:
    """Solve the ``stacked`` rows and right-hand sides (equalities, inequalities, then
    3-row cones; ``blocks``: the equality and inequality blocks and the number of cones)
    with the fast ``settings``; a numerical failure (with ``retry_infeasible``, a verdict of
    infeasibility too) is retried with the robust ones. No solve starts past the deadline,
    and each is given the time left: (status, Clarabel's solution, time in the solver,
    iterations)."""
    rows, rhs = stacked
    eq_A, in_A, n_soc = blocks
    fast, robust = settings
    A = stack(rows)
    b = np.concatenate(rhs)
    n_eq = sum(a.shape[0] for a in eq_A)
    n_in = sum(a.shape[0] for a in in_A)
    cones = [clarabel.ZeroConeT(n_eq), clarabel.NonnegativeConeT(n_in)] + [clarabel.SecondOrderConeT(3)] * n_soc
    if not deadline.limit(fast):
        return SolveStatus.TIMEOUT, None, 0.0, 0
    sol = clarabel.DefaultSolver(P, q, A, b, cones, fast).solve()
    status = status_of(sol.status)
    spent, iters = float(sol.solve_time), int(sol.iterations)
    if status is SolveStatus.FAILED or (retry_infeasible and status is SolveStatus.INFEASIBLE):
        if not deadline.limit(robust):
            return SolveStatus.TIMEOUT, None, spent, iters
        sol = clarabel.DefaultSolver(P, q, A, b, cones, robust).solve()
        status = status_of(sol.status)
        spent += float(sol.solve_time)
        iters += int(sol.iterations)
    return status, sol, spent, iters


def stack(rows: list[sp.csr_matrix]) -> sp.csc_matrix:
    """``rows`` one under the other, as the CSC matrix Clarabel takes: the matrix
    ``sp.vstack(rows, format="csc")`` gives, entry for entry, without its detour through
    COO. scipy joins CSR blocks directly, and one conversion to CSC follows;
    ``benchmarks/convex_stacking.py`` checks the two agree and times them."""
    A = sp.vstack(rows, format="csr").tocsc()
    A.sum_duplicates()  # as the COO route does (a no-op on rows without repeated entries)
    return A


def status_of(st: object) -> SolveStatus:
    """The re-solve status of Clarabel's ``st``."""
    name = str(st)
    if name.endswith("MaxTime"):  # stopped at the re-solve's deadline
        return SolveStatus.TIMEOUT
    if name.endswith("AlmostSolved"):
        return SolveStatus.INACCURATE
    if name.endswith("Solved"):
        return SolveStatus.OPTIMAL
    if "Infeasible" in name:
        return SolveStatus.INFEASIBLE
    return SolveStatus.FAILED
