"""Task-space straight lines: the tip moves on a segment, the joints within their limits.

:func:`plan_line` samples the segment from the start tip position to the end, solves
the inverse kinematics at every sample from the previous solution (so the elbow never
flips), refines the grid where the joints move fast, and re-times the path along its
arc length s (m) with a time-optimal forward/backward pass so that every joint's
velocity and acceleration stay within ``v_max`` and ``a_max``, at rest at both ends.
The result is a :class:`PiecewisePolynomial` of cubic Hermite pieces through the
re-timed joint samples — evaluated by the firmware like any other profile — and the
measured facts about it (tip deviation from the line, peak joint rates, distance to
singularities).

:func:`path_deviation` measures how far a joint-space move strays from the straight
line between its end points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import PlanningError
from armloop.host.model.kinematics import (
    forward,
    ik_dls,
    ik_two_link_nearest,
    reach_check,
    singular_values,
    wrap_near,
)
from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial, polyval_derivs


@dataclass(frozen=True)
class LinePlan:
    """A planned straight-line move and what was measured on it.

    Knot arrays have one row per knot k = 0..N: ``s`` arc length (m), ``t`` time (s),
    ``q`` (rad), ``qd`` (rad/s), ``tip`` the line point at s (m). The ``peak_*`` and
    ``max_deviation`` figures are measured on the Hermite pieces themselves.
    """

    trajectory: PiecewisePolynomial
    lengths: np.ndarray  # link lengths (m) the plan was made for
    p_start: np.ndarray  # m
    p_end: np.ndarray  # m
    s: np.ndarray
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    tip: np.ndarray
    sigma_min: np.ndarray  # smallest Jacobian singular value at each knot (m/rad)
    manipulability: np.ndarray  # sqrt(det J Jᵀ) at each knot (m²/rad²)
    peak_qd: np.ndarray  # rad/s per joint, exact maximum of |qd| over the pieces
    peak_qdd: np.ndarray  # rad/s² per joint, exact maximum of |qdd| over the pieces
    max_deviation: float  # m, largest distance of the sampled tip from the segment
    limit_scale: float  # fraction of v_max and a_max the re-timing planned with
    warnings: tuple[str, ...]

    @property
    def duration(self) -> float:
        return self.trajectory.duration

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def closest_singularity(self) -> tuple[float, np.ndarray]:
        """(smallest singular value along the line in m/rad, tip position there in m)."""
        k = int(np.argmin(self.sigma_min))
        return float(self.sigma_min[k]), self.tip[k]

    def tip_path(self, n: int = 2001) -> tuple[np.ndarray, np.ndarray]:
        """Times (s) and tip positions (m, shape (n, 2)) sampled from the pieces."""
        t = np.linspace(0.0, self.duration, n)
        return t, forward(self.lengths, self.trajectory.sample(t).q)


# ----------------------------------------------------------------------------- geometry


def segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (m) of each point (m, 2) from the segment a–b."""
    points = np.atleast_2d(np.asarray(points, dtype=float))
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    ab = b - a
    denom = float(ab @ ab)
    if denom == 0.0:
        return np.linalg.norm(points - a, axis=1)
    lam = np.clip((points - a) @ ab / denom, 0.0, 1.0)
    return np.linalg.norm(points - (a + lam[:, None] * ab), axis=1)


def path_deviation(lengths: np.ndarray, q_start: np.ndarray, q_end: np.ndarray,
                   n: int = 4001) -> float:
    """Largest distance (m) between the tip path of a joint-space move and the segment.

    A joint-space move interpolates every joint on the same normalised profile, so its
    tip path is forward(q_start + λ (q_end − q_start)), λ ∈ [0, 1], whatever the timing.
    The maximum is found on ``n`` samples and refined by golden-section search.
    """
    q0, q1 = np.asarray(q_start, dtype=float), np.asarray(q_end, dtype=float)
    a, b = forward(lengths, q0), forward(lengths, q1)

    def dist(lam: np.ndarray) -> np.ndarray:
        q = q0[None, :] + np.asarray(lam)[:, None] * (q1 - q0)[None, :]
        return segment_distance(forward(lengths, q), a, b)

    lam = np.linspace(0.0, 1.0, n)
    d = dist(lam)
    k = int(np.argmax(d))
    lo, hi = lam[max(k - 1, 0)], lam[min(k + 1, n - 1)]
    g = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(60):
        m1, m2 = hi - g * (hi - lo), lo + g * (hi - lo)
        d1, d2 = dist(np.array([m1, m2]))
        if d1 < d2:
            lo = m1
        else:
            hi = m2
    return float(max(d[k], dist(np.array([0.5 * (lo + hi)]))[0]))


