"""From a validated scenario to trains, track, plant, formulation and controller (SI)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from railmpc.controllers.algorithm1 import algorithm1
from railmpc.controllers.algorithm2 import algorithm2
from railmpc.controllers.empc import EmpcController
from railmpc.controllers.fallback import FaultInjector, SafeStop
from railmpc.controllers.filters.padding import Padding
from railmpc.controllers.filters.safe_stop import SafeStopFilter
from railmpc.controllers.latency import ComputeLatency
from railmpc.delays import ChannelName, DelayMode, DelaySplit
from railmpc.estimation import KalmanEstimator, KalmanSettings
from railmpc.formulations.base import PassingPoint
from railmpc.formulations.convex import ConvexFormulation, ConvexSettings, EnergyTerm
from railmpc.formulations.convex.template import grid_through
from railmpc.formulations.convex.window import CommittedWindow
from railmpc.formulations.envelope_fit import EnvelopeFit, fit_envelope
from railmpc.formulations.nonconvex import ByBrakingMode, EnergyAt, NonconvexFormulation, NonconvexSettings
from railmpc.guard import GuardSettings, OverspeedGuard, plan_margin_mps
from railmpc.plant import Disturbance, Plant
from railmpc.predictor import Predictor
from railmpc.scenario.schema import ScenarioSpec, TractionSpec, TrainSpec
from railmpc.streams import Stream, rng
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
    """The train of ``spec`` in SI. Its comfort limits bound the train's acceleration
    (``comfort_limits = "total"``: resistance and grade included, TTOBench's meaning), or
    are folded into the force caps (``"force"``: traction at most ``inertial mass *
    max_acceleration``, braking at most ``inertial mass * max_deceleration``, the
    acceleration the force alone would give)."""
    m_eff = spec.mass_kg * (1.0 + spec.rotating_mass_factor)
    traction = traction_envelope(spec.traction)
    by_force = spec.comfort_limits == "force"
    if by_force and spec.max_acceleration_mps2 is not None:
        traction = replace(traction, max_force_n=min(traction.max_force_n, m_eff * spec.max_acceleration_mps2))
    caps = [c for c in (spec.max_braking_force_n,) if c is not None]
    if spec.regen_max_force_n is not None:
        caps.append(spec.regen_max_force_n + spec.pneumatic_max_force_n)
    if by_force and spec.max_deceleration_mps2 is not None:
        caps.append(m_eff * spec.max_deceleration_mps2)
    return Train(
        mass_kg=spec.mass_kg,
        davis_a_n=spec.davis_a_n,
        davis_b_n_per_mps=spec.davis_b_n_per_mps,
        davis_c_n_per_mps2=spec.davis_c_n_per_mps2,
        traction=traction,
        max_braking_force_n=min(caps),
        traction_rate_limit_n_per_s=spec.traction_rate_limit_n_per_s,
        braking_rate_limit_n_per_s=spec.braking_rate_limit_n_per_s,
        traction_delay_s=spec.traction_delay_s,
        braking_delay_s=spec.braking_delay_s,
        braking_delay_from_traction_s=spec.braking_delay_from_traction_s,
        rotating_mass_factor=spec.rotating_mass_factor,
        regen_max_force_n=spec.regen_max_force_n,
        regen_power_w=spec.regen_power_w,
        pneumatic_max_force_n=spec.pneumatic_max_force_n,
        traction_efficiency=spec.traction_efficiency,
        regen_efficiency=spec.regen_efficiency,
        length_m=spec.length_m,
        auxiliary_power_w=spec.auxiliary_power_w,
        max_acceleration_mps2=None if by_force else spec.max_acceleration_mps2,
        max_deceleration_mps2=None if by_force else spec.max_deceleration_mps2,
    )


def curve_resistance_permille(radius_m: float) -> float:
    """Curve resistance [N/kN of weight, i.e. an equivalent gradient in permille] by Roeckl's
    formula for standard gauge: 650 / (R - 55) for R >= 300 m, 500 / (R - 30) below."""
    r = abs(radius_m)
    return 650.0 / (r - 55.0) if r >= 300.0 else 500.0 / (r - 30.0)


def _curve_profile(spec: ScenarioSpec) -> tuple[list[float], list[float]]:
    """Curve resistance as a step function (starts [m], equivalent gradient [permille]); a
    clothoid's curvature, linear in s, is averaged over ten equal steps."""
    t = spec.track
    starts: list[float] = []
    values: list[float] = []
    ends = [c.start_m for c in t.curvatures[1:]] + [t.length_m]
    for c, end in zip(t.curvatures, ends, strict=True):
        k0 = 0.0 if c.radius_start_m is None else 1.0 / abs(c.radius_start_m)
        k1 = 0.0 if c.radius_end_m is None else 1.0 / abs(c.radius_end_m)
        n = 1 if k0 == k1 else 10
        for i in range(n):
            k = k0 + (k1 - k0) * (i + 0.5) / n
            starts.append(c.start_m + (end - c.start_m) * i / n)
            values.append(0.0 if k == 0.0 else curve_resistance_permille(1.0 / k))
    return starts, values


def _merge_steps(a: PiecewiseConstant, starts: list[float], values: list[float]) -> PiecewiseConstant:
    """The step function ``a + (starts, values)`` (both start at 0)."""
    cuts = sorted(set(a.starts_m) | set(starts))
    extra = PiecewiseConstant(tuple(starts), tuple(values))
    sums = a.at(np.array(cuts)) + extra.at(np.array(cuts))
    return PiecewiseConstant(tuple(cuts), tuple(float(x) for x in sums))


def effective_limits(limit: PiecewiseConstant, length_m: float, max_speed_mps: float | None) -> PiecewiseConstant:
    """The limit at the head of a train ``length_m`` long: a raise takes effect only once the
    tail has left the lower limit (each raise moves ``length_m`` on; a restriction shorter
    than the train merges into the next), capped at the train's own ``max_speed_mps``."""
    starts, vals = list(limit.starts_m), list(limit.values)
    if length_m > 0:
        cuts = sorted({s for s in starts} | {s + length_m for s in starts[1:]})
        # the head at x sees the lowest limit on [x - length, x]
        lows = [float(limit.minimum(np.array([max(x - length_m, 0.0)]), np.array([x]))[0]) for x in cuts]
        starts, vals = [], []
        for x, v in zip(cuts, lows, strict=True):
            if not vals or v != vals[-1]:
                starts.append(x)
                vals.append(v)
    if max_speed_mps is not None:
        vals = [min(v, max_speed_mps) for v in vals]
    keep = [0] + [i for i in range(1, len(vals)) if vals[i] != vals[i - 1]]
    return PiecewiseConstant(tuple(starts[i] for i in keep), tuple(vals[i] for i in keep))


def make_track(spec: ScenarioSpec) -> Track:
    """The track as the train's head sees it: gradients with the curve resistance added
    (an equivalent gradient), speed limits held for the train's length and capped at its
    maximum speed."""
    t = spec.track
    gradient = PiecewiseConstant(
        tuple(g.start_m for g in t.gradients),
        tuple(float(np.sin(np.arctan(g.gradient_permille / 1000.0))) for g in t.gradients),
    )
    if t.curvatures:
        starts, permille = _curve_profile(spec)
        gradient = _merge_steps(gradient, starts, [w / 1000.0 for w in permille])
    limits = PiecewiseConstant(tuple(s.start_m for s in t.speed_limits), tuple(s.limit_mps for s in t.speed_limits))
    limits = effective_limits(limits, spec.train.length_m, spec.train.max_speed_mps)
    return Track(length_m=t.length_m, gradient=gradient, speed_limit=limits)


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
    controller: EmpcController
    timeout_s: float
    guard: OverspeedGuard | None = None


def true_train_of(spec: ScenarioSpec, model: Train) -> Train:
    """The plant's train: the model with ``simulation``'s errors, the spread ones drawn from
    their own stream of the seed (uniform: the mass error in ``mass_error +- spread``, each
    delay times ``1 + u`` with u in ``+- delay_error_spread``)."""
    sim = spec.simulation
    mass_error = sim.mass_error
    true_train = model.perturbed(1.0, 1.0 + sim.davis_error, sim.delay_error_s)
    if sim.mass_error_spread > 0 or sim.delay_error_spread > 0:
        u_mass, u_trk, u_brk = rng(sim.seed, Stream.MODEL_ERROR).uniform(-1.0, 1.0, 3)
        mass_error += sim.mass_error_spread * u_mass
        true_train = true_train.with_delay_factors(
            1.0 + sim.delay_error_spread * u_trk, 1.0 + sim.delay_error_spread * u_brk
        )
    return true_train.perturbed(1.0 + mass_error)


def delays_known(spec: ScenarioSpec, model: Train) -> Train:
    """The model with the delays the controller knows: one braking delay when it assumes
    constant delays (``controller.constant_delays``) or ignores them."""
    ctl = spec.controller
    if ctl.constant_delays or DelayMode(ctl.delay_mode) is DelayMode.IGNORE:
        return replace(model, braking_delay_from_traction_s=None)
    return model


def build(spec: ScenarioSpec) -> Built:
    """Build plant and controller for ``spec``."""
    model = make_train(spec.train)
    true_train = true_train_of(spec, model)
    track = make_track(spec)
    sch, ctl, sim = spec.schedule, spec.controller, spec.simulation
    mode = DelayMode(ctl.delay_mode)
    noise = Disturbance(
        sim.sensor_position_var_m2,
        sim.sensor_speed_var_m2ps2,
        sim.process_accel_bound_mps2,
        sim.seed,
        sim.measurement_loss_rate,
        sim.section,
    )
    plant = Plant(true_train, track, sim.period_s, sim.substeps, start_m=sch.origin_m, disturbance=noise)
    timeout = sim.timeout_s if sim.timeout_s is not None else sch.arrival_max_s + 600.0
    if ctl.formulation == "nonconvex":
        built = _build_nonconvex(spec, model, true_train, track, plant, timeout)
        built.guard = make_guard(spec, model, track)
        return built
    ctl_model = delays_known(spec, model)
    delays = DelaySplit.of(ctl_model, sim.period_s)
    if mode is DelayMode.EQUALIZE:  # the controller sees both channels after the longer delay
        ctl_model = replace(ctl_model, traction_delay_s=delays.longer_s, braking_delay_s=delays.longer_s)
    passing = passing_points(spec)
    # unequal delays compensated: the longer-delay channel's commands are committed over the
    # difference (formulations/convex/window.py), in each braking mode
    compensate = mode is DelayMode.COMPENSATE
    by_channel = compensate and (not delays.equal or delays.mode_dependent)
    slow = ChannelName.BRAKING if delays.shorter is ChannelName.TRACTION else ChannelName.TRACTION
    # (with mode-dependent delays it stretches to the braking delay of the mode the train is in)
    window = CommittedWindow(delays.difference_periods, sim.period_s, slow, sim.substeps) if by_channel else None
    nodes = grid_through(
        np.linspace(sch.origin_m, sch.destination_m - ctl.aim_short_m, ctl.nodes), [p.position_m for p in passing]
    )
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
        speed_margin_mps=plan_speed_margin(spec),
        passing=passing,
        node_power_limits=ctl.node_power_limits,
        window=window,
    )
    formulation = ConvexFormulation(ctl_model, track, nodes, envelope, settings)
    predictor = Predictor(ctl_model, track, sim.period_s, sim.substeps)
    pad = delays.difference_periods if mode is DelayMode.EQUALIZE else 0
    controller = algorithm1(
        formulation,
        predictor,
        nodes,
        sim.period_s,
        mode,
        model.max_braking_force_n,
        sch.destination_m,
        rate_limit_n_per_s=model.command_rate_limit_n_per_s,
        estimator=make_estimator(spec, ctl_model, track),
        safe_stop=safe_stop_filter(spec, model, track),
        faults=fault_injector(spec),
        padding=Padding(pad, delays.shorter) if pad > 0 else None,
        latency=compute_latency(spec),
        by_channel=by_channel,
    )
    guard = make_guard(spec, model, track)
    return Built(spec, model, true_train, track, nodes, envelope, plant, controller, timeout, guard)


