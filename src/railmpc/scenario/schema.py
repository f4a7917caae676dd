"""The scenario file schema (TOML), validated with pydantic.

Units are in the field names (``_m``, ``_s``, ``_mps``, ``_n``, ``_kg``, ``_w``,
``_permille``). Unknown keys, NaN and infinities are errors.
"""

from __future__ import annotations

import itertools
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, model_validator

from railmpc.delays import DelaySplit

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


class TunnelResistance(_Strict):
    cross_section_m2: Positive
    coefficient_n_per_mps2: NonNegative = Field(description="extra quadratic resistance in the tunnel [N s^2/m^2]")


class TrainSpec(_Strict):
    mass_kg: Positive
    rotating_mass_factor: float = Field(
        0.0, ge=0.0, le=1.0, description="inertia = mass_kg * (1 + factor) (TTOBench rho, as a fraction)"
    )
    davis_a_n: NonNegative = Field(description="constant resistance A [N]")
    davis_b_n_per_mps: NonNegative = Field(description="linear resistance B [N s/m]")
    davis_c_n_per_mps2: NonNegative = Field(description="quadratic resistance C [N s^2/m^2]")
    traction: TractionSpec
    max_braking_force_n: Positive | None = Field(
        None, description="the service braking limit [N]; default: regen_max_force_n + pneumatic_max_force_n"
    )
    regen_max_force_n: Positive | None = Field(None, description="the electric (regenerative) brake's force limit")
    regen_power_w: Positive | None = Field(None, description="the electric brake's power limit")
    pneumatic_max_force_n: NonNegative = Field(0.0, description="the pneumatic brake, blended on the electric one")
    max_acceleration_mps2: Positive | None = Field(None, description="comfort: traction <= inertial mass * this")
    max_deceleration_mps2: Positive | None = Field(None, description="comfort: braking <= inertial mass * this")
    max_speed_mps: Positive | None = Field(None, description="the train's own speed limit")
    traction_efficiency: float = Field(1.0, gt=0.0, le=1.0, description="wheel over pantograph, motoring")
    regen_efficiency: float = Field(1.0, ge=0.0, le=1.0, description="pantograph over wheel, regenerating")
    length_m: NonNegative = Field(0.0, description="a speed limit holds until the tail has left it")
    tunnel_resistance: list[TunnelResistance] = Field(default_factory=list)
    traction_rate_limit_n_per_s: Positive | None = None
    braking_rate_limit_n_per_s: Positive | None = None
    traction_delay_s: NonNegative = 0.0
    braking_delay_s: NonNegative = 0.0
    braking_delay_from_traction_s: NonNegative | None = Field(
        None,
        description="mode-dependent delays: the braking delay when braking follows traction (cut-off plus "
        "build-up; metro interfaces: <= 3.5 s in total); braking_delay_s is then the delay from coasting",
    )

    @model_validator(mode="after")
    def _check(self) -> TrainSpec:
        long = self.braking_delay_from_traction_s
        if long is not None and long < self.braking_delay_s:
            raise ValueError(
                f"braking_delay_from_traction_s = {long:g} s is shorter than braking_delay_s = "
                f"{self.braking_delay_s:g} s (braking from traction cannot be quicker than from coasting)"
            )
        if self.max_braking_force_n is None and self.regen_max_force_n is None:
            raise ValueError("give max_braking_force_n or regen_max_force_n (the train needs a brake)")
        if self.regen_power_w is not None and self.regen_max_force_n is None:
            raise ValueError("regen_power_w needs regen_max_force_n")
        return self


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


class CurvatureSection(_Strict):
    """A curve from ``start_m``: radius (signed: + right, - left; None = straight) at its start
    and end; a change of radius within a section is a clothoid (curvature linear in s)."""

    start_m: NonNegative
    radius_start_m: float | None = None
    radius_end_m: float | None = None

    @model_validator(mode="after")
    def _check(self) -> CurvatureSection:
        for name in ("radius_start_m", "radius_end_m"):
            r = getattr(self, name)
            if r is not None and abs(r) < 50.0:
                raise ValueError(f"{name} = {r:g} m: a radius below 50 m is not a railway curve")
        return self


class TunnelSection(_Strict):
    start_m: NonNegative
    length_m: NonNegative
    cross_section_m2: Positive


