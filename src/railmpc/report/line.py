"""Figures of a whole line: speed against position with the speed limits and the gradient,
force against position, and time against position with the timetable's windows."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: figures are files
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from railmpc.formulations.base import NO_PLAN, SolveStatus
from railmpc.results import JourneyResult
from railmpc.track import Track

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Profile:
    """A speed (and optionally force and time) profile over positions, for drawing."""

    label: str
    s_m: FloatArray
    v_mps: FloatArray
    force_n: FloatArray | None = None  # at the nodes or per interval (len(s) - 1)
    t_s: FloatArray | None = None  # from the journey's start


@dataclass(frozen=True)
class Window:
    """A timing point's window at a position, from the journey's start [s]."""

    position_m: float
    earliest_s: float | None
    latest_s: float | None


def _steps(track: Track, lo: float, hi: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(positions, speed limit, gradient permille) as step lines over [lo, hi]."""
    cuts = sorted({lo, hi, *[s for s in track.speed_limit.starts_m if lo < s < hi]})
    cuts += [s for s in track.gradient.starts_m if lo < s < hi]
    x = np.array(sorted(set(cuts)))
    xs = np.repeat(x, 2)[1:-1]
    mids = 0.5 * (x[:-1] + x[1:])
    lim = np.repeat(track.limit(mids), 2)
    grad = np.repeat(1000.0 * track.gradient.at(mids), 2)
    return xs, lim, grad


def line_figure(
    track: Track,
    profiles: Sequence[Profile],
    title: str,
    stops_m: Sequence[float] = (),
    windows: Sequence[Window] = (),
) -> Figure:
    """Speed against position (limits, gradient on a second axis, stops marked); a force
    panel if a profile has forces; a time panel against the windows if one has times. A
    profile labelled "_" continues the one before it (a journey's next section)."""
    with_force = any(p.force_n is not None for p in profiles)
    with_time = any(p.t_s is not None for p in profiles) and bool(windows)
    rows = 1 + with_force + with_time
    fig, axes = plt.subplots(rows, 1, figsize=(11, 3.6 * rows), sharex=True, constrained_layout=True, squeeze=False)
    ax = axes[:, 0]
    lo = min(float(p.s_m[0]) for p in profiles)
    hi = max(float(p.s_m[-1]) for p in profiles)
    xs, lim, grad = _steps(track, lo, hi)
    km = 1e-3
    colour, colours = -1, []
    for p in profiles:
        colour += p.label != "_"
        colours.append(f"C{max(colour, 0)}")
    ax[0].plot(xs * km, lim * 3.6, color="C3", lw=1.0, label="speed limit (at the head of the train)")
    for i, p in enumerate(profiles):
        ax[0].plot(p.s_m * km, p.v_mps * 3.6, color=colours[i], lw=1.2, label=p.label)
    for s in stops_m:
        if lo <= s <= hi:
            ax[0].axvline(s * km, color="0.6", lw=0.6, ls=":")
    ax[0].set_ylabel("speed [km/h]")
    ax[0].set_ylim(0, 1.15 * max(float(np.max(lim)) * 3.6, 1.0))
    ax[0].legend(loc="lower right", fontsize=8)
    g = ax[0].twinx()
    g.fill_between(xs * km, grad, color="0.5", alpha=0.15, step=None, label="gradient")
    g.set_ylabel("gradient [‰] (curves included)", color="0.4")
    span = max(float(np.max(np.abs(grad))), 1.0)
    g.set_ylim(-3 * span, 3 * span)
    row = 1
    if with_force:
        for i, p in enumerate(profiles):
            if p.force_n is None:
                continue
            f = p.force_n
            if f.size == p.s_m.size - 1:  # per interval: a step line
                xs_f = np.repeat(p.s_m, 2)[1:-1]
                ax[row].plot(xs_f * km, np.repeat(f, 2) * 1e-3, color=colours[i], lw=1.0, label=p.label)
            else:
                ax[row].plot(p.s_m * km, f * 1e-3, color=colours[i], lw=1.0, label=p.label)
        ax[row].axhline(0.0, color="k", lw=0.5)
        ax[row].set_ylabel("force [kN] (traction > 0)")
        row += 1
    if with_time:
        for i, p in enumerate(profiles):
            if p.t_s is not None:
                ax[row].plot(p.s_m * km, p.t_s, color=colours[i], lw=1.2, label=p.label)
        for w in windows:
            if w.earliest_s is not None and w.latest_s is not None:
                ax[row].plot([w.position_m * km] * 2, [w.earliest_s, w.latest_s], color="k", lw=3, alpha=0.6)
            for t in (w.earliest_s, w.latest_s):
                if t is not None:
                    ax[row].plot(w.position_m * km, t, "k_", ms=8)
        ax[row].set_ylabel("time [s]")
        ax[row].set_title("time against the timetable's windows (black bars)", fontsize=9)
        ax[row].legend(loc="upper left", fontsize=8)
    ax[-1].set_xlabel("position [km]")
    ax[0].set_title(title)
    return fig


