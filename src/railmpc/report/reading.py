"""The reading of a reproduction: a paragraph per claim, each with its numbers, for the
page and the Markdown table of ``railmpc reproduce thesis``."""

from __future__ import annotations

import os
from typing import Any

from railmpc.report.reproduce import APART, Reproduction, num


def _by_family(rep: Reproduction) -> dict[str, dict[str, dict[str, Any]]]:
    fam: dict[str, dict[str, dict[str, Any]]] = {}
    for c in rep.cases:
        fam.setdefault(c.family, {})[c.variant] = rep.kpis[c.name]
    return fam


def _span(values: list[float], fmt: str = "{:.2f}") -> str:
    if not values:
        return "—"
    lo, hi = min(values), max(values)
    return fmt.format(lo) if lo == hi else f"{fmt.format(lo)} to {fmt.format(hi)}"


def _err(kpi: dict[str, Any] | None) -> float | None:
    return None if kpi is None else num(kpi.get("stop_error_m"))


def reading(rep: Reproduction) -> list[str]:
    """A short reading of the table, each claim with its numbers (HTML paragraphs; the
    link to docs/thesis-interpretation.md is the placeholder ``{interp}``)."""
    out: list[str] = []
    for paragraphs in (_ignoring, _compensating, _equalising, _apart, _estimating, _differing, _figures):
        out += paragraphs(rep)
    return out


def _twin_errors(rep: Reproduction, noisy: bool) -> tuple[list[float], list[float], list[float]]:
    """The stop errors of the delay-blind rows, of their delay-aware twins and the thesis's."""
    fam = _by_family(rep)
    ign, aware, thesis = [], [], []
    for c in rep.cases:
        if c.variant != "ignore" or c.noisy != noisy:
            continue
        variants = fam[c.family]
        twin = variants.get("compensate") or variants.get("equalize")
        ei, et = _err(rep.kpis[c.name]), _err(twin)
        if ei is None or et is None:
            continue
        ign.append(ei)
        aware.append(et)
        if c.thesis_overshoot_m is not None:
            thesis.append(c.thesis_overshoot_m)
    return ign, aware, thesis


def _ignoring(rep: Reproduction) -> list[str]:
    """What ignoring the delays costs, without and with noise."""
    out: list[str] = []
    ign, aware, thesis = _twin_errors(rep, noisy=False)
    if ign:
        out.append(
            f"<b>Ignoring the delays overshoots the stop by metres.</b> Without noise the {len(ign)} "
            f"delay-blind rows stop {_span(ign, '{:+.1f}')} m from the mark (the thesis: "
            f"{_span(thesis, '{:+.1f}')} m); their delay-aware twins stop {_span(aware, '{:+.2f}')} m from it."
        )
    ign, aware, thesis = _twin_errors(rep, noisy=True)
    if ign:
        out.append(
            f"With the thesis's sensor and process noise, planning from the raw measurement as the thesis "
            f"did, the {len(ign)} delay-blind rows stop {_span(ign, '{:+.1f}')} m from the mark (the thesis: "
            f"{_span(thesis, '{:+.1f}')} m) and their delay-aware twins {_span(aware, '{:+.1f}')} m: "
            "one noisy draw each, and the raw noise alone moves the stop by metres "
            "(<code>docs/robustness.md</code>)."
        )
    return out


def _compensating(rep: Reproduction) -> list[str]:
    """How near the delay-aware rows stop."""
    out: list[str] = []
    clean = [c for c in rep.cases if not c.noisy and c.variant in ("compensate", "equalize", APART)]
    errs = [abs(e) for c in clean if (e := _err(rep.kpis[c.name])) is not None]
    if errs:
        late = [x for c in clean if c.min_energy and (x := num(rep.kpis[c.name].get("lateness_s"))) is not None]
        t_over = [abs(x) for c in clean if not c.ours_only and (x := c.thesis_overshoot_m) is not None]
        t_late = [x for c in clean if not c.ours_only and (x := c.thesis_delay_s) is not None]
        text = (
            f"<b>Compensating removes the overshoot.</b> The {len(errs)} noise-free delay-aware rows stop "
            f"within {max(errs):.2f} m of the mark (the thesis: {_span(t_over)} m off)"
        )
        if late:
            text += f", and the minimum-energy ones are at most {max(late):.2f} s late (the thesis: {_span(t_late)} s)"
        out.append(text + ".")
    return out