class TrackSpec(_Strict):
    length_m: Positive
    gradients: list[GradientSection] = Field(
        default_factory=lambda: [GradientSection(start_m=0.0, gradient_permille=0.0)]
    )
    speed_limits: list[SpeedLimitSection] = Field(min_length=1)
    curvatures: list[CurvatureSection] = Field(default_factory=list)
    tunnels: list[TunnelSection] = Field(default_factory=list)
    stops_m: list[NonNegative] = Field(default_factory=list, description="station positions (TTOBench stops)")

    @model_validator(mode="after")
    def _check(self) -> TrackSpec:
        _check_sections("gradients", [g.start_m for g in self.gradients], self.length_m)
        _check_sections("speed_limits", [s.start_m for s in self.speed_limits], self.length_m)
        if self.curvatures:
            _check_sections("curvatures", [c.start_m for c in self.curvatures], self.length_m)
        for i, (a, b) in enumerate(itertools.pairwise(self.stops_m), start=1):
            if b <= a:
                raise ValueError(f"stops_m[{i}] = {b} must be greater than the previous {a}")
        if self.stops_m and self.stops_m[-1] > self.length_m:
            raise ValueError(f"stops_m[{len(self.stops_m) - 1}] = {self.stops_m[-1]} is beyond length_m")
        for i, tu in enumerate(self.tunnels):
            if tu.start_m + tu.length_m > self.length_m:
                raise ValueError(f"tunnels[{i}] ends at {tu.start_m + tu.length_m:g} m, beyond length_m")
        return self


class TimingPoint(_Strict):
    """A TTOBench timing point: a time window and a speed window at a position (None: not
    set). Both speed bounds 0: a stopping point (a station's arrival or departure)."""

    position_m: NonNegative
    earliest_s: NonNegative | None = None
    latest_s: NonNegative | None = None
    min_speed_mps: NonNegative | None = None
    max_speed_mps: NonNegative | None = None

    @property
    def is_stop(self) -> bool:
        return self.min_speed_mps == 0.0 and self.max_speed_mps == 0.0

    @model_validator(mode="after")
    def _check(self) -> TimingPoint:
        if self.earliest_s is not None and self.latest_s is not None and self.latest_s < self.earliest_s:
            raise ValueError(f"latest_s = {self.latest_s:g} is before earliest_s = {self.earliest_s:g}")
        lo, hi = self.min_speed_mps, self.max_speed_mps
        if lo is not None and hi is not None and hi < lo:
            raise ValueError(f"max_speed_mps = {hi:g} is below min_speed_mps = {lo:g}")
        return self


class ScheduleSpec(_Strict):
    """One trip (origin, destination, arrival window) or a journey: TTOBench timing points,
    run section after section. With timing points the four trip fields are the whole
    journey's (filled in from the points)."""

    origin_m: NonNegative = 0.0
    destination_m: Positive
    arrival_min_s: NonNegative = 0.0
    arrival_max_s: Positive
    timing_points: list[TimingPoint] = Field(default_factory=list)

    @model_validator(mode="before")
    @classmethod
    def _from_points(cls, data: Any) -> Any:
        if not isinstance(data, dict) or not data.get("timing_points"):
            return data
        points = data["timing_points"]
        if not isinstance(points, list) or len(points) < 2 or not all(isinstance(p, dict) for p in points):
            return data  # the field validation reports it
        first, last = points[0], points[-1]
        derived = {
            "origin_m": first.get("position_m", 0.0),
            "destination_m": last.get("position_m"),
            "arrival_min_s": last.get("earliest_s") or 0.0,
            "arrival_max_s": last.get("latest_s") if last.get("latest_s") is not None else 1e6,
        }
        for key, value in derived.items():  # (a written-out journey repeats them)
            given = data.get(key)
            if given is not None and value is not None and given != value:
                raise ValueError(f"{key} = {given} disagrees with the timing points ({value}); give one or the other")
        return {**data, **derived}

    @model_validator(mode="after")
    def _check(self) -> ScheduleSpec:
        if self.destination_m <= self.origin_m:
            raise ValueError("destination_m must be beyond origin_m")
        if self.arrival_max_s <= self.arrival_min_s:
            raise ValueError("arrival_max_s must be greater than arrival_min_s")
        if self.timing_points:
            _check_journey(self.timing_points)
        return self

    @property
    def is_journey(self) -> bool:
        return len(self.sections()) > 1 or any(not p.is_stop for p in self.timing_points)

    def sections(self) -> list[tuple[TimingPoint, TimingPoint, list[TimingPoint]]]:
        """(departure, arrival, passing points between) of each section of a journey."""
        pts = self.timing_points
        out: list[tuple[TimingPoint, TimingPoint, list[TimingPoint]]] = []
        dep, passing = pts[0] if pts else None, []
        for p in pts[1:]:
            if not p.is_stop:
                passing.append(p)
            elif dep is None:
                dep = p
            else:
                assert dep is not None
                if p.position_m > dep.position_m:
                    out.append((dep, p, passing))
                    dep, passing = None, []
                else:
                    dep = p
        return out


