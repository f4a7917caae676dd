"""The lines campaign's summary: one row per line x train x controller (``lines.md``) and a
figure of the same (``lines.png``), from the rows of a sweep whose runs carry the line
fields of :mod:`railmpc.lines`."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: figures are files
import matplotlib.pyplot as plt
import numpy as np

from railmpc.campaigns.columns import Columns
from railmpc.outputs import write_atomic
from railmpc.report.line import save_line_figure

HEAD = (
    "line", "train", "controller", "runs", "errors", "stops within ±0.3 m", "worst stop [m]",
    "timing points kept", "worst late / early [s]", "max overspeed [m/s]", "both applied [s]", "failed re-solves",
    "safe stop [s]", "at departure [s]", "guard", "energy [kWh]", "plan [kWh]", "vs plan",
    "vs aimed plan", "solve p50 / p99 [ms]", "wall [s]",
)  # fmt: skip


def is_lines(cols: Columns) -> bool:
    """True if the rows are a lines campaign's (they name their track)."""
    return bool(np.any(cols.text("track_id") != ""))


def _sum(grp: Columns, key: str) -> float:
    return float(np.nansum(grp.num(key)))


def _max(grp: Columns, key: str) -> float:
    v = grp.num(key)
    v = v[np.isfinite(v)]
    return float(v.max()) if v.size else math.nan


def groups(cols: Columns) -> list[tuple[tuple[str, str, str], Columns]]:
    """The rows by (track, train, controller), in the order they first appear."""
    return [
        ((str(k[0]), str(k[1]), str(k[2])), cols.take(idx))
        for k, idx in cols.groups(["track_id", "train_id", "controller_id"])
    ]


def _vs(grp: Columns, key: str) -> float:
    """The closed-loop energy over the plan ``key``'s, less 1, over the rows that have it."""
    have = grp.where(np.isfinite(grp.num(key)))
    ref = _sum(have, key)
    return _sum(have, "energy_kwh") / ref - 1.0 if len(have) and ref > 0 else math.nan