def _build_nonconvex(
    spec: ScenarioSpec, model: Train, true_train: Train, track: Track, plant: Plant, timeout: float
) -> Built:
    sch, ctl, sim = spec.schedule, spec.controller, spec.simulation
    mode = DelayMode(ctl.delay_mode)
    blind = mode is DelayMode.IGNORE
    model = delays_known(spec, model)
    delays = DelaySplit.of(model, sim.period_s)
    n_cc = 0 if blind else delays.difference_periods
    settings = NonconvexSettings(
        w_t=ctl.w_t,
        w_e=ctl.w_e,
        w_dctrl=ctl.w_dctrl,
        arrival_min_s=sch.arrival_min_s,
        arrival_max_s=sch.arrival_max_s - ctl.arrival_allowance_s,
        budget_s=None,  # a wall clock limits a re-solve only through its deadline (real-time mode)
        max_iter=ctl.solve_max_iterations,
        braking_reserve=ctl.braking_reserve,
        braking_rate_reserve=ctl.braking_rate_reserve,
        energy_at=EnergyAt(ctl.energy_at),
        speed_margin_mps=plan_speed_margin(spec),
        passing=passing_points(spec),
    )
    aim = sch.destination_m - ctl.aim_short_m
    formulation = NonconvexFormulation(
        model, track, aim, sim.period_s, n_cc, delays.shorter, settings, origin_m=sch.origin_m
    )
    n = ctl.mileposts
    if ctl.max_milepost_spacing_m is not None:  # a long section: more mileposts (tau intervals)
        n = max(n, int(np.ceil((aim - sch.origin_m) / ctl.max_milepost_spacing_m)) + 1)
    mileposts = np.linspace(sch.origin_m, aim, n)
    chosen: NonconvexFormulation | ByBrakingMode = formulation
    if delays.mode_dependent:  # and the problem for braking from traction
        long = NonconvexFormulation(
            model,
            track,
            aim,
            sim.period_s,
            delays.from_traction_periods,
            ChannelName.TRACTION,
            settings,
            origin_m=sch.origin_m,
        )
        chosen = ByBrakingMode(formulation, long)
    controller = algorithm2(
        chosen,
        Predictor(model, track, sim.period_s, sim.substeps),
        mileposts,
        sim.period_s,
        mode,
        model.max_braking_force_n,
        sch.destination_m,
        estimator=make_estimator(spec, model, track),
        safe_stop=safe_stop_filter(spec, model, track),
        faults=fault_injector(spec),
        latency=compute_latency(spec),
    )
    return Built(spec, model, true_train, track, mileposts, None, plant, controller, timeout)


