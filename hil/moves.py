"""The moves every target streams, derived from the arm: where it powers up, a joint move
within its limits and a straight tip line it can reach. Used by the scenarios, the
emulated demo and the emulated port.

On the seed arm these are the seed article's moves: the 90° shoulder trapezoid (60 % of
the way to its 150° limit) and the approach to (30°, 45°) with the straight tip line to
(−30°, 45°) (a quarter of the shoulder's nearer limit, 30 % of the elbow's farther one).
"""

from __future__ import annotations

import numpy as np

from armloop.host.model.arm import ArmModel
from armloop.host.model.closed_loop import trapezoid_reference
from armloop.host.model.errors import ArmloopError
from armloop.host.model.trajectory.pieces import PiecewisePolynomial
from armloop.host.model.trajectory.sync import plan_for_model
from armloop.host.model.trajectory.task_space import plan_line

#: The joint move takes the first joint this fraction of the way to its farther limit.
MOVE_FRACTION = 0.6
#: The tip line: the first joint swings ± this fraction of its nearer limit, the second
#: sits this fraction of the way to its farther limit (away from the straight-arm
#: singularity).
LINE_SWING_FRACTION = 0.25
LINE_BEND_FRACTION = 0.3


class MoveUnavailable(ArmloopError):
    """The arm has no such move (a tip line on one joint, a line it cannot reach)."""


def start_pose(model: ArmModel) -> np.ndarray:
    """The pose the arm powers up in on the rig (rad): a quadrature joint at the pose its
    ``[joint.homing]`` states (the board counts from there), a potentiometer joint in the
    middle of its limits (absolute: the board starts from the pose it reads)."""
    q = np.zeros(model.n)
    for i, j in enumerate(model.joints):
        if j.encoder.kind == "potentiometer":
            q[i] = 0.5 * (j.limits.q_min + j.limits.q_max)
        else:
            q[i] = j.homing.position
    return q


def _far(q0: float, lo: float, hi: float) -> float:
    return hi if hi - q0 >= q0 - lo else lo


def joint_target(model: ArmModel, q0: np.ndarray | None = None) -> np.ndarray:
    """The joint move's end pose: the first joint :data:`MOVE_FRACTION` of the way from
    ``q0`` (default :func:`start_pose`) to its farther limit, the others where they are."""
    q0 = start_pose(model) if q0 is None else np.asarray(q0, dtype=float)
    j = model.joints[0].limits
    q1 = q0.copy()
    q1[0] = q0[0] + MOVE_FRACTION * (_far(q0[0], j.q_min, j.q_max) - q0[0])
    return q1


def joint_move(model: ArmModel) -> PiecewisePolynomial:
    """The first joint's synchronised trapezoid from :func:`start_pose` to
    :func:`joint_target` (the seed arm: (0, 0) -> (90°, 0))."""
    q0 = start_pose(model)
    return trapezoid_reference(model, q0, joint_target(model, q0))


#: The seed article's 90° shoulder move is :func:`joint_move` of the seed arm.
seed_move = joint_move


def line_poses(model: ArmModel) -> tuple[np.ndarray, np.ndarray]:
    """The tip line's end poses (rad): the first joint at ± :data:`LINE_SWING_FRACTION` of
    its nearer limit about the start pose, the second :data:`LINE_BEND_FRACTION` of the way
    to its farther limit; :class:`MoveUnavailable` on a one-joint arm."""
    if model.n < 2:
        raise MoveUnavailable("a straight tip line needs at least two joints (one joint's "
                              "tip moves on a circle)")
    q0 = start_pose(model)
    l0, l1 = model.joints[0].limits, model.joints[1].limits
    swing = LINE_SWING_FRACTION * min(l0.q_max - q0[0], q0[0] - l0.q_min)
    b, c = q0.copy(), q0.copy()
    bend = q0[1] + LINE_BEND_FRACTION * (_far(q0[1], l1.q_min, l1.q_max) - q0[1])
    b[:2] = (q0[0] + swing, bend)
    c[:2] = (q0[0] - swing, bend)
    return b, c


def task_line(model: ArmModel) -> PiecewisePolynomial:
    """From :func:`start_pose` to the first of :func:`line_poses` in joint space, then the
    straight tip line to the second (the seed arm: to (30°, 45°), the line to (−30°, 45°));
    :class:`MoveUnavailable` with the reason when the arm cannot make it."""
    b, c = line_poses(model)
    approach = plan_for_model(model, start_pose(model), b, "trapezoid").to_pieces()
    try:
        line = plan_line(model, b, q_end=c).trajectory
    except ArmloopError as exc:
        raise MoveUnavailable(f"the tip line between {np.degrees(b).round(1).tolist()}° and "
                              f"{np.degrees(c).round(1).tolist()}°: {exc}") from None
    return PiecewisePolynomial.concatenate([approach, line])


__all__ = ["MoveUnavailable", "joint_move", "joint_target", "line_poses", "seed_move",
           "start_pose", "task_line"]
