"""The report of ``railmpc reproduce thesis``: every Chapter 8 case beside ours.

:mod:`railmpc.reproduction` runs the thesis built-ins; this module judges and writes what
they produced, into the output folder:

- ``table.csv`` and ``table.md``: a row per case with the thesis figure, the thesis's
  final position, overshoot, trip time, trip delay and energy (its figure captions),
  ours for the same quantities, the differences, our solve times, and whether the row
  meets the figures set for it (:func:`requirements`);
- ``figures/NAME-response.png`` and ``figures/NAME-solve-times.png``: the two figures the
  thesis shows for each case, drawn the same way (:mod:`railmpc.report.figures`);
- ``index.html``: one self-contained page (figures embedded) with the table, a reading
  of it written from the numbers, and every figure;
- ``kpis.json``: our KPIs per case, the source of the committed regression reference
  (``tests/data/thesis-kpis.json``).
"""

from __future__ import annotations

import base64
import csv
import fnmatch
import html
import io
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from railmpc.outputs import write_atomic
from railmpc.plain import json_text
from railmpc.scenario import ScenarioSpec, builtin_names

STOP_WINDOW_M = 0.3  # stop within +-0.3 m of the mark
LATE_NOMINAL_S = 0.5  # a min-energy row arrives by t_max + 0.5 s
LATE_KALMAN_S = 1.0  # min-energy -kalman lateness p95 <= 1 s
OVERSPEED_MPS = 0.05  # max_overspeed_mps <= 0.05
CAMPAIGN_WITHIN = 0.95  # 95 % of the stops within +-0.3 m
CAMPAIGN_MAX_M = 1.0  # none beyond +-1 m

KPI_FIELDS = (
    "status",
    "final_position_m",
    "stop_error_m",
    "trip_time_s",
    "lateness_s",
    "energy_j",
    "max_overspeed_mps",
    "both_applied_s",
    "solves",
    "failed_solves",
    "creeps",
    "solve_time_median_s",
    "solve_time_max_s",
)


REPRODUCE_COMMAND = "reproduce thesis"


class ReproduceError(ValueError):
    """Bad input to a reproduction (e.g. a pattern that selects no case)."""


@dataclass(frozen=True)
class Case:
    """One thesis built-in and what the thesis reports for it."""

    name: str
    family: str  # the thesis case it belongs to (variants stripped), e.g. "tp2-min-time-short"
    variant: str  # "compensate", "ignore", "equalize", "compensate + kalman", "equalize + kalman"
    figure: str | None  # the thesis figure of its closed-loop response ("8.11"), None: not in the thesis
    ours_only: bool  # a variant the thesis did not run (the thesis columns show its family's case)
    min_energy: bool
    noisy: bool  # sensor or process noise: one seed is one draw (see --seeds)
    thesis_final_m: float | None
    thesis_trip_s: float | None
    thesis_energy_j: float | None
    destination_m: float
    arrival_max_s: float

    @property
    def thesis_overshoot_m(self) -> float | None:
        return None if self.thesis_final_m is None else self.thesis_final_m - self.destination_m

    @property
    def thesis_delay_s(self) -> float | None:
        """The thesis's "trip delay": past t_max in its min-energy cases, "N/A" in its
        min-time ones (they have no schedule)."""
        if self.thesis_trip_s is None or not self.min_energy:
            return None
        return self.thesis_trip_s - self.arrival_max_s