# ----------------------------------------------------------------------------- IK along the line


def _where(p: np.ndarray, s: float) -> str:
    return f"at s = {s * 1e3:.3f} mm, tip ({p[0]:.6f}, {p[1]:.6f}) m"


class _LineIK:
    """Solves the IK at line points, each from a neighbouring solution."""

    def __init__(self, model: ArmModel, p0: np.ndarray, p1: np.ndarray,
                 q_start: np.ndarray, q_end: np.ndarray | None) -> None:
        self.model, self.p0, self.p1 = model, p0, p1
        self.length = float(np.linalg.norm(p1 - p0))
        self.q_start, self.q_end = q_start, q_end
        self.lengths = model.lengths

    def point(self, s: float) -> np.ndarray:
        return self.p0 + (s / self.length) * (self.p1 - self.p0)

    def solve(self, s: float, q_prev: np.ndarray) -> np.ndarray:
        p = self.point(s)
        try:
            reach_check(self.lengths, p)
        except PlanningError as exc:
            raise PlanningError(
                f"straight line leaves the workspace {_where(p, s)}: {exc}"
            ) from None
        m = self.model
        if m.n == 2:
            q = ik_two_link_nearest(self.lengths, p, q_prev)
        else:
            q_ref = None
            if self.q_end is not None:
                q_ref = self.q_start + (s / self.length) * (self.q_end - self.q_start)
            try:
                q = ik_dls(self.lengths, p, q_prev, q_min=m.q_min, q_max=m.q_max,
                           q_ref=q_ref, ref_gain=0.9).q
            except PlanningError:
                self._explain_dls_failure(p, s, q_prev)
                raise
        self._check_limits(q, p, s)
        return q

    def _check_limits(self, q: np.ndarray, p: np.ndarray, s: float) -> None:
        for i, j in enumerate(self.model.joints):
            lo, hi = j.limits.q_min, j.limits.q_max
            if not (lo - 1e-9 <= q[i] <= hi + 1e-9):
                raise PlanningError(
                    f"straight line crosses joint '{j.name}' limit {_where(p, s)}: the joint "
                    f"would need {math.degrees(q[i]):.3f}°, outside "
                    f"[{math.degrees(lo):.3f}°, {math.degrees(hi):.3f}°]"
                )

    def _explain_dls_failure(self, p: np.ndarray, s: float, q_prev: np.ndarray) -> None:
        try:
            q_free = ik_dls(self.lengths, p, q_prev).q
        except PlanningError:
            raise PlanningError(
                f"inverse kinematics failed on the straight line {_where(p, s)}"
            ) from None
        self._check_limits(q_free, p, s)
        raise PlanningError(
            f"inverse kinematics within the joint limits failed on the straight line "
            f"{_where(p, s)}"
        )


def _solve_grid(ik: _LineIK, q_start: np.ndarray, max_step: float, max_joint_step: float,
                min_step: float) -> tuple[np.ndarray, np.ndarray]:
    """Knots s (m) and solutions q (rad): uniform in s, halved wherever a joint would move
    more than ``max_joint_step`` between neighbours. A jump that survives halving down to
    ``min_step`` is a discontinuity of the joint path: the line cannot be followed."""
    n0 = max(8, math.ceil(ik.length / max_step))
    s_list = [0.0]
    q_list = [q_start]
    for k in range(1, n0 + 1):
        s_target = ik.length * k / n0
        stack = [s_target]
        while stack:
            s_b = stack[-1]
            s_a, q_a = s_list[-1], q_list[-1]
            q_b = ik.solve(s_b, q_a)
            jump = np.abs(q_b - q_a)
            if float(jump.max()) > max_joint_step:
                if s_b - s_a > min_step:
                    stack.append(0.5 * (s_a + s_b))
                    continue
                i = int(np.argmax(jump))
                p = ik.point(s_a)
                raise PlanningError(
                    f"straight line passes through a singularity {_where(p, s_a)}: joint "
                    f"'{ik.model.joints[i].name}' would have to jump by "
                    f"{math.degrees(jump[i]):.3f}° in {min_step * 1e3:.2e} mm of path"
                )
            s_list.append(s_b)
            q_list.append(q_b)
            stack.pop()
    return np.array(s_list), np.array(q_list)