def _median(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(np.median(finite)) if finite.size else math.nan


def summary_row(grp: Columns) -> dict[str, float]:
    """The figures of one line x train x controller over its runs (seeds)."""
    ok = grp.finished()
    energy, plan = _sum(ok, "energy_kwh"), _sum(ok, "plan_energy_kwh")
    planned = int(np.count_nonzero(np.isfinite(ok.num("plan_energy_kwh"))))
    return {
        "runs": len(grp),
        "errors": len(grp) - len(ok),
        "stops": _sum(ok, "stops"),
        "within": _sum(ok, "stops_within_0_3_m"),
        "worst": _max(ok, "worst_stop_error_m"),
        "points": _sum(ok, "timing_points"),
        "kept": _sum(ok, "timing_points_kept"),
        "late": _max(ok, "worst_lateness_s"),
        "early": _max(ok, "worst_earliness_s"),
        "overspeed": _max(ok, "max_overspeed_mps"),
        "both": _sum(ok, "both_applied_s"),
        "solves": _sum(ok, "solves"),
        "failed": _sum(ok, "failed_solves"),
        "fallback": _sum(ok, "fallback_s"),
        "departure": _sum(ok, "departure_fallback_s"),
        "guard": _sum(ok, "guard_interventions"),
        "energy": energy / max(len(ok), 1),
        "plan": plan / planned if planned else math.nan,
        "vs_plan": _vs(ok, "plan_energy_kwh"),
        "vs_aimed": _vs(ok, "plan_energy_aimed_kwh"),
        "p50": _median(ok.num("solve_time_median_s")),
        "p99": _max(ok, "solve_time_p99_s"),
        "wall": _sum(grp, "wall_s"),
    }


def _f(x: float, spec: str) -> str:
    return format(x, spec) if math.isfinite(x) else "–"


def lines_markdown(cols: Columns, title: str) -> str:
    """lines.md: the campaign's totals, then one row per line x train x controller."""
    rows_out = []
    for (track, train, ctl), grp in groups(cols):
        s = summary_row(grp)
        rows_out.append(
            [
                track, train, ctl, str(s["runs"]), str(s["errors"]),
                f"{s['within']:.0f} / {s['stops']:.0f}", _f(s["worst"], ".3f"), f"{s['kept']:.0f} / {s['points']:.0f}",
                f"{_f(s['late'], '.1f')} / {_f(s['early'], '.1f')}", _f(s["overspeed"], "+.2f"), _f(s["both"], ".1f"),
                f"{s['failed']:.0f} / {s['solves']:.0f} ({100 * s['failed'] / max(s['solves'], 1):.1f} %)",
                _f(s["fallback"], ".1f"), _f(s["departure"], ".1f"), f"{s['guard']:.0f}", _f(s["energy"], ".1f"),
                _f(s["plan"], ".1f"), _f(100 * s["vs_plan"], "+.1f") + " %", _f(100 * s["vs_aimed"], "+.1f") + " %",
                f"{_f(1e3 * s['p50'], '.0f')} / {_f(1e3 * s['p99'], '.0f')}", _f(s["wall"], ".0f"),
            ]
        )  # fmt: skip
    every = summary_row(cols)
    lines = [
        f"# Lines campaign {title}",
        "",
        f"{len(cols)} runs, {every['errors']} errors; stops within ±0.3 m: {every['within']:.0f} of "
        f"{every['stops']:.0f} (worst {_f(every['worst'], '.3f')} m); timing points kept: {every['kept']:.0f} of "
        f"{every['points']:.0f}; max overspeed {_f(every['overspeed'], '+.3f')} m/s; traction and braking "
        f"together {_f(every['both'], '.1f')} s; failed re-solves {every['failed']:.0f} of {every['solves']:.0f}; "
        f"safe stop {_f(every['fallback'], '.1f')} s ({_f(every['departure'], '.1f')} s at departure); "
        f"computing {_f(every['wall'], '.0f')} s.",
        "",
        "| " + " | ".join(HEAD) + " |",
        "|" + "---|" * len(HEAD),
    ]
    lines += ["| " + " | ".join(r) + " |" for r in rows_out]
    failed = cols.where(cols.text("plan_error") != "")
    if len(failed):
        lines += ["", "Open-loop plans that failed (no energy against the plan for these runs):", ""]
        lines += [
            f"- {track}, {train}, {ctl}, seed {seed}: {why}"
            for track, train, ctl, seed, why in zip(
                *(failed.text(c) for c in ("track_id", "train_id", "controller_id", "seed", "plan_error")), strict=True
            )
        ]
    return "\n".join(lines) + "\n"


def lines_figure(runs: Columns, path: Path) -> Path:
    """Per line (rows) and train x controller (columns): the worst stop error and the energy
    against the open-loop plan, as two heat maps."""
    table = groups(runs)
    tracks = list(dict.fromkeys(k[0] for k, _ in table))
    cols = list(dict.fromkeys((k[1], k[2]) for k, _ in table))
    worst = np.full((len(tracks), len(cols)), np.nan)
    vs = np.full_like(worst, np.nan)
    for (track, train, ctl), grp in table:
        s = summary_row(grp)
        i, j = tracks.index(track), cols.index((train, ctl))
        worst[i, j], vs[i, j] = s["worst"], 100 * s["vs_plan"]
    fig, axes = plt.subplots(1, 2, figsize=(13, 0.45 * len(tracks) + 2.5), constrained_layout=True)
    for ax, data, label, cmap, vmax in (
        (axes[0], worst, "worst stop error [m]", "viridis", 1.0),
        (axes[1], vs, "closed-loop energy against the plan [%]", "coolwarm", 10.0),
    ):
        vmin = 0.0 if cmap == "viridis" else -vmax
        im = ax.imshow(np.clip(data, vmin, vmax), cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto")
        ax.set_xticks(range(len(cols)), [f"{a}\n{b}" for a, b in cols], fontsize=7, rotation=30, ha="right")
        ax.set_yticks(range(len(tracks)), tracks, fontsize=7)
        for i in range(len(tracks)):
            for j in range(len(cols)):
                if math.isfinite(data[i, j]):
                    ax.text(j, i, f"{data[i, j]:.2f}" if cmap == "viridis" else f"{data[i, j]:+.1f}", ha="center",
                            va="center", fontsize=6, color="w" if cmap == "viridis" else "k")  # fmt: skip
        ax.set_title(label, fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.8)
    save_line_figure(fig, path)
    return path


def write_lines_summary(cols: Columns, title: str, out_dir: Path) -> list[Path]:
    """lines.md and lines.png in ``out_dir``."""
    md = out_dir / "lines.md"
    write_atomic(md, lines_markdown(cols, title))
    return [md, lines_figure(cols, out_dir / "lines.png")]
