"""Track description: length, piecewise-constant gradient and speed-limit profiles.

Positions are metres from the track origin. Gradients are stored as the sine of
the slope angle (positive = uphill in the direction of travel), speed limits in m/s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True)
class PiecewiseConstant:
    """A step function of position: ``values[i]`` holds on ``[starts[i], starts[i+1])``.

    ``starts[0]`` must be the track origin; the last value holds to the track end.
    """

    starts_m: tuple[float, ...]
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.starts_m) != len(self.values) or not self.starts_m:
            raise ValueError("a profile needs one value per start position, at least one")
        if any(b <= a for a, b in zip(self.starts_m, self.starts_m[1:], strict=False)):
            raise ValueError("profile start positions must be strictly increasing")

    def at(self, s: ArrayLike) -> FloatArray:
        """The value at positions ``s`` [m] (vectorised)."""
        idx = np.searchsorted(np.asarray(self.starts_m), np.asarray(s, dtype=float), side="right") - 1
        return np.asarray(self.values, dtype=float)[np.clip(idx, 0, len(self.values) - 1)]

    def integral(self, s: ArrayLike) -> FloatArray:
        """``∫_{starts[0]}^{s} value ds`` (vectorised; exact for the step function)."""
        starts = np.asarray(self.starts_m, dtype=float)
        vals = np.asarray(self.values, dtype=float)
        cum = np.concatenate(([0.0], np.cumsum(vals[:-1] * np.diff(starts))))
        pos = np.asarray(s, dtype=float)
        idx = np.clip(np.searchsorted(starts, pos, side="right") - 1, 0, len(vals) - 1)
        return cum[idx] + vals[idx] * (pos - starts[idx])

    def mean(self, a: ArrayLike, b: ArrayLike) -> FloatArray:
        """Mean value over each interval ``[a, b]`` (b > a)."""
        lo, hi = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        return (self.integral(hi) - self.integral(lo)) / (hi - lo)

    def minimum(self, a: ArrayLike, b: ArrayLike) -> FloatArray:
        """Minimum value over each closed interval ``[a, b]``."""
        lo = np.atleast_1d(np.asarray(a, dtype=float))
        hi = np.atleast_1d(np.asarray(b, dtype=float))
        starts = np.asarray(self.starts_m, dtype=float)
        vals = np.asarray(self.values, dtype=float)
        i0 = np.clip(np.searchsorted(starts, lo, side="right") - 1, 0, len(vals) - 1)
        i1 = np.clip(np.searchsorted(starts, hi, side="right") - 1, 0, len(vals) - 1)
        out = np.empty(lo.shape)
        for n, (p, q) in enumerate(zip(i0, i1, strict=True)):
            out[n] = vals[p : q + 1].min()
        return out


@dataclass(frozen=True)
class Track:
    """A line between two stops (more stops arrive with whole-line journeys).

    Args:
        length_m: the track length [m]; positions run from 0 to length_m.
        gradient: sine of the slope angle (positive = uphill), by position.
        speed_limit: the permitted speed [m/s], by position.
    """

    length_m: float
    gradient: PiecewiseConstant
    speed_limit: PiecewiseConstant

    def grade_force(self, s: ArrayLike, mass_kg: float) -> FloatArray:
        """Longitudinal gravity force [N] on a point mass at ``s`` (negative uphill)."""
        return -mass_kg * GRAVITY_MPS2 * self.gradient.at(s)

    def mean_grade_force(self, a: ArrayLike, b: ArrayLike, mass_kg: float) -> FloatArray:
        """Mean gravity force [N] over ``[a, b]``: the work done divided by the length."""
        return -mass_kg * GRAVITY_MPS2 * self.gradient.mean(a, b)

    def limit(self, s: ArrayLike) -> FloatArray:
        """Speed limit [m/s] at ``s``."""
        return self.speed_limit.at(s)

    @property
    def max_limit_mps(self) -> float:
        return float(max(self.speed_limit.values))


def flat_track(length_m: float, speed_limit_mps: float) -> Track:
    """A level track with one speed limit (the thesis test track)."""
    return Track(
        length_m=length_m,
        gradient=PiecewiseConstant((0.0,), (0.0,)),
        speed_limit=PiecewiseConstant((0.0,), (speed_limit_mps,)),
    )
