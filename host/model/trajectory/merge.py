"""No piece shorter than a minimum: sliver pieces merged into quintic pieces, or the move re-timed.

A board streams pieces through a queue of a few slots; a piece shorter than the time the
link needs to refill a slot lets the queue run dry (``armloop.codegen.streaming`` derives
that minimum from the board and the link). The planners cut a move wherever a profile
changes phase, so an S-curve's jerk phase, a sync break or a task-space knot can give a
piece of a few ticks. :func:`merge_short_pieces` rewrites such a trajectory so that every
piece lasts at least ``min_duration``:

* a piece already long enough is kept exactly (the part of a piece a merged span leaves
  is a shift of its polynomial, exact);
* a run of short pieces, with as much of the next piece as makes the span long enough,
  becomes one **quintic** piece matching the trajectory's position and velocity at both
  ends of the span, and its acceleration where the plan's is continuous there (a quintic
  Hermite piece; where the plan's acceleration steps, as a trapezoid's or a task-space
  line's does, that end's acceleration is fitted by least squares to the plan's
  positions instead), so the pieces around it continue exactly as before. Within the
  span it deviates from the plan; it is kept only if the deviation of every joint stays
  within ``tolerance`` (rad) and its velocity, acceleration and jerk within the joint's
  limits (or the plan's own peak over the span where the plan itself exceeds a limit;
  no jerk bound where the plan's acceleration steps). A span that fails grows to the
  next break, up to :data:`MAX_SPAN_FACTOR` times the minimum;
* a span at the end of the move that is too short is merged with the piece before it.

If no such span exists (or the caller's ``accept`` check refuses the result) the whole
move is **re-timed**: slowed by a factor ``s`` (``q(t/s)``: velocity /s, acceleration
/s², jerk /s³, so every limit still holds), the first of :data:`STRETCHES` that merges,
refined by bisection towards the last that did not; beyond the last a
:class:`PlanningError` names the span and the fix.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.pieces import (
    FloatPiece,
    PiecewisePolynomial,
    polyval_derivs,
    shift_polynomial,
    stretch_trajectory,
)
from armloop.host.model.trajectory.ticks import whole_ticks

#: A merged span may grow to this many times the minimum duration before the move is
#: re-timed instead.
MAX_SPAN_FACTOR = 4.0
#: Time-scale factors tried, in order, when no merge fits (1: the plan as it is).
STRETCHES = (1.0, 1.05, 1.1, 1.15, 1.2, 1.25, 1.3, 1.4, 1.5, 1.75, 2.0, 2.5, 3.0, 4.0, 6.0, 8.0,
             12.0, 16.0)
#: Bisection steps between the last stretch that failed and the first that merged.
BISECTIONS = 4
#: Points per span at which the merged piece is compared with the plan (besides the
#: plan's own breaks inside the span, where its derivatives jump).
CHECK_POINTS = 97
#: Relative slack on the limit checks: float rounding only.
LIMIT_SLACK = 1e-9


@dataclass(frozen=True)
class MergeResult:
    """The trajectory with no piece shorter than the minimum, and what was done to it.

    ``stretch``: the time-scale factor the move was re-timed by (1.0: not re-timed);
    ``merged``: how many quintic pieces replaced runs of short pieces; ``deviation``
    (rad, per joint): the largest |merged - plan| found, the plan being the re-timed one.
    """

    trajectory: PiecewisePolynomial
    stretch: float
    merged: int
    deviation: np.ndarray


def quintic_hermite(t: float, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Coefficients (n, 6), ascending, local time, of the quintic through ``start`` and
    ``end`` = (position, velocity, acceleration) arrays of shape (3, n) at 0 and ``t`` s."""
    p0, v0, a0 = start
    p1, v1, a1 = end
    dp = p1 - p0
    c3 = (20 * dp - (8 * v1 + 12 * v0) * t - (3 * a0 - a1) * t**2) / (2 * t**3)
    c4 = (-30 * dp + (14 * v1 + 16 * v0) * t + (3 * a0 - 2 * a1) * t**2) / (2 * t**4)
    c5 = (12 * dp - 6 * (v1 + v0) * t - (a0 - a1) * t**2) / (2 * t**5)
    return np.stack([p0, v0, a0 / 2, c3, c4, c5], axis=1)