def compute_latency(spec: ScenarioSpec) -> ComputeLatency:
    """The computing latency the loop charges a re-plan (``simulation.compute_latency``)."""
    ctl, sim = spec.controller, spec.simulation
    return ComputeLatency.of(sim.compute_latency, ctl.compute_periods, ctl.solve_budget_s, sim.period_s)


def passing_points(spec: ScenarioSpec) -> tuple[PassingPoint, ...]:
    """The trip's passing points for the formulations: their latest times brought forward by
    ``controller.arrival_allowance_s`` (as the arrival's), to the middle of the window at
    most. An earliest time is dropped where it cannot be kept together with the arrival
    (passing then, even at full effort to the stop the train would arrive late:
    :func:`passing_conflicts`), and by the convex controller at minimum time, which cannot
    hold back (see the arrival's ``ScenarioSpec`` rule)."""
    ctl = spec.controller
    convex_min_time = ctl.formulation == "convex" and ctl.w_e == 0.0
    conflicts = passing_conflicts(spec)
    out = []
    for p in spec.schedule.passing_points:
        lo, hi = p.earliest_s, p.latest_s
        if hi is not None:
            hi = max(hi - ctl.arrival_allowance_s, 0.5 * (hi if lo is None else lo + hi))
        if convex_min_time or p.position_m in conflicts:
            lo = None
        out.append(PassingPoint(p.position_m, lo, hi, p.min_speed_mps, p.max_speed_mps))
    return tuple(out)


