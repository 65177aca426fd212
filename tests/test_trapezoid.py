"""Trapezoidal profile: the seed's figures, the triangular branch, stretching, properties.

Also home of the profile checks shared by the other trajectory tests, and of the test
that every registered trajectory seed figure passes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import armloop.host.app.seedcheck.trajectory  # noqa: F401  (registers the figures)
from armloop.host.app.seedcheck import _REGISTRY
from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial, polyval_derivs
from armloop.host.model.trajectory.profile import Profile, plan_profile, profile_names
from armloop.host.model.trajectory.trapezoid import plan_trapezoid

DQ90 = math.radians(90.0)

# ----------------------------------------------------------------------------- shared checks

# Strategies over a realistic range: moves up to 10 rad either way (or none), limits over
# three to four decades.
q0s = st.floats(-3.0, 3.0)
moves = st.one_of(st.just(0.0), st.floats(1e-6, 10.0), st.floats(-10.0, -1e-6))
v_limits = st.floats(0.05, 20.0)
a_limits = st.floats(0.05, 200.0)
j_limits = st.floats(0.5, 5000.0)
stretch = st.floats(1.0, 5.0)


def as_poly(p: Profile) -> PiecewisePolynomial:
    pcs = p.pieces()
    if not pcs:
        return PiecewisePolynomial([FloatPiece(0.0, np.array([[p.q0]]))])
    return PiecewisePolynomial([FloatPiece(d, c[None, :]) for d, c in pcs])


def scales(p: Profile, j_max: float = 1.0) -> tuple[float, float, float, float]:
    """Magnitudes to make the tolerances of q, qd, qdd, qddd relative."""
    q = max(1.0, abs(p.q0), abs(p.q1))
    return q, max(1.0, p.peak_velocity), max(1.0, p.peak_acceleration), max(1.0, j_max)


def sample_grid(p: Profile, n: int = 601) -> np.ndarray:
    T = max(p.duration, 1e-3)
    return np.linspace(-0.1 * T, 1.1 * T, n)


def assert_pieces_match(p: Profile, j_max: float = 1.0, smooth_orders: int = 2) -> None:
    """Sampling the pieces equals sampling the profile to 1e-12 (relative).

    Absolute time carries one rounding of t (an ulp of T) into the local time of a
    piece, which moves derivative k by up to that times derivative k+1: that term is
    added to the tolerance. Orders below ``smooth_orders`` are continuous and compared
    everywhere; higher orders step at breakpoints, where either side is a valid value,
    so they are compared only away from the breaks.
    """
    t = np.concatenate([sample_grid(p), p.breaks(), [p.duration]])
    poly = as_poly(p).sample(t)
    prof = p.sample(t)
    away = np.min(np.abs(t[:, None] - p.breaks()[None, :]), axis=1) > 1e-9 * max(p.duration, 1)
    sc = (*scales(p, j_max), 0.0)
    dt = 4.0 * np.finfo(float).eps * max(p.duration, 1.0)
    for k, got in enumerate((poly.q, poly.qd, poly.qdd, poly.qddd)):
        sel = slice(None) if k < smooth_orders else away
        tol = 1e-12 * sc[k] + dt * sc[k + 1]
        np.testing.assert_allclose(got[sel, 0], prof[k][sel], rtol=0, atol=tol,
                                   err_msg=f"derivative {k}")


def assert_endpoints(p: Profile, j_max: float = 1.0) -> None:
    """Starts at q0 and ends at q1 at rest (1e-12 relative)."""
    sq, sv, sa, _ = scales(p, j_max)
    pcs = p.pieces()
    if not pcs:
        assert p.duration == 0.0 and p.q0 == p.q1
        return
    first, last = pcs[0], pcs[-1]
    assert abs(first[1][0] - p.q0) <= 1e-12 * sq
    assert abs(first[1][1]) <= 1e-12 * sv
    end = [polyval_derivs(last[1][None, :], np.array([last[0]]), k)[0, 0] for k in range(3)]
    assert abs(end[0] - p.q1) <= 1e-12 * sq
    assert abs(end[1]) <= 1e-12 * sv
    q, qd, _, _ = p.sample(np.array([0.0, p.duration, p.duration + 1.0]))
    assert abs(q[0] - p.q0) <= 1e-12 * sq and abs(q[1] - p.q1) <= 1e-12 * sq
    assert q[2] == p.q1 and qd[2] == 0.0
    assert math.isclose(sum(d for d, _ in pcs), p.duration, rel_tol=1e-12, abs_tol=1e-300)


def assert_continuous(p: Profile, orders: int, j_max: float = 1.0) -> None:
    """Derivatives 0 .. orders-1 agree across every piece boundary (1e-9 relative)."""
    pcs = p.pieces()
    sc = scales(p, j_max)
    for (d0, c0), (_, c1) in zip(pcs[:-1], pcs[1:], strict=True):
        for k in range(orders):
            end = polyval_derivs(c0[None, :], np.array([d0]), k)[0, 0]
            start = polyval_derivs(c1[None, :], np.array([0.0]), k)[0, 0]
            assert abs(end - start) <= 1e-9 * sc[k], (k, end, start)


def assert_within_limits(p: Profile, v_max: float, a_max: float,
                         j_max: float | None = None) -> None:
    """|qd|, |qdd| (and |qddd|) never exceed the limits, 1e-9 relative, on a dense grid."""
    t = np.concatenate([np.linspace(0.0, p.duration, 2001), p.breaks()])
    _, qd, qdd, qddd = p.sample(t)
    assert np.max(np.abs(qd)) <= v_max * (1 + 1e-9)
    assert np.max(np.abs(qdd)) <= a_max * (1 + 1e-9)
    if j_max is not None:
        assert np.max(np.abs(qddd)) <= j_max * (1 + 1e-9)


def assert_monotonic(p: Profile) -> None:
    """A rest-to-rest move never overshoots: velocity keeps the sign of the move."""
    _, qd, _, _ = p.sample(np.linspace(0.0, p.duration, 1001))
    assert np.all(qd * math.copysign(1.0, p.distance) >= -1e-12 * max(1.0, p.peak_velocity))


# ----------------------------------------------------------------------------- known cases


def test_seed_90_degree_move() -> None:
    p = plan_trapezoid(0.0, DQ90, 1.0, 2.0)
    assert p.t_acc == 0.5 and p.t_decel == 0.5
    assert p.t_cruise == pytest.approx(DQ90 - 0.5, abs=1e-15)
    assert p.duration == pytest.approx(DQ90 + 0.5, abs=1e-15)
    assert not p.triangular and p.v_peak == 1.0
    t = np.array([0.0, 0.25, 0.5, 1.0, 1.5708, 2.0708])
    q, v, _, _ = p.sample(t)
    np.testing.assert_allclose(np.degrees(q), [0.0, 3.5810, 14.3239, 42.9718, 75.6763, 90.0],
                               atol=0.5e-4)
    np.testing.assert_allclose(v, [0.0, 0.5, 1.0, 1.0, 0.99999, 0.0], atol=0.5e-5)
    # The pieces: accelerate, cruise, decelerate; exact coefficients.
    (d1, c1), (d2, c2), (d3, c3) = p.pieces()
    assert (d1, d3) == (0.5, 0.5)
    np.testing.assert_allclose(c1, [0.0, 0.0, 1.0], atol=0)
    np.testing.assert_allclose(c2, [0.25, 1.0, 0.0], atol=0)
    np.testing.assert_allclose(c3, [DQ90 - 0.25, 1.0, -1.0], atol=1e-15)


def test_short_move_is_triangular() -> None:
    p = plan_trapezoid(0.0, 0.2, 1.0, 2.0)
    assert p.triangular and p.t_cruise == 0.0
    assert p.v_peak == pytest.approx(math.sqrt(0.4), rel=1e-15)
    assert p.duration == pytest.approx(2.0 * math.sqrt(0.4) / 2.0, rel=1e-15)
    assert round(p.v_peak, 4) == 0.6325 and round(p.duration, 4) == 0.6325
    assert len(p.pieces()) == 2  # the zero-length cruise is omitted
    q, v, _, _ = p.sample(np.linspace(0, p.duration, 1001))
    assert np.max(q) <= 0.2 + 1e-15  # no overshoot on short moves
    assert np.max(v) <= p.v_peak


def test_boundary_between_triangle_and_trapezoid() -> None:
    # D = V²/A exactly: V is reached at the midpoint, no cruise.
    p = plan_trapezoid(0.0, 0.5, 1.0, 2.0)
    assert p.v_peak == pytest.approx(1.0, rel=1e-15) and p.t_cruise == 0.0
    assert p.duration == pytest.approx(1.0, rel=1e-15)


def test_negative_move_mirrors_positive() -> None:
    a = plan_trapezoid(0.3, 1.3, 0.7, 1.5)
    b = plan_trapezoid(0.3, -0.7, 0.7, 1.5)
    assert a.duration == b.duration
    t = np.linspace(0, a.duration, 101)
    qa, va, aa, _ = a.sample(t)
    qb, vb, ab, _ = b.sample(t)
    np.testing.assert_allclose(qa - 0.3, 0.3 - qb, atol=1e-15)
    np.testing.assert_allclose(va, -vb, atol=0)
    np.testing.assert_allclose(aa, -ab, atol=0)


def test_stretched_closed_form() -> None:
    # 1 rad in 3 s at A = 2: v = 2·1/(3 + √(9 - 2)), t_acc = v/2.
    p = plan_trapezoid(0.0, 1.0, 1.0, 2.0, duration=3.0)
    v = 2.0 / (3.0 + math.sqrt(7.0))
    assert p.duration == 3.0
    assert p.v_peak == pytest.approx(v, rel=1e-15)
    assert p.t_acc == pytest.approx(v / 2.0, rel=1e-15)
    assert p.sample(np.array([3.0]))[0][0] == pytest.approx(1.0, abs=1e-15)


def test_stretch_to_the_optimum_is_the_optimum() -> None:
    opt = plan_trapezoid(0.0, DQ90, 1.0, 2.0)
    same = plan_trapezoid(0.0, DQ90, 1.0, 2.0, duration=opt.duration)
    assert same == opt


def test_zero_length_moves() -> None:
    p = plan_trapezoid(0.4, 0.4, 1.0, 2.0)
    assert p.duration == 0.0 and p.pieces() == []
    q, v, a, j = p.sample(np.array([-1.0, 0.0, 1.0]))
    assert np.all(q == 0.4) and not (v.any() or a.any() or j.any())
    held = plan_trapezoid(0.4, 0.4, 1.0, 2.0, duration=1.5)
    (d, c), = held.pieces()
    assert d == 1.5 and np.array_equal(c, [0.4, 0.0, 0.0])


@pytest.mark.parametrize("kwargs, match", [
    ({"duration": 2.0}, "shorter than the fastest possible"),
    ({"v_max": 0.0}, "v_max must be > 0"),
    ({"a_max": -1.0}, "a_max must be > 0"),
    ({"q1": float("nan")}, "q1 must be finite"),
    ({"duration": -1.0}, "duration must be >= 0"),
])
def test_user_errors(kwargs: dict, match: str) -> None:
    args = {"q0": 0.0, "q1": DQ90, "v_max": 1.0, "a_max": 2.0} | kwargs
    with pytest.raises(PlanningError, match=match):
        plan_trapezoid(**args)


def test_registry() -> None:
    assert {"trapezoid", "quintic", "scurve"} <= set(profile_names())
    p = plan_profile("trapezoid", 0.0, DQ90, 1.0, 2.0)
    assert p == plan_trapezoid(0.0, DQ90, 1.0, 2.0)
    with pytest.raises(PlanningError, match="unknown profile 'cubic'"):
        plan_profile("cubic", 0.0, 1.0, 1.0, 1.0)


# ----------------------------------------------------------------------------- properties


def max_distance(T: float, v_max: float, a_max: float) -> float:
    """Farthest any rest-to-rest motion within |v| <= V, |a| <= A gets in time T.

    Bang-bang at A up to v = min(V, A·T/2), then cruise: distance v·(T - v/A).
    """
    v = min(v_max, a_max * T / 2.0)
    return v * (T - v / a_max)


@settings(derandomize=True, max_examples=150, deadline=None)
@given(q0s, moves, v_limits, a_limits)
def test_time_optimal_properties(q0: float, dq: float, v: float, a: float) -> None:
    p = plan_trapezoid(q0, q0 + dq, v, a)
    q1 = q0 + dq
    assert_endpoints(p)
    assert_pieces_match(p, smooth_orders=2)
    assert_continuous(p, orders=2)
    assert_within_limits(p, v, a)
    assert_monotonic(p)
    d = abs(q1 - q0)
    if d == 0.0:
        assert p.duration == 0.0
        return
    # Every accelerating piece saturates A; V binds or there is no cruise.
    for dur, c in p.pieces():
        assert abs(2.0 * c[2]) in (0.0, a) and dur > 0.0
    assert p.v_peak == v or p.t_cruise == 0.0
    # No shorter profile exists: the farthest reach in this time is exactly the move,
    # and a slightly shorter time falls short of it.
    assert max_distance(p.duration, v, a) == pytest.approx(d, rel=1e-9)
    assert max_distance(p.duration * (1 - 1e-6), v, a) < d


@settings(derandomize=True, max_examples=100, deadline=None)
@given(v_limits, a_limits, st.floats(0.5, 2.0))
def test_near_the_triangle_boundary(v: float, a: float, r: float) -> None:
    d = r * v * v / a  # around the distance where V starts to be reached
    p = plan_trapezoid(0.0, d, v, a)
    assert_within_limits(p, v, a)
    assert p.triangular == (d <= v * v / a)
    assert max_distance(p.duration, v, a) == pytest.approx(d, rel=1e-9)
    assert max_distance(p.duration * (1 - 1e-6), v, a) < d


@settings(derandomize=True, max_examples=150, deadline=None)
@given(q0s, moves, v_limits, a_limits, stretch)
def test_stretched_properties(q0: float, dq: float, v: float, a: float, k: float) -> None:
    opt = plan_trapezoid(q0, q0 + dq, v, a)
    T = max(opt.duration, 1e-3) * k
    p = plan_trapezoid(q0, q0 + dq, v, a, duration=T)
    assert p.duration == T
    assert_endpoints(p)
    assert_pieces_match(p)
    assert_continuous(p, orders=2)
    assert_within_limits(p, v, a)
    assert_monotonic(p)
    if dq != 0.0:
        assert p.peak_acceleration == a  # stretched at the same A, lower cruise
    with pytest.raises(PlanningError):
        plan_trapezoid(q0, q0 + dq, v, a, duration=opt.duration * (1 - 1e-9) - 1e-12)


# ----------------------------------------------------------------------------- seed figures

TRAJECTORY_FIGURES = [
    f for f in _REGISTRY.values() if f.compute.__module__ == "armloop.host.app.seedcheck.trajectory"
]


def test_trajectory_figures_registered() -> None:
    ids = {f.id for f in TRAJECTORY_FIGURES}
    assert len(ids) >= 50
    for required in ("trapezoid.total_time", "trapezoid.table.q@0.25", "quintic.coef.a3",
                     "compare.quintic_peak_v_same_time", "quintic.peak_a_tau1"):
        assert required in ids


@pytest.mark.parametrize("fig", TRAJECTORY_FIGURES, ids=lambda f: f.id)
def test_trajectory_seed_figure(fig) -> None:
    value = fig.compute()
    assert abs(value - fig.seed) <= fig.tolerance, f"{fig.id}: {value} vs seed {fig.seed}"
