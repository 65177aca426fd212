"""Trapezoidal velocity profile: constant acceleration, cruise, constant deceleration.

Rest to rest over ``D = |q1 - q0|`` with limits ``v_max`` (V), ``a_max`` (A):

- ``D >= V²/A``: trapezoid, ``t_acc = V/A``, ``t_cruise = (D - V²/A)/V``,
  total ``D/V + V/A``;
- shorter moves: triangle (V never reached), ``v_peak = √(A·D)``,
  ``t_acc = v_peak/A``, no cruise, total ``2·√(D/A)``.

Stretched to a longer duration T, the cruise velocity is lowered at the same A:
``v·T - v²/A = D`` → ``v = 2D / (T + √(T² - 4D/A))``. Jerk is unbounded (the
acceleration steps), so ``j_max`` is accepted only for the common planner signature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from armloop.host.model.trajectory.profile import (
    PieceList,
    SymmetricProfile,
    check_inputs,
    integrate_phases,
    register_profile,
    resolve_duration,
)


@dataclass(frozen=True)
class TrapezoidProfile(SymmetricProfile):
    """A planned trapezoidal (or triangular) move. Times in s, rad, rad/s, rad/s²."""

    q0: float
    q1: float
    v_max: float
    a_max: float
    t_acc: float
    t_cruise: float
    v_peak: float
    duration: float

    name = "trapezoid"

    @property
    def t_decel(self) -> float:
        return self.t_acc

    @property
    def triangular(self) -> bool:
        """True when the move never cruises (V not reached, or stretched to no cruise)."""
        return self.t_cruise <= 0.0 and self.v_peak > 0.0

    @property
    def peak_acceleration(self) -> float:
        return self.a_max if self.v_peak > 0.0 else 0.0

    def _accel_half(self, tau: np.ndarray) -> tuple[np.ndarray, ...]:
        a = self.a_max
        return a * tau * tau / 2.0, a * tau, np.full(tau.shape, a), np.zeros(tau.shape)

    def pieces(self) -> PieceList:
        s = 1.0 if self.q1 >= self.q0 else -1.0
        a = self.a_max if self.v_peak > 0.0 else 0.0
        phases = [(self.t_acc, a, 0.0), (self.t_cruise, 0.0, 0.0), (self.t_acc, -a, 0.0)]
        return integrate_phases(self.q0, s, phases, degree=2)


def trapezoid_min_time(distance: float, v_max: float, a_max: float) -> float:
    """Shortest rest-to-rest time over ``|distance|`` (rad) under V and A (s)."""
    d = abs(distance)
    if d * a_max >= v_max * v_max:
        return d / v_max + v_max / a_max
    return 2.0 * math.sqrt(d / a_max)


@register_profile("trapezoid")
def plan_trapezoid(
    q0: float,
    q1: float,
    v_max: float,
    a_max: float,
    j_max: float | None = None,
    duration: float | None = None,
) -> TrapezoidProfile:
    """Plan a trapezoidal move, time-optimal or stretched to ``duration`` (s)."""
    q0, q1, v_max, a_max, _, duration = check_inputs(q0, q1, v_max, a_max, j_max, duration)
    d = abs(q1 - q0)
    d_acc = v_max * v_max / (2.0 * a_max)
    if 2.0 * d_acc >= d:  # triangle: V is never reached
        v_peak = math.sqrt(a_max * d)
        t_acc, t_cruise = v_peak / a_max, 0.0
    else:
        v_peak = v_max
        t_acc, t_cruise = v_max / a_max, (d - 2.0 * d_acc) / v_max
    t_opt = t_acc + t_cruise + t_acc
    stretch = resolve_duration(t_opt, duration, "trapezoid")
    if stretch is None:
        return TrapezoidProfile(q0, q1, v_max, a_max, t_acc, t_cruise, v_peak, t_opt)
    T = stretch
    # Smaller root of v²/A - v·T + D = 0, in the form without cancellation.
    v = 2.0 * d / (T + math.sqrt(max(0.0, T * T - 4.0 * d / a_max)))
    v = min(v, v_max)
    t_acc = v / a_max
    return TrapezoidProfile(q0, q1, v_max, a_max, t_acc, max(0.0, T - 2.0 * t_acc), v, T)