def fit_quintic(t: float, start: np.ndarray, end: np.ndarray, tau: np.ndarray,
                q: np.ndarray, free_start: np.ndarray, free_end: np.ndarray) -> np.ndarray:
    """The quintic over [0, t] through ``start`` and ``end`` ((3, n): position, velocity,
    acceleration), closest in least squares to the plan's positions ``q`` (n, m) at
    ``tau``, where for joint j the start (end) acceleration is left free if
    ``free_start[j]`` (``free_end[j]``): where the plan's own acceleration jumps, the
    board checks only position and velocity continuity. Coefficients (n, 6)."""
    out = quintic_hermite(t, start, end)
    x = tau / t
    basis = x[:, None] ** np.arange(6)[None, :]  # in scaled time u = tau / t
    for j in np.flatnonzero(free_start | free_end):
        cons = [np.eye(6)[0], np.eye(6)[1], np.ones(6), np.arange(6.0)]
        rhs = [start[0, j], start[1, j] * t, end[0, j], end[1, j] * t]
        k = np.arange(6.0)
        if not free_start[j]:
            cons.append(np.eye(6)[2] * 2)
            rhs.append(start[2, j] * t * t)
        if not free_end[j]:
            cons.append(k * (k - 1))
            rhs.append(end[2, j] * t * t)
        a_mat = np.array(cons)
        m = len(cons)
        kkt = np.block([[2 * basis.T @ basis, a_mat.T], [a_mat, np.zeros((m, m))]])
        sol = np.linalg.solve(kkt, np.concatenate([2 * basis.T @ q[j], rhs]))
        out[j] = sol[:6] / t ** np.arange(6)
    return out


class _Plan:
    """The plan's pieces by absolute time, with one-sided evaluation at breaks."""

    def __init__(self, pp: PiecewisePolynomial) -> None:
        self.pp = pp
        self.breaks = pp.breaks

    def index(self, t: float, right: bool) -> int:
        """The piece holding ``t``: the one starting at t (``right``) or ending at it."""
        side = "right" if right else "left"
        i = int(np.searchsorted(self.breaks, t, side=side)) - 1
        return min(max(i, 0), len(self.pp.pieces) - 1)

    def state(self, t: float, right: bool, orders: int = 3) -> np.ndarray:
        """(orders, n): position and derivatives at ``t``, from the right or the left."""
        i = self.index(t, right)
        tau = np.array([t - self.breaks[i]])
        c = self.pp.pieces[i].coeffs
        return np.stack([polyval_derivs(c, tau, o)[:, 0] for o in range(orders)])

    def exact(self, t0: float, t1: float) -> FloatPiece:
        """The plan over [t0, t1], which lies within one of its pieces."""
        i = self.index(t0, True)
        return FloatPiece(t1 - t0, shift_polynomial(self.pp.pieces[i].coeffs,
                                                    t0 - self.breaks[i]))

    def next_break(self, t: float, eps: float) -> float:
        """The first break after ``t`` (by more than ``eps``), or the end."""
        later = self.breaks[self.breaks > t + eps]
        return float(later[0]) if later.size else float(self.breaks[-1])

    def accel_jumps(self, t: float) -> np.ndarray:
        """Per joint: whether the plan's acceleration is discontinuous at ``t``."""
        if t <= self.breaks[0] or t >= self.breaks[-1]:
            return np.zeros(self.pp.n_joints, dtype=bool)
        a_l, a_r = self.state(t, False)[2], self.state(t, True)[2]
        return np.abs(a_r - a_l) > 1e-9 * np.maximum(1.0, np.abs(a_l) + np.abs(a_r))

    def samples(self, t0: float, t1: float) -> tuple[np.ndarray, list[np.ndarray]]:
        """Times in [t0, t1] (a grid plus both sides of every break inside) and the
        plan's position, velocity, acceleration and jerk there, each (n, m)."""
        inner = self.breaks[(self.breaks > t0) & (self.breaks < t1)]
        grid = np.linspace(t0, t1, CHECK_POINTS)
        # from the right at the grid (t1 from the left) and from both sides at the breaks
        times = np.concatenate([grid[:-1], [t1], inner, inner])
        right = np.concatenate([np.ones(CHECK_POINTS - 1, bool), [False],
                                np.zeros(inner.size, bool), np.ones(inner.size, bool)])
        last = len(self.pp.pieces) - 1
        idx = np.where(right, np.searchsorted(self.breaks, times, side="right"),
                       np.searchsorted(self.breaks, times, side="left")) - 1
        idx = np.clip(idx, 0, last)
        n = self.pp.n_joints
        out = [np.empty((n, times.size)) for _ in range(4)]
        for i in np.unique(idx):
            sel = idx == i
            tau = times[sel] - self.breaks[i]
            for o in range(4):
                out[o][:, sel] = polyval_derivs(self.pp.pieces[i].coeffs, tau, o)
        return times, out