def save_line_figure(fig: Figure, path: Path) -> Path:
    """Save ``fig`` as PNG under a temporary name, renamed when complete."""
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def journey_figures(result: JourneyResult, out_dir: Path) -> list[Path]:
    """journey.png (speed against position with limits and gradient, force, time against the
    timetable's windows) and solve_times.png (every re-solve of the journey) of a
    :class:`railmpc.journey.JourneyResult`."""
    from railmpc.report.figures import shade_periods
    from railmpc.scenario.build import make_track

    spec = result.spec
    track = make_track(spec)
    profiles = []
    windows = []
    for r in result.sections:
        log = r.result.log
        s = np.append(log.s_m, r.result.metrics.final_position_m)
        v = np.append(log.v_mps, 0.0)
        t = np.append(log.t_s, r.result.metrics.trip_time_s) + r.depart_s
        f = np.append(log.traction_applied_n - log.braking_applied_n, 0.0)
        profiles.append(Profile("closed loop" if r.index == 0 else "_", s, v, f, t))
        sec = r.section
        windows.append(Window(sec.to_m, sec.arrive_min_s, sec.arrive_max_s if np.isfinite(sec.arrive_max_s) else None))
        windows.append(Window(sec.from_m, sec.depart_s, None))
    d = result.to_dict()
    title = (
        f"{spec.name}: {d['sections_run']} sections, worst stop {d['max_abs_stop_error_m']:.2f} m, "
        f"{d['arrivals_on_time']}/{d['sections_run']} on time, {d['energy_kwh']:.1f} kWh"
    )
    stops = [r.section.from_m for r in result.sections] + [result.sections[-1].section.to_m]
    labelled: set[str] = set()

    def once(name: str) -> str | None:
        if name in labelled:
            return None
        labelled.add(name)
        return name

    guard = f"overspeed guard ({d['guard_interventions']}×)"
    safe = f"safe stop ({d['fallback_events']}×)"
    line = line_figure(track, profiles, title, stops, windows)
    speed_ax, force_ax = line.axes[0], line.axes[1]
    for a in (speed_ax, force_ax):  # where the guard or the safe stop drove, along the line
        shown: set[str] = set()
        for r in result.sections:
            log = r.result.log
            for on, colour, name in ((log.guard, "C4", guard), (log.fallback, "C3", safe)):
                if on is not None and on.any():
                    shade_periods(a, log.s_m * 1e-3, on, colour, None if name in shown else name)
                    shown.add(name)
    if d["guard_interventions"] or d["fallback_events"]:
        speed_ax.legend(loc="lower right", fontsize=8)
    paths = [save_line_figure(line, out_dir / "journey.png")]
    fig, ax = plt.subplots(figsize=(11, 4), constrained_layout=True)

    for r in result.sections:
        recs = [x for x in r.result.log.solves if x.status is not SolveStatus.NOTHING_TO_PLAN]
        t = np.array([x.t_s for x in recs]) + r.depart_s
        dt = np.array([x.solve_time_s for x in recs]) * 1e3
        bad = np.array([x.status in NO_PLAN for x in recs], dtype=bool)
        ax.plot(t[~bad], dt[~bad], ".", ms=3, color="C0", label=once("solved"))
        if bad.any():
            ax.plot(t[bad], dt[bad], "x", ms=6, color="C3", label=once("failed"))
        tj = r.result.log.t_s + r.depart_s
        shade_periods(ax, tj, r.result.log.guard, "C4", once(guard))
        shade_periods(ax, tj, r.result.log.fallback, "C3", once(safe))
    ax.set_yscale("log")
    ax.set_xlabel("journey time [s]")
    ax.set_ylabel("solve time [ms]")
    ax.set_title(f"{spec.name}: every re-solve ({d['solves']}, {d['failed_solves']} failed)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right")
    path = out_dir / "solve_times.png"
    paths.append(save_line_figure(fig, path))
    return paths
