"""The scenario file schema (TOML), validated with pydantic.

Units are in the field names (``_m``, ``_s``, ``_mps``, ``_n``, ``_kg``, ``_w``,
``_permille``). Unknown keys, NaN and infinities are errors.
"""

from __future__ import annotations

import itertools
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class ConstantTraction(_Strict):
    """F_max = max_force_n at every speed."""

    kind: Literal["constant"]
    max_force_n: Positive


class ConstantPowerTraction(_Strict):
    """F_max = min{max_force_n, power_w / v}."""

    kind: Literal["constant_power"]
    max_force_n: Positive
    power_w: Positive


class FieldWeakeningTraction(_Strict):
    """F_max = min{U, P/v, k_P P/v^2} (thesis Eq. 3.3.1)."""

    kind: Literal["field_weakening"]
    max_force_n: Positive
    power_w: Positive
    field_weakening_speed_mps: Positive = Field(description="k_P [m/s]")


class QuadraticTraction(_Strict):
    """F_max = min{U, r0 + r_v v + r_v2 v^2} (thesis Test Problem 1)."""

    kind: Literal["quadratic"]
    max_force_n: Positive
    coefficients: tuple[float, float, float] = Field(description="r0 [N], r_v [N s/m], r_v2 [N s^2/m^2]")


class TableTraction(_Strict):
    """F_max by linear interpolation in a (speed, force) table, held beyond the last point."""

    kind: Literal["table"]
    speeds_mps: list[NonNegative] = Field(min_length=2)
    forces_n: list[NonNegative] = Field(min_length=2)

    @model_validator(mode="after")
    def _check(self) -> TableTraction:
        if len(self.speeds_mps) != len(self.forces_n):
            raise ValueError("speeds_mps and forces_n must have the same length")
        if any(b <= a for a, b in zip(self.speeds_mps, self.speeds_mps[1:], strict=False)):
            raise ValueError("speeds_mps must be strictly increasing")
        if self.forces_n[0] <= 0:
            raise ValueError("forces_n must start above zero (the train could not start)")
        return self


TractionSpec = Annotated[
    ConstantTraction | ConstantPowerTraction | FieldWeakeningTraction | QuadraticTraction | TableTraction,
    Field(discriminator="kind"),
]


class TrainSpec(_Strict):
    mass_kg: Positive
    davis_a_n: NonNegative = Field(description="constant resistance A [N]")
    davis_b_n_per_mps: NonNegative = Field(description="linear resistance B [N s/m]")
    davis_c_n_per_mps2: NonNegative = Field(description="quadratic resistance C [N s^2/m^2]")
    traction: TractionSpec
    max_braking_force_n: Positive
    traction_rate_limit_n_per_s: Positive | None = None
    braking_rate_limit_n_per_s: Positive | None = None
    traction_delay_s: NonNegative = 0.0
    braking_delay_s: NonNegative = 0.0


class GradientSection(_Strict):
    start_m: NonNegative
    gradient_permille: float = Field(ge=-100, le=100, description="positive = uphill")


class SpeedLimitSection(_Strict):
    start_m: NonNegative
    limit_mps: Positive


def _check_sections(name: str, starts: list[float], length: float) -> None:
    if not starts or starts[0] != 0.0:
        raise ValueError(f"{name}[0].start_m must be 0 (the profile must cover the whole track)")
    for i, (a, b) in enumerate(itertools.pairwise(starts), start=1):
        if b <= a:
            raise ValueError(f"{name}[{i}].start_m = {b} must be greater than the previous {a}")
    if starts[-1] >= length:
        raise ValueError(f"{name}[{len(starts) - 1}].start_m = {starts[-1]} is not before the track end {length}")


class TrackSpec(_Strict):
    length_m: Positive
    gradients: list[GradientSection] = Field(
        default_factory=lambda: [GradientSection(start_m=0.0, gradient_permille=0.0)]
    )
    speed_limits: list[SpeedLimitSection] = Field(min_length=1)

    @model_validator(mode="after")
    def _check(self) -> TrackSpec:
        _check_sections("gradients", [g.start_m for g in self.gradients], self.length_m)
        _check_sections("speed_limits", [s.start_m for s in self.speed_limits], self.length_m)
        return self