def _fits(plan: _Plan, t0: float, t1: float, coeffs: np.ndarray, tol: np.ndarray,
          limits: np.ndarray, t: np.ndarray, plan_vals: list[np.ndarray]
          ) -> tuple[bool, np.ndarray]:
    """Whether the quintic over [t0, t1] stays within ``tol`` of the plan (``plan_vals``
    at times ``t``: :meth:`_Plan.samples`) and within the limits (3, n: v, a, j) or the
    plan's own peaks; and its deviation per joint."""
    tau = t - t0
    inner = plan.breaks[(plan.breaks > t0) & (plan.breaks < t1)]
    # where the plan's acceleration steps it has no jerk bound of its own to keep
    steps = np.zeros(plan.pp.n_joints, dtype=bool)
    for b in [t0, t1, *inner]:
        steps |= plan.accel_jumps(float(b))
    dev = np.max(np.abs(polyval_derivs(coeffs, tau, 0) - plan_vals[0]), axis=1)
    if np.any(dev > tol):
        return False, dev
    for o in range(1, 4):
        bound = np.maximum(limits[o - 1], np.max(np.abs(plan_vals[o]), axis=1))
        if o == 3:
            bound = np.where(steps, np.inf, bound)
        if np.any(np.max(np.abs(polyval_derivs(coeffs, tau, o)), axis=1)
                  > bound * (1 + LIMIT_SLACK)):
            return False, dev
    return True, dev


def _merge(pp: PiecewisePolynomial, min_duration: float, tol: np.ndarray,
           limits: np.ndarray) -> tuple[PiecewisePolynomial, int, np.ndarray] | str:
    """One pass of the merge at the plan's own timing; a reason string where it fails."""
    plan = _Plan(pp)
    end = pp.duration
    eps = 1e-12 * max(1.0, end)
    out: list[tuple[float, float, FloatPiece, bool]] = []  # (t0, t1, piece, merged)
    dev = np.zeros(pp.n_joints)
    t = 0.0
    while t < end - eps:
        b = plan.next_break(t, eps)
        if b - t >= min_duration:
            out.append((t, b, plan.exact(t, b), False))
            t = b
            continue
        t0 = t
        if end - t0 < min_duration and out:  # the move's tail: join the piece before
            t0 = out.pop()[0]
        t1 = min(t0 + min_duration, end)
        if end - t1 < min_duration:
            t1 = end
        else:
            nb = plan.next_break(t1 - eps, eps)
            if nb - t1 < min_duration:  # leave no sliver of the piece it reaches into
                t1 = nb if end - nb >= min_duration or nb >= end else end
        while True:
            ts, vals = plan.samples(t0, t1)
            coeffs = fit_quintic(t1 - t0, plan.state(t0, True), plan.state(t1, False),
                                 ts - t0, vals[0], plan.accel_jumps(t0), plan.accel_jumps(t1))
            ok, d = _fits(plan, t0, t1, coeffs, tol, limits, ts, vals)
            if ok:
                break
            if t1 >= end or t1 - t0 >= MAX_SPAN_FACTOR * min_duration:
                worst = int(np.argmax(d / tol))
                return (f"no quintic over t = {t0:.4f}..{t1:.4f} s stays within "
                        f"{tol[worst]:.3g} rad of the plan (joint {worst} off by "
                        f"{d[worst]:.3g} rad) and within its limits")
            t1 = plan.next_break(t1, eps)
            if end - t1 < min_duration:
                t1 = end
        out.append((t0, t1, FloatPiece(t1 - t0, coeffs), True))
        dev = np.maximum(dev, d)
        t = t1
    merged = sum(1 for *_, m in out if m)
    return PiecewisePolynomial([p for _, _, p, _ in out]), merged, dev


