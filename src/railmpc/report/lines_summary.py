"""The lines campaign's summary: one row per line x train x controller (``lines.md``) and a
figure of the same (``lines.png``), from the rows of a sweep whose runs carry the line
fields of :mod:`railmpc.lines`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: figures are files
import matplotlib.pyplot as plt
import numpy as np

from railmpc.outputs import write_atomic
from railmpc.report.line import save_line_figure

HEAD = (
    "line", "train", "controller", "runs", "errors", "stops within ±0.3 m", "worst stop [m]",
    "timing points kept", "worst late / early [s]", "max overspeed [m/s]", "both applied [s]", "failed re-solves",
    "safe stop [s]", "at departure [s]", "guard", "energy [kWh]", "plan [kWh]", "vs plan",
    "vs aimed plan", "solve p50 / p99 [ms]", "wall [s]",
)  # fmt: skip


def is_lines(rows: list[dict[str, Any]]) -> bool:
    """True if the rows are a lines campaign's (they name their track)."""
    return any(r.get("track_id") for r in rows)


def _num(r: dict[str, Any], key: str) -> float:
    v = r.get(key)
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


def _sum(grp: list[dict[str, Any]], key: str) -> float:
    return float(np.nansum([_num(r, key) for r in grp]))


def _max(grp: list[dict[str, Any]], key: str) -> float:
    vals = [_num(r, key) for r in grp if math.isfinite(_num(r, key))]
    return max(vals) if vals else math.nan


def groups(rows: list[dict[str, Any]]) -> dict[tuple[str, str, str], list[dict[str, Any]]]:
    """The rows by (track, train, controller), in the order they first appear."""
    out: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        key = (str(r.get("track_id", "")), str(r.get("train_id", "")), str(r.get("controller_id", "")))
        out.setdefault(key, []).append(r)
    return out


def _vs(rows: list[dict[str, Any]], key: str) -> float:
    """The closed-loop energy over the plan ``key``'s, less 1, over the rows that have it."""
    have = [r for r in rows if math.isfinite(_num(r, key))]
    ref = _sum(have, key)
    return _sum(have, "energy_kwh") / ref - 1.0 if have and ref > 0 else math.nan


def _median(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.median(finite)) if finite else math.nan


def summary_row(grp: list[dict[str, Any]]) -> dict[str, float]:
    """The figures of one line x train x controller over its runs (seeds)."""
    ok = [r for r in grp if r.get("status") != "error"]
    energy, plan = _sum(ok, "energy_kwh"), _sum(ok, "plan_energy_kwh")
    planned = [r for r in ok if math.isfinite(_num(r, "plan_energy_kwh"))]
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
        "plan": plan / max(len(planned), 1) if planned else math.nan,
        "vs_plan": _vs(ok, "plan_energy_kwh"),
        "vs_aimed": _vs(ok, "plan_energy_aimed_kwh"),
        "p50": _median([_num(r, "solve_time_median_s") for r in ok]),
        "p99": _max(ok, "solve_time_p99_s"),
        "wall": _sum(grp, "wall_s"),
    }


def _f(x: float, spec: str) -> str:
    return format(x, spec) if math.isfinite(x) else "–"


def lines_markdown(rows: list[dict[str, Any]], title: str) -> str:
    """lines.md: the campaign's totals, then one row per line x train x controller."""
    table = groups(rows)
    rows_out = []
    for (track, train, ctl), grp in table.items():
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
    every = summary_row(rows)
    lines = [
        f"# Lines campaign {title}",
        "",
        f"{len(rows)} runs, {every['errors']} errors; stops within ±0.3 m: {every['within']:.0f} of "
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
    failed = [r for r in rows if r.get("plan_error")]
    if failed:
        lines += ["", "Open-loop plans that failed (no energy against the plan for these runs):", ""]
        lines += [
            f"- {r.get('track_id', '')}, {r.get('train_id', '')}, {r.get('controller_id', '')}, seed "
            f"{r.get('seed', '')}: {r['plan_error']}"
            for r in failed
        ]
    return "\n".join(lines) + "\n"


def lines_figure(rows: list[dict[str, Any]], path: Path) -> Path:
    """Per line (rows) and train x controller (columns): the worst stop error and the energy
    against the open-loop plan, as two heat maps."""
    table = groups(rows)
    tracks = list(dict.fromkeys(k[0] for k in table))
    cols = list(dict.fromkeys((k[1], k[2]) for k in table))
    worst = np.full((len(tracks), len(cols)), np.nan)
    vs = np.full_like(worst, np.nan)
    for (track, train, ctl), grp in table.items():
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


def write_lines_summary(rows: list[dict[str, Any]], title: str, out_dir: Path) -> list[Path]:
    """lines.md and lines.png in ``out_dir``."""
    md = out_dir / "lines.md"
    write_atomic(md, lines_markdown(rows, title))
    return [md, lines_figure(rows, out_dir / "lines.png")]
