"""Rigid-body dynamics of the planar chain (float reference).

The chain moves in a vertical plane; joint 1's angle is from the horizontal +x axis,
later joints are relative; gravity acts along −y with magnitude ``model.gravity``.
Masses: link i at ``link.com`` from its joint with inertia ``link.inertia`` about its
centre of mass; the tip mass (gripper + payload) is a point at the end of the last link.
Each joint's drive adds its reflected inertia J on the diagonal of M and a viscous
friction b·q̇. Equations in ``docs/control.md``.

Every function accepts one pose, q of shape (n,), or a batch, shape (..., n); results
gain the same leading dimensions. SI units: rad, rad/s, rad/s², N·m, J.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError

FORMS = ("full", "simplified")
FEEDFORWARD_FORMS = ("full", "simplified", "gravity")


@dataclass(frozen=True)
class _Bodies:
    """The model's constant arrays, built once per model."""

    link: np.ndarray  # (B,) index of the link each body rides on
    mass: np.ndarray  # (B,) kg
    offset: np.ndarray  # (B,) m from that link's joint, along the link
    mask: np.ndarray  # (B, n) True where joint k moves body b (k <= link)
    both: np.ndarray  # (B, n, n) mask[b, k] and mask[b, l]
    kmax: np.ndarray  # (n, n) max(k, l)
    lengths: np.ndarray  # (n,) m
    rotational: np.ndarray  # (n, n) Σ I_b Jw_bᵀ Jw_b, kg·m² (constant for a planar chain)
    drive_inertia: np.ndarray  # (n,) J, kg·m²
    viscous: np.ndarray  # (n,) b, N·m·s/rad


_CACHE: dict[int, tuple[ArmModel, _Bodies]] = {}


def _bodies(model: ArmModel) -> _Bodies:
    hit = _CACHE.get(id(model))
    if hit is not None and hit[0] is model:
        return hit[1]
    n = model.n
    link = np.array(list(range(n)) + [n - 1])
    mass = np.array([j.link.mass for j in model.joints] + [model.tip.mass])
    offset = np.array([j.link.com for j in model.joints] + [model.joints[-1].link.length])
    inertia = np.array([j.link.inertia for j in model.joints] + [0.0])
    mask = np.arange(n)[None, :] <= link[:, None]
    jw = mask.astype(float)
    b = _Bodies(
        link=link, mass=mass, offset=offset, mask=mask,
        both=mask[:, :, None] & mask[:, None, :],
        kmax=np.maximum(np.arange(n)[:, None], np.arange(n)[None, :]),
        lengths=model.lengths,
        rotational=np.einsum("b,bk,bl->kl", inertia, jw, jw),
        drive_inertia=np.array([j.drive.inertia for j in model.joints]),
        viscous=np.array([j.drive.viscous for j in model.joints]),
    )
    if len(_CACHE) > 64:
        _CACHE.clear()
    _CACHE[id(model)] = (model, b)
    return b