def merge_short_pieces(pp: PiecewisePolynomial, min_duration: float, tolerance: np.ndarray,
                       v_max: np.ndarray, a_max: np.ndarray, j_max: np.ndarray,
                       accept: Callable[[PiecewisePolynomial], str | None] | None = None,
                       tick_hz: float | None = None) -> MergeResult:
    """``pp`` with every piece at least ``min_duration`` s long (see the module docstring).

    ``tolerance`` (rad, per joint): how far a merged piece may deviate from the plan;
    ``v_max``, ``a_max``, ``j_max``: the joints' limits, which a merged piece keeps.
    ``accept(trajectory)``: a further check of a merged trajectory (the board's envelope,
    from the layers that know it), the reason it fails or None; a refused merge is tried
    again at the next stretch. A move shorter than ``min_duration`` becomes one piece.
    With ``tick_hz`` a re-timed move still lasts a whole number of control ticks
    (:func:`armloop.host.model.trajectory.ticks.whole_ticks`), so it ends on its target.
    Raises :class:`PlanningError` when even re-timed by the largest of :data:`STRETCHES`
    no merge fits.
    """
    tol = np.broadcast_to(np.asarray(tolerance, dtype=float), (pp.n_joints,))
    limits = np.stack([np.broadcast_to(np.asarray(x, dtype=float), (pp.n_joints,))
                       for x in (v_max, a_max, j_max)])
    if pp.duration <= 0.0 or all(p.duration >= min_duration for p in pp.pieces):
        return MergeResult(pp, 1.0, 0, np.zeros(pp.n_joints))
    def attempt(s: float) -> MergeResult | str:
        if tick_hz is not None and s != 1.0:
            s = whole_ticks(pp.duration * s, tick_hz) / pp.duration
        got = _merge(stretch_trajectory(pp, s) if s != 1.0 else pp, min_duration, tol, limits)
        if isinstance(got, str):
            return got
        traj, merged, dev = got
        reason = accept(traj) if accept is not None else None
        return MergeResult(traj, s, merged, dev) if reason is None else reason

    reason = ""
    failed = None
    for s in STRETCHES:
        got = attempt(s)
        if isinstance(got, MergeResult):
            best = got
            lo = failed
            for _ in range(BISECTIONS if lo is not None else 0):  # the least slow-down
                mid = 0.5 * (lo + best.stretch)
                trial = attempt(mid)
                if isinstance(trial, MergeResult):
                    best = trial
                else:
                    lo = mid
            return best
        reason, failed = got, s
    raise PlanningError(
        f"the move cannot be made of pieces of at least {min_duration * 1e3:.1f} ms (what "
        f"the board's queue needs), even {STRETCHES[-1]:g} times slower: {reason}; plan a "
        "smoother move (the quintic profile), a lower control rate, or an arm with fewer "
        "joints (a deeper queue)")
