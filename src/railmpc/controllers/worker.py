"""The real-time mode's re-solves in a worker process the loop can abandon.

A solver's own wall-clock check (IPOPT's iteration callback, Clarabel's time limit) is
read between iterations, and under load one iteration has taken seconds. So in the
real-time mode the loop hands each re-solve to a worker process and waits for it until
the request's deadline; a worker not done by then is killed, a spare worker takes over,
and the re-solve is a time-out. A re-solve then holds the loop for its deadline plus the
time to send a signal, whatever the load; the next spare is forked while the next re-solve
computes.

The workers are forked from the loop's process, so they start with every problem built
there (:meth:`railmpc.formulations.base.Formulation.prepare_run` runs in the loop's process
first). Each answer carries the formulation's new warm-start state back, and a worker's
first request carries the state the loop's process holds then (``warm_state`` /
``restore_warm_state``), so any worker starts a re-solve from the last plan the loop
received, as a formulation solving in the loop's process would. Needs the ``fork`` start
method (Linux and macOS); without it the re-solves run in the loop's process, held to
their deadlines by the solvers' own checks only.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import signal
import time
import weakref
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection

from railmpc.formulations.base import Formulation, PlanRequest, SolveResult, SolveStatus


def forking_available() -> bool:
    """Whether this platform can fork a worker process."""
    return hasattr(os, "fork") and "fork" in multiprocessing.get_all_start_methods()


@dataclass
class _Process:
    """A worker: its process id and the loop's end of its pipe."""

    pid: int
    conn: Connection
    current: bool = False  # it holds the loop's warm-start state (it has answered, or been sent it)

    def kill(self) -> None:
        """Kill it (it may be mid-solve: nothing it holds is needed); it is reaped later."""
        self.conn.close()
        try:
            os.kill(self.pid, signal.SIGKILL)
        except ProcessLookupError:  # already gone
            pass

    def reaped(self, wait: bool) -> bool:
        """Whether it has been reaped (``wait``: until it is)."""
        try:
            pid, _ = os.waitpid(self.pid, 0 if wait else os.WNOHANG)
        except ChildProcessError:
            return True
        return pid != 0


class _Pool:
    """The workers: the one that solves, a spare forked beforehand, and the killed ones
    not yet reaped."""

    def __init__(self) -> None:
        self.active: _Process | None = None
        self.spare: _Process | None = None
        self.dead: list[_Process] = []

    def living(self) -> list[_Process]:
        return [p for p in (self.active, self.spare) if p is not None]

    def kill_active(self) -> None:
        """The active worker is killed; the spare takes over."""
        if self.active is not None:
            self.active.kill()
            self.dead.append(self.active)
        self.active, self.spare = self.spare, None
        self.dead = [p for p in self.dead if not p.reaped(wait=False)]

    def close(self) -> None:
        for p in self.living():
            p.kill()
            self.dead.append(p)
        self.active = self.spare = None
        for p in self.dead:
            p.reaped(wait=True)
        self.dead.clear()


class SolveWorker:
    """A formulation whose re-solves run in a worker process, abandoned at their deadlines.

    Args:
        inner: the formulation; the loop's process keeps a copy whose warm-start state
            follows every answer, and each worker is forked from it.

    ``restarts`` counts the workers killed at a deadline (or lost).
    """

    def __init__(self, inner: Formulation) -> None:
        self.inner = inner
        self.restarts = 0
        self._pool = _Pool()
        weakref.finalize(self, self._pool.close)

    # --- the Formulation protocol
    def prepare_run(self, request: PlanRequest) -> None:
        """Build the run's problems here, then fork workers that start with them."""
        self.inner.prepare_run(request)
        self._pool.close()
        self._pool.active, self._pool.spare = self._fork(), self._fork()

    def set_mass(self, mass_kg: float) -> None:
        self.inner.set_mass(mass_kg)
        for p in self._pool.living():
            try:
                p.conn.send(("mass", mass_kg))
            except OSError:  # a worker that died: the next re-solve replaces it
                pass

    def warm_state(self) -> object:
        return self.inner.warm_state()

    def restore_warm_state(self, state: object) -> None:
        self.inner.restore_warm_state(state)

    def solve(self, request: PlanRequest) -> SolveResult:
        """The re-solve, computed by a worker; a time-out if it is not done by the
        request's deadline (that worker is then killed). Its ``solve_time_s`` is the time
        the loop waited, the pipe included."""
        wall0 = time.perf_counter()
        pool = self._pool
        if pool.active is None:
            pool.active = self._fork()
        conn = pool.active.conn
        try:
            warm = None if pool.active.current else self.inner.warm_state()
            conn.send(("solve", request, warm))
            pool.active.current = True
        except OSError:  # the worker died since its last answer
            return self._lost(wall0, SolveStatus.FAILED)
        if pool.spare is None:  # forked while the active worker computes
            pool.spare = self._fork()
        left = None if request.deadline_s is None else max(request.deadline_s - (time.perf_counter() - wall0), 0.0)
        if conn.poll(left):
            try:
                kind, payload, warm = conn.recv()
            except (EOFError, OSError):  # the worker died (not at a deadline): closed or reset
                return self._lost(wall0, SolveStatus.FAILED)
            if kind == "raised":
                raise payload
            self.inner.restore_warm_state(warm)
            return replace(payload, solve_time_s=time.perf_counter() - wall0)
        return self._lost(wall0, SolveStatus.TIMEOUT)

    def close(self) -> None:
        """Stop the workers (the run is over)."""
        self._pool.close()

    # --- the workers
    def _lost(self, wall0: float, status: SolveStatus) -> SolveResult:
        """A re-solve that gave nothing: its worker is killed and the spare takes over."""
        self._pool.kill_active()
        self.restarts += 1
        wall = time.perf_counter() - wall0
        return SolveResult(status, None, wall, wall, 0, math.nan, budget_exceeded=status is SolveStatus.TIMEOUT)

    def _fork(self) -> _Process:
        """A new worker forked from this process."""
        loop_end, worker_end = multiprocessing.Pipe()
        pid = os.fork()
        if pid == 0:  # the worker: serve until the loop's end closes, then leave at once
            code = 1
            try:
                loop_end.close()
                for p in self._pool.living():  # the other workers' pipes are the loop's
                    p.conn.close()
                _serve(self.inner, worker_end)
                code = 0
            finally:
                os._exit(code)
        worker_end.close()
        return _Process(pid, loop_end)


def _serve(inner: Formulation, conn: Connection) -> None:
    """The worker's loop: re-solves and mass updates from the loop's process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # an interrupt is the loop's to handle
    while True:
        try:
            kind, *args = conn.recv()
        except EOFError:
            return
        if kind == "mass":
            inner.set_mass(args[0])
            continue
        request, warm = args
        if warm is not None:  # sent with a worker's first request: its state from the fork may be stale
            inner.restore_warm_state(warm)
        try:
            res = inner.solve(request)
        except Exception as exc:  # raised again in the loop's process
            conn.send(("raised", exc, None))
            continue
        conn.send(("solved", res, inner.warm_state()))
