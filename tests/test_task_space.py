"""Task-space straight lines: on the line, within the limits, no elbow flip, clear errors."""

from __future__ import annotations

import copy
import math
import tomllib
from types import SimpleNamespace

import numpy as np
import pytest

from armloop.host.app.seedcheck.kinematics import midpoint_distance
from armloop.host.model.arm import load_model, model_from_dict
from armloop.host.model.errors import PlanningError
from armloop.host.model.kinematics import forward, ik_two_link, ik_two_link_both, joint_positions
from armloop.host.model.trajectory.task_space import (
    _solve_grid,
    path_deviation,
    peak_rates,
    plan_line,
    segment_distance,
)
from tests.support import SEED_ARM

MODEL = load_model(SEED_ARM)
L = MODEL.lengths
Q_START = np.radians([30.0, 45.0])
Q_END = np.radians([-30.0, 45.0])
STEP = math.radians(0.5)  # plan_line's default max_joint_step


def _arm(mutate) -> object:
    data = tomllib.loads(SEED_ARM.read_text())
    mutate(data)
    return model_from_dict(data)


def _three_link(data):
    wrist = copy.deepcopy(data["joint"][1])
    wrist["name"] = "wrist"
    wrist["link"]["length"] = 0.08
    wrist.pop("pins", None)  # the seed arm's Uno wiring covers two joints only
    data["joint"].append(wrist)


@pytest.fixture(scope="module")
def seed_line():
    return plan_line(MODEL, Q_START, q_end=Q_END)


