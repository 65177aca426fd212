"""Quintic profile: the seed's coefficients and table, peaks, shortest duration, properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.quintic import plan_quintic, quintic, quintic_min_time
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


def test_seed_coefficients_and_table() -> None:
    p = quintic(0.0, DQ90, 2.0)
    c = p.coefficients
    np.testing.assert_allclose(c, [0, 0, 0, 10 * DQ90 / 8, -15 * DQ90 / 16, 6 * DQ90 / 32],
                               rtol=1e-15, atol=0)
    np.testing.assert_allclose(c, [0, 0, 0, 1.963495, -1.472622, 0.294524], atol=0.5e-6)
    (d, pc), = p.pieces()
    assert d == 2.0 and np.array_equal(pc, c)
    q, v, a, _ = p.sample(np.array([0.0, 0.5, 1.0, 1.5, 2.0]))
    np.testing.assert_allclose(np.degrees(q), [0, 9.3164, 45, 80.6836, 90], atol=0.5e-4)
    np.testing.assert_allclose(v, [0, 0.82835, 1.47262, 0.82835, 0], atol=0.5e-5)
    np.testing.assert_allclose(a, [0, 2.20893, 0, -2.20893, 0], atol=0.5e-5)
    # Exact values: q(T/4) = Δ·(10/64 - 15/256 + 6/1024) = Δ·53/512.
    assert q[1] == pytest.approx(DQ90 * 53 / 512, rel=1e-15)
    assert q[2] == pytest.approx(DQ90 / 2, rel=1e-15)


def test_peaks_where_and_how_large() -> None:
    p = quintic(0.0, DQ90, 2.0)
    assert p.peak_velocity == pytest.approx(1.472622, abs=0.5e-6)
    assert p.peak_acceleration == pytest.approx(2.267249, abs=0.5e-6)
    t = np.linspace(0.0, 2.0, 400_001)  # step 5 µs: the argmax is within 2.5e-6 of τ
    _, v, a, j = p.sample(t)
    tau = t / 2.0
    assert tau[np.argmax(v)] == pytest.approx(0.5, abs=3e-6)
    assert tau[np.argmax(a)] == pytest.approx(0.5 - math.sqrt(3) / 6, abs=3e-6)
    assert tau[np.argmin(a)] == pytest.approx(0.5 + math.sqrt(3) / 6, abs=3e-6)
    assert round(tau[np.argmax(a)], 4) == 0.2113 and round(tau[np.argmin(a)], 4) == 0.7887
    # The analytic peaks are the sampled ones (the grid hits τ = 0.5 exactly).
    assert np.max(v) == pytest.approx(p.peak_velocity, rel=1e-14)
    assert np.max(a) == pytest.approx(p.peak_acceleration, rel=1e-9)
    assert np.max(np.abs(j)) == pytest.approx(p.peak_jerk, rel=1e-14)


def test_against_the_trapezoid_at_the_same_time() -> None:
    T = DQ90 + 0.5  # the trapezoid's 2.0708 s
    p = quintic(0.0, DQ90, T)
    assert round(p.peak_velocity, 4) == 1.4223
    assert round(p.peak_acceleration, 4) == 2.1149
    # ... and v capped at 1.0 instead: 1.875·Δ s, the velocity bound binds.
    capped = plan_quintic(0.0, DQ90, 1.0, 2.0)
    assert capped.duration == pytest.approx(1.875 * DQ90, rel=1e-15)
    assert round(capped.duration, 4) == 2.9452
    assert capped.peak_velocity == pytest.approx(1.0, rel=1e-15)


def test_acceleration_or_jerk_can_bind() -> None:
    # Acceleration binds: T = √(10/√3·Δ/A).
    p = plan_quintic(0.0, 1.0, 100.0, 1.0)
    assert p.duration == pytest.approx(math.sqrt(10 / math.sqrt(3)), rel=1e-15)
    assert p.peak_acceleration == pytest.approx(1.0, rel=1e-14)
    # Jerk binds: T = ∛(60·Δ/J).
    p = plan_quintic(0.0, 1.0, 100.0, 100.0, j_max=1.0)
    assert p.duration == pytest.approx(60 ** (1 / 3), rel=1e-15)
    assert p.peak_jerk == pytest.approx(1.0, rel=1e-14)


def test_duration_given_and_errors() -> None:
    p = plan_quintic(1.0, 0.0, 1.0, 2.0, duration=4.0)
    assert p.duration == 4.0 and p.coefficients[3] == pytest.approx(-10 / 64, rel=1e-15)
    with pytest.raises(PlanningError, match="shorter than the fastest possible"):
        plan_quintic(0.0, DQ90, 1.0, 2.0, duration=2.0)
    with pytest.raises(PlanningError, match="cannot take 0 s"):
        quintic(0.0, 1.0, 0.0)
    with pytest.raises(PlanningError, match="j_max must be > 0"):
        plan_quintic(0.0, 1.0, 1.0, 1.0, j_max=0.0)


def test_zero_length() -> None:
    p = plan_quintic(0.2, 0.2, 1.0, 1.0)
    assert p.duration == 0.0 and p.pieces() == []
    held = plan_quintic(0.2, 0.2, 1.0, 1.0, duration=2.0)
    (d, c), = held.pieces()
    assert d == 2.0 and np.array_equal(c, [0.2, 0, 0, 0, 0, 0])


@settings(derandomize=True, max_examples=150, deadline=None)
@given(q0s, moves, v_limits, a_limits, st.one_of(st.none(), j_limits))
def test_shortest_duration_properties(q0: float, dq: float, v: float, a: float,
                                      j: float | None) -> None:
    p = plan_quintic(q0, q0 + dq, v, a, j_max=j)
    if dq == 0.0:
        assert p.duration == 0.0
        return
    jerk = p.peak_jerk  # scale of the third derivative
    assert_endpoints(p, jerk)
    assert_pieces_match(p, jerk, smooth_orders=4)
    assert_within_limits(p, v, a, j)
    assert_monotonic(p)
    # Shortest: the peaks scale as 1/T, 1/T², 1/T³, so at the optimum one limit is met
    # exactly — any shorter T would exceed it.
    ratios = [p.peak_velocity / v, p.peak_acceleration / a]
    if j is not None:
        ratios.append(p.peak_jerk / j)
    assert max(ratios) == pytest.approx(1.0, rel=1e-12)
    assert p.duration == pytest.approx(quintic_min_time(dq, v, a, j), rel=1e-15)


@settings(derandomize=True, max_examples=100, deadline=None)
@given(q0s, moves, v_limits, a_limits, j_limits, stretch)
def test_stretched_properties(q0: float, dq: float, v: float, a: float, j: float,
                              k: float) -> None:
    T = max(plan_quintic(q0, q0 + dq, v, a, j_max=j).duration, 1e-3) * k
    p = plan_quintic(q0, q0 + dq, v, a, j_max=j, duration=T)
    assert p.duration == T
    assert_endpoints(p, j)
    assert_pieces_match(p, j, smooth_orders=4)
    assert_continuous(p, orders=3, j_max=j)  # one piece: trivially; kept for the contract
    assert_within_limits(p, v, a, j)
