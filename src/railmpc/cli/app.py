"""The ``railmpc`` command's Typer app, its consoles and the helpers every command uses."""

from __future__ import annotations

import math
import os
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path
from types import FrameType
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)
from rich.text import Text

from railmpc.scenario import ScenarioError, load_scenario
from railmpc.scenario.schema import ScenarioSpec

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Delay-compensating economic MPC for commuter trains.",
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts are plain: "[m/s]" and "[default: ...]" are text, not markup
)
err = Console(stderr=True)
# the --force every command that writes into a folder has (reproduce thesis words its own)
ForceOption = Annotated[
    bool, typer.Option("--force", help="Replace files in the output folder that railmpc did not write.")
]
out = Console()


def fail(message: str) -> typer.Exit:
    err.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    return typer.Exit(code=2)


class Terminated(KeyboardInterrupt):
    """A SIGTERM, raised in the main thread as an interrupt (:func:`sigterm_as_interrupt`)."""


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Inside the block, a SIGTERM (what ``kill``, a batch system or a container runtime
    sends) ends the work as Ctrl-C does: :class:`Terminated`, a KeyboardInterrupt, is
    raised in the main thread, so every ``finally`` on the way out runs (a campaign commits
    the runs it holds, an output folder is left whole). In a process forked inside the
    block the signal keeps its default action: the process ends."""
    here = os.getpid()

    def handler(signum: int, frame: FrameType | None) -> None:
        if os.getpid() != here:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        raise Terminated

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def check_out(target: Path, writes: tuple[str, ...] = (), force: bool = False, whole: str | None = None) -> None:
    """Refuse an output place that cannot or must not be written, before any work."""
    from railmpc.outputs import OutputError, check_output_place

    try:
        check_output_place(target, writes, force=force, replaces_folder_of=whole)
    except OutputError as e:
        raise fail(str(e)) from None


def remaining_s(task: Task) -> float | None:
    """The time ``task`` still needs at its average rate since it started (None before its
    first step). Rich's own estimate, over its last thousand samples, swings when runs
    finish in bursts (a chunk of runs at once)."""
    if task.total is None or not task.completed or task.elapsed is None:
        return None
    return max(task.total - task.completed, 0.0) * task.elapsed / task.completed


class AverageRemainingColumn(ProgressColumn):
    """The time remaining by :func:`remaining_s`."""

    max_refresh = 0.5

    def render(self, task: Task) -> Text:
        left = remaining_s(task)
        text = "-:--:--" if left is None else str(timedelta(seconds=int(left)))
        return Text(text, style="progress.remaining")


PLAIN_PROGRESS_S = 60.0  # with no terminal, a progress line at most this often [s]


class CountingProgress(Progress):
    """A progress bar of counted work (runs, cases) with its rate of completion: done/total,
    a free info field, elapsed and remaining time. With no terminal (a job under ``nohup``,
    a batch system) the bar is off, and a plain line says the same every ``every_s``
    seconds, and once more when a task that had one completes."""

    def __init__(self, console: Console, every_s: float = PLAIN_PROGRESS_S, **kwargs: Any) -> None:
        super().__init__(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            AverageRemainingColumn(),
            console=console,
            disable=not console.is_terminal,
            **kwargs,
        )
        self.every_s = every_s
        self._plain_at: dict[TaskID, float] = {}  # when each task's last plain line was written

    def update(self, task_id: TaskID, **kwargs: Any) -> None:
        super().update(task_id, **kwargs)
        if self.disable:
            self._plain_line(task_id)

    def _plain_line(self, task_id: TaskID) -> None:
        task = next((t for t in self.tasks if t.id == task_id), None)
        if task is None or task.total is None or task.start_time is None:
            return
        now = self.get_time()
        last = self._plain_at.get(task_id, task.start_time)
        finished = task.completed >= task.total
        if not (now - last >= self.every_s or (finished and task_id in self._plain_at)):
            return
        self._plain_at[task_id] = math.inf if finished else now  # a finished task says no more
        left = remaining_s(task)
        parts = [
            f"{task.description}: {task.completed:.0f}/{task.total:.0f} ({task.completed / max(task.total, 1):.1%})",
            *([str(task.fields["info"])] if task.fields.get("info") else []),
            f"{timedelta(seconds=int(now - task.start_time))} elapsed",
            *([f"about {timedelta(seconds=int(left))} left"] if left is not None and not finished else []),
        ]
        self.console.print(", ".join(parts), markup=False, highlight=False, soft_wrap=True)


def counting_progress() -> Progress:
    """The :class:`CountingProgress` of the commands, on stderr."""
    return CountingProgress(err, PLAIN_PROGRESS_S)


def load(scenario: str, closed_loop: bool = True) -> ScenarioSpec:
    try:
        spec = load_scenario(scenario, closed_loop=closed_loop)
    except ScenarioError as e:
        raise fail(str(e)) from None
    model_notes(spec)
    return spec


def size_warnings(spec: ScenarioSpec) -> None:
    from railmpc.scenario.loader import size_warnings

    for w in size_warnings(spec):
        err.print(f"[bold yellow]warning:[/] {escape(w)}", highlight=False, soft_wrap=True)


def model_notes(spec: ScenarioSpec) -> None:
    """Say what the scenario describes that the model leaves out."""
    if spec.track.tunnels and spec.train.tunnel_resistance:
        err.print(
            f"[yellow]note:[/] the track has {len(spec.track.tunnels)} tunnels; their extra resistance "
            "(the train's tunnel resistance) is not modelled",
            highlight=False,
        )
