"""Integer reference of the generated control step: the spec of ``armloop_control.c``.

Each function here has exactly the integer semantics of the C function of the same
name (``templates/armloop_control.c.j2``), operation for operation: C shifts of
negative values floor, every clamp and wrap where the C has one. The ``*_batch``
functions are the same computations vectorised over many independent vectors with
numpy (int64 holds every intermediate exactly), used for the 100,000-vector checks;
they are checked against the scalar ones.

Conversions between SI values and the integer formats, the error budgets of the
integer step against the float reference, and :class:`IntegerController` (the integer
step wrapped as a ``armloop.host.model.closed_loop`` controller) live here too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from armloop.codegen.fixed import wrap, wrap_np
from armloop.codegen.pieces_fixed import DEFAULT_BUDGET_COUNTS
from armloop.codegen.quantize import (
    DERIV_FRAC_BITS,
    INT32_MAX,
    INTEGRAL_EXTRA_BITS,
    POSITION_FRAC_BITS,
    Formats,
    Gain,
    JointFormat,
)
from armloop.codegen.trig import SIN_ERROR_BOUND_Q15, cos_q15, sin_q15_np
from armloop.host.model.arm import ArmModel

MODE_LIMP, MODE_HOLD, MODE_TRACK = 0, 1, 2
FF_GRAVITY, FF_DYNAMICS = 0x01, 0x02


def _clamp(x: int, lim: int) -> int:
    return lim if x > lim else -lim if x < -lim else x


def gain_np(g: Gain, x: np.ndarray) -> np.ndarray:
    """Vectorised :meth:`Gain.apply`."""
    return g.apply_np(x)


def _angle(jf: JointFormat, q_q8: int) -> int:
    if jf.angle_shift > 0:
        return (q_q8 >> jf.angle_shift) & 0xFFFF
    return wrap(q_q8 << -jf.angle_shift, 32) & 0xFFFF


@dataclass
class ControlState:
    """``armloop_state_t``: integral (torque Q T+8), derivative (counts/tick Q8), previous y."""

    integral: list[int]
    deriv: list[int]
    prev: list[int]

    def copy(self) -> ControlState:
        return ControlState(list(self.integral), list(self.deriv), list(self.prev))


@dataclass
class StepOutput:
    duty: list[int]
    torque: list[int]
    ff: list[int]


def control_reset(f: Formats, q_meas) -> ControlState:
    """``armloop_control_reset``."""
    return ControlState([0] * f.n, [0] * f.n, [int(v) for v in q_meas])


def control_enable(f: Formats, q_meas, torque, ff) -> ControlState:
    """``armloop_control_enable``: reset, then integral = clamp((torque - ff) << 8, ±i_limit)."""
    s = control_reset(f, q_meas)
    for j, jf in enumerate(f.joints):
        want = wrap(wrap(int(torque[j]) - int(ff[j]), 32) << 8, 32)
        s.integral[j] = _clamp(want, jf.i_limit)
    return s


def gravity(f: Formats, q_q8) -> list[int]:
    """``armloop_gravity``: g(q) in torque Q T from the pose in counts Q8."""
    phi = 0
    link = []
    for j, jf in enumerate(f.joints):
        phi = (phi + _angle(jf, int(q_q8[j]))) & 0xFFFF
        link.append(jf.gravity.apply(cos_q15(phi)))
    out = [0] * f.n
    acc = 0
    for m in range(f.n - 1, -1, -1):
        acc += link[m]
        out[m] = acc
    return out


def torque_to_duty(f: Formats, joint: int, torque: int) -> int:
    """``armloop_torque_to_duty``."""
    if not 0 <= joint < f.n:
        return 0
    return _clamp(f.joints[joint].duty.with_x_max(INT32_MAX).apply(int(torque)), f.pwm_top)


def control_step(f: Formats, s: ControlState, q_meas, q_des, qd_des, qdd_des,
                 mode: int = MODE_TRACK, ff_flags: int = FF_GRAVITY | FF_DYNAMICS) -> StepOutput:
    """``armloop_control_step``: updates ``s`` in place and returns the outputs."""
    n = f.n
    if mode == MODE_LIMP:
        s.integral, s.deriv, s.prev = [0] * n, [0] * n, [int(v) for v in q_meas]
        return StepOutput([0] * n, [0] * n, [0] * n)
    ffg = gravity(f, q_des) if ff_flags & FF_GRAVITY else [0] * n
    dyn = bool(ff_flags & FF_DYNAMICS) and mode == MODE_TRACK
    out = StepOutput([0] * n, [0] * n, [0] * n)
    for i, jf in enumerate(f.joints):
        ff = ffg[i]
        if dyn:
            ff += jf.inertia.apply(_clamp(int(qdd_des[i]), jf.qdd_max))
            ff += jf.velocity.apply(_clamp(int(qd_des[i]), jf.qd_max))
        y = int(q_meas[i])
        e = wrap(int(q_des[i]) - wrap(y << 8, 32), 32)
        e = _clamp(e, jf.e_max)
        dy = _clamp(wrap(y - s.prev[i], 32), jf.dy_max)
        s.prev[i] = y
        if jf.alpha:
            x = wrap(-(dy * 256) - s.deriv[i], 32)
            s.deriv[i] = wrap(s.deriv[i] + jf.alpha_stage.apply(x), 32)
            dt = jf.kd.apply(s.deriv[i])
        else:
            s.deriv[i] = -(dy * 256)
            dt = jf.kd_dy.apply(-dy) if jf.kd_dy else jf.kd.apply(s.deriv[i])
        pt = jf.kp.apply(e)
        u = pt + (s.integral[i] >> 8) + dt + ff
        lim = jf.torque_limit
        if not ((u > lim and e > 0) or (u < -lim and e < 0)):
            s.integral[i] = _clamp(s.integral[i] + jf.ki.apply(e), jf.i_limit)
        u = _clamp(pt + (s.integral[i] >> 8) + dt + ff, lim)
        out.torque[i] = u
        out.ff[i] = ff
        out.duty[i] = _clamp(jf.duty.apply(u), jf.duty_limit)
    return out


# ----------------------------------------------------------------------------- batches


@dataclass
class BatchState:
    """Many independent states, arrays of shape (vectors, n) int64."""

    integral: np.ndarray
    deriv: np.ndarray
    prev: np.ndarray

    def copy(self) -> BatchState:
        return BatchState(self.integral.copy(), self.deriv.copy(), self.prev.copy())


def _clamp_np(x: np.ndarray, lim) -> np.ndarray:
    return np.clip(x, -np.asarray(lim), np.asarray(lim))


def gravity_batch(f: Formats, q_q8: np.ndarray) -> np.ndarray:
    """Vectorised :func:`gravity`: q_q8 (V, n) -> torque (V, n)."""
    q = np.asarray(q_q8, dtype=np.int64)
    phi = np.zeros(q.shape[0], dtype=np.int64)
    link = np.empty_like(q)
    for j, jf in enumerate(f.joints):
        if jf.angle_shift > 0:
            a = (q[:, j] >> jf.angle_shift) & 0xFFFF
        else:
            a = wrap_np(q[:, j] << -jf.angle_shift, 32) & 0xFFFF
        phi = (phi + a) & 0xFFFF
        link[:, j] = gain_np(jf.gravity, sin_q15_np((phi + 0x4000) & 0xFFFF))
    return np.cumsum(link[:, ::-1], axis=1)[:, ::-1]


def control_step_batch(f: Formats, s: BatchState, q_meas, q_des, qd_des, qdd_des, mode,
                       ff_flags) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised :func:`control_step`; ``mode`` and ``ff_flags`` per vector (V,).

    Updates ``s`` in place; returns (duty, torque, ff), each (V, n).
    """
    q_meas = np.asarray(q_meas, dtype=np.int64)
    q_des = np.asarray(q_des, dtype=np.int64)
    qd_des = np.asarray(qd_des, dtype=np.int64)
    qdd_des = np.asarray(qdd_des, dtype=np.int64)
    mode = np.asarray(mode, dtype=np.int64)
    ff_flags = np.asarray(ff_flags, dtype=np.int64)
    limp = mode == MODE_LIMP
    grav = (ff_flags & FF_GRAVITY) != 0
    dyn = ((ff_flags & FF_DYNAMICS) != 0) & (mode == MODE_TRACK)
    ffg = gravity_batch(f, q_des)
    v = q_meas.shape[0]
    duty = np.zeros((v, f.n), dtype=np.int64)
    torque = np.zeros((v, f.n), dtype=np.int64)
    ffo = np.zeros((v, f.n), dtype=np.int64)
    for i, jf in enumerate(f.joints):
        ff = np.where(grav, ffg[:, i], 0)
        ff = ff + np.where(dyn, gain_np(jf.inertia, _clamp_np(qdd_des[:, i], jf.qdd_max))
                           + gain_np(jf.velocity, _clamp_np(qd_des[:, i], jf.qd_max)), 0)
        y = q_meas[:, i]
        e = wrap_np(q_des[:, i] - wrap_np(y << 8, 32), 32)
        e = _clamp_np(e, jf.e_max)
        dy = _clamp_np(wrap_np(y - s.prev[:, i], 32), jf.dy_max)
        if jf.alpha:
            x = wrap_np(-(dy * 256) - s.deriv[:, i], 32)
            deriv = wrap_np(s.deriv[:, i] + jf.alpha_stage.apply_np(x), 32)
            dt = gain_np(jf.kd, deriv)
        else:
            deriv = -(dy * 256)
            dt = gain_np(jf.kd_dy, -dy) if jf.kd_dy else gain_np(jf.kd, deriv)
        pt = gain_np(jf.kp, e)
        u = pt + (s.integral[:, i] >> 8) + dt + ff
        lim = jf.torque_limit
        pushing = ((u > lim) & (e > 0)) | ((u < -lim) & (e < 0))
        integral = np.where(pushing, s.integral[:, i],
                            _clamp_np(s.integral[:, i] + gain_np(jf.ki, e), jf.i_limit))
        u = _clamp_np(pt + (integral >> 8) + dt + ff, lim)
        du = _clamp_np(gain_np(jf.duty, u), jf.duty_limit)
        s.integral[:, i] = np.where(limp, 0, integral)
        s.deriv[:, i] = np.where(limp, 0, deriv)
        s.prev[:, i] = y
        torque[:, i] = np.where(limp, 0, u)
        ffo[:, i] = np.where(limp, 0, ff)
        duty[:, i] = np.where(limp, 0, du)
    return duty, torque, ffo


