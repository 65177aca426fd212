"""One entry point for planning a move from the model, in joint or task space."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.pieces import PiecewisePolynomial
from armloop.host.model.trajectory.sync import plan_for_model
from armloop.host.model.trajectory.task_space import plan_line

SPACES = ("joint", "task")


@dataclass(frozen=True)
class PlannedMove:
    """A planned move: the pieces the firmware will evaluate and how they were made."""

    trajectory: PiecewisePolynomial
    space: str
    profile: str
    q_from: np.ndarray
    q_to: np.ndarray
    detail: Any  # the JointTrajectory or LinePlan behind the pieces

    @property
    def duration(self) -> float:
        return self.trajectory.duration


def plan_move(
    model: ArmModel,
    q_from: np.ndarray,
    q_to: np.ndarray,
    profile: str = "trapezoid",
    space: str = "joint",
) -> PlannedMove:
    """Plan a rest-to-rest move between two joint poses (rad) under the model's limits.

    ``space="joint"``: the joints follow ``profile`` synchronised. ``space="task"``: the
    tip follows a straight line, re-timed so the joint limits hold (``profile`` is then
    recorded as ``"line"``). Poses outside the limits are refused before planning.
    """
    q_from = np.asarray(q_from, dtype=float)
    q_to = np.asarray(q_to, dtype=float)
    if space == "joint":

        jt = plan_for_model(model, q_from, q_to, profile=profile)
        return PlannedMove(jt.to_pieces(), space, profile, q_from, q_to, jt)
    if space == "task":

        model.check_within_limits(q_from, "start pose")
        model.check_within_limits(q_to, "target pose")
        line = plan_line(model, q_from, q_end=q_to)
        return PlannedMove(line.trajectory, space, "line", q_from, q_to, line)
    raise PlanningError(f"unknown space {space!r}: choose one of {', '.join(SPACES)}")


def dense_times(pp: PiecewisePolynomial, step: float = 1e-3) -> np.ndarray:
    """Sample times covering a trajectory at ``step`` (s) plus every piece boundary."""
    n = max(2, int(np.ceil(pp.duration / step)) + 1)
    return np.unique(np.concatenate([np.linspace(0.0, pp.duration, n), pp.breaks]))