def passing_conflicts(spec: ScenarioSpec) -> dict[float, float]:
    """The passing points whose earliest time the arrival's latest cannot follow: position
    -> the earliest arrival after passing then (at full effort from the point, at its
    speed limit, to the stop)."""
    from railmpc.planning.runtime import max_effort

    sch = spec.schedule
    points = [p for p in sch.passing_points if p.earliest_s is not None]
    if not points or not np.isfinite(sch.arrival_max_s):
        return {}
    train, track = make_train(spec.train), make_track(spec)
    out = {}
    for p in points:
        assert p.earliest_s is not None
        v = float(track.limit(np.array([p.position_m]))[0])
        try:
            rest = max_effort(train, track, p.position_m, sch.destination_m, v_start_mps=v, step_m=2.0).running_time_s
        except ValueError:  # full traction below the resistance on the way: no running time to compare
            continue
        if p.earliest_s + rest > sch.arrival_max_s - spec.controller.arrival_allowance_s:
            out[p.position_m] = p.earliest_s + rest
    return out


def plan_speed_margin(spec: ScenarioSpec) -> float:
    """How far under every limit the plans keep: ``controller.speed_margin_mps``, or at least
    what the guard needs to leave a train on its plan alone
    (:func:`railmpc.guard.plan_margin_mps`). The guard's settings decide it whether the
    guard is on or off, so that switching the guard off changes nothing but the guard."""
    return max(spec.controller.speed_margin_mps, plan_margin_mps(guard_settings(spec), spec.simulation.period_s))


