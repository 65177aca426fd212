"""Synchronised joint-space moves: every joint starts and arrives together.

Each joint is planned time-optimally under its own limits; the slowest sets the
duration T (or a longer requested duration does), and every other joint is replanned
stretched to exactly T with the same profile, which never exceeds its limits.
:meth:`JointTrajectory.to_pieces` turns the joints' pieces into one multi-joint
:class:`PiecewisePolynomial` on common breakpoints.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.pieces import (
    FloatPiece,
    PiecewisePolynomial,
    Samples,
    shift_polynomial,
)
from armloop.host.model.trajectory.profile import DURATION_RTOL, Profile, get_planner

# Breakpoints of different joints closer than this (s, relative to max(1, T)) are one.
MERGE_TOL = 1e-12

ArrayLike = float | Sequence[float] | np.ndarray


@dataclass(frozen=True)
class JointTrajectory:
    """A synchronised rest-to-rest move of n joints (rad, s)."""

    profile: str
    profiles: tuple[Profile, ...]
    duration: float

    @property
    def n_joints(self) -> int:
        return len(self.profiles)

    @property
    def q0(self) -> np.ndarray:
        return np.array([p.q0 for p in self.profiles])

    @property
    def q1(self) -> np.ndarray:
        return np.array([p.q1 for p in self.profiles])

    def sample(self, t: ArrayLike) -> Samples:
        """All joints at times ``t`` (s), clamped to the move; arrays (len(t), n)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        cols = [p.sample(t) for p in self.profiles]
        q, qd, qdd, qddd = (np.stack([c[k] for c in cols], axis=1) for k in range(4))
        return Samples(t, q, qd, qdd, qddd)

    def breaks(self) -> np.ndarray:
        """Common breakpoints: the union of every joint's, near-duplicates merged (s)."""
        T = self.duration
        tol = MERGE_TOL * max(1.0, T)
        every = np.sort(np.concatenate([p.breaks() for p in self.profiles] + [[0.0, T]]))
        kept = [0.0]
        for b in every:
            if b - kept[-1] > tol and b < T - tol:
                kept.append(float(b))
        if T > 0.0:
            kept.append(T)
        return np.array(kept)

    def to_pieces(self) -> PiecewisePolynomial:
        """One multi-joint piecewise polynomial on :meth:`breaks`.

        On each common sub-interval every joint's own piece is re-expanded about the
        sub-interval's start (:func:`shift_polynomial`). A move of zero duration
        becomes one zero-duration piece holding the start pose.
        """
        b = self.breaks()
        if b.size < 2:
            return PiecewisePolynomial([FloatPiece(0.0, self.q0[:, None])])
        per_joint = []
        for p in self.profiles:
            own = p.pieces()
            if not own:  # a joint that does not move holds its position
                own = [(self.duration, np.array([p.q0]))]
            starts = np.concatenate([[0.0], np.cumsum([d for d, _ in own])[:-1]])
            per_joint.append((starts, [c for _, c in own]))
        degree = max(c.size - 1 for _, cs in per_joint for c in cs)
        out = []
        for t0, t1 in zip(b[:-1], b[1:], strict=True):
            mid = 0.5 * (t0 + t1)
            rows = []
            for starts, coeffs in per_joint:
                i = int(np.clip(np.searchsorted(starts, mid, side="right") - 1, 0, len(starts) - 1))
                c = np.pad(coeffs[i], (0, degree + 1 - coeffs[i].size))
                rows.append(shift_polynomial(c, t0 - starts[i]))
            out.append(FloatPiece(float(t1 - t0), np.array(rows)))
        return PiecewisePolynomial(out)


def _per_joint(values: ArrayLike | None, n: int, what: str) -> np.ndarray | None:
    if values is None:
        return None
    a = np.asarray(values, dtype=float)
    if a.ndim == 0:
        return np.full(n, float(a))
    if a.shape != (n,):
        raise PlanningError(f"{what}: expected {n} values (one per joint), got shape {a.shape}")
    return a


def plan_joint_move(
    q0: ArrayLike,
    q1: ArrayLike,
    v_max: ArrayLike,
    a_max: ArrayLike,
    j_max: ArrayLike | None = None,
    profile: str = "trapezoid",
    duration: float | None = None,
) -> JointTrajectory:
    """Plan a synchronised rest-to-rest move from pose ``q0`` to ``q1`` (rad).

    Limits are per joint (or one value for all). ``duration=None``: the slowest joint's
    shortest time; otherwise exactly ``duration`` s, which must not be shorter.
    """
    planner = get_planner(profile)
    q0a = np.atleast_1d(np.asarray(q0, dtype=float))
    q1a = np.atleast_1d(np.asarray(q1, dtype=float))
    if q0a.ndim != 1 or q0a.shape != q1a.shape or q0a.size == 0:
        raise PlanningError(
            f"start and target poses must be lists of the same length, got shapes "
            f"{q0a.shape} and {q1a.shape}"
        )
    n = q0a.size
    v = _per_joint(v_max, n, "v_max")
    a = _per_joint(a_max, n, "a_max")
    j = _per_joint(j_max, n, "j_max")
    assert v is not None and a is not None

    def plan(k: int, dur: float | None) -> Profile:
        jk = None if j is None else float(j[k])
        try:
            return planner(q0a[k], q1a[k], v[k], a[k], j_max=jk, duration=dur)
        except PlanningError as exc:
            raise PlanningError(f"joint {k + 1}: {exc}") from None

    fastest = [plan(k, None) for k in range(n)]
    slowest = max(range(n), key=lambda k: fastest[k].duration)
    t_min = fastest[slowest].duration
    if duration is not None:
        if duration < t_min * (1.0 - DURATION_RTOL):
            raise PlanningError(
                f"requested duration {duration:.9g} s is too short: joint {slowest + 1} "
                f"needs at least {t_min:.9g} s for this move under its limits"
            )
        T = float(duration)
    else:
        T = t_min
    profiles = [fastest[k] if fastest[k].duration == T else plan(k, T) for k in range(n)]
    return JointTrajectory(profile, tuple(profiles), T)


def plan_for_model(
    model: ArmModel,
    q0: ArrayLike,
    q1: ArrayLike,
    profile: str = "trapezoid",
    duration: float | None = None,
) -> JointTrajectory:
    """Plan a synchronised move under the model's limits.

    Both poses are checked against the position limits first; a move outside them
    is refused before anything is planned.
    """
    q0a = np.atleast_1d(np.asarray(q0, dtype=float))
    q1a = np.atleast_1d(np.asarray(q1, dtype=float))
    for q, what in ((q0a, "start pose"), (q1a, "target pose")):
        if q.shape != (model.n,):
            raise PlanningError(f"{what}: expected {model.n} joint values, got {q.size}")
        model.check_within_limits(q, what)
    return plan_joint_move(
        q0a, q1a, model.v_max, model.a_max, model.j_max, profile=profile, duration=duration
    )
