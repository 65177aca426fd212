"""Synchronised multi-joint moves and their conversion to common-breakpoint pieces."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import armloop.host.model.trajectory.sync as sync
from armloop.host.model.arm import load_model
from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.pieces import polyval_derivs
from armloop.host.model.trajectory.sync import MERGE_TOL, plan_for_model, plan_joint_move
from armloop.host.model.trajectory.trapezoid import plan_trapezoid
from tests.support import SEED_ARM

PROFILES = ("trapezoid", "quintic", "scurve")


@pytest.fixture(scope="module")
def arm():
    return load_model(SEED_ARM)


def assert_pieces_equal_samples(traj, n: int = 801) -> None:
    """The common-breakpoint pieces sample like the per-joint profiles (1e-12 relative,
    plus one ulp of absolute time times the next derivative, as for single profiles)."""
    poly = traj.to_pieces()
    assert poly.duration == pytest.approx(traj.duration, rel=1e-12, abs=1e-300)
    T = max(traj.duration, 1e-3)
    breaks = poly.breaks
    t = np.linspace(-0.1 * T, 1.1 * T, n)
    away = np.min(np.abs(t[:, None] - breaks[None, :]), axis=1) > 1e-9 * max(T, 1.0)
    got, want = poly.sample(t), traj.sample(t)
    scale_q = max(1.0, float(np.max(np.abs(np.concatenate([traj.q0, traj.q1])))))
    sv = max(1.0, max(p.peak_velocity for p in traj.profiles))
    sa = max(1.0, max(p.peak_acceleration for p in traj.profiles))
    dt = 4.0 * np.finfo(float).eps * max(T, 1.0)
    np.testing.assert_allclose(got.q, want.q, rtol=0, atol=1e-12 * scale_q + dt * sv)
    np.testing.assert_allclose(got.qd, want.qd, rtol=0, atol=1e-12 * sv + dt * sa)
    np.testing.assert_allclose(got.qdd[away], want.qdd[away], rtol=0, atol=1e-11 * sa)


def test_seed_arm_trapezoid_sync(arm) -> None:
    # Shoulder 90°, elbow 30°: the shoulder is slowest; the elbow is stretched to match.
    q0, q1 = np.zeros(2), np.radians([90.0, 30.0])
    traj = plan_for_model(arm, q0, q1, "trapezoid")
    shoulder, elbow = traj.profiles
    assert traj.duration == shoulder.duration == pytest.approx(math.pi / 2 + 0.5, rel=1e-15)
    assert shoulder == plan_trapezoid(0.0, q1[0], 1.0, 2.0)  # the slowest is time-optimal
    assert elbow.duration == traj.duration
    # The elbow at A = 2 with lower cruise: v·T - v²/A = Δ.
    v = elbow.v_peak
    assert v * traj.duration - v * v / 2.0 == pytest.approx(q1[1], rel=1e-14)
    assert v < 1.0 and elbow.peak_acceleration == 2.0
    end = traj.sample(np.array([traj.duration]))
    np.testing.assert_allclose(end.q[0], q1, rtol=0, atol=1e-15)
    # Union of the breakpoints: 0, both joints' two interior breaks, T.
    b = traj.breaks()
    assert b.size == 6 and b[0] == 0.0 and b[-1] == traj.duration
    np.testing.assert_allclose(b[1:-1], sorted([0.5, shoulder.duration - 0.5, elbow.t_acc,
                                                traj.duration - elbow.t_acc]), atol=1e-15)
    poly = traj.to_pieces()
    assert len(poly.pieces) == 5 and poly.degree == 2 and poly.n_joints == 2
    assert_pieces_equal_samples(traj)


@pytest.mark.parametrize("profile", PROFILES)
def test_each_profile_synchronises(arm, profile: str) -> None:
    q0, q1 = np.radians([10.0, -40.0]), np.radians([-60.0, 45.0])
    traj = plan_for_model(arm, q0, q1, profile)
    assert traj.profile == profile
    assert all(p.duration == traj.duration for p in traj.profiles)
    assert all(p.name == profile for p in traj.profiles)
    assert_pieces_equal_samples(traj)
    degree = {"trapezoid": 2, "quintic": 5, "scurve": 3}[profile]
    assert traj.to_pieces().degree == degree


def test_identical_joints_share_breakpoints() -> None:
    # Same move on three joints: the union must not invent sub-intervals.
    traj = plan_joint_move([0, 0, 0], [1, 1, 1], 1.0, 2.0, 10.0, profile="scurve")
    assert len(traj.to_pieces().pieces) == 7


def test_near_duplicate_breaks_merge() -> None:
    # Two joints whose breakpoints differ by rounding only (different offsets, same move).
    traj = plan_joint_move([0.1, 1e3 + 0.1], [0.9, 1e3 + 0.9], 1.0, 2.0, profile="trapezoid")
    poly = traj.to_pieces()
    assert min(p.duration for p in poly.pieces) > MERGE_TOL
    assert abs(traj.profiles[1].t_acc - 0.5) > 0.0  # the rounding is there ...
    assert len(poly.pieces) == 3  # ... yet only accelerate, cruise, decelerate remain
    assert_pieces_equal_samples(traj)


def test_a_still_joint_holds() -> None:
    traj = plan_joint_move([0.0, 0.3], [1.0, 0.3], 1.0, 2.0, 10.0, profile="scurve")
    s = traj.sample(np.linspace(0, traj.duration, 50))
    assert np.all(s.q[:, 1] == 0.3) and not s.qd[:, 1].any()
    assert_pieces_equal_samples(traj)


def test_nothing_moves() -> None:
    traj = plan_joint_move([0.2, 0.3], [0.2, 0.3], 1.0, 2.0, profile="quintic")
    assert traj.duration == 0.0
    poly = traj.to_pieces()
    assert poly.duration == 0.0 and len(poly.pieces) == 1
    np.testing.assert_array_equal(poly.sample([0.0, 1.0]).q, [[0.2, 0.3], [0.2, 0.3]])


def test_requested_duration() -> None:
    traj = plan_joint_move([0, 0], [1, -2], 1.0, 2.0, profile="trapezoid", duration=5.0)
    assert traj.duration == 5.0 and all(p.duration == 5.0 for p in traj.profiles)
    with pytest.raises(PlanningError, match="joint 2 needs at least 2.5"):
        plan_joint_move([0, 0], [1, -2], 1.0, 2.0, profile="trapezoid", duration=2.0)


def test_user_errors(arm) -> None:
    with pytest.raises(PlanningError, match="same length"):
        plan_joint_move([0, 0], [1], 1.0, 2.0)
    with pytest.raises(PlanningError, match="v_max: expected 2 values"):
        plan_joint_move([0, 0], [1, 1], [1.0, 1.0, 1.0], 2.0)
    with pytest.raises(PlanningError, match="unknown profile"):
        plan_joint_move([0], [1], 1.0, 2.0, profile="linear")
    with pytest.raises(PlanningError, match="joint 1: this profile needs a jerk limit"):
        plan_joint_move([0], [1], 1.0, 2.0, profile="scurve")
    with pytest.raises(PlanningError, match="target pose: expected 2 joint values"):
        plan_for_model(arm, [0, 0], [0, 0, 0])


def test_limits_checked_before_planning(arm, monkeypatch) -> None:
    def must_not_plan(*args, **kwargs):
        raise AssertionError("planned a move outside the position limits")

    monkeypatch.setattr(sync, "plan_joint_move", must_not_plan)
    # The elbow's limit is ±150°.
    with pytest.raises(PlanningError, match="target pose: joint 'elbow' at 160.0000°"):
        plan_for_model(arm, [0.0, 0.0], np.radians([0.0, 160.0]))
    with pytest.raises(PlanningError, match="start pose: joint 'shoulder'"):
        plan_for_model(arm, np.radians([-130.0, 0.0]), [0.0, 0.0])


# ----------------------------------------------------------------------------- properties

joint_counts = st.integers(1, 6)


@st.composite
def joint_moves(draw):
    n = draw(joint_counts)
    floats = lambda lo, hi: st.lists(st.floats(lo, hi), min_size=n, max_size=n)  # noqa: E731
    q0 = draw(floats(-3.0, 3.0))
    dq = draw(st.lists(st.one_of(st.just(0.0), st.floats(-6.0, 6.0)), min_size=n, max_size=n))
    v, a, j = draw(floats(0.05, 20.0)), draw(floats(0.05, 200.0)), draw(floats(0.5, 5000.0))
    profile = draw(st.sampled_from(PROFILES))
    return np.array(q0), np.array(q0) + np.array(dq), np.array(v), np.array(a), np.array(j), \
        profile


@settings(derandomize=True, max_examples=120, deadline=None)
@given(joint_moves())
def test_sync_properties(case) -> None:
    q0, q1, v, a, j, profile = case
    traj = plan_joint_move(q0, q1, v, a, j, profile=profile)
    fastest = [plan_joint_move(q0[k:k + 1], q1[k:k + 1], v[k], a[k], j[k], profile=profile)
               for k in range(q0.size)]
    # The slowest joint sets the duration; everyone starts and arrives together.
    assert traj.duration == max(f.duration for f in fastest)
    assert all(p.duration == traj.duration for p in traj.profiles)
    t = np.concatenate([np.linspace(0.0, traj.duration, 1001), traj.breaks()])
    s = traj.sample(t)
    # Never exceeding a limit (1e-9 relative), exact endpoints (1e-12 relative).
    assert np.all(np.abs(s.qd) <= v * (1 + 1e-9))
    assert np.all(np.abs(s.qdd) <= a * (1 + 1e-9))
    if profile == "scurve":
        assert np.all(np.abs(s.qddd) <= j * (1 + 1e-9))
    if profile == "quintic":
        assert all(p.peak_jerk <= jk * (1 + 1e-12) for p, jk in zip(traj.profiles, j,
                                                                     strict=True))
    end = traj.to_pieces().pieces[-1]
    q_end = polyval_derivs(end.coeffs, np.array([end.duration]), 0)[:, 0]
    scale = np.maximum(1.0, np.maximum(np.abs(q0), np.abs(q1)))
    assert np.all(np.abs(q_end - q1) <= 1e-12 * scale)
    assert_pieces_equal_samples(traj)
    # Continuity across the common breakpoints: q and qd (and qdd when smooth).
    poly = traj.to_pieces()
    orders = 2 if profile == "trapezoid" else 3
    sv = max(1.0, float(np.max(v)))
    sa = max(1.0, float(np.max(a)))
    for p0, p1 in zip(poly.pieces[:-1], poly.pieces[1:], strict=True):
        for k, sc in zip(range(orders), (float(np.max(scale)), sv, sa), strict=False):
            e = polyval_derivs(p0.coeffs, np.array([p0.duration]), k)[:, 0]
            b = polyval_derivs(p1.coeffs, np.array([0.0]), k)[:, 0]
            assert np.all(np.abs(e - b) <= 1e-9 * sc)