def _case(spec: ScenarioSpec) -> Case:
    name = spec.name
    key = name.removeprefix("thesis-")
    kalman = key.endswith("-kalman")
    key = key.removesuffix("-kalman")
    mode = spec.controller.delay_mode
    key = key.removesuffix("-ignore").removesuffix("-equalize")
    key = re.sub(r"^tp([45])a-", r"tp\1-", key)  # TP4-A / TP5-A: TP4 / TP5 equalised
    variant = mode + (" + kalman" if kalman else "")
    ref = spec.reference
    fig = None
    if ref is not None:
        m = re.search(r"Fig\. (8\.\d+)", ref.source)
        fig = m.group(1) if m else None
    sim = spec.simulation
    return Case(
        name=name,
        family=key,
        variant=variant,
        figure=fig,
        ours_only=kalman or ref is None,
        min_energy=spec.controller.w_e > 0,
        noisy=sim.sensor_position_var_m2 > 0 or sim.sensor_speed_var_m2ps2 > 0 or sim.process_accel_bound_mps2 > 0,
        thesis_final_m=ref.final_position_m if ref else None,
        thesis_trip_s=ref.trip_time_s if ref else None,
        thesis_energy_j=ref.energy_j if ref else None,
        destination_m=spec.schedule.destination_m,
        arrival_max_s=spec.schedule.arrival_max_s,
    )


def thesis_cases(only: str | None = None) -> list[str]:
    """The thesis built-ins, in the thesis's order; ``only``: comma-separated glob
    patterns on the names (``*tp1*,*tp2-min-time*``)."""
    names = [n for n in builtin_names() if n.startswith("thesis-")]
    if only is None:
        return names
    pats = [p.strip() for p in only.split(",") if p.strip()]
    picked = [n for n in names if any(fnmatch.fnmatchcase(n, p) for p in pats)]
    if not picked:
        raise ReproduceError(f"--only {only!r} selects none of the {len(names)} thesis cases (see `railmpc scenarios`)")
    return picked


# ----------------------------------------------------------------------------- checks
def requirements(case: Case, kpi: dict[str, Any], campaign: dict[str, Any] | None = None) -> tuple[str, str]:
    """Whether a row meets the figures set for it: ("pass" | "FAIL"
    | "n/a", what was checked or missed).

    - every row but the delay-blind baselines: no overspeed (<= 0.05 m/s), traction and
      braking never together;
    - noise-free ``compensate``/``equalize`` rows: stop within +-0.3 m, a min-energy row
      at most 0.5 s late;
    - ``-kalman`` rows: with a campaign, 95 % of the stops within +-0.3 m, none
      beyond 1 m, lateness p95 <= 1 s; one seed can only be held to what holds for
      every seed: within 1 m (and at most 1 s late in min energy);
    - the raw-measurement disturbed rows have no stop figure: they show why estimation
      matters; the baselines show what ignoring the delays costs.
    """
    if case.variant == "ignore":
        return "n/a", "delay-blind baseline"
    missed: list[str] = []
    checked: list[str] = []
    if kpi.get("status") != "arrived":
        missed.append(f"status {kpi.get('status')}")
    over = kpi.get("max_overspeed_mps")
    if isinstance(over, float) and over > OVERSPEED_MPS:
        missed.append(f"overspeed {over:.3f} m/s")
    both = kpi.get("both_applied_s")
    if isinstance(both, float) and both > 0:
        missed.append(f"traction and braking together {both:.2f} s")
    checked.append("safety")
    err = kpi.get("stop_error_m")
    late = kpi.get("lateness_s")
    if "kalman" in case.variant:
        if campaign is not None:
            st = campaign.get("metrics", {}).get("stop_error_m", {})
            within, worst = st.get("within_0.3_m", math.nan), st.get("abs_max", math.nan)
            if not within >= CAMPAIGN_WITHIN:
                missed.append(f"{within:.0%} within ±0.3 m")
            if not worst <= CAMPAIGN_MAX_M:
                missed.append(f"worst stop {worst:.2f} m")
            if case.min_energy:
                lp95 = campaign.get("metrics", {}).get("lateness_s", {}).get("p95", math.nan)
                if not lp95 <= LATE_KALMAN_S:
                    missed.append(f"lateness p95 {lp95:.2f} s")
            checked.append(f"{campaign.get('runs', 0)} seeds")
        else:  # one seed: "none beyond 1 m" holds for each; "95 % within 0.3 m" needs --seeds
            if not (isinstance(err, float) and abs(err) <= CAMPAIGN_MAX_M):
                missed.append(f"stop {err:+.2f} m")
            if case.min_energy and not (isinstance(late, float) and late <= LATE_KALMAN_S):
                missed.append(f"late {late:.2f} s")
            checked.append("within 1 m (one seed; the 95 % figure needs --seeds)")
    elif case.noisy:
        checked.append("raw measurement: no stop figure")
    else:
        if not (isinstance(err, float) and abs(err) <= STOP_WINDOW_M):
            missed.append(f"stop {err:+.2f} m")
        if case.min_energy and not (isinstance(late, float) and late <= LATE_NOMINAL_S):
            missed.append(f"late {late:.2f} s")
        checked.append("stop" + (", lateness" if case.min_energy else ""))
    if missed:
        return "FAIL", "; ".join(missed)
    return "pass", ", ".join(checked)


