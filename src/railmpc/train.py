"""Train parameters: mass, Davis resistance, traction envelope, braking, delays.

Everything is SI: kg, N, m/s, W, s. The thesis works per unit mass (m = 1 kg),
which is the ordinary SI case with ``mass_kg = 1``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class EnvelopeKind(StrEnum):
    """Shape of the maximum-traction-force curve ``F_max(v)``."""

    CONSTANT = "constant"  # F_max = U
    CONSTANT_POWER = "constant_power"  # min{U, P/v}
    FIELD_WEAKENING = "field_weakening"  # min{U, P/v, k_P P / v^2}   (thesis Eq. 3.3.1)
    QUADRATIC = "quadratic"  # min{U, r0 + r_v v + r_v2 v^2}  (thesis Test Problem 1)
    TABLE = "table"  # piecewise-linear through (speed, force) points


@dataclass(frozen=True)
class TractionEnvelope:
    """Maximum traction force as a function of speed.

    Args:
        kind: the curve's shape.
        max_force_n: U, the force cap at low speed [N].
        power_w: P, the power limit [W] (constant power, field weakening).
        field_weakening_speed_mps: k_P [m/s], the speed where P/v meets k_P P/v^2.
        coefficients: (r0 [N], r_v [N s/m], r_v2 [N s^2/m^2]) for the quadratic kind.
        speeds_mps, forces_n: the table's points (speeds increasing), for the table kind;
            held constant beyond the last point.
    """

    kind: EnvelopeKind
    max_force_n: float
    power_w: float | None = None
    field_weakening_speed_mps: float | None = None
    coefficients: tuple[float, float, float] | None = None
    speeds_mps: tuple[float, ...] | None = None
    forces_n: tuple[float, ...] | None = None

    def max_force(self, v: ArrayLike) -> FloatArray:
        """Maximum traction force [N] at speed ``v`` [m/s] (vectorised, v >= 0)."""
        speed = np.maximum(np.asarray(v, dtype=float), 0.0)
        cap = np.full_like(speed, self.max_force_n)
        kind = self.kind
        if kind is EnvelopeKind.CONSTANT:
            return cap
        if kind is EnvelopeKind.QUADRATIC:
            assert self.coefficients is not None
            r0, rv, rv2 = self.coefficients
            return np.minimum(cap, np.maximum(r0 + rv * speed + rv2 * speed**2, 0.0))
        if kind is EnvelopeKind.TABLE:
            assert self.speeds_mps is not None and self.forces_n is not None
            return np.minimum(cap, np.interp(speed, self.speeds_mps, self.forces_n))
        assert self.power_w is not None
        with np.errstate(divide="ignore"):
            out = np.minimum(cap, np.where(speed > 0, self.power_w / speed, np.inf))
            if kind is EnvelopeKind.FIELD_WEAKENING:
                assert self.field_weakening_speed_mps is not None
                fw = self.field_weakening_speed_mps * self.power_w
                out = np.minimum(out, np.where(speed > 0, fw / speed**2, np.inf))
        return out


@dataclass(frozen=True)
class Train:
    """A point-mass train (thesis Chapter 3).

    Resistance is the Davis formula ``C(v) = A + B v + C v^2`` with non-negative
    coefficients, acting against the motion; the constant term ``A`` acts only while
    the train moves (it is static friction at rest).

    Args:
        mass_kg: m [kg].
        davis_a_n: A [N].
        davis_b_n_per_mps: B [N s/m].
        davis_c_n_per_mps2: C [N s^2/m^2].
        traction: the maximum-traction curve.
        max_braking_force_n: the braking limit [N] (a magnitude, > 0).
        traction_rate_limit_n_per_s: max |dF_trk/dt| at the wheel [N/s], None = unlimited.
        braking_rate_limit_n_per_s: max |dF_brk/dt| [N/s], None = unlimited.
        traction_delay_s: time from a traction command to its effect [s].
        braking_delay_s: time from a braking command to its effect [s].
        rotating_mass_factor: rho_rot >= 0: the inertia is ``mass_kg (1 + rho_rot)``
            (wheels, axles, motors); gravity acts on ``mass_kg`` alone.
        regen_max_force_n, regen_power_w: the regenerative (electric) brake's force and
            power limits [N], [W]; None: the train has no regenerative brake.
        pneumatic_max_force_n: the pneumatic (friction) brake's force limit [N], blended on
            top of the electric brake (electric first).
        traction_efficiency: eta_trk in (0, 1], wheel over pantograph while motoring.
        regen_efficiency: eta_reg in [0, 1], pantograph over wheel while regenerating.
        length_m: the train's length [m] (a speed limit holds until the tail has left it).
        auxiliary_power_w: the auxiliaries (HVAC, lighting, compressors, converters' own
            consumption) [W], drawn at the pantograph the whole running time.
        max_acceleration_mps2, max_deceleration_mps2: comfort limits on the train's
            acceleration [m/s^2] (resistance and grade included, TTOBench's meaning), kept
            by the planners and the controllers' formulations, not by the plant (whose
            limits are the forces'); None: no such limit.
        braking_delay_from_traction_s: the braking delay when the brake is applied while
            traction is on (cut-off plus build-up); ``braking_delay_s`` is then the delay
            from coasting. None: one braking delay (:class:`railmpc.dynamics.ModeChannel`).

    ``max_braking_force_n`` is the overall cap; with a regenerative
    brake the limit at speed v is ``min(cap, min(F_reg, P_reg / v) + F_pn)``.
    """

    mass_kg: float
    davis_a_n: float
    davis_b_n_per_mps: float
    davis_c_n_per_mps2: float
    traction: TractionEnvelope
    max_braking_force_n: float
    traction_rate_limit_n_per_s: float | None = None
    braking_rate_limit_n_per_s: float | None = None
    traction_delay_s: float = 0.0
    braking_delay_s: float = 0.0
    rotating_mass_factor: float = 0.0
    regen_max_force_n: float | None = None
    regen_power_w: float | None = None
    pneumatic_max_force_n: float = 0.0
    traction_efficiency: float = 1.0
    regen_efficiency: float = 1.0
    length_m: float = 0.0
    braking_delay_from_traction_s: float | None = None
    auxiliary_power_w: float = 0.0
    max_acceleration_mps2: float | None = None
    max_deceleration_mps2: float | None = None

    @property
    def inertial_mass_kg(self) -> float:
        """The mass the forces accelerate [kg]: ``mass_kg (1 + rotating_mass_factor)``."""
        return self.mass_kg * (1.0 + self.rotating_mass_factor)

    @property
    def gravity_share(self) -> float:
        """Gravity's acceleration per unit of ``g sin(slope)``: 1 / (1 + rotating factor)."""
        return 1.0 / (1.0 + self.rotating_mass_factor)

    def regen_limit(self, v: ArrayLike) -> FloatArray:
        """The regenerative brake's force limit [N] at speed ``v`` [m/s] (0 without one)."""
        speed = np.maximum(np.asarray(v, dtype=float), 0.0)
        if self.regen_max_force_n is None:
            return np.zeros_like(speed)
        out = np.full_like(speed, self.regen_max_force_n)
        if self.regen_power_w is not None:
            with np.errstate(divide="ignore", over="ignore"):
                out = np.minimum(out, np.where(speed > 0, self.regen_power_w / speed, np.inf))
        return out

    def max_braking(self, v: ArrayLike) -> FloatArray:
        """The braking limit [N] at speed ``v`` [m/s]."""
        speed = np.asarray(v, dtype=float)
        cap = np.full_like(speed, self.max_braking_force_n)
        if self.regen_max_force_n is None:
            return cap
        return np.minimum(cap, self.regen_limit(speed) + self.pneumatic_max_force_n)

    @property
    def safety_braking_cap_n(self) -> float:
        """The braking force the safe stop and the overspeed guard apply at most [N]:
        ``max_braking_force_n``, no more than ``inertial mass * max_deceleration`` (a brake
        that could do more still stops the train no harder than its comfort deceleration
        from the brake alone)."""
        d = self.max_deceleration_mps2
        return self.max_braking_force_n if d is None else min(self.max_braking_force_n, self.inertial_mass_kg * d)

    def safety_braking(self, v: ArrayLike) -> FloatArray:
        """:meth:`max_braking` at speed ``v``, at most :attr:`safety_braking_cap_n`."""
        return np.minimum(self.max_braking(v), self.safety_braking_cap_n)

    def braking_speed_dependent(self, v_top_mps: float) -> bool:
        """True if the braking limit falls below its cap at some speed up to ``v_top_mps``."""
        if self.regen_max_force_n is None or self.regen_power_w is None:
            return False
        return bool(self.max_braking(v_top_mps) < self.max_braking_force_n - 1e-9)

    def regenerated(self, braking_n: ArrayLike, v: ArrayLike) -> FloatArray:
        """The share [N] of a braking force the electric brake takes at speed ``v`` (blending:
        electric first, the pneumatic brake tops up)."""
        return np.minimum(np.asarray(braking_n, dtype=float), self.regen_limit(v))

    def per_unit_mass(self) -> Train:
        """The same train per kilogram of inertia: every force, power and rate limit divided
        by ``inertial_mass_kg`` (an inertial mass of 1; the thesis's scaling), so that an NLP
        sees O(1) numbers."""
        k = 1.0 / self.inertial_mass_kg
        env = self.traction

        def scale(x: float | None) -> float | None:
            return None if x is None else x * k

        traction = replace(
            env,
            max_force_n=env.max_force_n * k,
            power_w=scale(env.power_w),
            coefficients=None if env.coefficients is None else tuple(c * k for c in env.coefficients),  # type: ignore[arg-type]
            forces_n=None if env.forces_n is None else tuple(f * k for f in env.forces_n),
        )
        return replace(
            self,
            mass_kg=self.mass_kg * k,
            davis_a_n=self.davis_a_n * k,
            davis_b_n_per_mps=self.davis_b_n_per_mps * k,
            davis_c_n_per_mps2=self.davis_c_n_per_mps2 * k,
            traction=traction,
            max_braking_force_n=self.max_braking_force_n * k,
            traction_rate_limit_n_per_s=scale(self.traction_rate_limit_n_per_s),
            braking_rate_limit_n_per_s=scale(self.braking_rate_limit_n_per_s),
            regen_max_force_n=scale(self.regen_max_force_n),
            regen_power_w=scale(self.regen_power_w),
            pneumatic_max_force_n=self.pneumatic_max_force_n * k,
        )

    def resistance(self, v: ArrayLike) -> FloatArray:
        """Running resistance C(v) [N] of a moving train at speed ``v`` [m/s]."""
        speed = np.asarray(v, dtype=float)
        return self.davis_a_n + self.davis_b_n_per_mps * speed + self.davis_c_n_per_mps2 * speed**2

    def max_traction(self, v: ArrayLike) -> FloatArray:
        """Maximum traction force [N] at speed ``v`` [m/s]."""
        return self.traction.max_force(v)

    @property
    def command_rate_limit_n_per_s(self) -> float | None:
        """The tightest rate limit of the two channels [N/s] (None if neither has one): the
        bound on a single signed force that may switch from one channel to the other."""
        rates = [r for r in (self.traction_rate_limit_n_per_s, self.braking_rate_limit_n_per_s) if r]
        return min(rates) if rates else None

    @property
    def delays_equal(self) -> bool:
        return abs(self.traction_delay_s - self.braking_delay_s) < 1e-12

    def with_mass_factor(self, factor: float) -> Train:
        """The same train with its mass scaled by ``factor`` (model mismatch)."""
        return replace(self, mass_kg=self.mass_kg * factor)

    def with_delay_factors(self, traction: float, braking: float) -> Train:
        """The same train with its traction delay scaled by ``traction`` and its braking
        delays (both, with mode-dependent delays) by ``braking``."""
        return replace(
            self,
            traction_delay_s=self.traction_delay_s * traction,
            braking_delay_s=self.braking_delay_s * braking,
            braking_delay_from_traction_s=None
            if self.braking_delay_from_traction_s is None
            else self.braking_delay_from_traction_s * braking,
        )

    def perturbed(self, mass_factor: float = 1.0, davis_factor: float = 1.0, delay_offset_s: float = 0.0) -> Train:
        """The true train of a model-mismatch study: mass and Davis coefficients scaled,
        both delays shifted."""
        return replace(
            self,
            mass_kg=self.mass_kg * mass_factor,
            davis_a_n=self.davis_a_n * davis_factor,
            davis_b_n_per_mps=self.davis_b_n_per_mps * davis_factor,
            davis_c_n_per_mps2=self.davis_c_n_per_mps2 * davis_factor,
            traction_delay_s=self.traction_delay_s + delay_offset_s,
            braking_delay_s=self.braking_delay_s + delay_offset_s,
            braking_delay_from_traction_s=None
            if self.braking_delay_from_traction_s is None
            else self.braking_delay_from_traction_s + delay_offset_s,
        )

    def balancing_speed(self, grade_force_n: float = 0.0, v_cap: float = 200.0) -> float:
        """Speed [m/s] where full traction equals resistance minus ``grade_force_n``."""
        speeds = np.linspace(0.0, v_cap, 20001)
        net = self.max_traction(speeds) + grade_force_n - self.resistance(speeds)
        negative = np.nonzero(net <= 0.0)[0]
        return float(speeds[negative[0]]) if negative.size else v_cap


def pantograph_kwh(train: Train, traction_j: float, regenerated_j: float, running_s: float = 0.0) -> float:
    """Energy at the pantograph [kWh]: ``traction / eta_trk - eta_reg * regenerated`` plus
    the auxiliaries over ``running_s`` (:func:`auxiliary_kwh`)."""
    motion = (traction_j / train.traction_efficiency - train.regen_efficiency * regenerated_j) / 3.6e6
    return motion + auxiliary_kwh(train, running_s)


def auxiliary_kwh(train: Train, running_s: float) -> float:
    """The auxiliaries' energy over ``running_s`` seconds [kWh]."""
    return train.auxiliary_power_w * running_s / 3.6e6
