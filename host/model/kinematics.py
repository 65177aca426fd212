"""Kinematics of the planar serial chain: forward, Jacobian, inverse (analytic and DLS).

Conventions (the same as :mod:`armloop.host.model.arm`): the chain moves in a vertical x–y plane
with the base joint at the origin; joint 1's angle is measured from the horizontal +x
axis, every later joint's angle relative to the previous link; counter-clockwise is
positive. Lengths in m, angles in rad. Only the tip *position* (x, y) is a task
coordinate; the tip's orientation is free.

Elbow branches of the 2-link arm (:func:`ik_two_link`), named by the sign of q2:

- ``"down"``: q2 >= 0. The elbow lies clockwise of the base→tip line — below it when
  the tip is to the right of the base (x > 0).
- ``"up"``: q2 <= 0. The elbow lies counter-clockwise of the base→tip line — above it
  when the tip is to the right of the base.

The names follow the arm reaching to +x; for a tip to the left of the base the
geometric picture is mirrored (the ``"up"`` elbow hangs below the line). The branch is
a property of the joint solution, not of the world, so a path keeps its branch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from armloop.host.model.errors import PlanningError

ELBOW_BRANCHES = ("up", "down")


def _as_poses(q: np.ndarray | list[float]) -> tuple[np.ndarray, bool]:
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        return q[None, :], True
    if q.ndim != 2:
        raise ValueError(f"joint values must have shape (n,) or (m, n), got {q.shape}")
    return q, False


def absolute_angles(q: np.ndarray) -> np.ndarray:
    """Angle of every link from the +x axis (rad): the running sum of the joint angles."""
    return np.cumsum(np.asarray(q, dtype=float), axis=-1)


def joint_positions(lengths: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Positions (m) of the base, every joint and the tip.

    ``q`` shape (n,) → (n + 1, 2); ``q`` shape (m, n) → (m, n + 1, 2). Row 0 is the base
    at the origin, row n the tip.
    """
    lengths = np.asarray(lengths, dtype=float)
    qq, single = _as_poses(q)
    if qq.shape[1] != lengths.size:
        raise ValueError(f"{qq.shape[1]} joint values for {lengths.size} links")
    th = absolute_angles(qq)
    seg = np.stack([lengths * np.cos(th), lengths * np.sin(th)], axis=-1)  # (m, n, 2)
    pts = np.concatenate([np.zeros((qq.shape[0], 1, 2)), np.cumsum(seg, axis=1)], axis=1)
    return pts[0] if single else pts