@dataclass
class Reproduction:
    """What a reproduction produced."""

    cases: list[Case]
    kpis: dict[str, dict[str, Any]]
    campaigns: dict[str, dict[str, Any]] = field(default_factory=dict)
    wall_s: float = 0.0
    out_dir: Path = Path(".")

    def verdicts(self) -> dict[str, tuple[str, str]]:
        return {c.name: requirements(c, self.kpis[c.name], self.campaigns.get(c.name)) for c in self.cases}


# ----------------------------------------------------------------------------- outputs
def write_report(rep: Reproduction, folder: Path) -> None:
    """kpis.json, table.csv, table.md and index.html of ``rep`` into ``folder`` (whose
    ``figures/`` the runs filled)."""
    write_atomic(folder / "kpis.json", json_text(_kpis_json(rep)))
    write_atomic(folder / "table.csv", table_csv(rep))
    write_atomic(folder / "table.md", table_md(rep))
    write_atomic(folder / "index.html", index_html(rep, folder / "figures"))


def _kpis_json(rep: Reproduction) -> dict[str, Any]:
    return {
        "note": "railmpc's own KPIs per thesis case (railmpc reproduce thesis); not the thesis's numbers",
        "cases": {c.name: {k: rep.kpis[c.name].get(k) for k in KPI_FIELDS if k in rep.kpis[c.name]} for c in rep.cases},
    }


COLUMNS = (
    ("case", "case"),
    ("figure", "thesis fig."),
    ("variant", "controller"),
    ("thesis_final_m", "thesis final pos. [m]"),
    ("final_m", "ours [m]"),
    ("thesis_overshoot_m", "thesis overshoot [m]"),
    ("overshoot_m", "ours [m]"),
    ("thesis_trip_s", "thesis trip time [s]"),
    ("trip_s", "ours [s]"),
    ("d_trip_s", "Δ trip [s]"),
    ("thesis_delay_s", "thesis trip delay [s]"),
    ("delay_s", "ours [s]"),
    ("thesis_energy_j", "thesis energy [J]"),
    ("energy_j", "ours [J]"),
    ("d_energy_pct", "Δ energy [%]"),
    ("solve_median_ms", "solve median [ms]"),
    ("solve_max_ms", "solve max [ms]"),
    ("failed_solves", "failed solves"),
    ("meets", "meets its figures"),
)
CAMPAIGN_COLUMNS = (
    ("mc_seeds", "seeds"),
    ("mc_within", "within ±0.3 m"),
    ("mc_err_p50", "stop error p50 [m]"),
    ("mc_err_p95", "|stop error| p95 [m]"),
    ("mc_trip_p50", "trip p50 [s]"),
    ("mc_trip_p95", "trip p95 [s]"),
    ("mc_late_p95", "lateness p95 [s]"),
    ("mc_energy_p50", "energy p50 [J]"),
)