# ----------------------------------------------------------------------------- conversions


def counts_from_rad(jf: JointFormat, q: float) -> int:
    """Encoder counts of angle q (rad), rounded."""
    return round(q * jf.counts_per_rad)


def rad_from_counts(jf: JointFormat, counts: float) -> float:
    return counts / jf.counts_per_rad


def q8_from_rad(jf: JointFormat, q: float) -> int:
    """Desired position in counts Q8 (floor, as ``(int32_t)(D0 >> 32)``)."""
    return math.floor(q * jf.counts_per_rad * 2**POSITION_FRAC_BITS)


def velocity_from_si(f: Formats, jf: JointFormat, qd: float) -> int:
    """Desired velocity (rad/s) in counts/tick Q fv, rounded."""
    return round(qd * jf.counts_per_rad / f.rate_hz * 2**f.velocity_bits)


def accel_from_si(f: Formats, jf: JointFormat, qdd: float) -> int:
    """Desired acceleration (rad/s²) in counts/tick² Q fa, rounded."""
    return round(qdd * jf.counts_per_rad / f.rate_hz**2 * 2**f.accel_bits)


def si_of_inputs(f: Formats, q_des, qd_des, qdd_des) -> tuple[np.ndarray, ...]:
    """The SI values (rad, rad/s, rad/s²) exactly represented by integer inputs (..., n)."""
    cpr = np.array([jf.counts_per_rad for jf in f.joints])
    q = np.asarray(q_des, dtype=float) / (cpr * 2**POSITION_FRAC_BITS)
    qd = np.asarray(qd_des, dtype=float) * f.rate_hz / (cpr * 2**f.velocity_bits)
    qdd = np.asarray(qdd_des, dtype=float) * f.rate_hz**2 / (cpr * 2**f.accel_bits)
    return q, qd, qdd


