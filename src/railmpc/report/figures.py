"""Figures of one run, drawn like the thesis's Figs. 8.1-8.2.

- the closed-loop response: position, velocity with the speed limit, acceleration,
  traction and braking (commanded and applied) against time;
- the computation time of every re-solve, failures marked.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: figures are files
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from railmpc.formulations.base import NO_PLAN, SolveStatus
from railmpc.metrics import Metrics
from railmpc.records import TripLog


def _caption(m: Metrics) -> str:
    late = f"{m.lateness_s:.2f} s" if m.lateness_s > 0 else "on time"
    return (
        f"Final position {m.final_position_m:.2f} m (stop error {m.stop_error_m:+.2f} m), "
        f"trip time {m.trip_time_s:.2f} s ({late}), energy {m.energy_j:.2f} J"
    )


def response_figure(log: TripLog, metrics: Metrics, title: str) -> Figure:
    """Position, velocity, acceleration, traction and braking against time."""
    fig, ax = plt.subplots(5, 1, figsize=(9, 11), sharex=True, constrained_layout=True)
    t = log.t_s
    ax[0].plot(t, log.s_m, color="C0")
    ax[0].axhline(metrics.target_position_m, color="k", lw=0.8, ls="--", label="stop")
    ax[0].set_ylabel("position [m]")
    ax[0].legend(loc="lower right")
    ax[1].plot(t, log.v_mps, color="C0", label="velocity")
    limit = log.speed_limit_mps
    if np.nanmax(limit) < 3 * max(np.nanmax(log.v_mps), 1e-9):  # draw the limit when it is in view
        ax[1].plot(t, limit, color="C3", lw=1.0, label="speed limit")
    else:
        lo, hi = np.nanmin(limit), np.nanmax(limit)
        span = f"{lo:.0f}" if lo == hi else f"{lo:.0f}-{hi:.0f}"
        ax[1].set_title(f"speed limit {span} m/s (off scale)", fontsize=8)
    ax[1].set_ylabel("velocity [m/s]")
    ax[1].legend(loc="upper right")
    ax[2].plot(t, log.a_mps2, color="C0")
    ax[2].set_ylabel("acceleration [m/s²]")
    ax[3].plot(t, log.traction_cmd_n, color="C1", lw=0.8, label="commanded")
    ax[3].plot(t, log.traction_applied_n, color="C2", lw=1.2, label="applied")
    ax[3].set_ylabel("traction [N]")
    ax[3].legend(loc="upper right")
    ax[4].plot(t, log.braking_cmd_n, color="C1", lw=0.8, label="commanded")
    ax[4].plot(t, log.braking_applied_n, color="C2", lw=1.2, label="applied")
    for a in (ax[1], ax[4]):
        shade_periods(a, t, log.guard, "C4", f"overspeed guard ({metrics.guard_interventions}×)")
        shade_periods(a, t, log.fallback, "C3", f"safe stop ({metrics.fallback_events}×)")
    ax[1].legend(loc="upper right")
    ax[4].set_ylabel("braking [N]")
    ax[4].set_xlabel("time [s]")
    ax[4].legend(loc="upper left")
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.suptitle(f"{title}: closed-loop response\n{_caption(metrics)}", fontsize=10)
    return fig


def shade_periods(ax: plt.Axes, t: np.ndarray, on: np.ndarray | None, color: str, label: str | None) -> None:
    """Shade the periods where ``on`` holds, from the ``t`` (time or position) of its first
    period to that of the period after its last (one legend entry, none if ``label`` is None)."""
    if on is None or not on.any() or t.size == 0:
        return
    n = min(on.size, t.size)
    on = on[:n]
    step = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    edges = np.flatnonzero(np.diff(np.concatenate(([0], on.astype(int), [0]))))
    for k, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        end = t[b] if b < t.size else t[b - 1] + step
        ax.axvspan(t[a], end, color=color, alpha=0.18, lw=0, label=label if k == 0 else None)


def solve_time_figure(log: TripLog, metrics: Metrics, title: str) -> Figure:
    """Wall time of every re-solve against the time it was made."""
    fig, ax = plt.subplots(figsize=(9, 4), constrained_layout=True)
    recs = [r for r in log.solves if r.status is not SolveStatus.NOTHING_TO_PLAN]
    t = np.array([r.t_s for r in recs])
    dt = np.array([r.solve_time_s for r in recs]) * 1e3
    injected = np.array([r.injected for r in recs], dtype=bool)
    bad = np.array([r.status in NO_PLAN for r in recs], dtype=bool) & ~injected
    timeout = injected & np.array([r.status is SolveStatus.TIMEOUT for r in recs], dtype=bool)
    if t.size:
        ok = ~bad & ~injected
        ax.plot(t[ok], dt[ok], ".", ms=3, color="C0", label="solved")
        if bad.any():
            ax.plot(t[bad], dt[bad], "x", ms=6, color="C3", label=f"failed ({int(bad.sum())})")
        # injected faults: failures along the bottom, time-outs along the top (their budget
        # would squash the scale)
        edge = ax.get_xaxis_transform()
        if (injected & ~timeout).any():
            n = int((injected & ~timeout).sum())
            ax.plot(t[injected & ~timeout], np.full(n, 0.02), "v", ms=5, color="C1", transform=edge,
                    label=f"injected failure ({n})")  # fmt: skip
        if timeout.any():
            n = int(timeout.sum())
            ax.plot(t[timeout], np.full(n, 0.97), "^", ms=5, color="C4", transform=edge,
                    label=f"injected time-out ({n})")  # fmt: skip
        deadline = np.array([r.deadline_s for r in recs]) * 1e3
        if np.isfinite(deadline).any():  # the real-time mode: its deadline, and the re-solves past it
            ax.axhline(float(np.nanmax(deadline)), color="C3", lw=0.8, label=f"deadline {np.nanmax(deadline):.0f} ms")
            missed = np.array([r.overrun_s > 0.0 for r in recs], dtype=bool)
            if missed.any():
                ax.plot(t[missed], dt[missed], "o", mfc="none", ms=7, color="C3",
                        label=f"past the deadline, abandoned ({int(missed.sum())})")  # fmt: skip
        ax.axhline(
            metrics.solve_time_median_s * 1e3,
            color="k",
            lw=0.8,
            ls="--",
            label=f"median {metrics.solve_time_median_s * 1e3:.1f} ms",
        )
    shade_periods(
        ax, log.t_s, log.fallback, "C3", f"safe stop drove ({metrics.fallback_events}×, {metrics.fallback_s:.1f} s)"
    )
    shade_periods(
        ax, log.t_s, log.guard, "C4", f"overspeed guard ({metrics.guard_interventions}×, {metrics.guard_s:.1f} s)"
    )
    ax.set_xlabel("time [s]")
    ax.set_ylabel("solve time [ms]")
    ax.grid(True, alpha=0.3)
    if t.size:
        nodes = ax.twinx()
        nodes.plot(t, [r.nodes for r in recs], color="C7", lw=0.8, alpha=0.7, label="nodes in the problem")
        nodes.set_ylabel("nodes in the problem", color="C7")
        nodes.set_ylim(bottom=0)
        handles = ax.get_legend_handles_labels()
        extra = nodes.get_legend_handles_labels()
        ax.legend(handles[0] + extra[0], handles[1] + extra[1], loc="upper right")
    ax.set_title(
        f"{title}: computation time of each solve\n{metrics.solves} solves, "
        f"max {metrics.solve_time_max_s * 1e3:.1f} ms, p95 {metrics.solve_time_p95_s * 1e3:.1f} ms",
        fontsize=10,
    )
    return fig


def estimation_figure(log: TripLog, metrics: Metrics, title: str) -> Figure:
    """The estimator at work: its position and speed errors against the true state, and
    the mass estimate against the true mass."""
    assert log.estimate is not None
    est = log.estimate
    n = min(len(est), log.t_s.size)
    t = log.t_s[:n]
    fig, ax = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True, constrained_layout=True)
    ax[0].plot(t, est[:n, 0] - log.s_m[:n], lw=0.6)
    ax[0].set_ylabel("position error [m]")
    ax[1].plot(t, est[:n, 1] - log.v_mps[:n], lw=0.6)
    ax[1].set_ylabel("speed error [m/s]")
    ax[2].plot(t, est[:n, 2], lw=1.0, label="estimate")
    if np.isfinite(metrics.true_mass_kg):
        ax[2].axhline(metrics.true_mass_kg, color="k", ls="--", lw=0.8, label=f"true {metrics.true_mass_kg:g} kg")
        band = 0.01 * metrics.true_mass_kg
        ax[2].axhspan(metrics.true_mass_kg - band, metrics.true_mass_kg + band, color="C2", alpha=0.15, label="±1 %")
    braking = np.flatnonzero(log.braking_applied_n[:n] > 0.05 * max(float(log.braking_applied_n.max()), 1e-9))
    if braking.size:
        for a in ax:
            a.axvline(t[braking[0]], color="C3", lw=0.8, ls=":")
        ax[2].text(t[braking[0]], ax[2].get_ylim()[0], " braking", color="C3", va="bottom", fontsize=8)
    ax[2].set_ylabel("mass [kg]")
    ax[2].set_xlabel("time [s]")
    ax[2].legend(loc="upper right")
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.suptitle(f"{title}: state and mass estimation\n{_caption(metrics)}", fontsize=10)
    return fig


def save_figures(log: TripLog, metrics: Metrics, title: str, out_dir: Path) -> list[Path]:
    """Write ``response.png``, ``solve_times.png`` (and ``estimation.png`` when the
    controller estimated the state) into ``out_dir``; return the paths."""
    paths = []
    figures = [("response.png", response_figure), ("solve_times.png", solve_time_figure)]
    if log.estimate is not None and len(log.estimate):
        figures.append(("estimation.png", estimation_figure))
    for name, make in figures:
        fig = make(log, metrics, title)
        path = out_dir / name
        tmp = path.with_suffix(".tmp.png")
        fig.savefig(tmp, dpi=110)
        plt.close(fig)
        tmp.replace(path)
        paths.append(path)
    return paths
