"""A sweep's summary: a markdown table per combination and figures over the swept axes
(a heat map of a p95 for each pair of axes, a line with the p5-p95 band for one axis)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: figures are files
import matplotlib.pyplot as plt
import numpy as np

from railmpc.campaigns.columns import Columns
from railmpc.outputs import write_atomic
from railmpc.report.line import save_line_figure

# (column, label, transform) of the figures
FIGURE_METRICS = (
    ("stop_error_m", "|stop error| [m]", np.abs),
    ("lateness_s", "lateness [s]", np.asarray),
    ("energy_j", "energy at the wheel [J]", np.asarray),
)


def axes_of(grid: dict[str, list[Any]]) -> list[tuple[str, str]]:
    """(label, column) per swept axis: a zipped key's first path is its coordinate."""
    return [(key, key.split(",")[0].strip()) for key in grid]


def _values(cols: Columns, col: str, f: Any) -> np.ndarray:
    """The finite values of ``col`` over the runs that finished, through ``f`` (abs or identity)."""
    v = cols.finished().num(col)
    return np.asarray(f(v[np.isfinite(v)]), dtype=float)


def _coords(cols: Columns, col: str) -> list[float]:
    """The sorted distinct numeric values of ``col``."""
    if not cols.is_number(col):
        return []
    v = cols.num(col)
    return [float(x) for x in np.unique(v[np.isfinite(v)])]


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else math.nan


def _label(k: Any) -> str:
    return f"{k:g}" if isinstance(k, float) else str(k)


