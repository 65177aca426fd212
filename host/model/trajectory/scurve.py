"""Jerk-limited S-curve: seven constant-jerk phases, acceleration continuous.

Rest to rest over ``D = |q1 - q0|`` under V, A, J. The acceleration half is three
phases — jerk ``+J`` for ``t_j``, zero jerk at ``a_peak`` for ``t_a``, jerk ``-J`` for
``t_j`` — reaching ``v_peak = a_peak·(t_j + t_a)`` after ``t_acc = 2·t_j + t_a`` and
covering ``v_peak·t_acc/2``; then a cruise of ``t_v`` at ``v_peak``; then the time
mirror of the acceleration half. Time-optimal cases (closed form):

1. V reached (``D >= V·t_acc(V)``), with ``t_acc(v) = 2√(v/J)`` if ``v·J < A²``
   (A not reached: ``t_j = √(v/J)``, ``t_a = 0``) else ``v/A + A/J``
   (``t_j = A/J``, ``t_a = v/A - A/J``); cruise ``t_v = D/V - t_acc(V)``.
2. V not reached, A reached (``D >= 2A³/J²``): ``t_j = A/J``, ``t_v = 0``,
   ``t_a² + 3·t_j·t_a + 2·t_j² = D/A``.
3. Neither reached: ``t_j = ∛(D/(2J))``, ``t_a = t_v = 0``.

Stretched to a longer duration T, the peak velocity is lowered at the same A and J:
``T = t_acc(v) + D/v`` falls strictly as v rises, so ``v`` is found by bisection to
the float resolution; the cruise takes the rest, ``t_v = T - 2·t_acc(v)``.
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
class SCurveProfile(SymmetricProfile):
    """A planned S-curve. ``t_j``: each jerk phase, ``t_a``: each constant-acceleration
    phase, ``t_v``: cruise (s); ``a_peak`` (rad/s²), ``v_peak`` (rad/s) magnitudes."""

    q0: float
    q1: float
    v_max: float
    a_max: float
    j_max: float
    t_j: float
    t_a: float
    t_v: float
    a_peak: float
    v_peak: float
    duration: float

    name = "scurve"

    @property
    def t_acc(self) -> float:
        return 2.0 * self.t_j + self.t_a

    @property
    def peak_acceleration(self) -> float:
        return self.a_peak

    @property
    def peak_jerk(self) -> float:
        return self.j_max if self.t_j > 0.0 else 0.0

    def phase_durations(self) -> list[float]:
        """The seven phase durations (s), zeros included."""
        tj, ta = self.t_j, self.t_a
        return [tj, ta, tj, self.t_v, tj, ta, tj]

    def _phases(self) -> list[tuple[float, float, float]]:
        j, ap = self.j_max, self.a_peak
        starts = [0.0, ap, ap, 0.0, 0.0, -ap, -ap]
        jerks = [j, 0.0, -j, 0.0, -j, 0.0, j]
        return list(zip(self.phase_durations(), starts, jerks, strict=True))

    def _accel_half(self, tau: np.ndarray) -> tuple[np.ndarray, ...]:
        j, ap, tj, ta = self.j_max, self.a_peak, self.t_j, self.t_a
        p, v, a, jk = (np.zeros(tau.shape) for _ in range(4))
        # Phase 1 (jerk +J), from rest.
        m = tau <= tj
        x = tau[m]
        p[m], v[m], a[m], jk[m] = j * x**3 / 6.0, j * x * x / 2.0, j * x, j
        # Phase 2 (constant acceleration a_peak).
        p1, v1 = j * tj**3 / 6.0, j * tj * tj / 2.0
        m = (tau > tj) & (tau <= tj + ta)
        x = tau[m] - tj
        p[m], v[m], a[m] = p1 + v1 * x + ap * x * x / 2.0, v1 + ap * x, ap
        # Phase 3 (jerk -J), written backwards from its end at (v_peak, a = 0).
        m = tau > tj + ta
        x = self.t_acc - tau[m]
        p_end = self.v_peak * self.t_acc / 2.0
        p[m] = p_end - self.v_peak * x + j * x**3 / 6.0
        v[m], a[m], jk[m] = self.v_peak - j * x * x / 2.0, j * x, -j
        return p, v, a, jk

    def pieces(self) -> PieceList:
        s = 1.0 if self.q1 >= self.q0 else -1.0
        return integrate_phases(self.q0, s, self._phases(), degree=3)


def _accel_times(v: float, a_max: float, j_max: float) -> tuple[float, float]:
    """``(t_j, t_a)`` of the fastest rise from rest to velocity ``v`` under A and J."""
    if v * j_max >= a_max * a_max:
        t_j = a_max / j_max
        return t_j, v / a_max - t_j
    return math.sqrt(v / j_max), 0.0


def scurve_min_time(distance: float, v_max: float, a_max: float, j_max: float) -> float:
    """Shortest S-curve time over ``|distance|`` (rad) under V, A, J (s)."""
    return plan_scurve(0.0, abs(distance), v_max, a_max, j_max).duration


@register_profile("scurve")
def plan_scurve(
    q0: float,
    q1: float,
    v_max: float,
    a_max: float,
    j_max: float | None = None,
    duration: float | None = None,
) -> SCurveProfile:
    """Plan a jerk-limited S-curve, time-optimal or stretched to ``duration`` (s)."""
    q0, q1, V, A, J, duration = check_inputs(
        q0, q1, v_max, a_max, j_max, duration, need_jerk=True
    )
    assert J is not None
    d = abs(q1 - q0)
    t_j, t_a = _accel_times(V, A, J)
    if d >= V * (2.0 * t_j + t_a):  # case 1: V reached, cruise
        v_peak = V
        t_v = d / V - (2.0 * t_j + t_a)
    elif V * J >= A * A and d >= 2.0 * A**3 / J**2:  # case 2: A reached, not V
        t_j = A / J
        r = math.sqrt(t_j * t_j + 4.0 * d / A)
        t_a = 2.0 * (d / A - 2.0 * t_j * t_j) / (3.0 * t_j + r)
        t_v = 0.0
        v_peak = A * (t_j + t_a)
    else:  # case 3: neither
        t_j, t_a, t_v = (d / (2.0 * J)) ** (1.0 / 3.0), 0.0, 0.0
        v_peak = J * t_j * t_j
    t_opt = 2.0 * (2.0 * t_j + t_a) + t_v
    stretch = resolve_duration(t_opt, duration, "scurve")
    if stretch is None:
        return SCurveProfile(q0, q1, V, A, J, t_j, t_a, t_v, min(J * t_j, A), v_peak, t_opt)

    T = stretch
    if d == 0.0:
        return SCurveProfile(q0, q1, V, A, J, 0.0, 0.0, T, 0.0, 0.0, T)

    def total(v: float) -> float:
        tj, ta = _accel_times(v, A, J)
        return 2.0 * tj + ta + d / v

    lo, hi = 0.0, v_peak  # total(lo) = ∞ > T >= total(hi)
    for _ in range(2000):
        mid = 0.5 * (lo + hi)
        if not lo < mid < hi:
            break
        if total(mid) > T:
            lo = mid
        else:
            hi = mid
    t_j, t_a = _accel_times(hi, A, J)
    t_v = max(0.0, T - 2.0 * (2.0 * t_j + t_a))
    return SCurveProfile(q0, q1, V, A, J, t_j, t_a, t_v, min(J * t_j, A), hi, T)