# ----------------------------------------------------------------------------- budgets


def _stage_error(g: Gain, x_max: float, lsb: float) -> float:
    """Worst |implemented - wanted| of one stage over |x| <= x_max, in output units (N·m)."""
    return (abs(g.value - g.ratio) * x_max + 1.0) * lsb


def error_budgets(model: ArmModel, f: Formats) -> dict:
    """Worst-case |integer - float| of the feedforward terms (N·m) per joint, from the formats.

    Gravity, for joint k: Σ_{m>=k} G_m·((m+1)·2π/65536 + 2.1/32768) + one LSB and the
    coefficient's rounding per link — the floor of each joint's binary angle (one unit per
    joint up to m), the table's error, the product's floor. Computed torque adds the
    inertia and velocity stages' coefficient rounding at their input clamps and one LSB
    each. Pieces: the setpoint within the forward-difference budget plus the Q8 floor
    (encoder counts). Inputs are compared at the SI values they represent exactly
    (:func:`si_of_inputs`).
    """
    lsb = f.torque_lsb
    unit = 2 * math.pi / 65536
    per_link = []
    for m, jf in enumerate(f.joints):
        floor_units = sum(1 for j in f.joints[: m + 1] if j.angle_shift > 0)
        angle_err = floor_units * unit + SIN_ERROR_BOUND_Q15 / 32768.0
        per_link.append(jf.g_coefficient * angle_err + _stage_error(jf.gravity, 32768, lsb))
    grav = [sum(per_link[k:]) for k in range(f.n)]
    ct = [grav[k] + _stage_error(jf.inertia, jf.qdd_max, lsb)
          + _stage_error(jf.velocity, jf.qd_max, lsb) for k, jf in enumerate(f.joints)]
    # forward-difference pieces: the stage-1 split budget, plus the floor of D0 >> 32
    pieces = DEFAULT_BUDGET_COUNTS + 2.0**-POSITION_FRAC_BITS
    return {"gravity": grav, "computed_torque": ct, "pieces_counts": pieces}