class ScheduleSpec(_Strict):
    origin_m: NonNegative = 0.0
    destination_m: Positive
    arrival_min_s: NonNegative = 0.0
    arrival_max_s: Positive

    @model_validator(mode="after")
    def _check(self) -> ScheduleSpec:
        if self.destination_m <= self.origin_m:
            raise ValueError("destination_m must be beyond origin_m")
        if self.arrival_max_s <= self.arrival_min_s:
            raise ValueError("arrival_max_s must be greater than arrival_min_s")
        return self


class ControllerSpec(_Strict):
    formulation: Literal["convex", "nonconvex"] = "convex"
    delay_mode: Literal["compensate", "ignore", "equalize"] = "compensate"
    nodes: int = Field(401, ge=3, le=20001, description="convex: position nodes from origin to destination")
    mileposts: int = Field(201, ge=3, le=5001, description="nonconvex: re-plan positions (tau nodes)")
    w_rho: Positive = Field(1000.0, description="convex: weight on sum(rho), time (thesis w_rho)")
    w_e: NonNegative = Field(
        0.0, description="weight on energy (convex: the traction impulse of Eq. 5.2.1.1; nonconvex: J at the wheel)"
    )
    w_t: NonNegative = Field(1.0, description="nonconvex: weight on the arrival time (thesis w_t)")
    w_dctrl: NonNegative = Field(0.0, description="nonconvex: weight on sum |dF/dt| (thesis w_dctrl)")
    solve_budget_s: Positive = Field(2.0, description="nonconvex: wall-clock budget of one re-solve")
    energy_term: Literal["traction", "regenerative"] = "traction"
    regen_factor: float = Field(0.0, ge=0.0, lt=1.0, description="sigma: recovered share of braking")
    envelope_pieces: int = Field(3, ge=1, le=12, description="quadratics under a non-quadratic traction curve")
    solver_tol: float = Field(1e-8, gt=0, le=1e-3)
    braking_reserve: float = Field(
        0.0,
        ge=0.0,
        lt=0.5,
        description="share of the braking limit the plan keeps in hand for the re-plans (0: the hard limit only)",
    )
    braking_rate_reserve: float = Field(
        0.0,
        ge=0.0,
        lt=0.5,
        description="nonconvex: share of the braking rate limit the plan keeps in hand (0: the rate limit only)",
    )
    estimator: Literal["none", "kalman"] = Field(
        "none", description="none: plan from the raw measurement; kalman: from a Kalman filter's estimate"
    )
    estimate_mass: bool = Field(False, description="kalman: estimate the mass online and plan with it")
    estimator_position_var_m2: Positive = Field(0.1, description="kalman: the position sensor's variance")
    estimator_speed_var_m2ps2: Positive = Field(0.1, description="kalman: the speed sensor's variance")
    estimator_accel_var_m2ps4: Positive = Field(
        0.1**2 / 3.0, description="kalman: variance of the unmodelled acceleration (uniform +-0.1: 0.1^2/3)"
    )
    estimator_mass_drift: NonNegative = Field(
        1e-9, description="kalman: relative random-walk variance of the mass per period (the forgetting)"
    )
    planning_mass_sigmas: NonNegative = Field(
        0.0,
        le=10.0,
        description="estimate_mass: plan with the mass estimate plus this many of its standard deviations",
    )
    aim_short_m: NonNegative = Field(
        0.0,
        le=5.0,
        description="the plans end this far short of the stop; a train left short of the 0.3 m window (less two sd of"
        " its rest position) creeps on"
        " to it (an overshoot cannot be undone, a short stop can)",
    )
    arrival_allowance_s: NonNegative = Field(
        0.0,
        description="the plans arrive this long before schedule.arrival_max_s, keeping time in hand for a creep",
    )

    @model_validator(mode="after")
    def _check(self) -> ControllerSpec:
        if self.estimate_mass and self.estimator != "kalman":
            raise ValueError('estimate_mass needs estimator = "kalman"')
        if self.planning_mass_sigmas > 0 and not self.estimate_mass:
            raise ValueError("planning_mass_sigmas needs estimate_mass = true")
        if self.aim_short_m > 0 and self.delay_mode == "ignore":
            raise ValueError('aim_short_m needs a delay-aware controller (delay_mode "compensate" or "equalize")')
        if self.braking_rate_reserve > 0 and self.formulation != "nonconvex":
            raise ValueError("braking_rate_reserve is implemented in the nonconvex formulation only")
        return self