# ----------------------------------------------------------------------------- re-timing


def _retime(s: np.ndarray, dq: np.ndarray, ddq: np.ndarray, v: np.ndarray,
            a: np.ndarray, singular_ends: tuple[bool, bool] = (False, False),
            x_cap: np.ndarray | None = None) -> np.ndarray:
    """ṡ² (m²/s²) at the knots: the fastest profile within the limits, at rest at both ends.

    ``dq``/``ddq``: q'(s) (rad/m), q''(s) (rad/m²) at the knots; ``v``/``a``: limits.
    With x = ṡ² and s̈ constant on each segment (x_{k+1} = x_k + 2 Δs s̈), joint j's
    acceleration q'_j s̈ + q''_j x lies within ±a_j iff
    s̈ ∈ β_j x ± a_j/|q'_j| with β_j = −q''_j/q'_j. The forward pass takes the largest
    s̈ whose bound holds at both knots of the segment, the backward pass the smallest;
    both are closed-form in x. Each knot is also capped by the velocity limit curve
    min_j (v_j/|q'_j|)² and by the largest x at which some s̈ satisfies every joint.
    An end knot flagged in ``singular_ends`` has an unbounded q'; its bound is skipped
    (the arm is at rest there anyway) so that the move can start or finish at all.
    ``x_cap`` adds caps on x per knot.
    """
    eps = 1e-9
    moving = np.abs(dq) > eps  # (K, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_vel = np.min(np.where(moving, (v / np.abs(dq)) ** 2, np.inf), axis=1)
        # joints that barely move: their acceleration is q'' x alone
        x_still = np.min(np.where(~moving & (np.abs(ddq) > 0), a / np.abs(ddq), np.inf), axis=1)
        beta = np.where(moving, -ddq / np.where(moving, dq, 1.0), 0.0)
        cap = np.where(moving, a / np.abs(np.where(moving, dq, 1.0)), np.inf)
        # some s̈ fits every joint iff every lower bound is below every upper bound:
        # (β_i − β_j) x <= cap_i + cap_j
        db = beta[:, :, None] - beta[:, None, :]
        rhs = cap[:, :, None] + cap[:, None, :]
        pair = moving[:, :, None] & moving[:, None, :] & (db > 0)
        x_acc = np.min(np.where(pair, rhs / np.where(pair, db, 1.0), np.inf), axis=(1, 2))
    x_lim = np.minimum(np.minimum(np.minimum(x_vel, x_still), x_acc), 1e12)
    if x_cap is not None:
        x_lim = np.minimum(x_lim, x_cap)
    x_lim[0] = x_lim[-1] = 0.0

    K = s.size
    ds = np.diff(s)
    x = x_lim.copy()
    inf = np.full(dq.shape[1], np.inf)
    for k in range(K - 1):
        h2 = 2.0 * ds[k]
        # upper bound at knot k: x_{k+1} <= x_k (1 + 2Δs β) + 2Δs cap
        # (skipped where 1 + 2Δs β <= 0: the step is too coarse for that joint's q''
        # and the bound would stop the move; the bound at k+1 and the caps still hold)
        f = 1.0 + h2 * beta[k]
        up_k = np.where(moving[k] & (f > 0.0), x[k] * f + h2 * cap[k], inf)
        # upper bound at knot k+1: x_{k+1} (1 − 2Δs β) <= x_k + 2Δs cap
        g = 1.0 - h2 * beta[k + 1]
        ok = moving[k + 1] & (g > 0.0) & (k + 1 < K - 1 or not singular_ends[1])
        up_k1 = np.where(ok, (x[k] + h2 * cap[k + 1]) / np.where(ok, g, 1.0), inf)
        if k == 0 and singular_ends[0]:
            up_k = inf
        x[k + 1] = max(0.0, min(x[k + 1], float(up_k.min()), float(up_k1.min())))
    for k in range(K - 2, -1, -1):
        h2 = 2.0 * ds[k]
        # lower bound at knot k: x_k (1 + 2Δs β) <= x_{k+1} + 2Δs cap
        g = 1.0 + h2 * beta[k]
        ok = moving[k] & (g > 0.0) & (k > 0 or not singular_ends[0])
        lo_k = np.where(ok, (x[k + 1] + h2 * cap[k]) / np.where(ok, g, 1.0), inf)
        # lower bound at knot k+1: x_k <= x_{k+1} (1 − 2Δs β) + 2Δs cap
        lo_k1 = inf
        if k + 1 < K - 1 or not singular_ends[1]:
            f = 1.0 - h2 * beta[k + 1]
            lo_k1 = np.where(moving[k + 1] & (f > 0.0), x[k + 1] * f + h2 * cap[k + 1], inf)
        x[k] = max(0.0, min(x[k], float(lo_k.min()), float(np.min(lo_k1))))
    return x


