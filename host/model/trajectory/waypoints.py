"""Waypoint sequences: stop at every pose, optionally dwell, as one trajectory.

Each consecutive pair of poses is one synchronised rest-to-rest move
(:func:`armloop.host.model.trajectory.sync.plan_joint_move`); a dwell holds a pose for a while.
The result is one :class:`PiecewisePolynomial` plus the times that delimit every move.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial
from armloop.host.model.trajectory.sync import ArrayLike, JointTrajectory, plan_joint_move


@dataclass(frozen=True)
class WaypointPlan:
    """A planned waypoint sequence.

    ``trajectory``: the whole motion; ``moves[i]`` goes from pose i to pose i+1 and runs
    over ``segments[i] = (start, end)`` (s); ``arrivals[i]`` is when pose i is reached
    (``arrivals[0]`` = 0), ``departures[i]`` when it is left (after its dwell).
    """

    trajectory: PiecewisePolynomial
    moves: tuple[JointTrajectory, ...]
    segments: tuple[tuple[float, float], ...]
    arrivals: np.ndarray
    departures: np.ndarray

    @property
    def duration(self) -> float:
        return self.trajectory.duration

    @property
    def boundaries(self) -> np.ndarray:
        """Every segment boundary in time order: move starts and ends, dwells (s)."""
        return np.unique(np.concatenate([self.arrivals, self.departures]))


def _poses(poses: Sequence[ArrayLike] | np.ndarray) -> np.ndarray:
    try:
        p = np.asarray(poses, dtype=float)
    except ValueError:
        raise PlanningError("waypoints must all have the same number of joints") from None
    if p.ndim == 1:
        p = p[:, None]
    if p.ndim != 2 or p.shape[0] < 2 or p.shape[1] < 1:
        raise PlanningError(
            f"need at least two waypoints of one or more joints, got shape {p.shape}"
        )
    if not np.all(np.isfinite(p)):
        raise PlanningError("waypoints must be finite numbers")
    return p


def _dwells(dwell: float | Sequence[float], n_poses: int) -> np.ndarray:
    d = np.asarray(dwell, dtype=float)
    if not np.all(np.isfinite(d)) or np.any(d < 0.0):
        raise PlanningError(f"dwell times must be finite and >= 0, got {d.tolist()}")
    if d.ndim == 0:
        # One value: the hold at every intermediate pose.
        d = np.concatenate([[0.0], np.full(n_poses - 2, float(d)), [0.0]])
    if d.shape != (n_poses,):
        raise PlanningError(
            f"dwell: give one value, or one per waypoint ({n_poses}), got {d.size}"
        )
    return d


def plan_waypoints(
    poses: Sequence[ArrayLike] | np.ndarray,
    v_max: ArrayLike,
    a_max: ArrayLike,
    j_max: ArrayLike | None = None,
    profile: str = "trapezoid",
    dwell: float | Sequence[float] = 0.0,
) -> WaypointPlan:
    """Plan stop-at-every-pose motion through ``poses`` (shape (m, n), rad).

    ``dwell`` (s): one value held at every intermediate pose, or one value per pose
    (the first holds the start before moving, the last holds the final pose).
    """
    p = _poses(poses)
    d = _dwells(dwell, p.shape[0])
    n = p.shape[1]
    pieces: list[FloatPiece] = []
    moves, segments, arrivals, departures = [], [], [0.0], []
    t = 0.0
    for i in range(p.shape[0]):
        if d[i] > 0.0:
            pieces.append(FloatPiece(float(d[i]), p[i][:, None]))
            t += float(d[i])
        departures.append(t)
        if i == p.shape[0] - 1:
            break
        try:
            move = plan_joint_move(p[i], p[i + 1], v_max, a_max, j_max, profile=profile)
        except PlanningError as exc:
            raise PlanningError(f"move from waypoint {i} to {i + 1}: {exc}") from None
        moves.append(move)
        if move.duration > 0.0:
            pieces.extend(move.to_pieces().pieces)
        segments.append((t, t + move.duration))
        t += move.duration
        arrivals.append(t)
    if not pieces:  # every pose equal, no dwell: the arm holds still for no time
        pieces = [FloatPiece(0.0, p[0].reshape(n, 1))]
    return WaypointPlan(
        PiecewisePolynomial(pieces),
        tuple(moves),
        tuple(segments),
        np.array(arrivals),
        np.array(departures),
    )


def plan_waypoints_for_model(
    model: ArmModel,
    poses: Sequence[ArrayLike] | np.ndarray,
    profile: str = "trapezoid",
    dwell: float | Sequence[float] = 0.0,
) -> WaypointPlan:
    """:func:`plan_waypoints` under the model's limits; every waypoint is checked
    against the position limits before anything is planned."""
    p = _poses(poses)
    if p.shape[1] != model.n:
        raise PlanningError(f"waypoints: expected {model.n} joint values each, got {p.shape[1]}")
    for i, q in enumerate(p):
        model.check_within_limits(q, f"waypoint {i}")
    return plan_waypoints(p, model.v_max, model.a_max, model.j_max, profile=profile, dwell=dwell)