class SimulationSpec(_Strict):
    period_s: Positive = Field(0.07, description="T_S, the control period")
    substeps: int = Field(4, ge=1, le=1000, description="RK4 sub-steps per period")
    timeout_s: Positive | None = Field(None, description="default: arrival_max_s + 600 s")
    seed: int = Field(0, ge=0, description="seeds the sensor and process noise")
    mass_error: float = Field(0.0, gt=-0.9, lt=10.0, description="true mass = model mass * (1 + mass_error)")
    davis_error: float = Field(
        0.0, gt=-0.9, lt=10.0, description="true Davis A, B, C = the model's * (1 + davis_error)"
    )
    delay_error_s: float = Field(
        0.0, ge=-100.0, le=100.0, description="true delays = the model's + delay_error_s (both channels)"
    )
    sensor_position_var_m2: NonNegative = Field(0.0, description="Gaussian position sensor noise (thesis: 0.1)")
    sensor_speed_var_m2ps2: NonNegative = Field(0.0, description="Gaussian speed sensor noise (thesis: 0.1)")
    process_accel_bound_mps2: NonNegative = Field(
        0.0, description="uniform random acceleration in +-bound, per period (thesis: 0.1)"
    )


class ReferenceSpec(_Strict):
    """A published result this scenario reproduces (informational, never used by the run)."""

    source: str
    final_position_m: float | None = None
    trip_time_s: float | None = None
    energy_j: float | None = None


class ScenarioSpec(_Strict):
    name: str = Field(min_length=1)
    description: str = ""
    train: TrainSpec
    track: TrackSpec
    schedule: ScheduleSpec
    controller: ControllerSpec = ControllerSpec()
    simulation: SimulationSpec = SimulationSpec()
    reference: ReferenceSpec | None = None

    @model_validator(mode="after")
    def _check(self) -> ScenarioSpec:
        if self.schedule.destination_m > self.track.length_m:
            raise ValueError(
                f"schedule.destination_m = {self.schedule.destination_m} is beyond the track end "
                f"(track.length_m = {self.track.length_m})"
            )
        ctl, t, period = self.controller, self.train, self.simulation.period_s
        trip = self.schedule.destination_m - self.schedule.origin_m
        sch = self.schedule
        if ctl.arrival_allowance_s > 0 and sch.arrival_max_s - ctl.arrival_allowance_s <= sch.arrival_min_s:
            raise ValueError(
                f"controller.arrival_allowance_s = {ctl.arrival_allowance_s:g} s leaves no arrival window "
                f"(schedule: {sch.arrival_min_s:g} to {sch.arrival_max_s:g} s)"
            )
        if ctl.aim_short_m >= 0.5 * trip:
            raise ValueError(f"controller.aim_short_m = {ctl.aim_short_m:g} m is not short of a {trip:g} m trip")
        unequal = abs(t.traction_delay_s - t.braking_delay_s) > 1e-9
        if ctl.delay_mode == "compensate" and ctl.formulation == "convex" and unequal:
            raise ValueError(
                "train: the convex controller needs equal traction and braking delays "
                f'(got {t.traction_delay_s} s and {t.braking_delay_s} s); use delay_mode = "equalize" '
                'or formulation = "nonconvex"'
            )
        sim = self.simulation
        for name, d in (("traction_delay_s", t.traction_delay_s), ("braking_delay_s", t.braking_delay_s)):
            if d + sim.delay_error_s < 0:
                raise ValueError(
                    f"simulation.delay_error_s = {sim.delay_error_s:g} s makes the true train.{name} negative"
                )
        if ctl.delay_mode == "equalize" and ctl.formulation != "convex":
            raise ValueError('controller.delay_mode: "equalize" pads the shorter delay for the convex controller')
        if ctl.delay_mode in ("equalize", "compensate") and unequal:
            steps = abs(t.traction_delay_s - t.braking_delay_s) / period
            if abs(steps - round(steps)) > 1e-6:
                raise ValueError(
                    f"train: the delay difference {abs(t.traction_delay_s - t.braking_delay_s):g} s must be a whole "
                    f"number of control periods (simulation.period_s = {period:g} s)"
                )
        return self
