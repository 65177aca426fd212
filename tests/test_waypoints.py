"""Waypoint sequences: stop at every pose, dwell, one piecewise trajectory."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import armloop.host.model.trajectory.waypoints as waypoints
from armloop.host.model.arm import load_model
from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.pieces import polyval_derivs
from armloop.host.model.trajectory.sync import plan_joint_move
from armloop.host.model.trajectory.waypoints import plan_waypoints, plan_waypoints_for_model
from tests.support import SEED_ARM

POSES = np.radians([[0.0, 0.0], [90.0, 30.0], [45.0, -60.0], [45.0, -60.0], [-30.0, 0.0]])


@pytest.fixture(scope="module")
def arm():
    return load_model(SEED_ARM)


def assert_stops_at_every_pose(plan, poses: np.ndarray) -> None:
    s = plan.trajectory.sample(np.concatenate([plan.arrivals, plan.departures]))
    m = len(poses)
    np.testing.assert_allclose(s.q[:m], poses, rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.q[m:], poses, rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.qd, 0.0, atol=1e-12)


@pytest.mark.parametrize("profile", ["trapezoid", "quintic", "scurve"])
def test_seed_arm_sequence(arm, profile: str) -> None:
    plan = plan_waypoints_for_model(arm, POSES, profile, dwell=0.25)
    moves = [plan_joint_move(a, b, arm.v_max, arm.a_max, arm.j_max, profile=profile)
             for a, b in zip(POSES[:-1], POSES[1:], strict=True)]
    # Each move is the synchronised move on its own; dwells only at intermediate poses.
    assert [m.duration for m in plan.moves] == [m.duration for m in moves]
    n_dwell = len(POSES) - 2
    assert plan.duration == pytest.approx(sum(m.duration for m in moves) + 0.25 * n_dwell,
                                          rel=1e-14)
    assert plan.moves[2].duration == 0.0  # the repeated pose: a zero-length move
    assert_stops_at_every_pose(plan, POSES)
    # Segments run back to back, separated by the dwells.
    assert plan.arrivals[0] == 0.0 and plan.departures[-1] == plan.arrivals[-1]
    for i, (start, end) in enumerate(plan.segments):
        assert start == plan.departures[i] and end == plan.arrivals[i + 1]
        assert end - start == pytest.approx(plan.moves[i].duration, abs=1e-15)
    np.testing.assert_allclose(plan.departures[1:-1] - plan.arrivals[1:-1], 0.25, atol=1e-14)
    # The pose is held through each dwell.
    t = np.linspace(plan.arrivals[1], plan.departures[1], 20)
    s = plan.trajectory.sample(t)
    np.testing.assert_allclose(s.q, np.tile(POSES[1], (20, 1)), rtol=0, atol=1e-12)
    assert np.all(s.qd == 0.0)
    # The pieces chain continuously (q, qd) across every boundary, moves and dwells alike.
    pcs = plan.trajectory.pieces
    for p0, p1 in zip(pcs[:-1], pcs[1:], strict=True):
        for k in range(2):
            e = polyval_derivs(p0.coeffs, np.array([p0.duration]), k)[:, 0]
            b = polyval_derivs(p1.coeffs, np.array([0.0]), k)[:, 0]
            np.testing.assert_allclose(e, b, rtol=0, atol=1e-9)
    assert set(np.round(plan.boundaries, 12)) == set(
        np.round(np.concatenate([plan.arrivals, plan.departures]), 12))


def test_dwell_per_pose() -> None:
    poses = [[0.0], [1.0], [0.0]]
    plan = plan_waypoints(poses, 1.0, 2.0, dwell=[0.5, 0.0, 2.0])
    # Each 1 rad move at V 1, A 2 takes 1/1 + 1/2 = 1.5 s.
    np.testing.assert_allclose(plan.arrivals, [0.0, 2.0, 3.5], atol=1e-15)
    np.testing.assert_allclose(plan.departures, [0.5, 2.0, 5.5], atol=1e-15)
    assert plan.duration == pytest.approx(5.5, rel=1e-15)
    # Held at the start, then the final pose held after arriving.
    assert plan.trajectory.sample([0.25]).q[0, 0] == 0.0
    assert plan.trajectory.sample([1.25]).q[0, 0] == pytest.approx(0.5, abs=1e-15)
    assert plan.trajectory.sample([4.5]).q[0, 0] == pytest.approx(0.0, abs=1e-15)


def test_all_poses_equal() -> None:
    plan = plan_waypoints([[0.1, 0.2], [0.1, 0.2]], 1.0, 1.0)
    assert plan.duration == 0.0 and len(plan.trajectory.pieces) == 1
    np.testing.assert_array_equal(plan.trajectory.sample([0.0]).q, [[0.1, 0.2]])


def test_every_waypoint_checked_before_planning(arm, monkeypatch) -> None:
    def must_not_plan(*args, **kwargs):
        raise AssertionError("planned before every waypoint was checked")

    monkeypatch.setattr(waypoints, "plan_joint_move", must_not_plan)
    bad = POSES.copy()
    bad[3, 1] = np.radians(-151.0)  # past the elbow's -150°
    with pytest.raises(PlanningError, match="waypoint 3: joint 'elbow' at -151.0000°"):
        plan_waypoints_for_model(arm, bad)


@pytest.mark.parametrize("poses, kwargs, match", [
    ([[0.0, 0.0]], {}, "at least two waypoints"),
    ([[0.0, 0.0], [1.0]], {}, "same number of joints"),
    ([[0.0], [float("inf")]], {}, "finite"),
    ([[0.0], [1.0], [2.0]], {"dwell": [1.0, 2.0]}, "one per waypoint"),
    ([[0.0], [1.0]], {"dwell": -1.0}, ">= 0"),
    ([[0.0], [1.0]], {"profile": "scurve"}, "move from waypoint 0 to 1: joint 1: .*jerk"),
])
def test_user_errors(poses, kwargs, match: str) -> None:
    with pytest.raises(PlanningError, match=match):
        plan_waypoints(poses, 1.0, 2.0, **kwargs)


def test_model_pose_width(arm) -> None:
    with pytest.raises(PlanningError, match="expected 2 joint values each"):
        plan_waypoints_for_model(arm, [[0.0], [1.0]])


@settings(derandomize=True, max_examples=60, deadline=None)
@given(
    st.integers(1, 4).flatmap(lambda n: st.lists(
        st.lists(st.floats(-2.0, 2.0), min_size=n, max_size=n), min_size=2, max_size=5)),
    st.sampled_from(["trapezoid", "quintic", "scurve"]),
    st.one_of(st.just(0.0), st.floats(0.0, 1.0)),
)
def test_waypoint_properties(poses, profile: str, dwell: float) -> None:
    poses = np.array(poses)
    plan = plan_waypoints(poses, 1.5, 3.0, 20.0, profile=profile, dwell=dwell)
    assert_stops_at_every_pose(plan, poses)
    assert np.all(np.diff(plan.arrivals) >= 0.0)
    s = plan.trajectory.sample(np.linspace(0.0, plan.duration, 1500))
    assert np.all(np.abs(s.qd) <= 1.5 * (1 + 1e-9))
    assert np.all(np.abs(s.qdd) <= 3.0 * (1 + 1e-9))
    assert plan.duration == pytest.approx(
        sum(m.duration for m in plan.moves) + dwell * (len(poses) - 2), rel=1e-12, abs=1e-15)