# ----------------------------------------------------------------------------- closed loop


@dataclass
class IntegerController:
    """The integer control step as a ``armloop.host.model.closed_loop`` controller (SI in, N·m out).

    Each tick converts the measured angles to counts (rounded: the plant's encoders are
    already quantised), the desired motion to the integer input formats, runs
    :func:`control_step` and returns its torque in N·m. ``reset`` is called by the loop.
    """

    model: ArmModel
    formats: Formats
    ff_flags: int = FF_GRAVITY | FF_DYNAMICS
    state: ControlState | None = field(default=None, init=False)

    def reset(self, measured) -> None:
        f = self.formats
        self.state = control_reset(f, [counts_from_rad(jf, q)
                                       for jf, q in zip(f.joints, measured, strict=True)])

    def __call__(self, t, target, measured, qd_des, qdd_des) -> np.ndarray:
        f = self.formats
        js = f.joints
        qm = [counts_from_rad(jf, q) for jf, q in zip(js, measured, strict=True)]
        if self.state is None:
            self.state = control_reset(f, qm)
        out = control_step(
            f, self.state, qm,
            [q8_from_rad(jf, q) for jf, q in zip(js, target, strict=True)],
            [velocity_from_si(f, jf, v) for jf, v in zip(js, qd_des, strict=True)],
            [accel_from_si(f, jf, a) for jf, a in zip(js, qdd_des, strict=True)],
            MODE_TRACK, self.ff_flags)
        return np.array(out.torque, dtype=float) * f.torque_lsb


__all__ = [
    "DERIV_FRAC_BITS",
    "INTEGRAL_EXTRA_BITS",
    "BatchState",
    "ControlState",
    "IntegerController",
    "StepOutput",
    "accel_from_si",
    "control_enable",
    "control_reset",
    "control_step",
    "control_step_batch",
    "counts_from_rad",
    "error_budgets",
    "gravity",
    "gravity_batch",
    "q8_from_rad",
    "si_of_inputs",
    "torque_to_duty",
    "velocity_from_si",
]