def _check_journey(points: list[TimingPoint]) -> None:
    """TTOBench's timing-point rules (journeys/README.md)."""
    if len(points) < 2:
        raise ValueError("timing_points: a journey needs at least two timing points")
    for name, p in (("first", points[0]), ("last", points[-1])):
        if not p.is_stop:
            raise ValueError(f"timing_points: the {name} point must be a stopping point (both speed bounds 0)")
    for i, (a, b) in enumerate(itertools.pairwise(points), start=1):
        if b.position_m < a.position_m:
            raise ValueError(
                f"timing_points[{i}].position_m = {b.position_m:g} is before the previous {a.position_m:g}"
            )
        if b.position_m == a.position_m and not (a.is_stop and b.is_stop):
            raise ValueError(
                f"timing_points[{i}]: two points at {b.position_m:g} m must both be stopping points "
                "(a station's arrival and departure)"
            )
        if i >= 2 and b.position_m == a.position_m == points[i - 2].position_m:
            raise ValueError(f"timing_points[{i}]: three points at {b.position_m:g} m")
        ta = a.earliest_s if a.earliest_s is not None else a.latest_s
        tb = b.latest_s if b.latest_s is not None else b.earliest_s
        if ta is not None and tb is not None and tb < ta:
            raise ValueError(f"timing_points[{i}]: its window ends at {tb:g} s, before the previous point's {ta:g} s")
    for i, p in enumerate(points[1:-1], start=1):
        prev, nxt = points[i - 1], points[i + 1]
        if p.is_stop and prev.position_m != p.position_m and nxt.position_m != p.position_m:
            raise ValueError(
                f"timing_points[{i}]: a station at {p.position_m:g} m needs an arrival and a departure point"
            )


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
    energy_at: Literal["wheel", "pantograph"] = Field(
        "wheel",
        description="nonconvex: w_e weighs the traction energy at the wheel, or at the pantograph (traction / "
        "eta_trk less eta_reg times the electric brake's work)",
    )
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
    speed_margin_mps: float = Field(0.0, ge=0.0, le=5.0, description="the plans keep this far below every speed limit")
    constant_delays: bool = Field(
        False,
        description="with mode-dependent delays: assume train.braking_delay_s in every mode (the baseline that "
        "does not know the modes)",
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


# a journey's stop must be within this of one of the track's stations [m]
STATION_TOLERANCE_M = 1.0

# the control periods a train controller plausibly runs at [s]: faster ones only cost time
# (1e-6 s would take hours), slower ones leave a trip a handful of decisions
PERIOD_RANGE_S = (1e-3, 1.0)


class SimulationSpec(_Strict):
    period_s: float = Field(
        0.07, ge=PERIOD_RANGE_S[0], le=PERIOD_RANGE_S[1], description="T_S, the control period (1 ms to 1 s)"
    )
    substeps: int = Field(4, ge=1, le=1000, description="RK4 sub-steps per period")
    timeout_s: Positive | None = Field(None, description="default: arrival_max_s + 600 s")
    seed: int = Field(0, ge=0, description="seeds the sensor and process noise")
    section: int | None = Field(
        None,
        ge=0,
        description="the journey section this trip is: its noise, faults and lost readings come from streams of "
        "their own (railmpc.streams); set by the journey",
    )
    mass_error: float = Field(0.0, gt=-0.9, lt=10.0, description="true mass = model mass * (1 + mass_error)")
    davis_error: float = Field(
        0.0, gt=-0.9, lt=10.0, description="true Davis A, B, C = the model's * (1 + davis_error)"
    )
    delay_error_s: float = Field(
        0.0, ge=-100.0, le=100.0, description="true delays = the model's + delay_error_s (both channels)"
    )
    sensor_position_var_m2: float = Field(
        0.0, ge=0.0, le=1e4, description="Gaussian position sensor noise (thesis: 0.1; at most a 100 m deviation)"
    )
    sensor_speed_var_m2ps2: float = Field(
        0.0, ge=0.0, le=100.0, description="Gaussian speed sensor noise (thesis: 0.1; at most a 10 m/s deviation)"
    )
    process_accel_bound_mps2: float = Field(
        0.0,
        ge=0.0,
        le=10.0,
        description="uniform random acceleration in +-bound, per period (thesis: 0.1; at most 1 g)",
    )
    mass_error_spread: float = Field(
        0.0, ge=0.0, lt=0.9, description="per seed, the mass error is drawn uniformly in mass_error +- this"
    )
    delay_error_spread: float = Field(
        0.0, ge=0.0, lt=1.0, description="per seed and channel, true delay = the model's * (1 + u), u in +- this"
    )
    solver_fault_rate: float = Field(
        0.0, ge=0.0, lt=1.0, description="share of re-solves made to fail or time out (fault injection)"
    )
    solver_fault_kind: Literal["fail", "timeout", "mixed"] = Field(
        "mixed", description="an injected fault: the solver fails, runs out of its budget, or either"
    )
    measurement_loss_rate: float = Field(
        0.0, ge=0.0, lt=1.0, description="share of readings lost (the controller sees NaN)"
    )


class GuardSpec(_Strict):
    """The overspeed guard (``railmpc.guard``): an ATP-like supervisor between controller and plant."""

    enabled: bool = Field(True, description="cut traction and brake before any speed limit can be exceeded")
    delay_margin: float = Field(0.0, ge=0.0, le=1.0, description="it assumes delays this share longer than the model's")
    mass_margin: float = Field(0.0, ge=0.0, le=0.5, description="it counts on the braking of a train this much heavier")
    accel_bound_mps2: NonNegative = Field(
        0.0,
        description="a sustained unmodelled push it allows for [m/s^2] (the process noise is zero-mean and averages "
        "out: taken as a sustained push, its bound made the guard brake before every restriction)",
    )
    sigmas: NonNegative = Field(2.0, description="standard deviations of its speed estimate added to it")
    tolerance_mps: float = Field(
        0.05,
        ge=0.0,
        le=2.0,
        description="it keeps the speed this far under every limit (its estimate's and model's error)",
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
    guard: GuardSpec = GuardSpec()
    reference: ReferenceSpec | None = None

    @model_validator(mode="after")
    def _check(self, info: ValidationInfo) -> ScenarioSpec:
        closed_loop = not isinstance(info.context, dict) or info.context.get("closed_loop", True)
        if self.schedule.destination_m > self.track.length_m:
            raise ValueError(
                f"schedule.destination_m = {self.schedule.destination_m} is beyond the track end "
                f"(track.length_m = {self.track.length_m})"
            )
        stations = self.track.stops_m
        if stations:
            for i, p in enumerate(self.schedule.timing_points):
                nearest = min(stations, key=lambda x: abs(x - p.position_m))
                if p.is_stop and abs(nearest - p.position_m) > STATION_TOLERANCE_M:
                    raise ValueError(
                        f"schedule.timing_points[{i}].position_m = {p.position_m:g} m is a stop but no station of "
                        f"the track (track.stops_m; the nearest is at {nearest:g} m)"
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
        delays = DelaySplit(t.traction_delay_s, t.braking_delay_s, period, t.braking_delay_from_traction_s)
        unequal = not delays.equal
        if closed_loop and ctl.delay_mode == "compensate" and ctl.formulation == "convex" and unequal:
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
        if ctl.formulation == "convex" and ctl.w_e == 0.0 and sch.arrival_min_s > 0.0 and not sch.timing_points:
            raise ValueError(
                f"schedule.arrival_min_s = {sch.arrival_min_s:g} s: the convex controller at minimum time cannot "
                "hold back to an earliest arrival (its relaxation rho v >= 1 loosens and the train overshot a "
                'Beijing stop by 4-6 m); set controller.w_e > 0 or formulation = "nonconvex"'
            )
        if abs(sim.mass_error) + sim.mass_error_spread >= 0.9:
            raise ValueError(
                f"simulation.mass_error_spread = {sim.mass_error_spread:g} with mass_error = {sim.mass_error:g} "
                "can make the true mass vanish (|mass_error| + spread must be below 0.9)"
            )
        long = t.braking_delay_from_traction_s
        if long is not None:
            if closed_loop and ctl.formulation != "nonconvex":
                raise ValueError(
                    'train.braking_delay_from_traction_s: mode-dependent delays need formulation = "nonconvex" '
                    "(Algorithm 2 chooses the time region of the mode it is in)"
                )
            if closed_loop and not delays.from_traction_whole:
                raise ValueError(
                    f"train.braking_delay_from_traction_s = {long:g} s must exceed traction_delay_s by a whole "
                    f"number of control periods (simulation.period_s = {period:g} s)"
                )
            if long + sim.delay_error_s < 0:
                raise ValueError(f"simulation.delay_error_s = {sim.delay_error_s:g} s makes the true delays negative")
        if ctl.delay_mode == "equalize" and ctl.formulation != "convex":
            raise ValueError('controller.delay_mode: "equalize" pads the shorter delay for the convex controller')
        if closed_loop and ctl.delay_mode in ("equalize", "compensate") and unequal:
            if not delays.difference_whole:
                raise ValueError(
                    f"train: the delay difference {abs(t.traction_delay_s - t.braking_delay_s):g} s must be a whole "
                    f"number of control periods (simulation.period_s = {period:g} s)"
                )
        return self
