"""The seed article's moves, as every target streams them: the 90° shoulder move and
the approach to the straight tip line. Used by the scenarios and the emulated demo.
"""

from __future__ import annotations

import math

import numpy as np

from armloop.host.model.arm import ArmModel
from armloop.host.model.closed_loop import trapezoid_reference
from armloop.host.model.trajectory.pieces import PiecewisePolynomial
from armloop.host.model.trajectory.sync import plan_for_model
from armloop.host.model.trajectory.task_space import plan_line


def seed_move(model: ArmModel) -> PiecewisePolynomial:
    """The seed's 90° shoulder move (0, 0) -> (90°, 0): a synchronised trapezoid."""

    q1 = np.zeros(model.n)
    q1[0] = math.radians(90.0)
    return trapezoid_reference(model, np.zeros(model.n), q1)


def task_line(model: ArmModel) -> PiecewisePolynomial:
    """To (30°, 45°) in joint space, then the seed's straight tip line to (−30°, 45°)."""

    a = np.zeros(model.n)
    b = np.zeros(model.n)
    c = np.zeros(model.n)
    b[:2] = np.radians([30.0, 45.0])
    c[:2] = np.radians([-30.0, 45.0])
    approach = plan_for_model(model, a, b, "trapezoid").to_pieces()
    line = plan_line(model, b, q_end=c).trajectory
    return PiecewisePolynomial.concatenate([approach, line])