def guard_settings(spec: ScenarioSpec) -> GuardSettings:
    g, sim = spec.guard, spec.simulation
    return GuardSettings(
        delay_margin=g.delay_margin,
        mass_margin=g.mass_margin,
        accel_bound_mps2=g.accel_bound_mps2,
        sigmas=g.sigmas,
        tolerance_mps=g.tolerance_mps,
        sensor_position_var_m2=sim.sensor_position_var_m2,
        sensor_speed_var_m2ps2=sim.sensor_speed_var_m2ps2,
        process_accel_bound_mps2=sim.process_accel_bound_mps2,
    )


def make_guard(spec: ScenarioSpec, model: Train, track: Track) -> OverspeedGuard | None:
    """The overspeed guard ``spec.guard`` asks for (None: off)."""
    if not spec.guard.enabled:
        return None
    sim = spec.simulation
    return OverspeedGuard(model, track, sim.period_s, sim.substeps, guard_settings(spec), spec.schedule.origin_m)


def safe_stop_filter(spec: ScenarioSpec, model: Train, track: Track) -> SafeStopFilter | None:
    """The safe stop for when the re-solves fail (None for the thesis's delay-blind
    baselines, which stay as they were)."""
    if spec.controller.delay_mode == "ignore":
        return None
    return SafeStopFilter(SafeStop(model, track, spec.schedule.destination_m, plan_speed_margin(spec)))


def fault_injector(spec: ScenarioSpec) -> FaultInjector | None:
    """The fault injector the scenario asks for (None: no injected faults)."""
    sim = spec.simulation
    if sim.solver_fault_rate <= 0:
        return None
    return FaultInjector(
        sim.solver_fault_rate, sim.solver_fault_kind, sim.seed, spec.controller.solve_budget_s, sim.section
    )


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