def _equalising(rep: Reproduction) -> list[str]:
    """What equalising costs and how fast it solves."""
    out: list[str] = []
    fam = _by_family(rep)
    eq, speed = [], []
    for c in rep.cases:
        if c.variant != "equalize":
            continue
        a, b = fam[c.family].get("compensate"), rep.kpis[c.name]
        if a is None:
            continue
        ks = ("trip_time_s", "energy_j", "solve_time_median_s", "solve_time_max_s", "failed_solves")
        va, vb = [num(a.get(k)) for k in ks], [num(b.get(k)) for k in ks]
        if any(v is None for v in va + vb) or not all(va[:4]) or not all(vb[:4]):
            continue
        ta, ja, ma, xa, fa = (float(v) for v in va if v is not None)
        tb, jb, mb, xb, fb = (float(v) for v in vb if v is not None)
        speed.append((ma / mb, xa / xb, 1e3 * ma, 1e3 * mb, fa, fb))
        if not c.noisy:
            eq.append((100 * (tb / ta - 1), 100 * (jb / ja - 1)))
    if speed:
        med, worst = [s[0] for s in speed], [s[1] for s in speed]
        faster = "faster" if min(med) >= 1 else ("faster at worst" if min(worst) >= 1 else "not always faster")
        text = f"<b>Equalising the delays to use the convex controller costs little, and solves {faster}.</b> "
        if eq:
            text += (
                f"Over the {len(eq)} noise-free pairs, against compensating the unequal delays with the nonconvex "
                f"controller, the trip time changes by {_span([e[0] for e in eq], '{:+.1f}')} % and the energy by "
                f"{_span([e[1] for e in eq], '{:+.1f}')} %. "
            )
        text += (
            f"Over all {len(speed)} pairs the convex median re-solve takes {_span([s[3] for s in speed], '{:.0f}')} "
            f"ms against the nonconvex {_span([s[2] for s in speed], '{:.0f}')} ms ({_span(med, '{:.1f}')} times as "
            f"fast), and its slowest re-solve is {_span(worst, '{:.1f}')} times as fast. The convex controller "
            f"failed {int(sum(s[5] for s in speed))} re-solves, the nonconvex {int(sum(s[4] for s in speed))}. "
        )
        if min(med) < 10:
            text += (
                "That is not the one to three orders of magnitude the thesis reports (Sec. 8.2.3): our "
                "warm-started nonconvex re-solves (IPOPT on a CasADi NLP with exact sparse derivatives) take tens "
                "of milliseconds at the median, and the gain is in the worst case and in robustness."
            )
        out.append(text)
    return out


def _apart(rep: Reproduction) -> list[str]:
    """The convex controller that keeps unequal delays apart, against Algorithm 2 and the
    equalising one on the same rows."""
    fam = _by_family(rep)
    rows = []
    for c in rep.cases:
        if c.variant != APART:
            continue
        ks = ("trip_time_s", "energy_j", "solve_time_median_s")
        by = [fam[c.family].get(v) for v in ("compensate", "equalize")] + [rep.kpis[c.name]]
        vals = [[num(k.get(x)) if k is not None else None for x in ks] for k in by]
        if any(v is None for row in vals for v in row):
            continue
        (ta, ja, ma), (te, je, _), (tc, jc, mc) = ([float(v) for v in row if v is not None] for row in vals)
        rows.append((100 * (tc / ta - 1), 100 * (jc / ja - 1), 100 * (tc / te - 1), 100 * (jc / je - 1), ma / mc))
    if not rows:
        return []
    f = "{:+.1f}"
    return [
        f"<b>The convex controller can keep unequal delays apart.</b> Over the {len(rows)} "
        f"noise-free rows, against Algorithm 2 the trip time changes by {_span([r[0] for r in rows], f)} % and "
        f"the energy by {_span([r[1] for r in rows], f)} %; against equalising by "
        f"{_span([r[2] for r in rows], f)} % and {_span([r[3] for r in rows], f)} %. Its median re-solve is "
        f"{_span([r[4] for r in rows], '{:.1f}')} times as fast as Algorithm 2's "
        "(<code>docs/convex-unequal-delays.md</code>)."
    ]


