"""The overspeed guard on noisy runs of the shipped lines: each run with the guard on and
off, the same seed. Reports the runs over a limit, the runs where the guard acted, and the
largest energy and stop-error differences between the two where the guard-off run kept
every limit (the guard should cost nothing there).

The runs: every section of ``beijing-yizhuang-journey`` with the convex controller
(equalised delays, 151 nodes) and with Algorithm 2 (the built-in's), and the 31 km
``flirt-fribourg-bern`` section with its convex controller; thesis noise (sensor variances
0.1, process noise 0.1 m/s^2), a Kalman filter, seeds 0 and 1. 108 runs, 6.5 minutes on
2 cores (2026-12-15).

    python3 benchmarks/guard_on_off.py [--out rows.jsonl]
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from railmpc.api import run
from railmpc.journey import section_spec
from railmpc.planning.sections import scenario_sections
from railmpc.scenario import ScenarioSpec, load_scenario
from railmpc.scenario.loader import scenario_from_dict

NOISE = {"sensor_position_var_m2": 0.1, "sensor_speed_var_m2ps2": 0.1, "process_accel_bound_mps2": 0.1}
CONVEX = {"formulation": "convex", "delay_mode": "equalize", "nodes": 151, "w_rho": 1000.0, "w_e": 100.0}


def spec_of(line: str, form: str, index: int, guard: bool, seed: int) -> ScenarioSpec:
    data = load_scenario(line).model_dump(mode="json", exclude_none=True)
    data["simulation"].update(NOISE)
    data["simulation"]["seed"] = seed
    ctl = data["controller"]
    ctl["estimator"] = "kalman"
    if form == "convex" and ctl["formulation"] != "convex":
        ctl.update(CONVEX)
        for key in ("mileposts", "w_dctrl", "energy_at", "w_t"):
            ctl.pop(key, None)
    data["guard"] = {**data.get("guard", {}), "enabled": guard}
    spec = scenario_from_dict(data, line)
    if not spec.schedule.is_journey:
        return spec
    sec = scenario_sections(spec)[index]
    return section_spec(spec, index, sec, sec.from_m, sec.depart_s)


def one(job: tuple[str, str, int, bool, int]) -> dict[str, Any]:
    line, form, index, guard, seed = job
    t0 = time.perf_counter()
    m = run(spec_of(*job)).metrics
    return {
        "line": line,
        "form": form,
        "section": index,
        "guard": guard,
        "seed": seed,
        "max_overspeed_mps": m.max_overspeed_mps,
        "energy_kwh": m.energy_kwh,
        "stop_error_m": m.stop_error_m,
        "guard_interventions": m.guard_interventions,
        "both_applied_s": m.both_applied_s,
        "status": m.status,
        "wall_s": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="write every run as a JSON line here")
    args = ap.parse_args()
    jobs = [
        ("beijing-yizhuang-journey", form, i, guard, seed)
        for i in range(13)
        for form in ("convex", "nonconvex")
        for seed in (0, 1)
        for guard in (False, True)
    ]
    jobs += [("flirt-fribourg-bern", "convex", 0, guard, seed) for seed in (0, 1) for guard in (False, True)]
    with ProcessPoolExecutor(2) as pool:
        rows = list(pool.map(one, jobs))
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in rows)
    pairs: dict[tuple[Any, ...], dict[bool, dict[str, Any]]] = {}
    for r in rows:
        pairs.setdefault((r["line"], r["form"], r["section"], r["seed"]), {})[r["guard"]] = r
    kept = [p for p in pairs.values() if p[False]["max_overspeed_mps"] <= 0.0]
    d_energy = max(abs(p[True]["energy_kwh"] / p[False]["energy_kwh"] - 1.0) for p in kept)
    d_stop = max(abs(p[True]["stop_error_m"] - p[False]["stop_error_m"]) for p in kept)
    over = sum(p[True]["max_overspeed_mps"] > 0 for p in pairs.values())
    print(f"{len(pairs)} pairs; guard-on runs over a limit: {over}")
    print(f"guard-off runs over a limit: {len(pairs) - len(kept)}; pairs where the guard acted: "
          f"{sum(p[True]['guard_interventions'] > 0 for p in pairs.values())}")  # fmt: skip
    print(f"where the guard-off run kept every limit ({len(kept)}): max |energy on / off - 1| {d_energy:.2%}, "
          f"max |stop on - stop off| {d_stop:.3f} m")  # fmt: skip
    print(f"runs with both applied: {sum(r['both_applied_s'] > 0 for r in rows)}; not at rest: "
          f"{sum(r['status'] != 'arrived' for r in rows)}")  # fmt: skip


if __name__ == "__main__":
    main()