def _check_plan(plan, model, dev=1e-4):
    """What every plan must satisfy, measured on the pieces themselves."""
    traj = plan.trajectory
    assert traj.degree == 3
    # exact peaks from the cubic coefficients: the true limits hold strictly
    assert np.all(plan.peak_qd <= model.v_max * (1 + 1e-12))
    assert np.all(plan.peak_qdd <= model.a_max * (1 + 1e-12))
    # dense samples agree with the exact peaks (a sample can only be below a maximum)
    t = np.linspace(0.0, traj.duration, 20001)
    smp = traj.sample(t)
    assert np.all(np.max(np.abs(smp.qd), axis=0) <= plan.peak_qd + 1e-12)
    assert np.all(np.max(np.abs(smp.qdd), axis=0) <= plan.peak_qdd + 1e-12)
    # at rest at both ends, at the planned poses
    np.testing.assert_array_equal(smp.qd[0], 0.0)
    np.testing.assert_allclose(traj.sample([traj.duration]).qd[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(smp.q[0], plan.q[0], atol=1e-12)
    np.testing.assert_allclose(smp.q[-1], plan.q[-1], atol=1e-12)
    # the tip stays on the segment
    tip = forward(model.lengths, smp.q)
    measured = float(np.max(segment_distance(tip, plan.p_start, plan.p_end)))
    assert measured < dev
    assert plan.max_deviation < dev
    np.testing.assert_allclose(tip[-1], plan.p_end, atol=1e-9)
    # continuous in joint space: never more than the refinement step between knots
    assert float(np.max(np.abs(np.diff(plan.q, axis=0)))) <= STEP + 1e-12
    # the knots sit on the line; the merged pieces pass within the merge tolerance of
    # every knot pose (2e-5 m at the tip, i.e. 2e-5 / reach rad at any joint)
    np.testing.assert_allclose(forward(model.lengths, plan.q), plan.tip, atol=1e-9)
    np.testing.assert_allclose(traj.sample(plan.t).q, plan.q, rtol=0,
                               atol=2e-5 / model.reach + 1e-12)
    # merging leaves far fewer pieces than knots: the link carries them
    assert len(traj.pieces) <= max(1, (plan.t.size - 1) // 2)


# ----------------------------------------------------------------------------- the seed's line


def test_seed_line_on_the_line_and_within_limits(seed_line):
    _check_plan(seed_line, MODEL)
    np.testing.assert_allclose(seed_line.p_start, [0.212028, 0.244889], atol=5e-7)
    np.testing.assert_allclose(seed_line.p_end, [0.318094, -0.061177], atol=5e-7)
    np.testing.assert_allclose(seed_line.q[-1], Q_END, atol=1e-9)
    assert seed_line.length == pytest.approx(math.hypot(0.318094 - 0.212028,
                                                        -0.061177 - 0.244889), abs=1e-6)
    # ~1 mm knots merged into longer cubic pieces within 2e-5 m of every knot: the tip
    # stays within 0.02 mm of the line, on 25-odd pieces instead of 300-odd
    assert seed_line.max_deviation < 2e-5
    assert len(seed_line.trajectory.pieces) <= 40
    t, tip = seed_line.tip_path(501)
    assert t[-1] == pytest.approx(seed_line.duration) and tip.shape == (501, 2)
    assert float(np.max(segment_distance(tip, seed_line.p_start, seed_line.p_end))) < 2e-5


def test_seed_line_is_limit_bound_not_needlessly_slow(seed_line):
    # time-optimal re-timing: some joint runs at (nearly) its limit somewhere
    ratio = max(np.max(seed_line.peak_qd / MODEL.v_max), np.max(seed_line.peak_qdd / MODEL.a_max))
    assert ratio >= 0.97
    # and the move cannot be faster than the tip path allows at the joint limits:
    # every joint moves at most v_max, so T >= max_j |Δq_j| / v_max
    dq_total = np.sum(np.abs(np.diff(seed_line.q, axis=0)), axis=0)
    assert seed_line.duration >= float(np.max(dq_total / MODEL.v_max))


def test_seed_line_passes_the_task_midpoint(seed_line):
    s_mid = 0.5 * seed_line.length
    k = int(np.argmin(np.abs(seed_line.s - s_mid)))
    np.testing.assert_allclose(seed_line.tip[k], [0.265061, 0.091856], atol=1e-3)


def test_joint_space_path_deviation_of_the_seed_move():
    dev = path_deviation(L, Q_START, Q_END)
    # the largest distance from the line is at least the midpoint gap the seed prints …
    assert dev >= midpoint_distance() - 1e-12
    # … and here it equals it: by symmetry the gap is perpendicular to the line
    assert dev == pytest.approx(0.043398, abs=5e-7)


def test_path_deviation_known_case():
    # stretched arm swung 90° about the base: a quarter circle of radius 0.35 m whose
    # largest distance from its chord is R (1 − cos 45°)
    dev = path_deviation(L, [0.0, 0.0], [math.pi / 2, 0.0])
    assert dev == pytest.approx(0.35 * (1 - math.cos(math.pi / 4)), rel=1e-9)


# ----------------------------------------------------------------------------- no elbow flip


def _naive_higher_elbow(p):
    """A per-point IK rule of thumb: 'keep the elbow up' read as 'the higher elbow'."""
    sols = list(ik_two_link_both(L, p).values())
    return max(sols, key=lambda q: joint_positions(L, q)[1, 1])


def test_naive_rule_flips_the_elbow_where_ours_does_not():
    p0, p1 = np.array([0.25, 0.15]), np.array([-0.08, 0.25])
    q0 = ik_two_link(L, p0, "up")
    plan = plan_line(MODEL, q0, p_end=p1)
    _check_plan(plan, MODEL)
    # ours: one branch all the way (q2 < 0), continuous
    assert np.all(plan.q[:, 1] < 0)
    ours = float(np.max(np.abs(np.diff(plan.q, axis=0))))
    # naive: solved fresh at the same points; it switches branch where the tip crosses
    # above the base (x = 0), where both elbows are equally high
    naive = np.array([_naive_higher_elbow(p) for p in plan.tip])
    np.testing.assert_allclose(forward(L, naive), plan.tip, atol=1e-12)  # also on the line
    jumps = np.max(np.abs(np.diff(naive, axis=0)), axis=1)
    k = int(np.argmax(jumps))
    assert math.degrees(jumps[k]) > 60.0
    assert abs(plan.tip[k, 0]) < 2e-3
    assert math.degrees(ours) <= 0.5 + 1e-9
    assert np.sign(naive[0, 1]) != np.sign(naive[-1, 1])


# ----------------------------------------------------------------------------- singularities


def test_line_ending_at_full_stretch_slows_down_instead_of_diverging():
    # radially out to the reach: q2 ~ sqrt(reach − r), so dq/ds is unbounded at the end
    q0 = np.radians([-40.0, 80.0])
    p0 = forward(L, q0)
    p1 = 0.35 * p0 / np.linalg.norm(p0)
    plan = plan_line(MODEL, q0, p_end=p1)
    _check_plan(plan, MODEL)
    sigma, where = plan.closest_singularity
    assert sigma < 1e-6
    np.testing.assert_allclose(where, p1, atol=1e-9)
    assert plan.warnings and "singularity" in plan.warnings[0]
    assert abs(plan.q[-1, 1]) < 1e-3
    assert plan.duration < 10.0


def test_line_exactly_through_a_singularity_keeps_joint_speed_bounded():
    # equal links: the base is reachable fully folded (q2 = 180°); a line through it
    # passes the singularity and the elbow goes on past 180° without a jump
    def mutate(d):
        d["joint"][0]["link"]["length"] = 0.15
        d["joint"][0]["limits"].update(position_min_deg=-180.0, position_max_deg=180.0)
        d["joint"][1]["limits"].update(position_min_deg=0.0, position_max_deg=360.0)

    arm = _arm(mutate)
    q0 = ik_two_link(arm.lengths, [0.1, 0.0], "down")
    plan = plan_line(arm, q0, p_end=[-0.1, 0.0])
    _check_plan(plan, arm)
    sigma, where = plan.closest_singularity
    assert sigma < 1e-9
    np.testing.assert_allclose(where, [0.0, 0.0], atol=1e-9)
    assert plan.q[0, 1] < math.pi < plan.q[-1, 1]


def test_a_jump_that_survives_refinement_is_reported():
    # an IK whose solution is discontinuous at s = 0.05 m
    model = SimpleNamespace(joints=[SimpleNamespace(name="shoulder"),
                                    SimpleNamespace(name="elbow")])
    ik = SimpleNamespace(
        length=0.1, model=model,
        point=lambda s: np.array([s, 0.0]),
        solve=lambda s, q_prev: np.array([0.0, 0.0 if s < 0.05 else 1.0]),
    )
    with pytest.raises(PlanningError, match="singularity.*'elbow'.*jump by 57.296°"):
        _solve_grid(ik, np.zeros(2), 1e-3, STEP, 1e-7)


# ----------------------------------------------------------------------------- errors


def test_line_crossing_a_joint_limit_names_the_joint_and_where():
    q0 = ik_two_link(L, [0.25, 0.0], "down")
    with pytest.raises(PlanningError) as exc:
        plan_line(MODEL, q0, p_end=[0.06, 0.0])  # needs the elbow folded past 150°
    msg = str(exc.value)
    assert "'elbow'" in msg and "limit" in msg and "s = " in msg and "tip (" in msg


def test_line_leaving_the_workspace_names_the_point_and_reach():
    q0 = ik_two_link(L, [0.3, 0.1], "down")
    with pytest.raises(PlanningError, match=r"leaves the workspace.*reach of 0\.350000 m"):
        plan_line(MODEL, q0, p_end=[0.3, 0.3])


def test_line_through_the_unreachable_core():
    # wide elbow limits, so that the core (radius l1 − l2 = 0.05 m) is met before a limit
    arm = _arm(lambda d: d["joint"][1]["limits"].update(position_min_deg=0.0,
                                                        position_max_deg=360.0))
    q0 = ik_two_link(L, [0.12, -0.02], "down")
    with pytest.raises(PlanningError, match=r"unreachable core of radius 0\.050000 m"):
        plan_line(arm, q0, p_end=[-0.12, 0.02])


def test_end_pose_on_the_other_elbow_branch_is_refused():
    q_other = ik_two_link(L, forward(L, Q_END), "up")
    with pytest.raises(PlanningError, match="elbow"):
        plan_line(MODEL, Q_START, q_end=q_other)


def test_bad_requests():
    with pytest.raises(PlanningError, match="exactly one"):
        plan_line(MODEL, Q_START)
    with pytest.raises(PlanningError, match="coincide"):
        plan_line(MODEL, Q_START, p_end=forward(L, Q_START))
    with pytest.raises(PlanningError, match="start pose"):
        plan_line(MODEL, np.radians([30.0, 170.0]), p_end=[0.2, 0.1])


# ----------------------------------------------------------------------------- n joints


def test_three_link_line_by_dls():
    arm = _arm(_three_link)
    plan = plan_line(arm, np.radians([30.0, 40.0, 30.0]), p_end=[0.25, -0.1])
    _check_plan(plan, arm)
    assert np.all(plan.q >= arm.q_min) and np.all(plan.q <= arm.q_max)


def test_three_link_line_arrives_at_the_requested_pose():
    arm = _arm(_three_link)
    q_end = np.radians([-20.0, 50.0, 10.0])
    plan = plan_line(arm, np.radians([30.0, 40.0, 30.0]), q_end=q_end)
    _check_plan(plan, arm)
    np.testing.assert_allclose(plan.q[-1], q_end, atol=1e-9)


def test_peak_rates_exact_on_a_known_cubic():
    from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial

    # q = 3τ² − 2τ³ on [0, 1]: qd = 6τ − 6τ², peak 1.5 at τ = ½; qdd = 6 − 12τ, peak 6
    traj = PiecewisePolynomial([FloatPiece(1.0, np.array([[0.0, 0.0, 3.0, -2.0]]))])
    v, a = peak_rates(traj)
    assert v[0] == pytest.approx(1.5, abs=1e-15)
    assert a[0] == pytest.approx(6.0, abs=1e-15)