def _joint_array(model: ArmModel, value, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != model.n:
        raise ArmloopError(
            f"{what}: expected {model.n} joint values (shape (..., {model.n})), got shape "
            f"{arr.shape}"
        )
    return arr


def _kinematics(model: ArmModel, q: np.ndarray):
    """Joint origins o (..., n, 2), body points p (..., B, 2) and the bodies."""
    b = _bodies(model)
    phi = np.cumsum(q, axis=-1)
    u = np.stack([np.cos(phi), np.sin(phi)], axis=-1)  # (..., n, 2) link directions
    seg = b.lengths[:, None] * u
    o = np.cumsum(seg, axis=-2) - seg  # origin of joint k = sum of links before k
    p = o[..., b.link, :] + b.offset[:, None] * u[..., b.link, :]
    return o, p, b


def _rot90(v: np.ndarray) -> np.ndarray:
    """z × v for planar vectors (..., 2)."""
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


def _jacobians(model: ArmModel, q: np.ndarray):
    """Linear Jacobians Jv (..., B, 2, n) of the body points, their pose derivatives
    dJv (..., B, 2, n, n) with dJv[..., k, l] = ∂Jv[..., k]/∂q_l, the bodies, the joint
    origins and the body points."""
    o, p, b = _kinematics(model, q)
    rel = p[..., :, None, :] - o[..., None, :, :]  # (..., B, n, 2): p_b − o_k
    jv = np.where(b.mask[..., None], _rot90(rel), 0.0)  # (..., B, n, 2)
    jv = np.swapaxes(jv, -1, -2)  # (..., B, 2, n)
    # ∂(z×(p_b − o_k))/∂q_l = z×z×(p_b − o_max(k,l)) = −(p_b − o_max(k,l)) for k, l <= link(b)
    rel_kl = rel[..., :, b.kmax, :]  # (..., B, n, n, 2)
    djv = np.where(b.both[..., None], -rel_kl, 0.0)
    djv = np.moveaxis(djv, -1, -3)  # (..., B, 2, n, n)
    return jv, djv, b, o, p


def _drive(model: ArmModel) -> tuple[np.ndarray, np.ndarray]:
    b = _bodies(model)
    return b.drive_inertia, b.viscous


def gravity_torque(model: ArmModel, q) -> np.ndarray:
    """g(q) = ∂V/∂q (N·m): the torque each joint must supply to hold the pose.

    Joint k carries every mass beyond it: g_k = gravity · Σ m_b (x_b − x_k).
    """
    q = _joint_array(model, q, "gravity_torque q")
    o, p, b = _kinematics(model, q)
    return _gravity(model, o, p, b)


def _gravity(model: ArmModel, o: np.ndarray, p: np.ndarray, b: _Bodies) -> np.ndarray:
    lever = p[..., :, None, 0] - o[..., None, :, 0]  # (..., B, n)
    return model.gravity * np.sum(np.where(b.mask, b.mass[:, None] * lever, 0.0), axis=-2)


def mass_matrix(model: ArmModel, q, include_drive: bool = True) -> np.ndarray:
    """M(q) (kg·m²), (..., n, n): Σ m_b Jv_bᵀ Jv_b + I_b Jw_bᵀ Jw_b (+ diag(J) with the drives)."""
    q = _joint_array(model, q, "mass_matrix q")
    jv, _, b, _, _ = _jacobians(model, q)
    return _mass(model, jv, b, include_drive)


def _mass(model: ArmModel, jv: np.ndarray, b: _Bodies, include_drive: bool) -> np.ndarray:
    m = np.einsum("b,...bik,...bil->...kl", b.mass, jv, jv)
    m = 0.5 * (m + np.swapaxes(m, -1, -2))  # exactly symmetric despite rounding order
    m = m + b.rotational
    if include_drive:
        m = m + np.diag(b.drive_inertia)
    return m


def mass_matrix_derivative(model: ArmModel, q) -> np.ndarray:
    """∂M/∂q, (..., n, n, n) with [..., i, k, j] = ∂M_kj/∂q_i (the drives add nothing)."""
    q = _joint_array(model, q, "mass_matrix_derivative q")
    jv, djv, b, _, _ = _jacobians(model, q)
    return _mass_derivative(jv, djv, b)


def _mass_derivative(jv: np.ndarray, djv: np.ndarray, b: _Bodies) -> np.ndarray:
    half = np.einsum("b,...bxki,...bxj->...ikj", b.mass, djv, jv)
    return half + np.swapaxes(half, -1, -2)


def coriolis_matrix(model: ArmModel, q, qd) -> np.ndarray:
    """C(q, q̇) (N·m·s/rad), (..., n, n), from Christoffel symbols, so Ṁ − 2C is skew.

    C_kj = Σ_i ½(∂M_kj/∂q_i + ∂M_ki/∂q_j − ∂M_ij/∂q_k) q̇_i.
    """
    q = _joint_array(model, q, "coriolis_matrix q")
    qd = _joint_array(model, qd, "coriolis_matrix qd")
    jv, djv, b, _, _ = _jacobians(model, q)
    return _coriolis(_mass_derivative(jv, djv, b), qd)


def _coriolis(dm: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """C from ∂M/∂q laid out [..., i, k, j] = ∂M_kj/∂q_i."""
    gamma = 0.5 * (
        dm  # ∂M_kj/∂q_i at [i, k, j]
        + np.swapaxes(dm, -3, -1)  # ∂M_ki/∂q_j at [i, k, j] = dm[j, k, i]
        - np.moveaxis(dm, -3, -2)  # ∂M_ij/∂q_k at [i, k, j] = dm[k, i, j]
    )
    return np.einsum("...ikj,...i->...kj", gamma, qd)


def _check_form(form: str, allowed: tuple[str, ...]) -> None:
    if form not in allowed:
        raise ArmloopError(f"dynamics form must be one of {', '.join(allowed)}, got {form!r}")


def inverse_dynamics(model: ArmModel, q, qd, qdd, form: str = "full") -> np.ndarray:
    """Joint torque τ (N·m) that produces q̈ at (q, q̇).

    full: M(q) q̈ + C(q, q̇) q̇ + b q̇ + g(q); simplified: J q̈ + b q̇ + g(q), per joint,
    with J = drive.inertia and b = drive.viscous (the seed's single-joint model).
    """
    _check_form(form, FORMS)
    q = _joint_array(model, q, "inverse_dynamics q")
    qd = _joint_array(model, qd, "inverse_dynamics qd")
    qdd = _joint_array(model, qdd, "inverse_dynamics qdd")
    inertia, viscous = _drive(model)
    if form == "simplified":
        return inertia * qdd + viscous * qd + gravity_torque(model, q)
    m, c, g = _rigid_terms(model, q, qd)
    return (np.einsum("...kj,...j->...k", m, qdd) + np.einsum("...kj,...j->...k", c, qd)
            + viscous * qd + g)


def _rigid_terms(model: ArmModel, q: np.ndarray, qd: np.ndarray):
    """M (drives included), C and g from one pass over the kinematics."""
    jv, djv, b, o, p = _jacobians(model, q)
    return (_mass(model, jv, b, True), _coriolis(_mass_derivative(jv, djv, b), qd),
            _gravity(model, o, p, b))


def forward_dynamics(model: ArmModel, q, qd, tau, form: str = "full") -> np.ndarray:
    """q̈ (rad/s²) under the applied joint torque τ (N·m): the inverse of :func:`inverse_dynamics`
    (viscous friction b·q̇ included, nothing else)."""
    _check_form(form, FORMS)
    q = _joint_array(model, q, "forward_dynamics q")
    qd = _joint_array(model, qd, "forward_dynamics qd")
    tau = _joint_array(model, tau, "forward_dynamics tau")
    inertia, viscous = _drive(model)
    if form == "simplified":
        return (tau - viscous * qd - gravity_torque(model, q)) / inertia
    m, c, g = _rigid_terms(model, q, qd)
    rhs = tau - viscous * qd - g - np.einsum("...kj,...j->...k", c, qd)
    return np.linalg.solve(m, rhs[..., None])[..., 0]


def computed_torque(model: ArmModel, q_des, qd_des, qdd_des, form: str = "full") -> np.ndarray:
    """Feedforward τ_ff (N·m) from the desired motion.

    full: inverse_dynamics(full); simplified: J q̈_des + b q̇_des + g(q_des) (the seed's
    τ_ff); gravity: g(q_des) only.
    """
    _check_form(form, FEEDFORWARD_FORMS)
    if form == "gravity":
        return gravity_torque(model, q_des)
    return inverse_dynamics(model, q_des, qd_des, qdd_des, form=form)


def potential_energy(model: ArmModel, q) -> float | np.ndarray:
    """V(q) = gravity · Σ m_b y_b (J), zero with every mass at the height of joint 1."""
    q = _joint_array(model, q, "potential_energy q")
    _, p, b = _kinematics(model, q)
    v = model.gravity * np.sum(b.mass * p[..., 1], axis=-1)
    return float(v) if np.ndim(v) == 0 else v


def kinetic_energy(model: ArmModel, q, qd) -> float | np.ndarray:
    """T = ½ q̇ᵀ M(q) q̇ (J), drive inertias included."""
    qd = _joint_array(model, qd, "kinetic_energy qd")
    m = mass_matrix(model, q)
    t = 0.5 * np.einsum("...k,...kj,...j->...", qd, m, qd)
    return float(t) if np.ndim(t) == 0 else t