def _hermite_pieces(t: np.ndarray, q: np.ndarray, qd: np.ndarray) -> list[FloatPiece]:
    """Cubic Hermite pieces through positions ``q`` and velocities ``qd`` at times ``t``."""
    pieces = []
    for k in range(t.size - 1):
        h = float(t[k + 1] - t[k])
        q0, q1, v0, v1 = q[k], q[k + 1], qd[k], qd[k + 1]
        c2 = (3.0 * (q1 - q0) - h * (2.0 * v0 + v1)) / h**2
        c3 = (2.0 * (q0 - q1) + h * (v0 + v1)) / h**3
        pieces.append(FloatPiece(h, np.stack([q0, v0, c2, c3], axis=1)))
    return pieces


def _merge_knots(t: np.ndarray, q: np.ndarray, qd: np.ndarray, v_max: np.ndarray,
                 a_max: np.ndarray, tol_q: float, max_span: int) -> list[FloatPiece]:
    """Fewer, longer Hermite pieces through a subset of the knots.

    Greedy: each piece reaches the farthest knot (at most ``max_span`` knots on) for
    which the single cubic stays within ``tol_q`` rad of every skipped knot and within
    the true joint limits. Fewer pieces mean fewer bytes on the link; every piece still
    starts from the exact knot values.
    """
    pieces: list[FloatPiece] = []
    i, last = 0, t.size - 1
    while i < last:
        best_j = i + 1
        best = _hermite_pieces(t[[i, best_j]], q[[i, best_j]], qd[[i, best_j]])[0]
        for j in range(i + 2, min(last, i + max_span) + 1):
            cand = _hermite_pieces(t[[i, j]], q[[i, j]], qd[[i, j]])[0]
            inner = t[i + 1 : j] - t[i]
            err = np.abs(polyval_derivs(cand.coeffs, inner, 0).T - q[i + 1 : j])
            if float(err.max()) > tol_q:
                break
            pv, pa = piece_peaks(PiecewisePolynomial([cand]))
            if np.any(pv[0] > v_max) or np.any(pa[0] > a_max):
                break
            best_j, best = j, cand
        pieces.append(best)
        i = best_j
    return pieces


def piece_peaks(traj: PiecewisePolynomial) -> tuple[np.ndarray, np.ndarray]:
    """Exact maxima of |qd| (rad/s) and |qdd| (rad/s²) on each cubic piece: (P, n) each.

    On a cubic, qdd is linear (extremes at the ends) and qd quadratic (extremes at the
    ends or where qdd = 0).
    """
    c = np.stack([p.coeffs for p in traj.pieces])  # (P, n, d+1)
    if c.shape[2] > 4:
        raise ValueError("piece_peaks handles pieces of degree <= 3")
    c = np.pad(c, ((0, 0), (0, 0), (0, 4 - c.shape[2])))
    h = np.array([p.duration for p in traj.pieces])[:, None]
    c1, c2, c3 = c[..., 1], c[..., 2], c[..., 3]
    a0, a1 = 2.0 * c2, 2.0 * c2 + 6.0 * c3 * h
    v0, v1 = c1, c1 + 2.0 * c2 * h + 3.0 * c3 * h * h
    peak_a = np.maximum(np.abs(a0), np.abs(a1))
    vmax = np.maximum(np.abs(v0), np.abs(v1))
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where(c3 != 0.0, -c2 / (3.0 * np.where(c3 != 0.0, c3, 1.0)), -1.0)
    inside = (tau > 0.0) & (tau < h)
    v_mid = c1 + 2.0 * c2 * tau + 3.0 * c3 * tau * tau
    peak_v = np.where(inside, np.maximum(vmax, np.abs(v_mid)), vmax)
    return peak_v, peak_a


