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

import csv
import fnmatch
import io
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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
    variant: str  # "compensate", "ignore", "equalize", APART, "compensate + kalman", "equalize + kalman"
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


APART = "convex, delays apart"  # the -convex TP2 rows (docs/convex-unequal-delays.md)


def case_of(spec: ScenarioSpec) -> Case:
    name = spec.name
    key = name.removeprefix("thesis-")
    kalman = key.endswith("-kalman")
    key = key.removesuffix("-kalman")
    mode: str = spec.controller.delay_mode
    key = key.removesuffix("-ignore").removesuffix("-equalize").removesuffix("-convex")
    key = re.sub(r"^tp([45])a-", r"tp\1-", key)  # TP4-A / TP5-A: TP4 / TP5 equalised
    if mode == "compensate" and spec.controller.formulation == "convex" and name.endswith("-convex"):
        mode = APART  # unequal delays kept apart by the convex controller
    variant = mode + (" + kalman" if kalman else "")
    ref = spec.reference
    fig = None
    if ref is not None:
        m = re.search(r"Fig\. (8\.\d+)", ref.source)
        fig = m.group(1) if m else None
    return Case(
        name=name,
        family=key,
        variant=variant,
        figure=fig,
        ours_only=kalman or ref is None,
        min_energy=spec.controller.w_e > 0,
        noisy=spec.simulation.noisy,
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
def kpis_json(rep: Reproduction) -> dict[str, Any]:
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


def num(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def table_rows(rep: Reproduction) -> list[dict[str, Any]]:
    verdicts = rep.verdicts()
    out = []
    for c in rep.cases:
        k = rep.kpis[c.name]
        final, trip, energy = num(k.get("final_position_m")), num(k.get("trip_time_s")), num(k.get("energy_j"))
        med, mx = num(k.get("solve_time_median_s")), num(k.get("solve_time_max_s"))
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
            "delay_s": num(k.get("lateness_s")) if c.min_energy else None,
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


def table_columns(rep: Reproduction) -> tuple[tuple[str, str], ...]:
    return COLUMNS + (CAMPAIGN_COLUMNS if rep.campaigns else ())


def table_csv(rep: Reproduction) -> str:
    buf = io.StringIO()
    cols = [k for k, _ in table_columns(rep)] + ["error"]
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in table_rows(rep):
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


def cell_text(key: str, value: Any) -> str:
    if value is None or value == "":
        return "N/A" if key in ("thesis_delay_s", "delay_s") else "—"
    fmt = _FORMATS.get(key)
    if fmt is not None and isinstance(value, (int, float)):
        return fmt.format(value)
    return str(value)