def _num(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def _rows(rep: Reproduction) -> list[dict[str, Any]]:
    verdicts = rep.verdicts()
    out = []
    for c in rep.cases:
        k = rep.kpis[c.name]
        final, trip, energy = _num(k.get("final_position_m")), _num(k.get("trip_time_s")), _num(k.get("energy_j"))
        med, mx = _num(k.get("solve_time_median_s")), _num(k.get("solve_time_max_s"))
        verdict, why = verdicts[c.name]
        row: dict[str, Any] = {
            "case": c.name,
            "figure": (c.figure or "") + (" (variant)" if c.ours_only and c.figure else ""),
            "variant": c.variant,
            "thesis_final_m": c.thesis_final_m,
            "final_m": final,
            "thesis_overshoot_m": c.thesis_overshoot_m,
            "overshoot_m": None if final is None else final - c.destination_m,
            "thesis_trip_s": c.thesis_trip_s,
            "trip_s": trip,
            "d_trip_s": None if trip is None or c.thesis_trip_s is None else trip - c.thesis_trip_s,
            "thesis_delay_s": c.thesis_delay_s,
            "delay_s": _num(k.get("lateness_s")) if c.min_energy else None,
            "thesis_energy_j": c.thesis_energy_j,
            "energy_j": energy,
            "d_energy_pct": None
            if energy is None or not c.thesis_energy_j
            else 100.0 * (energy / c.thesis_energy_j - 1.0),
            "solve_median_ms": None if med is None else 1e3 * med,
            "solve_max_ms": None if mx is None else 1e3 * mx,
            "failed_solves": k.get("failed_solves"),
            "meets": f"{verdict} ({why})" if why else verdict,
            "error": k.get("error", ""),
        }
        camp = rep.campaigns.get(c.name)
        if camp is not None:
            mets = camp.get("metrics", {})
            st = mets.get("stop_error_m", {})
            row.update(
                {
                    "mc_seeds": camp.get("runs"),
                    "mc_within": st.get("within_0.3_m"),
                    "mc_err_p50": st.get("median"),
                    "mc_err_p95": st.get("abs_p95"),
                    "mc_trip_p50": mets.get("trip_time_s", {}).get("median"),
                    "mc_trip_p95": mets.get("trip_time_s", {}).get("p95"),
                    "mc_late_p95": mets.get("lateness_s", {}).get("p95"),
                    "mc_energy_p50": mets.get("energy_j", {}).get("median"),
                }
            )
        out.append(row)
    return out


def _columns(rep: Reproduction) -> tuple[tuple[str, str], ...]:
    return COLUMNS + (CAMPAIGN_COLUMNS if rep.campaigns else ())


def table_csv(rep: Reproduction) -> str:
    buf = io.StringIO()
    cols = [k for k, _ in _columns(rep)] + ["error"]
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in _rows(rep):
        w.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in cols})
    return buf.getvalue()


_FORMATS = {
    "thesis_final_m": "{:.2f}",
    "final_m": "{:.2f}",
    "thesis_overshoot_m": "{:+.2f}",
    "overshoot_m": "{:+.2f}",
    "thesis_trip_s": "{:.2f}",
    "trip_s": "{:.2f}",
    "d_trip_s": "{:+.2f}",
    "thesis_delay_s": "{:.2f}",
    "delay_s": "{:.2f}",
    "thesis_energy_j": "{:.0f}",
    "energy_j": "{:.0f}",
    "d_energy_pct": "{:+.1f}",
    "solve_median_ms": "{:.1f}",
    "solve_max_ms": "{:.0f}",
    "mc_within": "{:.0%}",
    "mc_err_p50": "{:+.2f}",
    "mc_err_p95": "{:.2f}",
    "mc_trip_p50": "{:.1f}",
    "mc_trip_p95": "{:.1f}",
    "mc_late_p95": "{:.2f}",
    "mc_energy_p50": "{:.0f}",
}


