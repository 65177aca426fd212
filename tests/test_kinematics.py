"""Forward kinematics, Jacobian, analytic 2-link IK (both elbows) and DLS IK."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.host.app.seedcheck import all_figures, run_all
from armloop.host.model.errors import PlanningError
from armloop.host.model.kinematics import (
    forward,
    ik_dls,
    ik_two_link,
    ik_two_link_both,
    ik_two_link_nearest,
    jacobian,
    joint_positions,
    manipulability,
    singular_values,
    wrap_near,
)

L = np.array([0.20, 0.15])

# ----------------------------------------------------------------------------- known cases

KNOWN_FK = [
    # (q1°, q2°) → (x, y) m, by hand
    ((0.0, 0.0), (0.35, 0.0)),
    ((90.0, 0.0), (0.0, 0.35)),
    ((0.0, 90.0), (0.20, 0.15)),
    ((90.0, -90.0), (0.15, 0.20)),
    ((180.0, 180.0), (-0.05, 0.0)),
    ((30.0, 45.0), (0.212028, 0.244889)),  # the seed's start pose
    ((-30.0, 45.0), (0.318094, -0.061177)),  # the seed's end pose
    ((0.0, 45.0), (0.306066, 0.106066)),  # the seed's joint-space midpoint
]


@pytest.mark.parametrize("q_deg, xy", KNOWN_FK)
def test_forward_known_poses(q_deg, xy):
    p = forward(L, np.radians(q_deg))
    assert p.shape == (2,)
    np.testing.assert_allclose(p, xy, atol=5e-7)  # the seed prints 6 decimals


def test_forward_vectorised_matches_single_poses():
    qs = np.radians([q for q, _ in KNOWN_FK])
    many = forward(L, qs)
    assert many.shape == (len(KNOWN_FK), 2)
    for q, p in zip(qs, many, strict=True):
        np.testing.assert_array_equal(p, forward(L, q))


def test_joint_positions_base_elbow_tip():
    pts = joint_positions(L, np.radians([0.0, 90.0]))
    np.testing.assert_allclose(pts, [[0, 0], [0.20, 0], [0.20, 0.15]], atol=1e-15)
    many = joint_positions(np.array([0.1, 0.2, 0.3]), np.zeros((4, 3)))
    assert many.shape == (4, 4, 2)
    np.testing.assert_allclose(many[2, :, 0], [0, 0.1, 0.3, 0.6])


def test_jacobian_known_pose():
    # stretched along +x: both joints move the tip straight up, by their lever arms
    np.testing.assert_allclose(jacobian(L, [0.0, 0.0]), [[0, 0], [0.35, 0.15]], atol=1e-15)
    assert manipulability(L, [0.0, 0.0]) == pytest.approx(0.0, abs=1e-15)
    q2 = math.radians(45.0)
    assert manipulability(L, [0.3, q2]) == pytest.approx(0.20 * 0.15 * math.sin(q2), rel=1e-12)


def test_forward_rejects_wrong_joint_count():
    with pytest.raises(ValueError):
        forward(L, [0.0, 0.0, 0.0])


# ----------------------------------------------------------------------------- 2-link IK


def test_ik_branches_sign_convention():
    p = np.array([0.30, 0.10])
    down, up = ik_two_link(L, p, "down"), ik_two_link(L, p, "up")
    assert down[1] > 0 > up[1]
    assert down[1] == pytest.approx(-up[1], abs=1e-15)
    # tip to the right of the base: the "up" elbow is above the base→tip line
    elbow_up = joint_positions(L, up)[1]
    elbow_down = joint_positions(L, down)[1]
    line_y = lambda x: p[1] / p[0] * x  # noqa: E731
    assert elbow_up[1] > line_y(elbow_up[0])
    assert elbow_down[1] < line_y(elbow_down[0])


def test_ik_seed_poses_exact():
    for q_deg in [(30.0, 45.0), (-30.0, 45.0), (0.0, 45.0)]:
        q = np.radians(q_deg)
        np.testing.assert_allclose(ik_two_link(L, forward(L, q), "down"), q, atol=1e-12)


def test_ik_full_stretch_and_boundary_rounding():
    # At the stretched pose q2 ≈ sqrt(2 (1 − cos q2)): a rounding error of ~1e-16 in the
    # reach becomes ~1e-8 rad in q2 — the IK is ill-conditioned there, hence 1e-7.
    np.testing.assert_allclose(ik_two_link(L, [0.35, 0.0], "up"), [0.0, 0.0], atol=1e-7)
    # a hair beyond the reach by rounding is still the stretched pose
    q = ik_two_link(L, [0.35 * (1 + 1e-13), 0.0])
    np.testing.assert_allclose(q, [0.0, 0.0], atol=1e-7)
    # folded: q2 = ±180°
    assert abs(ik_two_link(L, [0.05, 0.0], "down")[1]) == pytest.approx(math.pi, abs=1e-7)


@pytest.mark.parametrize("p, word", [((0.40, 0.0), "beyond"), ((0.0, 0.3501), "beyond"),
                                     ((0.02, 0.0), "inside")])
def test_ik_unreachable_names_point_and_reach(p, word):
    with pytest.raises(PlanningError) as exc:
        ik_two_link(L, p)
    msg = str(exc.value)
    assert word in msg and "0.350000" in msg and f"{p[0]:.6f}" in msg


def test_ik_nearest_keeps_the_branch_of_the_previous_pose():
    p = np.array([0.25, 0.1])
    both = ik_two_link_both(L, p)
    for q in both.values():
        np.testing.assert_allclose(ik_two_link_nearest(L, p, q + 0.01), q, atol=1e-12)


def test_wrap_near():
    np.testing.assert_allclose(wrap_near([3.0 * math.pi - 0.1], [math.pi]), [math.pi - 0.1])
    np.testing.assert_allclose(wrap_near([0.1], [2 * math.pi]), [2 * math.pi + 0.1])


reachable_2link = st.tuples(
    st.floats(0.051, 0.349), st.floats(-math.pi, math.pi)
).map(lambda ra: np.array([ra[0] * math.cos(ra[1]), ra[0] * math.sin(ra[1])]))


@settings(derandomize=True, max_examples=300, deadline=None)
@given(reachable_2link, st.sampled_from(["up", "down"]))
def test_fk_of_ik_is_identity(p, elbow):
    q = ik_two_link(L, p, elbow)
    np.testing.assert_allclose(forward(L, q), p, atol=1e-12)
    assert (q[1] >= 0) if elbow == "down" else (q[1] <= 0)


@settings(derandomize=True, max_examples=200, deadline=None)
@given(st.lists(st.floats(-math.pi, math.pi), min_size=2, max_size=2))
def test_ik_of_fk_recovers_the_pose_on_its_branch(qs):
    q = np.array(qs)
    if abs(math.sin(q[1])) < 1e-3:  # branches coincide at the stretched/folded poses
        return
    elbow = "down" if q[1] > 0 else "up"
    q_back = ik_two_link(L, forward(L, q), elbow)
    np.testing.assert_allclose(wrap_near(q_back, q), q, atol=1e-9)


# ----------------------------------------------------------------------------- Jacobian


@settings(derandomize=True, max_examples=150, deadline=None)
@given(st.integers(1, 6).flatmap(lambda n: st.tuples(
    st.lists(st.floats(0.05, 0.4), min_size=n, max_size=n),
    st.lists(st.floats(-math.pi, math.pi), min_size=n, max_size=n))))
def test_jacobian_equals_finite_differences(case):
    lengths, q = np.array(case[0]), np.array(case[1])
    jac = jacobian(lengths, q)
    h = 1e-6
    fd = np.empty_like(jac)
    for i in range(q.size):
        e = np.zeros(q.size)
        e[i] = h
        fd[:, i] = (forward(lengths, q + e) - forward(lengths, q - e)) / (2 * h)
    # central differences: error ~ h²·|p'''|/6 <= 1e-12 · reach — 1e-9 is generous
    np.testing.assert_allclose(jac, fd, atol=1e-9)
    sv = singular_values(lengths, q)
    assert sv[0] >= sv[1] >= 0


def test_jacobian_vectorised():
    qs = np.random.default_rng(3).uniform(-3, 3, (5, 3))
    lengths = np.array([0.2, 0.1, 0.05])
    many = jacobian(lengths, qs)
    assert many.shape == (5, 2, 3)
    for q, jac in zip(qs, many, strict=True):
        np.testing.assert_array_equal(jac, jacobian(lengths, q))


# ----------------------------------------------------------------------------- DLS IK


@settings(derandomize=True, max_examples=120, deadline=None)
@given(st.integers(3, 6).flatmap(lambda n: st.tuples(
    st.lists(st.floats(0.05, 0.3), min_size=n, max_size=n),
    st.lists(st.floats(-math.pi, math.pi), min_size=n, max_size=n),
    st.lists(st.floats(-math.pi, math.pi), min_size=n, max_size=n))))
def test_dls_converges_on_reachable_targets(case):
    lengths, q_true, q_seed = (np.array(c) for c in case)
    target = forward(lengths, q_true)
    res = ik_dls(lengths, target, q_seed)
    assert res.residual <= 1e-10
    np.testing.assert_allclose(forward(lengths, res.q), target, atol=1e-10)
    assert res.iterations <= 200


def test_dls_from_a_nearby_seed_stays_near_it():
    lengths = np.array([0.2, 0.15, 0.1])
    q0 = np.array([0.3, 0.4, 0.5])
    p = forward(lengths, q0) + np.array([1e-3, -5e-4])
    res = ik_dls(lengths, p, q0)
    assert float(np.max(np.abs(res.q - q0))) < 0.02  # ~1 mm of tip motion at ~0.1 m/rad


def test_dls_respects_joint_limits_using_redundancy():
    lengths = np.array([0.2, 0.15, 0.1])
    q_min, q_max = np.radians([-90, -10, -10]), np.radians([90, 10, 10])
    target = forward(lengths, np.radians([20.0, 5.0, 5.0]))
    res = ik_dls(lengths, target, np.zeros(3), q_min=q_min, q_max=q_max)
    assert np.all(res.q >= q_min) and np.all(res.q <= q_max)
    np.testing.assert_allclose(forward(lengths, res.q), target, atol=1e-10)


def test_dls_reports_a_target_blocked_by_limits():
    lengths = np.array([0.2, 0.15, 0.1])
    q_min, q_max = np.radians([-10, -10, -10]), np.radians([10, 10, 10])
    target = np.array([0.0, 0.3])  # reachable, but needs the shoulder near 90°
    with pytest.raises(PlanningError, match="did not converge.*joint limits"):
        ik_dls(lengths, target, np.zeros(3), q_min=q_min, q_max=q_max)


def test_dls_unreachable_target():
    with pytest.raises(PlanningError, match="beyond the arm's reach"):
        ik_dls(np.array([0.2, 0.15, 0.1]), [0.5, 0.0], np.zeros(3))


def test_dls_null_space_reference_reaches_that_pose():
    lengths = np.array([0.2, 0.15, 0.1])
    q_ref = np.array([0.2, 0.6, -0.4])
    res = ik_dls(lengths, forward(lengths, q_ref), q_ref + np.array([0.1, -0.2, 0.15]),
                 q_ref=q_ref)
    np.testing.assert_allclose(res.q, q_ref, atol=1e-6)


# ----------------------------------------------------------------------------- seed figures


def test_every_kinematics_seed_figure_passes():
    ids = [f.id for f in all_figures() if f.id.startswith("kinematics.")]
    assert len(ids) >= 15
    results = [r for r in run_all() if r.figure.startswith("kinematics.")]
    failed = [(r.figure, r.value, r.seed) for r in results if not r.ok]
    assert not failed