def summary_markdown(cols: Columns, grid: dict[str, list[Any]], title: str) -> str:
    axes = axes_of(grid)
    head = [lab for lab, _ in axes] + [
        "runs", "errors", "not at rest", "speed breaches", "within ±0.3 m", "stop error p50 (abs) [m]",
        "stop error p95 (abs) [m]", "stop error max (abs) [m]", "late p95 [s]", "energy mean [J]",
        "faults injected", "safe stops", "guard interventions",
    ]  # fmt: skip
    lines = [f"# Sweep {title}", "", f"{len(cols)} runs.", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, idx in cols.groups([c for _, c in axes]):
        grp = cols.take(idx)
        status = grp.text("status")
        stop = _values(grp, "stop_error_m", np.abs)
        late = _values(grp, "lateness_s", np.asarray)
        energy = _values(grp, "energy_j", np.asarray)
        errors = int(np.count_nonzero(status == "error"))
        resting = int(np.count_nonzero((status != "arrived") & (status != "error")))
        breaches = int(np.count_nonzero(_values(grp, "max_overspeed_mps", np.asarray) > 0.0))
        within = f"{100 * float(np.mean(stop <= 0.3)):.1f} %" if stop.size else "-"

        def total(col: str, grp: Columns = grp) -> str:
            return f"{float(np.sum(_values(grp, col, np.asarray))):g}"

        cells = [_label(k) for k in key] + [
            str(len(grp)), str(errors), str(resting), str(breaches), within, f"{_pct(stop, 50):.3f}",
            f"{_pct(stop, 95):.3f}", f"{float(np.max(stop)) if stop.size else math.nan:.3f}", f"{_pct(late, 95):.2f}",
            f"{float(np.mean(energy)) if energy.size else math.nan:.4g}", total("injected_faults"),
            total("fallback_events"), total("guard_interventions"),
        ]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _stop_histograms(cols: Columns, axes: list[tuple[str, str]], out_dir: Path) -> list[Path]:
    groups = list(cols.groups([c for _, c in axes], order="sorted")) if axes else []
    if not axes or len(groups) > 6:
        return []
    fig, ax = plt.subplots(figsize=(8, 4), constrained_layout=True)
    every = _values(cols, "stop_error_m", np.asarray)
    if every.size == 0:
        plt.close(fig)
        return []
    lo, hi = min(float(every.min()), -0.35), max(float(every.max()), 0.35)
    bins = np.linspace(lo, hi, 61).tolist()
    for i, (key, idx) in enumerate(groups):
        err = _values(cols.take(idx), "stop_error_m", np.asarray)
        label = ", ".join(f"{lab} = {_label(k)}" for (lab, _), k in zip(axes, key, strict=True))
        ax.hist(err, bins=bins, histtype="step", lw=1.5, color=f"C{i}", label=f"{label} ({err.size} runs)")
    for x in (-0.3, 0.3):
        ax.axvline(x, color="k", ls="--", lw=0.8)
    ax.set_xlabel("stop error [m] (positive: past the stop); dashed: ±0.3 m")
    ax.set_ylabel("runs")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    path = out_dir / "stop_errors.png"
    save_line_figure(fig, path)
    return [path]


def sweep_figures(cols: Columns, grid: dict[str, list[Any]], out_dir: Path) -> list[Path]:
    """Heat maps of the p95 per pair of axes, or lines with the p5-p95 band for one axis (an
    axis of one value is a constant, left out); with at most six combinations, the
    histogram of the stop errors of each (``stop_errors.png``)."""
    axes = [a for a in axes_of(grid) if len(_coords(cols, a[1])) > 1]
    paths: list[Path] = _stop_histograms(cols, axes, out_dir)
    if len(axes) == 1:
        lab, col = axes[0]
        xs = _coords(cols, col)
        at = cols.num(col)
        fig, ax = plt.subplots(1, len(FIGURE_METRICS), figsize=(5 * len(FIGURE_METRICS), 3.6), constrained_layout=True)
        for a, (m, mlab, f) in zip(np.atleast_1d(ax), FIGURE_METRICS, strict=True):
            stats = [_values(cols.where(at == x), m, f) for x in xs]
            a.plot(xs, [_pct(s, 50) for s in stats], "o-", color="C0", label="median")
            a.fill_between(xs, [_pct(s, 5) for s in stats], [_pct(s, 95) for s in stats], alpha=0.25, label="p5-p95")
            a.set_xlabel(lab)
            a.set_ylabel(mlab)
            a.legend(fontsize=8)
            a.grid(True, alpha=0.3)
        path = out_dir / "sweep.png"
        save_line_figure(fig, path)
        paths.append(path)
        return paths
    for (la, ca), (lb, cb) in itertools.combinations(axes, 2):
        xa, xb = _coords(cols, ca), _coords(cols, cb)
        at_a, at_b = cols.num(ca), cols.num(cb)
        fig, ax = plt.subplots(1, len(FIGURE_METRICS), figsize=(5 * len(FIGURE_METRICS), 4), constrained_layout=True)
        for a, (m, mlab, f) in zip(np.atleast_1d(ax), FIGURE_METRICS, strict=True):
            grid_v = np.full((len(xb), len(xa)), np.nan)
            for i, b in enumerate(xb):
                for j, v in enumerate(xa):
                    grid_v[i, j] = _pct(_values(cols.where((at_a == v) & (at_b == b)), m, f), 95)
            im = a.imshow(grid_v, origin="lower", aspect="auto", cmap="viridis")
            a.set_xticks(range(len(xa)), [f"{v:g}" for v in xa])
            a.set_yticks(range(len(xb)), [f"{v:g}" for v in xb])
            a.set_xlabel(la)
            a.set_ylabel(lb)
            a.set_title(f"p95 of {mlab}", fontsize=9)
            for i in range(len(xb)):
                for j in range(len(xa)):
                    if np.isfinite(grid_v[i, j]):
                        a.text(j, i, f"{grid_v[i, j]:.3g}", ha="center", va="center", color="w", fontsize=8)
            fig.colorbar(im, ax=a)
        safe = "-".join(c.replace(".", "_") for c in (ca, cb))
        path = out_dir / f"heatmap-{safe}.png"
        save_line_figure(fig, path)
        paths.append(path)
    return paths


def write_summary(cols: Columns, grid: dict[str, list[Any]], title: str, out_dir: Path) -> list[Path]:
    """summary.md and the figures."""
    from railmpc.outputs import record_outputs

    path = out_dir / "summary.md"
    write_atomic(path, summary_markdown(cols, grid, title))
    paths = [path, *sweep_figures(cols, grid, out_dir)] if grid else [path]
    from railmpc.report.lines_summary import is_lines, write_lines_summary

    if is_lines(cols):
        paths += write_lines_summary(cols, title, out_dir)
    record_outputs(out_dir, "sweep", [p.name for p in paths])
    return paths
