"""Open-loop planner speed and accuracy on TTOBench's 48.5 km 00_var_speed_limit_100 run.

NL_Intercity_VIRM6 from 0 to 48531 m in 1541 s at minimum energy at the pantograph (the
instance the issue names; for scale, the open CasADi + IPOPT multiple-shooting planner
ms-eetc was measured on this machine at ~10 s to build and ~13 s to solve at N = 300).
Measured in this one process: the convex planner (SOCP in v^2, Clarabel) at N = 100, 300
and 2000 intervals, with its energy against N = 2000 as the reference; the nonconvex
planner (NLP in time, IPOPT) at N = 300; and the whole command ``railmpc plan`` in a
fresh process (imports included). Prints a markdown table.

    python benchmarks/planner.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

from railmpc.planning.planner import Objective, PlannedSection, SectionRequest, plan
from railmpc.scenario import scenario_from_dict
from railmpc.scenario.build import make_track, make_train

LENGTH_M = 48531.0
RUNNING_TIME_S = 1541.0
SCENARIO = f"""name = "virm6-var-speed-limit-100"
[train]
ttobench = "NL_Intercity_VIRM6"
[track]
ttobench = "00_var_speed_limit_100"
[schedule]
origin_m = 0.0
destination_m = {LENGTH_M}
arrival_max_s = {RUNNING_TIME_S}
"""


def _timed(formulation: str, intervals: int, repeat: int) -> tuple[float, PlannedSection]:
    spec = scenario_from_dict(
        {
            "name": "virm6",
            "train": {"ttobench": "NL_Intercity_VIRM6"},
            "track": {"ttobench": "00_var_speed_limit_100"},
            "schedule": {"origin_m": 0.0, "destination_m": LENGTH_M, "arrival_max_s": RUNNING_TIME_S},
        },
        "benchmark",
    )
    walls = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        train, track = make_train(spec.train), make_track(spec)  # the model build counts
        req = SectionRequest(0.0, LENGTH_M, Objective.MIN_ENERGY, RUNNING_TIME_S, intervals=intervals)
        p = plan(train, track, req, formulation)
        walls.append(time.perf_counter() - t0)
    return statistics.median(walls), p


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per row (the median is shown)")
    args = ap.parse_args()
    rows = []
    ref_wall, ref = _timed("convex", 2000, 1)
    for form, n in (("convex", 100), ("convex", 300), ("nonconvex", 300)):
        wall, p = _timed(form, n, args.repeat)
        rows.append((form, n, wall, p))
    rows.append(("convex", 2000, ref_wall, ref))
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "virm6.toml"
        path.write_text(SCENARIO)
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-c", "from railmpc.cli import main; main()", "plan", str(path),
             "--objective", "min-energy", "--json", "--no-figures", "--out", str(Path(tmp) / "out")],
            check=True, capture_output=True,
        )  # fmt: skip
        cli_wall = time.perf_counter() - t0
    print(
        f"VIRM6 on 00_var_speed_limit_100, {LENGTH_M / 1000:.1f} km in {RUNNING_TIME_S:.0f} s, "
        "min energy at the pantograph"
    )
    print()
    print("| planner | N | wall incl. build [s] | solve [s] | energy [kWh] | vs N = 2000 | trip [s] | late [s] |")
    print("|---|---|---|---|---|---|---|---|")
    for form, n, wall, p in rows:
        rel = 100.0 * (p.energy_kwh / ref.energy_kwh - 1.0)
        print(
            f"| {form} | {n} | {wall:.2f} | {p.solve_s:.2f} | "
            f"{p.energy_kwh:.2f} | {rel:+.2f} % | {p.trip_time_s:.1f} | {p.late_s:.1f} |"
        )
    print()
    print(f"`railmpc plan` at N = 300 in a fresh process (Python start and imports included): {cli_wall:.2f} s")
    c300 = next(r for r in rows if r[0] == "convex" and r[1] == 300)
    n300 = next(r for r in rows if r[0] == "nonconvex")
    print(
        f"ratio convex N = 2000 / N = 300: {ref_wall / c300[2]:.1f}x; "
        f"nonconvex / convex at N = 300: {n300[2] / c300[2]:.1f}x"
    )


if __name__ == "__main__":
    main()