def _estimating(rep: Reproduction) -> list[str]:
    """What estimation does with noise and a wrong mass."""
    out: list[str] = []
    kal = [c for c in rep.cases if "kalman" in c.variant]
    t_kal = [x for c in kal if (x := c.thesis_overshoot_m) is not None]
    if kal and rep.campaigns:
        within = [
            rep.campaigns[c.name]["metrics"]["stop_error_m"]["within_0.3_m"]
            for c in kal
            if "stop_error_m" in rep.campaigns.get(c.name, {}).get("metrics", {})
        ]
        out.append(
            f"<b>With noise and a wrong mass, estimation stops on the mark.</b> The {len(kal)} "
            f"<code>-kalman</code> rows put {_span(within, '{:.0%}')} of their stops within ±0.3 m over their "
            f"campaigns, where the thesis's single raw runs ended {_span(t_kal, '{:+.2f}')} m from it."
        )
    elif kal:
        errs = [e for c in kal if (e := _err(rep.kpis[c.name])) is not None]
        out.append(
            f"<b>With noise and a wrong mass, estimation stops on the mark.</b> One seed of each of the "
            f"{len(kal)} <code>-kalman</code> rows stops {_span(errs, '{:+.2f}')} m from it, where the "
            f"thesis's single raw runs ended {_span(t_kal, '{:+.2f}')} m from it (one seed is one draw: "
            "<code>--seeds N</code> gives the statistics)."
        )

    return out


def _differing(rep: Reproduction) -> list[str]:
    """Where our trips differ from the thesis's, and why."""
    out: list[str] = []

    def trip_gap(prefix: tuple[str, ...]) -> list[float]:
        return [
            float(rep.kpis[c.name]["trip_time_s"]) - c.thesis_trip_s
            for c in rep.cases
            if c.family.startswith(prefix)
            and not c.ours_only
            and not c.min_energy
            and c.variant != "ignore"
            and c.thesis_trip_s is not None
            and num(rep.kpis[c.name].get("trip_time_s")) is not None
        ]

    tp1, tp2 = trip_gap(("tp1",)), trip_gap(("tp2", "tp3", "tp4", "tp5"))
    if tp1 or tp2:
        parts = []
        if tp1:
            parts.append(
                f"{_span(tp1, '{:+.1f}')} s in Test Problem 1, whose stated quadratic envelope lies above the "
                "field-weakening curve it is said to bound, so our train runs faster"
            )
        if tp2:
            parts.append(
                f"{_span(tp2, '{:+.1f}')} s in Test Problems 2-5, where the stated field-weakening curve caps "
                "the speed at 16.83 m/s: 615 s is the fastest trip it allows, and the thesis's 568.5 s would "
                "need an average of 17.6 m/s"
            )
        out.append(
            "<b>Where we differ.</b> Our minimum-time trips differ from the thesis's by "
            + "; and by ".join(parts)
            + ". Our delay-blind rows overshoot more than the thesis's: with the stated delays and 0.2 N/s "
            "braking ramps the braking cannot start in time. "
            '<a href="{interp}">docs/thesis-interpretation.md</a> gives the evidence for each, and every '
            "other place where we read the thesis's equations one way."
        )
    return out


def _figures(rep: Reproduction) -> list[str]:
    """Which rows meet their figures."""
    out: list[str] = []
    verdicts = rep.verdicts()
    failed = [n for n, (v, _) in verdicts.items() if v == "FAIL"]
    errors = [c.name for c in rep.cases if rep.kpis[c.name].get("status") == "error"]
    text = "<b>Figures.</b> " + (
        "Every delay-aware row meets the stop, lateness and safety figures set for it."
        if not failed
        else f"{len(failed)} row(s) miss their figures: " + ", ".join(f"<code>{n}</code>" for n in failed) + "."
    )
    if errors:
        text += f" {len(errors)} case(s) raised: " + ", ".join(f"<code>{n}</code>" for n in errors) + "."
    out.append(text + f" {len(rep.cases)} cases ran in {rep.wall_s / 60:.1f} min on {os.cpu_count()} cores.")
    return out
