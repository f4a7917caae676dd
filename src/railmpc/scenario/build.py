"""From a validated scenario to trains, track, plant, formulation and controller (SI)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from railmpc.controllers.algorithm1 import Algorithm1Controller, DelayMode
from railmpc.controllers.algorithm2 import Algorithm2Controller
from railmpc.controllers.equalize import EqualizingController
from railmpc.estimation import KalmanEstimator, KalmanSettings
from railmpc.formulations.convex import ConvexFormulation, ConvexSettings, EnergyTerm
from railmpc.formulations.envelope_fit import EnvelopeFit, fit_envelope
from railmpc.formulations.nonconvex import NonconvexFormulation, NonconvexSettings
from railmpc.plant import Disturbance, Plant
from railmpc.predictor import Predictor
from railmpc.scenario.schema import ScenarioSpec, TractionSpec, TrainSpec
from railmpc.track import PiecewiseConstant, Track
from railmpc.train import EnvelopeKind, TractionEnvelope, Train


def traction_envelope(spec: TractionSpec) -> TractionEnvelope:
    kind = EnvelopeKind(spec.kind)
    if spec.kind == "table":
        return TractionEnvelope(
            kind, max(spec.forces_n), speeds_mps=tuple(spec.speeds_mps), forces_n=tuple(spec.forces_n)
        )
    if spec.kind == "quadratic":
        return TractionEnvelope(kind, spec.max_force_n, coefficients=spec.coefficients)
    if spec.kind == "field_weakening":
        return TractionEnvelope(
            kind, spec.max_force_n, power_w=spec.power_w, field_weakening_speed_mps=spec.field_weakening_speed_mps
        )
    if spec.kind == "constant_power":
        return TractionEnvelope(kind, spec.max_force_n, power_w=spec.power_w)
    return TractionEnvelope(kind, spec.max_force_n)


def make_train(spec: TrainSpec) -> Train:
    return Train(
        mass_kg=spec.mass_kg,
        davis_a_n=spec.davis_a_n,
        davis_b_n_per_mps=spec.davis_b_n_per_mps,
        davis_c_n_per_mps2=spec.davis_c_n_per_mps2,
        traction=traction_envelope(spec.traction),
        max_braking_force_n=spec.max_braking_force_n,
        traction_rate_limit_n_per_s=spec.traction_rate_limit_n_per_s,
        braking_rate_limit_n_per_s=spec.braking_rate_limit_n_per_s,
        traction_delay_s=spec.traction_delay_s,
        braking_delay_s=spec.braking_delay_s,
    )


def make_track(spec: ScenarioSpec) -> Track:
    t = spec.track
    return Track(
        length_m=t.length_m,
        gradient=PiecewiseConstant(
            tuple(g.start_m for g in t.gradients),
            tuple(float(np.sin(np.arctan(g.gradient_permille / 1000.0))) for g in t.gradients),
        ),
        speed_limit=PiecewiseConstant(
            tuple(s.start_m for s in t.speed_limits), tuple(s.limit_mps for s in t.speed_limits)
        ),
    )


@dataclass
class Built:
    """Everything one closed-loop run needs, freshly built (runs never share state)."""

    spec: ScenarioSpec
    model: Train  # the controller's model
    true_train: Train  # the plant's train
    track: Track
    nodes_m: np.ndarray  # convex nodes or nonconvex mileposts
    envelope: EnvelopeFit | None
    plant: Plant
    controller: Algorithm1Controller | Algorithm2Controller | EqualizingController
    timeout_s: float


def build(spec: ScenarioSpec) -> Built:
    """Build plant and controller for ``spec``."""
    model = make_train(spec.train)
    sim = spec.simulation
    true_train = model.perturbed(1.0 + sim.mass_error, 1.0 + sim.davis_error, sim.delay_error_s)
    track = make_track(spec)
    sch, ctl, sim = spec.schedule, spec.controller, spec.simulation
    mode = DelayMode(ctl.delay_mode)
    noise = Disturbance(sim.sensor_position_var_m2, sim.sensor_speed_var_m2ps2, sim.process_accel_bound_mps2, sim.seed)
    plant = Plant(true_train, track, sim.period_s, sim.substeps, start_m=sch.origin_m, disturbance=noise)
    timeout = sim.timeout_s if sim.timeout_s is not None else sch.arrival_max_s + 600.0
    if ctl.formulation == "nonconvex":
        return _build_nonconvex(spec, model, true_train, track, plant, timeout)
    d_long = max(model.traction_delay_s, model.braking_delay_s)
    pad = round(abs(model.traction_delay_s - model.braking_delay_s) / sim.period_s)
    ctl_model = model
    if mode is DelayMode.EQUALIZE:  # the controller sees both channels after the longer delay
        ctl_model = replace(model, traction_delay_s=d_long, braking_delay_s=d_long)
    nodes = np.linspace(sch.origin_m, sch.destination_m - ctl.aim_short_m, ctl.nodes)
    v_top = min(track.max_limit_mps, 1.25 * model.balancing_speed(v_cap=max(track.max_limit_mps, 1.0)) + 1.0)
    envelope = fit_envelope(model.traction, v_top, ctl.envelope_pieces)
    settings = ConvexSettings(
        w_rho=ctl.w_rho,
        w_e=ctl.w_e,
        energy_term=EnergyTerm(ctl.energy_term),
        regen_factor=ctl.regen_factor,
        arrival_min_s=sch.arrival_min_s,
        arrival_max_s=sch.arrival_max_s - ctl.arrival_allowance_s,
        tol=ctl.solver_tol,
        rate_limit_n_per_s=model.command_rate_limit_n_per_s,
        braking_reserve=ctl.braking_reserve,
    )
    formulation = ConvexFormulation(ctl_model, track, nodes, envelope, settings)
    predictor = Predictor(ctl_model, track, sim.period_s, sim.substeps)
    inner = Algorithm1Controller(
        formulation,
        predictor,
        delay_s=ctl_model.traction_delay_s,
        nodes_m=nodes,
        period_s=sim.period_s,
        mode=DelayMode.IGNORE if mode is DelayMode.IGNORE else DelayMode.COMPENSATE,
        hold_brake_n=model.max_braking_force_n,
        rate_limit_n_per_s=model.command_rate_limit_n_per_s,
        estimator=make_estimator(spec, ctl_model, track),
        stop_m=sch.destination_m,
    )
    controller: Algorithm1Controller | EqualizingController = inner
    if mode is DelayMode.EQUALIZE and pad > 0:
        shorter = "traction" if model.traction_delay_s < model.braking_delay_s else "braking"
        controller = EqualizingController(inner, pad, shorter)
    return Built(spec, model, true_train, track, nodes, envelope, plant, controller, timeout)


def _build_nonconvex(
    spec: ScenarioSpec, model: Train, true_train: Train, track: Track, plant: Plant, timeout: float
) -> Built:
    sch, ctl, sim = spec.schedule, spec.controller, spec.simulation
    mode = DelayMode(ctl.delay_mode)
    blind = mode is DelayMode.IGNORE
    diff = model.braking_delay_s - model.traction_delay_s
    n_cc = 0 if blind else round(abs(diff) / sim.period_s)
    settings = NonconvexSettings(
        w_t=ctl.w_t,
        w_e=ctl.w_e,
        w_dctrl=ctl.w_dctrl,
        arrival_min_s=sch.arrival_min_s,
        arrival_max_s=sch.arrival_max_s - ctl.arrival_allowance_s,
        budget_s=ctl.solve_budget_s,
        braking_reserve=ctl.braking_reserve,
        braking_rate_reserve=ctl.braking_rate_reserve,
    )
    aim = sch.destination_m - ctl.aim_short_m
    formulation = NonconvexFormulation(
        model, track, aim, sim.period_s, n_cc, "traction" if diff >= 0 else "braking", settings
    )
    mileposts = np.linspace(sch.origin_m, aim, ctl.mileposts)
    controller = Algorithm2Controller(
        formulation,
        Predictor(model, track, sim.period_s, sim.substeps),
        model.traction_delay_s,
        model.braking_delay_s,
        mileposts,
        sim.period_s,
        mode,
        model.max_braking_force_n,
        estimator=make_estimator(spec, model, track),
        stop_m=sch.destination_m,
    )
    return Built(spec, model, true_train, track, mileposts, None, plant, controller, timeout)


def make_estimator(spec: ScenarioSpec, model: Train, track: Track) -> KalmanEstimator | None:
    """The Kalman filter ``spec.controller`` asks for (None: plan from the raw measurement)."""
    ctl, sim = spec.controller, spec.simulation
    if ctl.estimator == "none":
        return None
    settings = KalmanSettings(
        position_var_m2=ctl.estimator_position_var_m2,
        speed_var_m2ps2=ctl.estimator_speed_var_m2ps2,
        accel_var_m2ps4=ctl.estimator_accel_var_m2ps4,
        estimate_mass=ctl.estimate_mass,
        mass_drift=ctl.estimator_mass_drift,
        planning_sigmas=ctl.planning_mass_sigmas,
    )
    return KalmanEstimator(model, track, sim.period_s, sim.substeps, settings, spec.schedule.origin_m)