def _cell(key: str, value: Any) -> str:
    if value is None or value == "":
        return "N/A" if key in ("thesis_delay_s", "delay_s") else "—"
    fmt = _FORMATS.get(key)
    if fmt is not None and isinstance(value, (int, float)):
        return fmt.format(value)
    return str(value)


def _markdown(paragraph: str) -> str:
    """A reading paragraph (HTML) as markdown."""
    text = re.sub(r"</?b>", "**", paragraph)
    text = re.sub(r"</?code>", "`", text)
    return re.sub(r'<a href="\{interp\}">(.*?)</a>', r"[\1](docs/thesis-interpretation.md)", text)


def table_md(rep: Reproduction) -> str:
    """The reading, then the table."""
    cols = _columns(rep)
    lines = ["# The thesis's Chapter 8, reproduced by railmpc", ""]
    for p in reading(rep):
        lines += [_markdown(p), ""]
    lines += [
        "| " + " | ".join(h for _, h in cols) + " |",
        "|" + "|".join("---" for _ in cols) + "|",
    ]
    for row in _rows(rep):
        cells = [_cell(k, row.get(k)).replace("|", "\\|") for k, _ in cols]
        cells[0] = f"`{cells[0]}`"
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- reading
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
    return None if kpi is None else _num(kpi.get("stop_error_m"))


