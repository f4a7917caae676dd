"""The scenario file schema (TOML), validated with pydantic.

Units are in the field names (``_m``, ``_s``, ``_mps``, ``_n``, ``_kg``, ``_w``,
``_permille``). Unknown keys, NaN and infinities are errors.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, ValidationInfo, model_validator

from railmpc.delays import DelaySplit
from railmpc.scenario.schema_route import ScheduleSpec, TimingPoint, TrackSpec
from railmpc.scenario.schema_train import NonNegative, Positive, Strict, TractionSpec, TrainSpec

__all__ = [
    "PERIOD_RANGE_S",
    "ControllerSpec",
    "GuardSpec",
    "ReferenceSpec",
    "ScenarioSpec",
    "ScheduleSpec",
    "SimulationSpec",
    "TimingPoint",
    "TrackSpec",
    "TractionSpec",
    "TrainSpec",
]


class ControllerSpec(Strict):
    formulation: Literal["convex", "nonconvex"] = "convex"
    delay_mode: Literal["compensate", "ignore", "equalize"] = "compensate"
    nodes: int = Field(401, ge=3, le=20001, description="convex: position nodes from origin to destination")
    mileposts: int = Field(201, ge=3, le=5001, description="nonconvex: re-plan positions (tau nodes)")
    max_milepost_spacing_m: Positive | None = Field(
        None,
        description="nonconvex: at most this far between mileposts (a long section gets more than `mileposts`)",
    )
    w_rho: Positive = Field(1000.0, description="convex: weight on sum(rho), time (thesis w_rho)")
    w_e: NonNegative = Field(
        0.0, description="weight on energy (convex: the traction impulse of Eq. 5.2.1.1; nonconvex: J at the wheel)"
    )
    w_t: NonNegative = Field(1.0, description="nonconvex: weight on the arrival time (thesis w_t)")
    w_dctrl: NonNegative = Field(0.0, description="nonconvex: weight on sum |dF/dt| (thesis w_dctrl)")
    solve_budget_s: Positive = Field(
        1.0,
        description="the re-solve's deadline [s]: the computing latency charged with simulation.compute_latency = "
        '"budget" or "measured" (unless compute_periods), and with "measured" its wall-clock limit',
    )
    solve_max_iterations: int = Field(
        500, ge=1, le=100_000, description="nonconvex: IPOPT's iteration limit, the budget that does not depend on load"
    )
    compute_periods: int | None = Field(
        None,
        ge=1,
        le=10_000,
        description="the computing latency in control periods: a re-plan started at t acts from t + this many periods "
        '(default: solve_budget_s rounded up to whole periods); with compute_latency "none" unused',
    )
    energy_term: Literal["traction", "regenerative"] = "traction"
    energy_at: Literal["wheel", "pantograph"] = Field(
        "wheel",
        description="nonconvex: w_e weighs the traction energy at the wheel, or at the pantograph (traction / "
        "eta_trk less eta_reg times the electric brake's work)",
    )
    regen_factor: float = Field(0.0, ge=0.0, lt=1.0, description="sigma: recovered share of braking")
    envelope_pieces: int = Field(3, ge=1, le=12, description="quadratics under a non-quadratic traction curve")
    node_power_limits: bool = Field(
        True,
        description="convex: keep a constant-power limit (traction, electric brake) at both nodes of every interval; "
        "false: at its mean speed only (thesis Eq. 5.2.1.17)",
    )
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


# the fields of SimulationSpec that draw from the seed's streams when positive: the noise,
# then the rest
NOISE_SOURCES = ("sensor_position_var_m2", "sensor_speed_var_m2ps2", "process_accel_bound_mps2")
RANDOM_SOURCES = (
    *NOISE_SOURCES,
    "mass_error_spread",
    "delay_error_spread",
    "solver_fault_rate",
    "measurement_loss_rate",
)


class SimulationSpec(Strict):
    period_s: float = Field(
        0.07, ge=PERIOD_RANGE_S[0], le=PERIOD_RANGE_S[1], description="T_S, the control period (1 ms to 1 s)"
    )
    substeps: int = Field(4, ge=1, le=1000, description="RK4 sub-steps per period")
    compute_latency: Literal["none", "budget", "measured"] = Field(
        "none",
        description="how the loop charges computing: none (a plan acts at once, the thesis's setting), budget (every "
        "re-plan acts after controller.compute_periods, deterministic), measured (the same latency, and a re-solve "
        "whose wall time passes it is abandoned: a deadline miss; the real-time mode)",
    )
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

    @property
    def noisy(self) -> bool:
        """Sensor or process noise: one seed is one draw."""
        return any(getattr(self, f) > 0 for f in NOISE_SOURCES)

    @property
    def random_sources(self) -> tuple[str, ...]:
        """The fields that make a run draw from its seed (``railmpc.streams``: the sensor
        noise, the process noise, the model errors' spread, the solver faults, the lost
        readings); with none, every seed runs the same trip."""
        return tuple(f for f in RANDOM_SOURCES if getattr(self, f) > 0)


class GuardSpec(Strict):
    """The overspeed guard (``railmpc.guard``): an ATP-like supervisor between controller and plant."""

    enabled: bool = Field(True, description="cut traction and brake before any speed limit can be exceeded")
    delay_margin: float = Field(
        0.0, ge=0.0, le=1.0, description="the true delays may be up to this share longer than the model's, every delay"
    )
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


class ReferenceSpec(Strict):
    """A published result this scenario reproduces (informational, never used by the run)."""

    source: str
    final_position_m: float | None = None
    trip_time_s: float | None = None
    energy_j: float | None = None


class ScenarioSpec(Strict):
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
        if closed_loop and ctl.delay_mode == "equalize" and delays.mode_dependent and not ctl.constant_delays:
            raise ValueError(
                "train.braking_delay_from_traction_s: equalising pads to one braking delay (got "
                f"{t.braking_delay_s} s, and {t.braking_delay_from_traction_s} s from traction); use "
                'delay_mode = "compensate" or controller.constant_delays = true'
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
            convex_apart = ctl.formulation == "convex" and ctl.delay_mode == "compensate" and not ctl.constant_delays
            if closed_loop and convex_apart and delays.mode_dependent and t.braking_delay_s < t.traction_delay_s:
                raise ValueError(
                    f"train.braking_delay_s = {t.braking_delay_s:g} s: with mode-dependent delays the convex "
                    f"controller needs it at least traction_delay_s = {t.traction_delay_s:g} s (one slow channel)"
                )
            if closed_loop and ctl.delay_mode == "compensate" and not delays.from_traction_whole:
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