def peak_rates(traj: PiecewisePolynomial) -> tuple[np.ndarray, np.ndarray]:
    """Exact per-joint maxima of |qd| (rad/s) and |qdd| (rad/s²) over cubic pieces."""
    pv, pa = piece_peaks(traj)
    return pv.max(axis=0), pa.max(axis=0)


# ----------------------------------------------------------------------------- planner


def plan_line(
    model: ArmModel,
    q_start: np.ndarray,
    p_end: np.ndarray | None = None,
    q_end: np.ndarray | None = None,
    *,
    max_step: float = 1e-3,
    max_joint_step: float = math.radians(0.5),
    min_step: float = 1e-7,
    limit_scale: float = 0.98,
    singular_warning: float | None = None,
    samples_per_piece: int = 8,
    merge_tolerance: float = 2e-5,
    max_merge: int = 16,
    max_retime_passes: int = 40,
) -> LinePlan:
    """Plan a straight tip line from pose ``q_start`` (rad) to ``p_end`` (m) or ``q_end``.

    Give exactly one of ``p_end`` (tip position, x and y in m) or ``q_end`` (joint pose,
    rad; its tip is the end point, and the line must arrive at that very pose).
    ``max_step``: knot spacing along the line (m) before refinement; ``max_joint_step``:
    largest joint change between knots (rad); ``min_step``: finest spacing (m) before a
    joint jump counts as a discontinuity. The re-timing plans with ``limit_scale`` ×
    (v_max, a_max), then slows down locally wherever a Hermite piece still exceeds a
    true limit (at most ``max_retime_passes`` passes), so the pieces respect the true
    limits exactly (checked on the cubic coefficients, not on samples).
    A knot whose smallest Jacobian singular value is below ``singular_warning``
    (m/rad; default 2 % of the reach) adds a warning. Raises :class:`PlanningError`
    when the line leaves the workspace, crosses a joint limit, passes a singularity
    the joints cannot follow, or does not end at ``q_end``.
    """
    if (p_end is None) == (q_end is None):
        raise PlanningError("give exactly one of the end tip position or the end joint pose")
    if not 0.0 < limit_scale <= 1.0:
        raise ValueError("limit_scale must be in (0, 1]")
    q0 = np.asarray(q_start, dtype=float)
    if q0.shape != (model.n,):
        raise PlanningError(f"start pose: expected {model.n} joint values, got {q0.size}")
    model.check_within_limits(q0, "start pose")
    qe = None
    if q_end is not None:
        qe = np.asarray(q_end, dtype=float)
        if qe.shape != (model.n,):
            raise PlanningError(f"end pose: expected {model.n} joint values, got {qe.size}")
        model.check_within_limits(qe, "end pose")
        p1 = forward(model.lengths, qe)
    else:
        p1 = np.asarray(p_end, dtype=float)
        if p1.shape != (2,) or not np.all(np.isfinite(p1)):
            raise PlanningError(f"end point must be two finite numbers (x, y) in m, got {p_end}")
    lengths = model.lengths
    p0 = forward(lengths, q0)
    length = float(np.linalg.norm(p1 - p0))
    if length < 1e-9:
        raise PlanningError(
            f"start and end tip positions coincide at ({p0[0]:.6f}, {p0[1]:.6f}) m: "
            "a straight line needs two distinct points (use a joint-space move)"
        )

    ik = _LineIK(model, p0, p1, q0, qe)
    s, q = _solve_grid(ik, q0, max_step, max_joint_step, min_step)
    if qe is not None:
        off = wrap_near(qe, q[-1]) - q[-1]
        if float(np.max(np.abs(off))) > 1e-6:
            raise PlanningError(
                "the straight line from the start pose arrives at "
                f"({', '.join(f'{math.degrees(v):.3f}°' for v in q[-1])}), not at the requested "
                f"end pose ({', '.join(f'{math.degrees(v):.3f}°' for v in qe)}): a line keeps "
                "the elbow on its side; give the end as a tip position or choose an end pose "
                "on the same elbow branch"
            )
        q[-1] = wrap_near(qe, q[-1])

    dq = np.gradient(q, s, axis=0, edge_order=2)
    ddq = np.gradient(dq, s, axis=0, edge_order=2)
    tip = np.array([ik.point(v) for v in s])
    sv = singular_values(lengths, q)
    sigma_min, manip = sv[:, 1], sv[:, 0] * sv[:, 1]

    singular_ends = (bool(sigma_min[0] < 1e-6 * model.reach),
                     bool(sigma_min[-1] < 1e-6 * model.reach))
    # Plan with reduced limits; where a Hermite piece still exceeds a true limit (the
    # cubic between knots is not exactly the re-timed path), cap ṡ² at both its knots
    # by the excess — velocity scales with ṡ, acceleration with ṡ² — and plan again.
    v_lim, a_lim = limit_scale * model.v_max, limit_scale * model.a_max
    x_cap = np.full(s.size, np.inf)
    for _ in range(max_retime_passes):
        x = np.minimum(_retime(s, dq, ddq, v_lim, a_lim, singular_ends, x_cap), x_cap)
        sdot = np.sqrt(x)
        speed_sum = sdot[:-1] + sdot[1:]
        if np.any(speed_sum <= 0.0):
            k = int(np.argmin(speed_sum))
            raise PlanningError(
                f"straight line stalls at a singularity {_where(tip[k], s[k])}: the joints "
                "cannot move the tip there at any speed"
            )
        t = np.concatenate([[0.0], np.cumsum(2.0 * np.diff(s) / speed_sum)])
        qd = dq * sdot[:, None]
        qd[0] = qd[-1] = 0.0
        traj = PiecewisePolynomial(_hermite_pieces(t, q, qd))
        pv, pa = piece_peaks(traj)
        rv = np.max(pv / model.v_max, axis=1)
        ra = np.max(pa / model.a_max, axis=1)
        bad = np.flatnonzero((rv > 1.0) | (ra > 1.0))
        if bad.size == 0:
            break
        f = np.minimum((0.95 / np.maximum(rv[bad], 1.0)) ** 2, 0.95 / np.maximum(ra[bad], 1.0))
        for k, fk in zip(bad, f, strict=True):
            x_cap[k] = min(x_cap[k], x[k] * fk)
            x_cap[k + 1] = min(x_cap[k + 1], x[k + 1] * fk)
    else:
        worst = max(float(rv.max()), float(ra.max()))
        raise PlanningError(
            "could not re-time the straight line within the joint limits "
            f"(peak {worst:.3f} × limit after {max_retime_passes} passes); try a finer max_step"
        )
    if merge_tolerance > 0.0:
        traj = PiecewisePolynomial(_merge_knots(t, q, qd, model.v_max, model.a_max,
                                                merge_tolerance / model.reach, max_merge))
        pv, pa = piece_peaks(traj)
    peak_v, peak_a = pv.max(axis=0), pa.max(axis=0)

    tau = np.linspace(0.0, 1.0, samples_per_piece + 1)[1:-1]
    t_check = np.concatenate([t, (t[:-1, None] + np.diff(t)[:, None] * tau[None, :]).ravel()])
    tip_check = forward(lengths, traj.sample(t_check).q)
    max_dev = float(np.max(segment_distance(tip_check, p0, p1)))

    warn_at = 0.02 * model.reach if singular_warning is None else singular_warning
    warnings = []
    k = int(np.argmin(sigma_min))
    if sigma_min[k] < warn_at:
        warnings.append(
            f"the line passes close to a singularity {_where(tip[k], s[k])}: smallest "
            f"singular value {sigma_min[k]:.3e} m/rad (manipulability {manip[k]:.3e}); "
            "the move slows down there"
        )
    return LinePlan(
        trajectory=traj, lengths=lengths, p_start=p0, p_end=p1, s=s, t=t, q=q, qd=qd, tip=tip,
        sigma_min=sigma_min, manipulability=manip, peak_qd=peak_v, peak_qdd=peak_a,
        max_deviation=max_dev, limit_scale=limit_scale, warnings=tuple(warnings),
    )
