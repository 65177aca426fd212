"""Jerk-limited S-curve: every case, exact phase times, optimality against an
independent numeric minimal time, stretching, properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.pieces import polyval_derivs
from armloop.host.model.trajectory.scurve import SCurveProfile, plan_scurve
from armloop.host.model.trajectory.trapezoid import trapezoid_min_time
from tests.test_trapezoid import (
    a_limits,
    assert_continuous,
    assert_endpoints,
    assert_monotonic,
    assert_pieces_match,
    assert_within_limits,
    j_limits,
    moves,
    q0s,
    stretch,
    v_limits,
)

DQ90 = math.radians(90.0)


# ----------------------------------------------------------------------------- independent

def _rise(v: float, a_max: float, j_max: float) -> float:
    """Fastest time from rest to velocity v and acceleration 0 under A and J: the
    acceleration follows a trapezoid in time (area v, height <= A, slopes <= J)."""
    return trapezoid_min_time(v, a_max, j_max)


def max_distance(T: float, v_max: float, a_max: float, j_max: float) -> float:
    """Farthest rest-to-rest reach in time T: over peak velocities v, rise as fast as
    possible, cruise, mirror; distance v·(T - rise(v)) is concave in v, so a golden-section
    search finds its maximum over v <= V with 2·rise(v) <= T."""
    lo, hi = 0.0, v_max
    if 2.0 * _rise(v_max, a_max, j_max) > T:  # the largest v with time to rise and fall
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if 2.0 * _rise(mid, a_max, j_max) <= T else (lo, mid)
        hi = lo
    f = lambda v: v * (T - _rise(v, a_max, j_max))  # noqa: E731
    a, b = 0.0, hi
    g = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(120):
        c, d = b - g * (b - a), a + g * (b - a)
        if f(c) < f(d):
            a = c
        else:
            b = d
    return max(f(a), f(b), f(hi))


def numeric_min_time(d: float, v_max: float, a_max: float, j_max: float) -> float:
    """Bisection on feasibility: the least T whose farthest reach covers d."""
    lo, hi = 0.0, 2.0 * _rise(v_max, a_max, j_max) + d / v_max  # hi: feasible via v = V
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if not lo < mid < hi:
            break
        lo, hi = (lo, mid) if max_distance(mid, v_max, a_max, j_max) >= d else (mid, hi)
    return hi


# ----------------------------------------------------------------------------- known cases


def test_all_limits_reached() -> None:
    # 90° at V 1, A 2, J 10: t_j = 0.2, t_a = 0.3, cruise (Δ - 0.7)/1.
    p = plan_scurve(0.0, DQ90, 1.0, 2.0, 10.0)
    assert (p.t_j, p.t_a) == (pytest.approx(0.2, rel=1e-15), pytest.approx(0.3, rel=1e-14))
    assert p.t_v == pytest.approx(DQ90 - 0.7, rel=1e-14)
    assert p.duration == pytest.approx(DQ90 + 0.7, rel=1e-15)
    assert p.v_peak == 1.0 and p.a_peak == 2.0
    assert len(p.pieces()) == 7


def test_acceleration_limit_not_reached() -> None:
    # V·J < A²: the velocity limit is met before A: t_j = √(V/J), no constant-a phase.
    p = plan_scurve(0.0, 3.0, 1.0, 2.0, 1.0)
    assert p.t_j == pytest.approx(1.0, rel=1e-15) and p.t_a == 0.0
    assert p.a_peak == pytest.approx(1.0, rel=1e-15)
    assert p.t_v == pytest.approx(1.0, rel=1e-14)  # 3 rad - 2 rad during the two ramps
    assert len(p.pieces()) == 5


def test_velocity_limit_not_reached() -> None:
    # 0.2 rad at V 1, A 2, J 10: D >= 2A³/J² = 0.16, so A is reached, V is not.
    p = plan_scurve(0.0, 0.2, 1.0, 2.0, 10.0)
    tj = 0.2
    ta = (-3 * tj + math.sqrt(tj * tj + 4 * 0.2 / 2.0)) / 2
    assert p.t_j == pytest.approx(tj, rel=1e-15) and p.t_a == pytest.approx(ta, rel=1e-12)
    assert p.t_v == 0.0 and p.v_peak == pytest.approx(2.0 * (tj + ta), rel=1e-12)
    assert p.v_peak < 1.0 and len(p.pieces()) == 6


@pytest.mark.parametrize("d, case", [(0.15, 3), (0.17, 2), (0.2, 2), (0.69, 2), (0.71, 1)])
def test_either_side_of_the_case_boundaries(d: float, case: int) -> None:
    # V 1, A 2, J 10: A is reached from D = 2A³/J² = 0.16 on, V from D = 0.7 on.
    p = plan_scurve(0.0, d, 1.0, 2.0, 10.0)
    assert (p.t_a > 0.0) == (case <= 2) and (p.t_v > 0.0) == (case == 1)
    assert_within_limits(p, 1.0, 2.0, 10.0)
    assert p.duration == pytest.approx(numeric_min_time(d, 1.0, 2.0, 10.0), rel=1e-9)


def test_neither_limit_reached() -> None:
    # 0.01 rad: D < 2A³/J², pure jerk phases, t_j = ∛(D/(2J)).
    p = plan_scurve(0.0, 0.01, 1.0, 2.0, 10.0)
    assert p.t_j == pytest.approx((0.01 / 20.0) ** (1 / 3), rel=1e-15)
    assert p.t_a == 0.0 and p.t_v == 0.0
    assert p.a_peak < 2.0 and p.v_peak < 1.0
    assert len(p.pieces()) == 4
    np.testing.assert_allclose([6 * c[3] for _, c in p.pieces()], [10, -10, -10, 10], rtol=0)


def test_jerk_exact_and_acceleration_continuous() -> None:
    p = plan_scurve(-0.5, 1.0, 1.0, 2.0, 10.0)
    jerks = [6.0 * c[3] for _, c in p.pieces()]
    assert jerks == [10.0, 0.0, -10.0, 0.0, -10.0, 0.0, 10.0]
    assert_continuous(p, orders=3, j_max=10.0)


def test_stretched_keeps_a_and_j() -> None:
    opt = plan_scurve(0.0, DQ90, 1.0, 2.0, 10.0)
    p = plan_scurve(0.0, DQ90, 1.0, 2.0, 10.0, duration=4.0)
    assert p.duration == 4.0 and p.v_peak < opt.v_peak
    # T = t_acc(v) + D/v with t_acc = v/A + A/J on this branch.
    assert p.v_peak / 2.0 + 0.2 + DQ90 / p.v_peak == pytest.approx(4.0, rel=1e-14)
    assert p.sample(np.array([4.0]))[0][0] == DQ90
    same = plan_scurve(0.0, DQ90, 1.0, 2.0, 10.0, duration=opt.duration)
    assert same == opt


def test_errors_and_zero_move() -> None:
    with pytest.raises(PlanningError, match="needs a jerk limit"):
        plan_scurve(0.0, 1.0, 1.0, 1.0)
    with pytest.raises(PlanningError, match="shorter than the fastest possible"):
        plan_scurve(0.0, DQ90, 1.0, 2.0, 10.0, duration=2.2)
    p = plan_scurve(1.0, 1.0, 1.0, 1.0, 1.0)
    assert p.duration == 0.0 and p.pieces() == []
    held = plan_scurve(1.0, 1.0, 1.0, 1.0, 1.0, duration=0.5)
    (d, c), = held.pieces()
    assert d == 0.5 and np.array_equal(c, [1.0, 0, 0, 0])


def test_numeric_reference_on_known_case() -> None:
    # The independent computation itself, on the case with every limit reached.
    assert numeric_min_time(DQ90, 1.0, 2.0, 10.0) == pytest.approx(DQ90 + 0.7, rel=1e-12)


# ----------------------------------------------------------------------------- properties


def _check_phase_structure(p: SCurveProfile) -> None:
    """Jerk is ±J on jerk phases and 0 elsewhere; the binding limits saturate."""
    J = p.j_max
    for _, c in p.pieces():
        jerk = 6.0 * c[3]  # J/6·6 may be off by a rounding
        assert jerk == 0.0 or abs(abs(jerk) - J) <= 4e-16 * J
        if jerk == 0.0:  # a constant-acceleration or cruise piece
            a0 = polyval_derivs(c[None, :], np.array([0.0]), 2)[0, 0]
            assert min(abs(abs(a0) - p.a_peak), abs(a0)) <= 1e-9 * max(1.0, p.a_peak)
    assert p.t_a == 0.0 or p.a_peak == pytest.approx(p.a_max, rel=1e-12)


@settings(derandomize=True, max_examples=150, deadline=None)
@given(q0s, moves, v_limits, a_limits, j_limits)
def test_time_optimal_properties(q0: float, dq: float, v: float, a: float, j: float) -> None:
    p = plan_scurve(q0, q0 + dq, v, a, j)
    assert_endpoints(p, j)
    assert_pieces_match(p, j, smooth_orders=3)
    assert_continuous(p, orders=3, j_max=j)
    assert_within_limits(p, v, a, j)
    assert_monotonic(p)
    _check_phase_structure(p)
    d = abs(dq)
    if d == 0.0:
        assert p.duration == 0.0
        return
    assert p.t_v == 0.0 or p.v_peak == v  # V binds, or there is no cruise
    # Time-optimal: equal to an independent numeric minimum, and never shorter than the
    # trapezoid's (which ignores J).
    assert p.duration == pytest.approx(numeric_min_time(d, v, a, j), rel=1e-9)
    assert p.duration >= trapezoid_min_time(d, v, a) * (1 - 1e-12)


@settings(derandomize=True, max_examples=100, deadline=None)
@given(v_limits, a_limits, j_limits, st.floats(0.5, 2.0), st.booleans())
def test_near_case_boundaries(v: float, a: float, j: float, r: float, at_v: bool) -> None:
    # Moves placed around the distance where A (or V) starts to be reached, where a
    # wrong case choice would break a limit or lose time.
    t_j, t_a = (a / j, v / a - a / j) if v * j >= a * a else (math.sqrt(v / j), 0.0)
    edge = v * (2.0 * t_j + t_a) if at_v or v * j < a * a else 2.0 * a**3 / j**2
    d = r * edge
    p = plan_scurve(0.0, d, v, a, j)
    assert_within_limits(p, v, a, j)
    assert_endpoints(p, j)
    _check_phase_structure(p)
    assert p.duration == pytest.approx(numeric_min_time(d, v, a, j), rel=1e-9)


@settings(derandomize=True, max_examples=100, deadline=None)
@given(q0s, moves, v_limits, a_limits, j_limits, stretch)
def test_stretched_properties(q0: float, dq: float, v: float, a: float, j: float,
                              k: float) -> None:
    opt = plan_scurve(q0, q0 + dq, v, a, j)
    T = max(opt.duration, 1e-3) * k
    p = plan_scurve(q0, q0 + dq, v, a, j, duration=T)
    assert p.duration == T
    assert_endpoints(p, j)
    assert_pieces_match(p, j, smooth_orders=3)
    assert_continuous(p, orders=3, j_max=j)
    assert_within_limits(p, v, a, j)
    assert_monotonic(p)
    _check_phase_structure(p)
    with pytest.raises(PlanningError):
        plan_scurve(q0, q0 + dq, v, a, j, duration=opt.duration * (1 - 1e-9) - 1e-12)