def forward(lengths: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Tip position (m): ``q`` shape (n,) → array (x, y); shape (m, n) → (m, 2)."""
    pts = joint_positions(lengths, q)
    return pts[..., -1, :]


def jacobian(lengths: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Tip-position Jacobian d(x, y)/dq (m/rad): (n,) → (2, n); (m, n) → (m, 2, n).

    Column i is the velocity of the tip when joint i turns at 1 rad/s: the vector from
    joint i to the tip, rotated by +90°.
    """
    pts = joint_positions(lengths, q)
    single = pts.ndim == 2
    if single:
        pts = pts[None]
    r = pts[:, -1:, :] - pts[:, :-1, :]  # (m, n, 2): joint i → tip
    jac = np.stack([-r[..., 1], r[..., 0]], axis=1)  # (m, 2, n)
    return jac[0] if single else jac


def singular_values(lengths: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Singular values of the Jacobian, largest first (m/rad): (n,) → (2,); (m, n) → (m, 2).

    For a 1-joint chain the second value is 0.
    """
    jac = jacobian(lengths, q)
    sv = np.linalg.svd(jac, compute_uv=False)
    if sv.shape[-1] < 2:
        sv = np.concatenate([sv, np.zeros(sv.shape[:-1] + (1,))], axis=-1)
    return sv


def manipulability(lengths: np.ndarray, q: np.ndarray) -> np.ndarray | float:
    """Yoshikawa's manipulability sqrt(det(J Jᵀ)) (m²/rad²); 0 at a singularity.

    For the 2-link arm it equals l1·l2·|sin q2|.
    """
    sv = singular_values(lengths, q)
    w = sv[..., 0] * sv[..., 1]
    return float(w) if np.ndim(w) == 0 else w


def wrap_near(q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``q`` shifted by whole turns (2π per joint) to lie within ±π of ``ref``."""
    q = np.asarray(q, dtype=float)
    ref = np.asarray(ref, dtype=float)
    return ref + np.remainder(q - ref + math.pi, 2.0 * math.pi) - math.pi


# ----------------------------------------------------------------------------- 2-link IK


def _two_link_lengths(lengths: np.ndarray) -> tuple[float, float]:
    lengths = np.asarray(lengths, dtype=float)
    if lengths.size != 2:
        raise ValueError(f"analytic IK is for a 2-link arm, got {lengths.size} links")
    return float(lengths[0]), float(lengths[1])


def reach_check(lengths: np.ndarray, p: np.ndarray) -> None:
    """Raise :class:`PlanningError` if tip position ``p`` (m) lies outside the workspace.

    The workspace of a planar chain is the annulus between the smallest and the largest
    distance the tip can have from the base.
    """
    lengths = np.asarray(lengths, dtype=float)
    r_max = float(lengths.sum())
    longest = float(lengths.max())
    r_min = max(0.0, 2.0 * longest - r_max)
    x, y = float(p[0]), float(p[1])
    r = math.hypot(x, y)
    tol = 1e-12 * r_max
    if r > r_max + tol:
        raise PlanningError(
            f"target ({x:.6f}, {y:.6f}) m is {r:.6f} m from the base, beyond the arm's "
            f"reach of {r_max:.6f} m"
        )
    if r < r_min - tol:
        raise PlanningError(
            f"target ({x:.6f}, {y:.6f}) m is {r:.6f} m from the base, inside the "
            f"unreachable core of radius {r_min:.6f} m (reach {r_max:.6f} m)"
        )


def ik_two_link(lengths: np.ndarray, p: np.ndarray, elbow: str = "down") -> np.ndarray:
    """Joint angles (q1, q2) in rad that put the 2-link tip at ``p`` = (x, y) m.

    ``elbow`` is ``"down"`` (q2 >= 0) or ``"up"`` (q2 <= 0); see the module docstring.
    q1 lies in (-π, π]. At the base (only reachable when l1 = l2) q1 = 0 is returned.
    Raises :class:`PlanningError` for an unreachable target.
    """
    if elbow not in ELBOW_BRANCHES:
        raise ValueError(f"elbow must be one of {ELBOW_BRANCHES}, got {elbow!r}")
    l1, l2 = _two_link_lengths(lengths)
    reach_check(lengths, p)
    x, y = float(p[0]), float(p[1])
    r = math.hypot(x, y)
    # cos q2 and sin q2 from factored differences, which stay accurate near the
    # stretched and folded poses; rounding there may step just outside [0, 1]
    one_minus_c = (l1 + l2 - r) * (l1 + l2 + r) / (2.0 * l1 * l2)
    one_plus_c = (r - abs(l1 - l2)) * (r + abs(l1 - l2)) / (2.0 * l1 * l2)
    s2 = math.sqrt(max(0.0, one_minus_c) * max(0.0, one_plus_c))
    q2 = math.atan2(s2, 1.0 - one_minus_c)
    if elbow == "up":
        q2 = -q2
    q1 = math.atan2(y, x) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    if x == 0.0 and y == 0.0:
        q1 = 0.0
    q1 = math.remainder(q1, 2.0 * math.pi)
    return np.array([q1, q2])


def ik_two_link_both(lengths: np.ndarray, p: np.ndarray) -> dict[str, np.ndarray]:
    """Both elbow solutions for tip position ``p``: ``{"up": q, "down": q}``."""
    return {b: ik_two_link(lengths, p, b) for b in ELBOW_BRANCHES}


def ik_two_link_nearest(lengths: np.ndarray, p: np.ndarray, q_prev: np.ndarray) -> np.ndarray:
    """The 2-link solution for ``p`` nearest ``q_prev`` (each joint moved by whole turns
    to within ±π of ``q_prev``; the branch with the smaller largest joint change wins)."""
    q_prev = np.asarray(q_prev, dtype=float)
    best, best_d = None, math.inf
    for q in ik_two_link_both(lengths, p).values():
        q = wrap_near(q, q_prev)
        d = float(np.max(np.abs(q - q_prev)))
        if d < best_d:
            best, best_d = q, d
    assert best is not None
    return best


# ----------------------------------------------------------------------------- DLS IK


@dataclass(frozen=True)
class DLSResult:
    """A converged damped-least-squares solution."""

    q: np.ndarray  # rad, within the limits given
    iterations: int
    residual: float  # m, |p - forward(q)|


def ik_dls(
    lengths: np.ndarray,
    p: np.ndarray,
    q_seed: np.ndarray,
    *,
    q_min: np.ndarray | None = None,
    q_max: np.ndarray | None = None,
    q_ref: np.ndarray | None = None,
    ref_gain: float = 0.5,
    ref_tol: float = 1e-9,
    tol: float = 1e-10,
    max_iter: int = 200,
    damping: float = 1e-3,
) -> DLSResult:
    """Position IK for n joints by damped least squares, started from ``q_seed`` (rad).

    Each iteration takes the Levenberg–Marquardt step
    ``dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e`` (e = target − tip, m); λ starts at ``damping``·reach
    and grows when a step does not reduce |e|, shrinks when it does. Joints that sit
    on a limit (``q_min``/``q_max``, rad) and would be pushed past it are frozen for that
    step, and every iterate is clipped into the limits, so the answer always respects
    them. ``q_ref`` (optional) pulls the redundant motion towards a reference posture
    in the Jacobian's null space (gain ``ref_gain`` per iteration) without moving the
    tip; with it the iteration also runs until the null-space step is below ``ref_tol``
    (rad). Converged when |e| <= ``tol`` (m). Raises :class:`PlanningError` when the target
    is unreachable or the iteration does not converge within ``max_iter``.
    """
    lengths = np.asarray(lengths, dtype=float)
    p = np.asarray(p, dtype=float)
    n = lengths.size
    reach_check(lengths, p)
    lo = np.full(n, -np.inf) if q_min is None else np.asarray(q_min, dtype=float)
    hi = np.full(n, np.inf) if q_max is None else np.asarray(q_max, dtype=float)
    q = np.clip(np.asarray(q_seed, dtype=float).copy(), lo, hi)
    reach = float(lengths.sum())
    lam = damping * reach
    tip, jac = _tip_and_jacobian(lengths, q)
    e = p - tip
    err = float(np.linalg.norm(e))
    it = 0
    while it < max_iter:
        if err <= tol and q_ref is None:
            break
        it += 1
        free = np.ones(n, dtype=bool)
        for _ in range(n):  # drop joints pushed against their limits, then re-solve
            jf = jac * free
            dq = jf.T @ np.linalg.solve(jf @ jf.T + lam * lam * np.eye(2), e)
            if q_ref is not None:
                dq = dq + ref_gain * _null_project(jf, np.asarray(q_ref) - q) * free
            blocked = free & (((q <= lo) & (dq < 0)) | ((q >= hi) & (dq > 0)))
            if not blocked.any():
                break
            free &= ~blocked
        q_new = np.clip(q + dq, lo, hi)
        tip_new, jac_new = _tip_and_jacobian(lengths, q_new)
        e_new = p - tip_new
        err_new = float(np.linalg.norm(e_new))
        if err_new < err or (q_ref is not None and err_new <= max(err, tol)):
            q, e, err, jac = q_new, e_new, err_new, jac_new
            lam = max(lam * 0.3, 1e-12 * reach)
            if q_ref is not None and err <= tol and float(np.max(np.abs(dq))) < ref_tol:
                break
        else:
            lam = lam * 10.0
            if lam > 1e3 * reach:  # no step reduces the error: a local minimum
                break
    if err > tol:
        raise PlanningError(
            f"inverse kinematics did not converge for target ({p[0]:.6f}, {p[1]:.6f}) m: "
            f"residual {err * 1e3:.4f} mm after {it} iterations"
            + (" (joint limits may block it)" if q_min is not None or q_max is not None else "")
        )
    return DLSResult(q, it, err)


def _tip_and_jacobian(lengths: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tip position (2,) and Jacobian (2, n) of one pose: the lean inner loop of DLS."""
    th = np.cumsum(q)
    cx, cy = lengths * np.cos(th), lengths * np.sin(th)
    rx, ry = np.cumsum(cx[::-1])[::-1], np.cumsum(cy[::-1])[::-1]  # joint i → tip
    return np.array([rx[0], ry[0]]), np.array([-ry, rx])


def _null_project(jac: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Component of ``v`` in the null space of ``jac`` (rank-aware)."""
    _, s, vt = np.linalg.svd(jac)
    rank = int(np.sum(s > 1e-9 * max(1.0, s[0] if s.size else 1.0)))
    vr = vt[:rank]
    return v - vr.T @ (vr @ v)