def reading(rep: Reproduction) -> list[str]:
    """A short reading of the table, each claim with its numbers (HTML paragraphs; the
    link to docs/thesis-interpretation.md is the placeholder ``{interp}``)."""
    out: list[str] = []
    fam = _by_family(rep)
    verdicts = rep.verdicts()

    def twin_errors(noisy: bool) -> tuple[list[float], list[float], list[float]]:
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

    ign, aware, thesis = twin_errors(noisy=False)
    if ign:
        out.append(
            f"<b>Ignoring the delays overshoots the stop by metres.</b> Without noise the {len(ign)} "
            f"delay-blind rows stop {_span(ign, '{:+.1f}')} m from the mark (the thesis: "
            f"{_span(thesis, '{:+.1f}')} m); their delay-aware twins stop {_span(aware, '{:+.2f}')} m from it."
        )
    ign, aware, thesis = twin_errors(noisy=True)
    if ign:
        out.append(
            f"With the thesis's sensor and process noise, planning from the raw measurement as the thesis "
            f"did, the {len(ign)} delay-blind rows stop {_span(ign, '{:+.1f}')} m from the mark (the thesis: "
            f"{_span(thesis, '{:+.1f}')} m) and their delay-aware twins {_span(aware, '{:+.1f}')} m: "
            "one noisy draw each, and the raw noise alone moves the stop by metres "
            "(<code>docs/robustness.md</code>)."
        )
    clean = [c for c in rep.cases if not c.noisy and c.variant in ("compensate", "equalize")]
    errs = [abs(e) for c in clean if (e := _err(rep.kpis[c.name])) is not None]
    if errs:
        late = [x for c in clean if c.min_energy and (x := _num(rep.kpis[c.name].get("lateness_s"))) is not None]
        t_over = [abs(x) for c in clean if not c.ours_only and (x := c.thesis_overshoot_m) is not None]
        t_late = [x for c in clean if not c.ours_only and (x := c.thesis_delay_s) is not None]
        text = (
            f"<b>Compensating removes the overshoot.</b> The {len(errs)} noise-free delay-aware rows stop "
            f"within {max(errs):.2f} m of the mark (the thesis: {_span(t_over)} m off)"
        )
        if late:
            text += f", and the minimum-energy ones are at most {max(late):.2f} s late (the thesis: {_span(t_late)} s)"
        out.append(text + ".")
    eq, speed = [], []
    for c in rep.cases:
        if c.variant != "equalize":
            continue
        a, b = fam[c.family].get("compensate"), rep.kpis[c.name]
        if a is None:
            continue
        ks = ("trip_time_s", "energy_j", "solve_time_median_s", "solve_time_max_s", "failed_solves")
        va, vb = [_num(a.get(k)) for k in ks], [_num(b.get(k)) for k in ks]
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

    def trip_gap(prefix: tuple[str, ...]) -> list[float]:
        return [
            float(rep.kpis[c.name]["trip_time_s"]) - c.thesis_trip_s
            for c in rep.cases
            if c.family.startswith(prefix)
            and not c.ours_only
            and not c.min_energy
            and c.variant != "ignore"
            and c.thesis_trip_s is not None
            and _num(rep.kpis[c.name].get("trip_time_s")) is not None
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


def _interpretation_link() -> str:
    doc = Path(__file__).resolve().parents[3] / "docs" / "thesis-interpretation.md"
    return doc.as_uri() if doc.exists() else "docs/thesis-interpretation.md"


def _img(path: Path, alt: str) -> str:
    if not path.exists():
        return f"<p><em>{html.escape(alt)}: no figure (the case failed)</em></p>"
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def index_html(rep: Reproduction, fig_dir: Path) -> str:
    """One self-contained page: the table, its reading and every figure (embedded)."""
    cols = _columns(rep)
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h in cols)
    body = []
    for row in _rows(rep):
        cls = ' class="fail"' if str(row.get("meets", "")).startswith("FAIL") else ""
        cells = []
        for k, _ in cols:
            text = html.escape(_cell(k, row.get(k)))
            if k == "case":
                text = f'<a href="#{html.escape(row["case"])}">{text}</a>'
            cells.append(f"<td>{text}</td>")
        body.append(f"<tr{cls}>{''.join(cells)}</tr>")
    link = _interpretation_link()
    paras = "".join(f"<p>{p.replace('{interp}', html.escape(link))}</p>" for p in reading(rep))
    figs = []
    for c in rep.cases:
        kpi = rep.kpis[c.name]
        title = f"{c.name}" + (f" (thesis Fig. {c.figure})" if c.figure else "")
        err = f"<p class='fail'>error: {html.escape(str(kpi.get('error')))}</p>" if kpi.get("error") else ""
        figs.append(
            f'<section id="{html.escape(c.name)}"><h3>{html.escape(title)}</h3>{err}'
            f"{_img(fig_dir / f'{c.name}-response.png', c.name + ' closed-loop response')}"
            f"{_img(fig_dir / f'{c.name}-solve-times.png', c.name + ' computation times')}"
            + (
                _img(fig_dir.parent / "montecarlo" / c.name / "stop_errors.png", c.name + " stop errors over the seeds")
                if c.name in rep.campaigns
                else ""
            )
            + "</section>"
        )
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>railmpc: the thesis's Chapter 8 reproduced</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5em; max-width: 1800px; }}
table {{ border-collapse: collapse; font-size: 12px; }}
th, td {{ border: 1px solid #ccc; padding: 2px 5px; text-align: right; }}
td:nth-child(1), td:nth-child(3), td:last-child {{ text-align: left; }}
th {{ background: #f0f0f0; position: sticky; top: 0; }}
tr.fail td {{ background: #fde2e2; }}
p.fail {{ color: #a00; }}
section img {{ max-width: 49%; vertical-align: top; }}
</style></head><body>
<h1>The thesis's Chapter 8, reproduced by railmpc</h1>
<p>Each row is a built-in scenario (<code>railmpc scenarios</code>). The thesis columns are from its
figure captions. Variants the thesis did not run have none, except the <code>-kalman</code> rows, which
show the thesis's single raw-measurement run of their case. A positive overshoot is past the stop.
Trip delay is past the window's end (min-energy cases; the thesis reports N/A for its min-time ones).
Solve times are this machine's.</p>
{paras}
<table><thead><tr>{head}</tr></thead><tbody>
{"".join(body)}
</tbody></table>
<h2>Figures</h2>
<p>For each case, the two figures the thesis shows: the closed-loop response and the computation time
of each solve.</p>
{"".join(figs)}
</body></html>
"""
