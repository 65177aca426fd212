"""Seed figures of the joint-space versus task-space comparison (2-link arm).

Start pose (30°, 45°), end pose (−30°, 45°) on the seed arm (L1 = 0.20 m, L2 = 0.15 m):
tip positions, the joint-space midpoint against the task-space midpoint, their distance
and its share of the arm's reach.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np

from armloop.host.app.seedcheck import figure
from armloop.host.model.arm import ArmModel, load_model
from armloop.host.model.kinematics import forward
from armloop.host.model.resources import example

SEED_ARM = example("seed_arm")
Q_START = np.radians([30.0, 45.0])
Q_END = np.radians([-30.0, 45.0])


@cache
def _model() -> ArmModel:
    return load_model(SEED_ARM)


def _tip(q: np.ndarray) -> np.ndarray:
    return forward(_model().lengths, q)


def _joint_midpoint() -> np.ndarray:
    return _tip(0.5 * (Q_START + Q_END))


def _task_midpoint() -> np.ndarray:
    return 0.5 * (_tip(Q_START) + _tip(Q_END))


def _midpoint_gap() -> np.ndarray:
    return _joint_midpoint() - _task_midpoint()


@figure("kinematics.start_tip.x", seed=0.212028, digits=6,
        description="tip x at the start pose (30°, 45°), m")
def start_tip_x() -> float:
    return float(_tip(Q_START)[0])


@figure("kinematics.start_tip.y", seed=0.244889, digits=6,
        description="tip y at the start pose (30°, 45°), m")
def start_tip_y() -> float:
    return float(_tip(Q_START)[1])


@figure("kinematics.end_tip.x", seed=0.318094, digits=6,
        description="tip x at the end pose (−30°, 45°), m")
def end_tip_x() -> float:
    return float(_tip(Q_END)[0])


@figure("kinematics.end_tip.y", seed=-0.061177, digits=6,
        description="tip y at the end pose (−30°, 45°), m")
def end_tip_y() -> float:
    return float(_tip(Q_END)[1])


@figure("kinematics.forearm_term_45deg", seed=0.106066, digits=6,
        description="forearm term 0.15·cos(45°) of the joint-space midpoint, m")
def forearm_term() -> float:
    return float(_model().lengths[1] * math.cos(math.radians(45.0)))


@figure("kinematics.joint_midpoint.x", seed=0.306066, digits=6,
        description="tip x at the joint-space midpoint (0°, 45°), m")
def joint_midpoint_x() -> float:
    return float(_joint_midpoint()[0])


@figure("kinematics.joint_midpoint.y", seed=0.106066, digits=6,
        description="tip y at the joint-space midpoint (0°, 45°), m")
def joint_midpoint_y() -> float:
    return float(_joint_midpoint()[1])


@figure("kinematics.task_midpoint.x", seed=0.265061, digits=6,
        description="x of the straight line's midpoint, m")
def task_midpoint_x() -> float:
    return float(_task_midpoint()[0])


@figure("kinematics.task_midpoint.y", seed=0.091856, digits=6,
        description="y of the straight line's midpoint, m")
def task_midpoint_y() -> float:
    return float(_task_midpoint()[1])


@figure("kinematics.midpoint_gap.x", seed=0.041005, digits=6,
        description="x difference between the two midpoints, m")
def midpoint_gap_x() -> float:
    return float(_midpoint_gap()[0])


@figure("kinematics.midpoint_gap.y", seed=0.014210, digits=6,
        description="y difference between the two midpoints, m")
def midpoint_gap_y() -> float:
    return float(_midpoint_gap()[1])


# The seed prints the squares to 8 decimals but rounds them inconsistently (x from the
# 6-decimal difference, y from the unrounded one): agreement within one unit of the
# last printed digit is what can be asked of either.
@figure("kinematics.midpoint_gap.x_squared", seed=0.00168141, tolerance=1e-8,
        description="square of the x difference, m² (within one unit of the 8th decimal)")
def midpoint_gap_x_squared() -> float:
    return float(_midpoint_gap()[0] ** 2)


@figure("kinematics.midpoint_gap.y_squared", seed=0.00020193, tolerance=1e-8,
        description="square of the y difference, m² (within one unit of the 8th decimal)")
def midpoint_gap_y_squared() -> float:
    return float(_midpoint_gap()[1] ** 2)


@figure("kinematics.midpoint_distance", seed=0.043398, digits=6,
        description="distance between the joint-space and task-space midpoints, m")
def midpoint_distance() -> float:
    return float(np.linalg.norm(_midpoint_gap()))


@figure("kinematics.midpoint_distance_mm", seed=43.4, digits=1,
        description="the same distance in mm")
def midpoint_distance_mm() -> float:
    return 1e3 * midpoint_distance()


@figure("kinematics.reach_mm", seed=350.0, digits=0,
        description="the arm's total length (reach), mm")
def reach_mm() -> float:
    return 1e3 * _model().reach


@figure("kinematics.midpoint_distance_percent_of_reach", seed=12.0, digits=0,
        description="the distance as a share of the reach, % (the seed: 'over 12 percent')")
def midpoint_distance_percent() -> float:
    return 100.0 * midpoint_distance() / _model().reach
