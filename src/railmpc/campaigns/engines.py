"""Many runs on the local process pool or on a Dask cluster, with bounded submission: a
window of chunks in flight, refilled as chunks finish, so the memory of the process that
submits and the scheduler's task count stay flat however long the campaign.

A chunk is a few runs sent as one task, sized so that a task lasts about
``target_s`` (:class:`Chunker`): a run of seconds goes alone, a run of microseconds (the
campaign-overhead benchmark's) in hundreds, which keeps the per-task cost of the pool or
the scheduler off each run. A chunk whose result is lost (its worker process died, the
cluster could not deliver it) is run again, its runs one by one, ``RETRIES`` times; a run
that still cannot complete is a row with its error (``lost``), never a lost campaign.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

Work = Callable[[Any], dict[str, Any]]
Lost = Callable[[Any, str], dict[str, Any]]  # the row of a run that could not complete

RETRIES = 3  # runs again of a run whose result was lost
TARGET_S = 0.5  # a chunk's aimed duration
MAX_CHUNK = 1000
PARENT_POLL_S = 0.5  # how often a pool worker checks that the process it serves is alive


def run_chunk(work: Work, items: tuple[Any, ...]) -> tuple[list[dict[str, Any]], float]:
    """``work`` on each item, in a worker: the rows and the seconds they took."""
    t0 = time.perf_counter()
    rows = [work(item) for item in items]
    return rows, time.perf_counter() - t0


@dataclass(frozen=True)
class Chunk:
    items: tuple[Any, ...]
    tries: int = 0


class Chunker:
    """The size of the next chunk: one run until runs have been timed, then as many as
    last ``target_s`` at the mean time per run so far (at most ``max_runs``)."""

    def __init__(self, target_s: float = TARGET_S, max_runs: int = MAX_CHUNK) -> None:
        self.target_s, self.max_runs = target_s, max_runs
        self.runs, self.seconds = 0, 0.0

    def timed(self, runs: int, seconds: float) -> None:
        self.runs += runs
        self.seconds += seconds

    def size(self) -> int:
        if self.runs == 0:
            return 1
        per_run = max(self.seconds / self.runs, 1e-9)
        return max(1, min(self.max_runs, int(self.target_s / per_run)))


class ChunkQueue:
    """The runs still to go: the items not yet sent, and the runs of lost chunks."""

    def __init__(self, items: Iterable[Any]) -> None:
        self._fresh = iter(items)
        self._again: deque[Chunk] = deque()

    def take(self, size: int) -> Chunk | None:
        if self._again:
            return self._again.popleft()
        items = tuple(itertools.islice(self._fresh, size))
        return Chunk(items) if items else None

    def failed(self, chunk: Chunk, why: str, lost: Lost) -> Iterator[dict[str, Any]]:
        """A chunk whose result was lost: its runs again one by one, or the error rows of
        those tried ``RETRIES`` times."""
        for item in chunk.items:
            if chunk.tries < RETRIES:
                self._again.append(Chunk((item,), chunk.tries + 1))
            else:
                yield lost(item, why)


def local_rows(
    work: Work, items: Iterable[Any], jobs: int, lost: Lost, target_s: float = TARGET_S
) -> Iterator[dict[str, Any]]:
    """``work(item)`` for every item on ``jobs`` processes, rows as chunks finish (in order,
    in this process, with one job). A worker that dies breaks the pool: its chunks and
    those in flight beside it go again on a new pool. An interrupt, or the generator closed
    before its end, ends the workers at once: the runs they were making are lost, not
    waited for."""
    if jobs == 1:
        for item in items:
            yield work(item)
        return
    queue, chunker, window = ChunkQueue(items), Chunker(target_s), 2 * jobs
    pool = _pool(jobs)
    pending: dict[Future[tuple[list[dict[str, Any]], float]], Chunk] = {}
    try:
        while True:
            while len(pending) < window and (chunk := queue.take(chunker.size())) is not None:
                pending[pool.submit(run_chunk, work, chunk.items)] = chunk
            if not pending:
                return
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                chunk = pending.pop(fut)
                try:
                    rows, seconds = fut.result()
                except BrokenProcessPool as exc:
                    broken = True
                    yield from queue.failed(chunk, f"worker died: {exc}", lost)
                    continue
                chunker.timed(len(rows), seconds)
                yield from rows
            if broken:
                for fut, chunk in pending.items():  # finished before the break, or lost with the pool
                    if fut.done() and not fut.cancelled() and fut.exception() is None:
                        rows, seconds = fut.result()
                        chunker.timed(len(rows), seconds)
                        yield from rows
                    else:
                        yield from queue.failed(chunk, "worker died beside it", lost)
                pending.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                pool = _pool(jobs)
    except BaseException:  # an interrupt, or the rows no longer wanted: the runs in flight are not waited for
        _stop_workers(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _pool(jobs: int) -> ProcessPoolExecutor:
    """A pool of ``jobs`` worker processes that end with this process, however it ends."""
    return ProcessPoolExecutor(max_workers=jobs, initializer=_exit_with_parent, initargs=(os.getpid(),))


def _exit_with_parent(parent_pid: int) -> None:
    """A pool worker's initializer: a daemon thread ends the worker once ``parent_pid``, the
    process it serves, is gone (the worker is then re-parented). A process killed with
    SIGKILL cannot end its workers; without this each would finish the run it was making
    and then wait for another task for ever."""

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="railmpc-parent-watch", daemon=True).start()


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """End ``pool``'s worker processes now, mid-run (``terminate_workers``, from Python 3.14;
    before it, each of the pool's processes is terminated as that method does)."""
    terminate = getattr(pool, "terminate_workers", None)
    if terminate is not None:
        terminate()
        return
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()


def dask_rows(
    scheduler: str, work: Work, items: Iterable[Any], lost: Lost, target_s: float = TARGET_S
) -> Iterator[dict[str, Any]]:
    """``work(item)`` for every item on a Dask cluster: ``scheduler`` is an address
    (``tcp://host:8786``) or ``local:N`` for a LocalCluster of N single-threaded worker
    processes started here. At most two chunks per worker thread are in flight. A worker
    that dies mid-chunk has it run again by the scheduler (``distributed.scheduler.
    allowed-failures``); a chunk the client cannot collect goes again (``RETRIES``)."""
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler.startswith("local:"):
        n = int(scheduler.removeprefix("local:"))
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(scheduler, timeout=30)
    tag = uuid.uuid4().hex[:8]
    queue, chunker = ChunkQueue(items), Chunker(target_s)
    by_key: dict[Any, Chunk] = {}
    running = as_completed()
    counter = itertools.count()
    threads, asked = 1, -1e9

    def fill() -> None:
        nonlocal threads, asked
        if time.monotonic() - asked > 5.0:  # workers may join or leave a running cluster
            threads, asked = max(1, sum(client.nthreads().values())), time.monotonic()
        while len(by_key) < 2 * threads and (chunk := queue.take(chunker.size())) is not None:
            fut = client.submit(run_chunk, work, chunk.items, key=f"railmpc-{tag}-{next(counter)}", pure=False)
            by_key[fut.key] = chunk
            running.add(fut)

    try:
        fill()
        for fut in running:
            chunk = by_key.pop(fut.key)
            try:
                rows, seconds = fut.result()
            except Exception as exc:  # the cluster's failure: run_chunk's work never raises
                yield from queue.failed(chunk, f"{type(exc).__name__}: {exc}"[:500], lost)
            else:
                chunker.timed(len(rows), seconds)
                yield from rows
            fut.release()
            fill()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
