"""Built-in scenarios on TTOBench's real lines: Fribourg-Bern, the Beijing Yizhuang
journey and TTOBench's own St Gallen-Wil journey."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

Scenario = dict[str, Any]

# Algorithm 2 on a real line: a second is worth 60 kWh^-1 of pantograph energy
ALGORITHM2_LINE: dict[str, Any] = {
    "formulation": "nonconvex",
    "delay_mode": "compensate",
    "mileposts": 61,
    "w_t": 1.0,
    "w_e": 60.0 / 3.6e6,
    # a price on |dF/dt| (0.3 s for a full 310 kN swing in a second): without it the Beijing
    # train's traction chattered between 0 and 310 kN and took 31 % more energy than the plan
    "w_dctrl": 1e-5,
    "energy_at": "pantograph",
}


def _flirt_fribourg_bern() -> Scenario:
    """TTOBench's Stadler FLIRT (TPF) from Fribourg to Bern, one 31.2 km section, minimum time."""
    return {
        "name": "flirt-fribourg-bern",
        "description": (
            "TTOBench CH_Stadler_FLIRT_TPF on CH_Fribourg_Bern (31.2 km, 17 speed limits, 116 gradients), "
            "one section at minimum time, traction delay 0.7 s and braking delay 1.5 s, equalised (Algorithm 1 "
            "on the 1.5 s delay; Algorithm 2 ran this 31 km section 45 % slower, see docs/real-lines.md)."
        ),
        "train": {"ttobench": "CH_Stadler_FLIRT_TPF", "traction_delay_s": 0.7, "braking_delay_s": 1.5},
        "track": {"ttobench": "CH_Fribourg_Bern"},
        "schedule": {"origin_m": 0.0, "destination_m": 31240.7, "arrival_max_s": 1300.0},
        "controller": {
            "formulation": "convex",
            "delay_mode": "equalize",
            "nodes": 801,
            "w_rho": 1000.0,
            "speed_margin_mps": 0.1,
        },
        "simulation": {"period_s": 0.1, "substeps": 2},
    }


def _beijing_journey() -> Scenario:
    """TTOBench's Beijing subway train over the Yizhuang line, all 13 sections to a timetable."""
    return {
        "name": "beijing-yizhuang-journey",
        "description": (
            "TTOBench CN_Beijing_Subway on CN_Songjiazhuang_Yizhuang with the made-up all-stations timetable "
            "CN_Songjiazhuang_Yizhuang_Journey_railmpc_01 (13 sections, 30 s dwells), traction delay 0.7 s and "
            "braking delay 1.5 s, Algorithm 2, energy at the pantograph within each arrival window."
        ),
        "train": {"ttobench": "CN_Beijing_Subway", "traction_delay_s": 0.7, "braking_delay_s": 1.5},
        "track": {"ttobench": "CN_Songjiazhuang_Yizhuang"},
        "schedule": {"journey": "CN_Songjiazhuang_Yizhuang_Journey_railmpc_01"},
        "controller": {**ALGORITHM2_LINE, "arrival_allowance_s": 5.0, "speed_margin_mps": 0.1},
        "simulation": {"period_s": 0.1, "substeps": 2},
    }


def _stgallen_journey(formulation: str) -> Callable[[], Scenario]:
    """TTOBench's own St Gallen-Wil journey: two sections, a passing point in each."""

    def make() -> Scenario:
        convex = formulation == "convex"
        how = "the convex controller, equalised" if convex else "Algorithm 2"
        # the convex controller with the thesis's Test Problem 1 minimum-energy weights
        convex_ctl = {"formulation": "convex", "delay_mode": "equalize", "nodes": 401, "w_rho": 1000.0, "w_e": 1e4}
        ctl: dict[str, Any] = convex_ctl if convex else ALGORITHM2_LINE
        return {
            "name": "ttobench-stgallen-wil-journey" + ("-convex" if convex else ""),
            "description": (
                "TTOBench CH_Stadler_FLIRT_TPF on CH_StGallen_Wil with TTOBench's journey CH_StGallen_Wil_Journey_01 "
                "as published (a halt at 15 km, a passing point with a time window in each section, one with a "
                f"minimum speed), traction delay 0.7 s and braking delay 1.5 s, {how}, energy within each window."
            ),
            "train": {"ttobench": "CH_Stadler_FLIRT_TPF", "traction_delay_s": 0.7, "braking_delay_s": 1.5},
            "track": {"ttobench": "CH_StGallen_Wil"},
            "schedule": {"journey": "CH_StGallen_Wil_Journey_01"},
            "controller": {**ctl, "arrival_allowance_s": 5.0, "speed_margin_mps": 0.1},
            "simulation": {"period_s": 0.1, "substeps": 2},
        }

    return make


LINES: dict[str, Callable[[], Scenario]] = {
    "flirt-fribourg-bern": _flirt_fribourg_bern,
    "beijing-yizhuang-journey": _beijing_journey,
    "ttobench-stgallen-wil-journey": _stgallen_journey("nonconvex"),
    "ttobench-stgallen-wil-journey-convex": _stgallen_journey("convex"),
}
