"""Built-in scenarios: the thesis test problems (``thesis.md`` Section 8.2).

Each builtin is a plain dict in the scenario-file format, so ``railmpc scenarios --show``
prints exactly what ``railmpc run FILE`` would read. The ``reference`` block holds the
thesis's published result (caption of the figure named) for comparison; it is never
used by the run.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from railmpc.scenario.builtins_lines import LINES

Scenario = dict[str, Any]


def _thesis_train(delay_s: float) -> dict[str, Any]:
    """Test Problem 1 train (Sec. 8.2.2), m = 1 kg.

    The thesis lists the Davis coefficients as negative (C_0 = -0.1, ...) but uses them
    as resistance (Eq. 8.2.1.5: C(v) = 0.1 + 0.01 v + 0.001 v^2); braking and traction
    limits +-1.25 N; the traction envelope of Test Problem 1 is the convex bound of
    Eqs. (5.2.1.16-17): min{1.25, r0 + r_v v + r_v2 v^2}.
    """
    return {
        "mass_kg": 1.0,
        "davis_a_n": 0.1,
        "davis_b_n_per_mps": 0.01,
        "davis_c_n_per_mps2": 0.001,
        "traction": {"kind": "quadratic", "max_force_n": 1.25, "coefficients": [1.327, -3.663e-2, 2.528e-4]},
        "max_braking_force_n": 1.25,
        "traction_delay_s": delay_s,
        "braking_delay_s": delay_s,
    }


def _thesis_track() -> dict[str, Any]:
    """10 km, level, v_max = 100 m/s (Sec. 8.2.2)."""
    return {
        "length_m": 10000.0,
        "gradients": [{"start_m": 0.0, "gradient_permille": 0.0}],
        "speed_limits": [{"start_m": 0.0, "limit_mps": 100.0}],
    }


# name: (thesis figure, delay [s], w_e, thesis final position [m], trip time [s], energy [J])
_TP1: dict[str, tuple[str, float, float, float, float, float]] = {
    "min-time-2.8": ("8.1", 2.8, 0.0, 10002.15, 564.41, 6568.42),
    "min-time-7.0": ("8.3", 7.0, 0.0, 10001.51, 573.37, 6565.11),
    "min-energy-2.8": ("8.5", 2.8, 10000.0, 10000.73, 1003.73, 3463.84),
    "min-energy-7.0": ("8.7", 7.0, 568.97, 10001.15, 1005.69, 3626.36),
}


def _tp1(key: str, mode: str) -> Callable[[], Scenario]:
    fig, delay, w_e, pos, trip, energy = _TP1[key]

    def make() -> Scenario:
        objective = "minimum time" if w_e == 0 else "minimum energy"
        blind = mode == "ignore"
        name = f"thesis-tp1-{key}" + ("-ignore" if blind else "")
        desc = (
            f"Thesis Test Problem 1 (Sec. 8.2.2, Fig. {fig}): convex EMPC (Algorithm 1), {objective}, "
            f"equal traction/braking delays of {delay} s"
            + (", delays ignored by the controller (the delay-blind baseline)." if blind else ", delay compensated.")
        )
        sc: Scenario = {
            "name": name,
            "description": desc,
            "train": _thesis_train(delay),
            "track": _thesis_track(),
            "schedule": {"origin_m": 0.0, "destination_m": 10000.0, "arrival_min_s": 0.0, "arrival_max_s": 1000.0},
            "controller": {
                "formulation": "convex",
                "delay_mode": mode,
                "nodes": 401,
                "w_rho": 1000.0,
                "w_e": w_e,
            },
            "simulation": {"period_s": 0.07, "substeps": 4, "seed": 0},
        }
        if not blind:
            sc["reference"] = {
                "source": f"thesis Fig. {fig} caption",
                "final_position_m": pos,
                "trip_time_s": trip,
                "energy_j": energy,
            }
        return sc

    return make


def _tp2_train(d_trk: float, d_brk: float) -> dict[str, Any]:
    """Test Problem 2 train (Sec. 8.2.3): field-weakening traction min{U, P/v, k_P P/v^2}
    with U = 1.25, P = 12.5, k_P = 12.5; rate limits +-0.2 on both channels."""
    return {
        "mass_kg": 1.0,
        "davis_a_n": 0.1,
        "davis_b_n_per_mps": 0.01,
        "davis_c_n_per_mps2": 0.001,
        "traction": {
            "kind": "field_weakening",
            "max_force_n": 1.25,
            "power_w": 12.5,
            "field_weakening_speed_mps": 12.5,
        },
        "max_braking_force_n": 1.25,
        "traction_rate_limit_n_per_s": 0.2,
        "braking_rate_limit_n_per_s": 0.2,
        "traction_delay_s": d_trk,
        "braking_delay_s": d_brk,
    }


# key: (fig compensate, fig ignore, delays, (w_t, w_e, w_dctrl), thesis compensate, thesis ignore)
_TP2: dict[
    str,
    tuple[
        str,
        str,
        tuple[float, float],
        tuple[float, float, float],
        tuple[float, float, float],
        tuple[float, float, float],
    ],
] = {
    "min-time-short": (
        "8.11",
        "8.9",
        (1.4, 2.8),
        (1.0, 0.0, 0.0),
        (9999.73, 568.54, 6354.93),
        (10025.57, 567.63, 6360.59),
    ),
    "min-time-long": (
        "8.15",
        "8.13",
        (3.5, 7.0),
        (1.0, 0.0, 0.0),
        (9999.82, 598.43, 6130.40),
        (10016.44, 578.55, 6205.31),
    ),
    "min-energy-short": (
        "8.19",
        "8.17",
        (1.4, 2.8),
        (0.0, 1.0, 1.0),
        (10000.07, 1002.05, 3443.09),
        (10005.89, 997.36, 3423.78),
    ),
    "min-energy-long": (
        "8.23",
        "8.21",
        (3.5, 7.0),
        (0.0, 1.0, 1.0),
        (10000.34, 1003.24, 3550.94),
        (10002.22, 997.29, 3451.66),
    ),
}


def _tp2(key: str, mode: str) -> Callable[[], Scenario]:
    fig_c, fig_i, (d_trk, d_brk), (w_t, w_e, w_d), ref_c, ref_i = _TP2[key]

    def make() -> Scenario:
        objective = "minimum time" if w_e == 0 else "minimum energy"
        suffix = {"compensate": "", "ignore": "-ignore", "equalize": "-equalize", "convex": "-convex"}[mode]
        fig = fig_i if mode == "ignore" else fig_c
        what = {
            "compensate": "nonconvex EMPC (Algorithm 2), delays compensated",
            "ignore": "nonconvex EMPC with the delays ignored (the delay-blind baseline)",
            "equalize": f"convex EMPC (Algorithm 1) with the traction delay padded to {d_brk} s",
            "convex": "convex EMPC with the delays kept apart (the braking's committed window, "
            "docs/convex-unequal-delays.md)",
        }[mode]
        convex = mode in ("equalize", "convex")
        controller: dict[str, Any] = {
            "formulation": "convex" if convex else "nonconvex",
            "delay_mode": "compensate" if mode == "convex" else mode,
        }
        if convex:  # the convex controller's weights (thesis TP1 values)
            controller.update({"nodes": 401, "w_rho": 1000.0, "w_e": 0.0 if w_e == 0 else 10000.0})
        else:
            controller.update({"mileposts": 201, "w_t": w_t, "w_e": w_e, "w_dctrl": w_d})
        sc: Scenario = {
            "name": f"thesis-tp2-{key}{suffix}",
            "description": (
                f"Thesis Test Problem 2 (Sec. 8.2.3): {objective}, traction/braking delays {d_trk}/{d_brk} s, {what}."
            ),
            "train": _tp2_train(d_trk, d_brk),
            "track": _thesis_track(),
            "schedule": {"origin_m": 0.0, "destination_m": 10000.0, "arrival_min_s": 0.0, "arrival_max_s": 1000.0},
            "controller": controller,
            "simulation": {"period_s": 0.07, "substeps": 4, "seed": 0},
        }
        if not convex:
            ref = ref_i if mode == "ignore" else ref_c
            sc["reference"] = {
                "source": f"thesis Fig. {fig} caption",
                "final_position_m": ref[0],
                "trip_time_s": ref[1],
                "energy_j": ref[2],
            }
        return sc

    return make


# Test Problems 3-5 (Secs. 8.2.4-8.2.8): the TP2 short-delay plant (1.4 / 2.8 s) with
# sensor noise (variance 0.1 on position and speed), uniform process noise (+-0.1 m/s^2)
# and, from TP4 on, a true mass 5 % above or below the controller's.
# key: (thesis fig., TP2 row, mode, mass error, thesis final position, trip time, energy)
_DISTURBED: dict[str, tuple[str, str, str, float, tuple[float, float, float]]] = {
    "tp3-min-time-ignore": ("8.25", "min-time-short", "ignore", 0.0, (10031.30, 577.85, 6244.91)),
    "tp3-min-time-equalize": ("8.27", "min-time-short", "equalize", 0.0, (10001.64, 564.76, 6569.29)),
    "tp4-min-time-ignore": ("8.29", "min-time-short", "ignore", 0.05, (10037.77, 585.76, 6210.42)),
    "tp4-min-time": ("8.31", "min-time-short", "compensate", 0.05, (10005.37, 572.18, 6387.85)),
    "tp4-min-energy-ignore": ("8.33", "min-energy-short", "ignore", 0.05, (10009.24, 998.55, 3554.23)),
    "tp4-min-energy": ("8.35", "min-energy-short", "compensate", 0.05, (10003.16, 1003.17, 3507.59)),
    "tp4a-min-time-equalize": ("8.37", "min-time-short", "equalize", 0.05, (10002.40, 564.76, 6707.40)),
    "tp5-min-time-ignore": ("8.39", "min-time-short", "ignore", -0.05, (10021.19, 577.64, 6169.69)),
    "tp5-min-time": ("8.41", "min-time-short", "compensate", -0.05, (10001.15, 571.62, 6301.26)),
    "tp5-min-energy-ignore": ("8.43", "min-energy-short", "ignore", -0.05, (10011.00, 998.62, 3344.91)),
    "tp5-min-energy": ("8.45", "min-energy-short", "compensate", -0.05, (10000.74, 1004.36, 3271.07)),
    "tp5a-min-time-equalize": ("8.47", "min-time-short", "equalize", -0.05, (10001.34, 565.88, 6411.33)),
}


def _disturbed(key: str, kalman: bool) -> Callable[[], Scenario]:
    fig, row, mode, mass_error, ref = _DISTURBED[key]

    def make() -> Scenario:
        sc = _tp2(row, mode)()
        tp = key.split("-")[0].upper()
        mass = "" if mass_error == 0 else f", true mass {mass_error:+.0%} against the model"
        est = (
            "; Kalman filter with online mass estimation, planning with the mass estimate plus two of its"
            " standard deviations, "
            + (
                "a 15 % reserve on the braking level and on its rate, and 20 s in hand"
                if "energy" in key
                else "a 3 % braking reserve"
            )
            + ", aiming 0.2 m short of the stop and creeping on if left short (railmpc's extension)"
            if kalman
            else "; planned from the raw noisy measurement (as the thesis)"
        )
        sc["name"] = f"thesis-{key}" + ("-kalman" if kalman else "")
        sc["description"] = (
            f"Thesis Test Problem {tp[2:]} (Fig. {fig}): "
            + sc["description"].split(": ", 1)[1].rstrip(".")
            + f"; sensor noise (variance 0.1 on position and speed), process noise +-0.1 m/s^2{mass}{est}."
        )
        sc["simulation"] = {
            **sc["simulation"],
            "mass_error": mass_error,
            "sensor_position_var_m2": 0.1,
            "sensor_speed_var_m2ps2": 0.1,
            "process_accel_bound_mps2": 0.1,
        }
        if kalman:  # railmpc's robust setting: estimate state and mass, plan for a train on
            # the heavy side of the estimate, keep braking in hand, and aim short (an
            # overshoot cannot be undone, a short stop can be crept on from). A
            # minimum-energy plan coasts, then ramps its braking up at the rate limit as
            # late as it can: braking at most 85 % of the limit, rising at most at 85 % of
            # the rate limit, leaves its re-plans room to brake harder (the level alone
            # left 4 of 20 TP5 runs 0.4-0.6 m past the stop), and 20 s in hand keep a
            # creep within the schedule
            energy = "energy" in key
            sc["controller"] = {
                **sc["controller"],
                "estimator": "kalman",
                "estimate_mass": True,
                "planning_mass_sigmas": 2.0,
                "braking_reserve": 0.15 if energy else 0.03,
                **({"braking_rate_reserve": 0.15} if energy else {}),
                "aim_short_m": 0.2,
                "arrival_allowance_s": 20.0 if energy else 0.0,
            }
        sc["reference"] = {
            "source": f"thesis Fig. {fig} caption (a single noisy run)",
            "final_position_m": ref[0],
            "trip_time_s": ref[1],
            "energy_j": ref[2],
        }
        return sc

    return make


BUILTINS: dict[str, Callable[[], Scenario]] = {}
for _key in _TP1:
    BUILTINS[f"thesis-tp1-{_key}"] = _tp1(_key, "compensate")
for _key in _TP1:
    BUILTINS[f"thesis-tp1-{_key}-ignore"] = _tp1(_key, "ignore")
for _key in _TP2:
    for _mode in ("ignore", "compensate", "equalize", "convex"):
        BUILTINS[_tp2(_key, _mode)()["name"]] = _tp2(_key, _mode)
for _key, (_fig, _row, _mode, _err, _ref) in _DISTURBED.items():
    BUILTINS[f"thesis-{_key}"] = _disturbed(_key, kalman=False)
    if _mode != "ignore":
        BUILTINS[f"thesis-{_key}-kalman"] = _disturbed(_key, kalman=True)


BUILTINS.update(LINES)


# The short robustness scenarios: TTOBench's Beijing subway train (278 t, 310 kN,
# 260 kN electric brake, 4.3 MW) over 2 km with a 50 km/h restriction on a 15 permille
# climb and a 10 permille descent into the stop, thesis noise (Sec. 8.2.4), traction and
# braking delays 0.7 / 1.5 s. railmpc runtime: 129.6 s at full effort; the schedule gives
# 160 s (+23 %) and the plans aim to arrive 15 s early, so a creep stays within it.
def _short_track() -> dict[str, Any]:
    return {
        "length_m": 2100.0,
        "gradients": [
            {"start_m": 0.0, "gradient_permille": 0.0},
            {"start_m": 700.0, "gradient_permille": 15.0},
            {"start_m": 1300.0, "gradient_permille": -10.0},
        ],
        "speed_limits": [
            {"start_m": 0.0, "limit_mps": 22.2},
            {"start_m": 800.0, "limit_mps": 13.9},
            {"start_m": 1200.0, "limit_mps": 22.2},
        ],
    }


def _short(formulation: str) -> Callable[[], Scenario]:
    def make() -> Scenario:
        convex = formulation == "convex"
        controller: dict[str, Any] = {
            "formulation": formulation,
            "delay_mode": "equalize" if convex else "compensate",
            **({"nodes": 101, "w_rho": 1000.0, "w_e": 100.0} if convex else {}),
            **({} if convex else {"mileposts": 41, "w_t": 1.0, "w_e": 60.0 / 3.6e6, "w_dctrl": 1e-5}),
            # the plans keep 0.4 m/s under the limits: with delays 20 % off, the convex cruise
            # wanders +-0.25 m/s around its plan, and the guard keeps 0.1 m/s in hand
            "speed_margin_mps": 0.4,
            "estimator": "kalman",
            "estimate_mass": True,
            "planning_mass_sigmas": 2.0,
            "braking_reserve": 0.1,
            "aim_short_m": 0.2,
            "arrival_allowance_s": 15.0,
        }
        what = (
            "convex EMPC (Algorithm 1) with the traction delay padded to 1.5 s"
            if convex
            else "nonconvex EMPC (Algorithm 2), delays compensated"
        )
        return {
            "name": f"short-2km-{formulation}",
            "description": (
                "TTOBench CN_Beijing_Subway over 2 km: a 50 km/h restriction on a 15 permille climb, a 10 permille "
                f"descent into the stop; delays 0.7 / 1.5 s, {what}; thesis noise; Kalman filter with mass "
                "estimation, a 10 % braking reserve, aiming 0.2 m short and creeping on; the overspeed guard allows "
                "for a train 10 % heavier and delays 20 % longer (the robustness campaigns)."
            ),
            "train": {
                "ttobench": "CN_Beijing_Subway",
                "traction_delay_s": 0.7,
                "braking_delay_s": 1.5,
                # convex: a jerk limit of 0.75 m/s^3 (TTOBench gives none), so that its plans keep
                # their braking reserve (the convex one has it only with ramps). The nonconvex
                # plans keep it without; with the ramps their coarse tau grid failed 8-11 of 77
                # nominal re-solves before the restriction and ran 0.12 m/s over it
                **({"traction_rate_limit_n_per_s": 208e3, "braking_rate_limit_n_per_s": 208e3} if convex else {}),
            },
            "track": _short_track(),
            "schedule": {"origin_m": 0.0, "destination_m": 2000.0, "arrival_max_s": 160.0},
            "controller": controller,
            # the guard allows for what the campaigns vary: a train up to 10 % heavier, delays
            # up to 20 % longer, and keeps 0.1 m/s under the limits (with no margins, 2 of 50
            # campaign runs broke the restriction by 0.02 m/s; with them it does not act in a
            # run without errors)
            "guard": {"mass_margin": 0.1, "delay_margin": 0.2, "tolerance_mps": 0.1},
            "simulation": {
                "period_s": 0.1,
                "substeps": 2,
                "sensor_position_var_m2": 0.1,
                "sensor_speed_var_m2ps2": 0.1,
                "process_accel_bound_mps2": 0.1,
            },
        }

    return make


BUILTINS["short-2km-convex"] = _short("convex")
BUILTINS["short-2km-nonconvex"] = _short("nonconvex")


def _mode_delays(constant: bool, formulation: str = "nonconvex") -> Callable[[], Scenario]:
    """short-2km-nonconvex (or -convex, with delay_mode = "compensate") at minimum time (its
    braking follows its traction) with braking 1.5 s after coasting and 3.5 s after
    traction (metro interface limits: build-up <= 1.5 s, traction to brake <= 3.5 s in
    total), no noise."""
    convex = formulation == "convex"

    def make() -> Scenario:
        sc = _short(formulation)()
        sc["name"] = "short-2km-mode-delays" + ("-convex" if convex else "") + ("-constant" if constant else "")
        planner = "the convex controller keeps the channels apart and" if convex else "Algorithm 2"
        sc["description"] = (
            f"short-2km-{formulation} at minimum time, no noise, with mode-dependent delays: braking 1.5 s after "
            "coasting, 3.5 s straight after traction; "
            + (
                "the controller assumes 1.5 s throughout (the baseline)."
                if constant
                else f"{planner} plans with the delay of the mode it is in."
            )
        )
        sc["train"]["braking_delay_from_traction_s"] = 3.5
        sc["controller"] = {**sc["controller"], "w_e": 0.0, "constant_delays": constant}
        if convex:
            sc["controller"]["delay_mode"] = "compensate"
        for key in ("sensor_position_var_m2", "sensor_speed_var_m2ps2", "process_accel_bound_mps2"):
            sc["simulation"][key] = 0.0
        return sc

    return make


BUILTINS["short-2km-mode-delays"] = _mode_delays(False)
BUILTINS["short-2km-mode-delays-constant"] = _mode_delays(True)
BUILTINS["short-2km-mode-delays-convex"] = _mode_delays(False, "convex")
BUILTINS["short-2km-mode-delays-convex-constant"] = _mode_delays(True, "convex")

DEFAULT_SCENARIO = "thesis-tp1-min-time-2.8"
