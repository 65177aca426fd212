"""Quintic rest-to-rest polynomial: zero velocity and acceleration at both ends.

With ``Δ = q1 - q0`` and duration T, in normalised time ``τ = t/T``:
``q = q0 + Δ·(10τ³ - 15τ⁴ + 6τ⁵)``, i.e. coefficients
``[q0, 0, 0, 10Δ/T³, -15Δ/T⁴, 6Δ/T⁵]``. Peaks: velocity ``15/8·Δ/T`` at τ = 1/2,
acceleration ``10/√3·Δ/T²`` at τ = 1/2 ∓ √3/6 (0.2113, 0.7887), jerk ``60·Δ/T³`` at
both ends. The shortest duration under the limits is
``T = max(15/8·|Δ|/V, √(10/√3·|Δ|/A), ∛(60·|Δ|/J))`` (the jerk term only when
``j_max`` is given).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.profile import (
    PieceList,
    Profile,
    check_inputs,
    register_profile,
    resolve_duration,
)

V_FACTOR = 15.0 / 8.0  # peak |qd| = V_FACTOR·|Δ|/T
A_FACTOR = 10.0 / math.sqrt(3.0)  # peak |qdd| = A_FACTOR·|Δ|/T²
J_FACTOR = 60.0  # peak |qddd| = J_FACTOR·|Δ|/T³
TAU_PEAK_A = 0.5 - math.sqrt(3.0) / 6.0  # first acceleration peak, normalised time


@dataclass(frozen=True)
class QuinticProfile(Profile):
    """A planned quintic move: one polynomial piece of ``duration`` s."""

    q0: float
    q1: float
    duration: float

    name = "quintic"

    @property
    def coefficients(self) -> np.ndarray:
        """``[a0 … a5]`` in ascending powers of t (s), rad."""
        d, T = self.distance, self.duration
        if T <= 0.0:
            return np.array([self.q0, 0.0, 0.0, 0.0, 0.0, 0.0])
        return np.array([self.q0, 0.0, 0.0, 10.0 * d / T**3, -15.0 * d / T**4, 6.0 * d / T**5])

    @property
    def peak_velocity(self) -> float:
        return V_FACTOR * abs(self.distance) / self.duration if self.duration > 0 else 0.0

    @property
    def peak_acceleration(self) -> float:
        return A_FACTOR * abs(self.distance) / self.duration**2 if self.duration > 0 else 0.0

    @property
    def peak_jerk(self) -> float:
        return J_FACTOR * abs(self.distance) / self.duration**3 if self.duration > 0 else 0.0

    def pieces(self) -> PieceList:
        return [(self.duration, self.coefficients)] if self.duration > 0.0 else []

    def _sample_span(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        d, T = self.distance, self.duration
        x = t / T
        s = x**3 * (10.0 + x * (-15.0 + 6.0 * x))
        ds = 30.0 * x**2 * (1.0 - x) ** 2
        dds = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)
        ddds = 60.0 * (1.0 - 6.0 * x + 6.0 * x * x)
        return self.q0 + d * s, d * ds / T, d * dds / T**2, d * ddds / T**3


def quintic_min_time(
    distance: float, v_max: float, a_max: float, j_max: float | None = None
) -> float:
    """Shortest quintic duration over ``|distance|`` (rad) under the limits (s)."""
    d = abs(distance)
    t = max(V_FACTOR * d / v_max, math.sqrt(A_FACTOR * d / a_max))
    if j_max is not None:
        t = max(t, (J_FACTOR * d / j_max) ** (1.0 / 3.0))
    return t


@register_profile("quintic")
def plan_quintic(
    q0: float,
    q1: float,
    v_max: float,
    a_max: float,
    j_max: float | None = None,
    duration: float | None = None,
) -> QuinticProfile:
    """Plan a quintic move: the shortest one under the limits, or exactly ``duration`` s."""
    q0, q1, v_max, a_max, j_max, duration = check_inputs(q0, q1, v_max, a_max, j_max, duration)
    t_opt = quintic_min_time(q1 - q0, v_max, a_max, j_max)
    stretch = resolve_duration(t_opt, duration, "quintic")
    return QuinticProfile(q0, q1, t_opt if stretch is None else stretch)


def quintic(q0: float, q1: float, duration: float) -> QuinticProfile:
    """The quintic of exactly ``duration`` s, without limits (the seed's form)."""
    q0, q1, _, _, _, duration = check_inputs(q0, q1, 1.0, 1.0, None, duration)
    if duration == 0.0 and q1 != q0:
        raise PlanningError(f"a move from {q0} rad to {q1} rad cannot take 0 s")
    return QuinticProfile(q0, q1, duration)
