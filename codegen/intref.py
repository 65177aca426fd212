"""Integer reference of the generated control step: the spec of ``armloop_control.c``.

Each function here has exactly the integer semantics of the C function of the same
name (``templates/armloop_control.c.j2``), operation for operation: C shifts of
negative values floor, every clamp and wrap where the C has one. The sequence of
operations is written once (``_step``, ``_gravity``, ``_enable``) over words that are
either Python ints or int64 numpy arrays, with the C semantics the two do not share in
small helpers (``_wrap32``, ``_clamp``, ``_gain``, ``_select``). The public functions run
it on Python ints (one call, as the runtime's reference makes every tick); the
``*_batch`` functions run it on the columns of (vectors, n) arrays, element-wise, for the
100,000-vector checks. Both are therefore the same computation, not two copies kept equal.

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

# ----------------------------------------------------------------------------- C semantics
# The functions below are written once over "words": a Python int (one vector) or an int64
# numpy array (the same word of many independent vectors, element-wise; int64 holds every
# intermediate of the step exactly). ``+ - * & |``, comparisons and ``>>`` (arithmetic on
# both, as gcc's on signed values) mean the same on either; these helpers are the rest.

Word = int | np.ndarray


def _wrap32(x: Word) -> Word:
    """``(int32_t)(uint32_t)x``: x modulo 2^32 into the int32 range."""
    return wrap_np(x, 32) if isinstance(x, np.ndarray) else wrap(x, 32)


def _clamp(x: Word, lim: int) -> Word:
    """``ctl_clamp``/``CLAMP32``: x limited to ±lim (lim >= 0)."""
    if isinstance(x, np.ndarray):
        return np.clip(x, -lim, lim)
    return lim if x > lim else -lim if x < -lim else x


def _gain(g: Gain, x: Word) -> Word:
    """The constant-multiply stage ``g`` applied to x (its C expression)."""
    return g.apply_np(x) if isinstance(x, np.ndarray) else g.apply(x)


def _select(cond, a: Word, b: Word) -> Word:
    """``cond ? a : b``, element-wise when ``cond`` is a batch (a bool array)."""
    if isinstance(cond, np.ndarray):
        return np.where(cond, a, b)
    return a if cond else b


def _any(cond) -> bool:
    """Whether ``cond`` holds for any vector: a term no vector selects need not be computed."""
    return bool(cond.any()) if isinstance(cond, np.ndarray) else bool(cond)


def _all(cond) -> bool:
    """Whether ``cond`` holds for every vector."""
    return bool(cond.all()) if isinstance(cond, np.ndarray) else bool(cond)


def _cos_q15(phi: Word) -> Word:
    """``ctl_cos_q15`` of a uint16 binary angle, Q15 (:func:`armloop.codegen.trig.cos_q15`)."""
    if isinstance(phi, np.ndarray):
        return sin_q15_np((phi + 0x4000) & 0xFFFF)
    return cos_q15(phi)


def _angle(jf: JointFormat, q_q8: Word) -> Word:
    """The joint's uint16 binary angle: bits ``angle_shift..`` of the Q8 pose."""
    if jf.angle_shift > 0:
        return (q_q8 >> jf.angle_shift) & 0xFFFF
    return _wrap32(q_q8 << -jf.angle_shift) & 0xFFFF


# ----------------------------------------------------------------------------- the C functions
# Each takes and returns per-joint lists of words; the public functions below run them on
# Python ints (one call) or on the columns of (vectors, n) arrays (a batch).


def _gravity(f: Formats, q_q8: list) -> list:
    """``gravity_into``: g(q) in torque Q T from the pose in counts Q8."""
    phi = 0
    link = []
    for j, jf in enumerate(f.joints):
        phi = (phi + _angle(jf, q_q8[j])) & 0xFFFF
        link.append(_gain(jf.gravity, _cos_q15(phi)))
    out = [0] * f.n
    acc = 0
    for m in range(f.n - 1, -1, -1):
        acc = acc + link[m]
        out[m] = acc
    return out


def _enable(f: Formats, torque: list, ff: list) -> list:
    """The integral of ``armloop_control_enable``."""
    return [_clamp(_wrap32(_wrap32(torque[j] - ff[j]) << 8), jf.i_limit)
            for j, jf in enumerate(f.joints)]


def _step(f: Formats, integral: list, deriv: list, prev: list, q_meas: list, q_des: list,
          qd_des: list, qdd_des: list, mode: Word, ff_flags: Word) -> tuple[list, ...]:
    """``armloop_control_step``, operation for operation: the one copy of its sequence.

    Returns the new (integral, deriv, prev) and the outputs (duty, torque, ff). Where the
    C branches on the mode or the flags, a batch computes both sides and selects per
    vector; a side no vector takes is skipped (so one call runs the C's path only).
    """
    limp = mode == MODE_LIMP
    zero = [0] * f.n
    if _all(limp):
        return zero, zero, list(q_meas), zero, zero, zero  # armloop_control_reset
    grav = (ff_flags & FF_GRAVITY) != 0
    dyn = ((ff_flags & FF_DYNAMICS) != 0) & (mode == MODE_TRACK)
    ffg = _gravity(f, q_des) if _any(grav) else zero
    res: tuple[list, ...] = ([], [], [], [], [], [])
    for i, jf in enumerate(f.joints):
        ff = _select(grav, ffg[i], 0)
        if _any(dyn):
            ff = ff + _select(dyn, _gain(jf.inertia, _clamp(qdd_des[i], jf.qdd_max))
                              + _gain(jf.velocity, _clamp(qd_des[i], jf.qd_max)), 0)
        y = q_meas[i]
        e = _wrap32(q_des[i] - _wrap32(y << 8))
        e = _clamp(e, jf.e_max)
        dy = _clamp(_wrap32(y - prev[i]), jf.dy_max)
        if jf.alpha:
            x = _wrap32(-(dy * 256) - deriv[i])
            d = _wrap32(deriv[i] + _gain(jf.alpha_stage, x))
            dt = _gain(jf.kd, d)
        else:
            d = -(dy * 256)
            dt = _gain(jf.kd_dy, -dy) if jf.kd_dy else _gain(jf.kd, d)
        pt = _gain(jf.kp, e)
        it = integral[i]
        u = pt + (it >> 8) + dt + ff
        lim = jf.torque_limit
        pushing = ((u > lim) & (e > 0)) | ((u < -lim) & (e < 0))
        it = _select(pushing, it, _clamp(it + _gain(jf.ki, e), jf.i_limit))
        u = _clamp(pt + (it >> 8) + dt + ff, lim)
        du = _clamp(_gain(jf.duty, u), jf.duty_limit)
        if _any(limp):  # armloop_control_reset, outputs 0
            it, d, du, u, ff = (_select(limp, 0, w) for w in (it, d, du, u, ff))
        for out, word in zip(res, (it, d, y, du, u, ff), strict=True):
            out.append(word)
    return res


# ----------------------------------------------------------------------------- one call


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


def _ints(v) -> list[int]:
    return [int(x) for x in v]


def control_reset(f: Formats, q_meas) -> ControlState:
    """``armloop_control_reset``."""
    return ControlState([0] * f.n, [0] * f.n, _ints(q_meas))


def control_enable(f: Formats, q_meas, torque, ff) -> ControlState:
    """``armloop_control_enable``: reset, then integral = clamp((torque - ff) << 8, ±i_limit)."""
    s = control_reset(f, q_meas)
    s.integral = _enable(f, _ints(torque), _ints(ff))
    return s


def gravity(f: Formats, q_q8) -> list[int]:
    """``armloop_gravity``: g(q) in torque Q T from the pose in counts Q8."""
    return _gravity(f, _ints(q_q8))


def torque_to_duty(f: Formats, joint: int, torque: int) -> int:
    """``armloop_torque_to_duty``."""
    if not 0 <= joint < f.n:
        return 0
    return _clamp(f.joints[joint].duty.with_x_max(INT32_MAX).apply(int(torque)), f.pwm_top)


def control_step(f: Formats, s: ControlState, q_meas, q_des, qd_des, qdd_des,
                 mode: int = MODE_TRACK, ff_flags: int = FF_GRAVITY | FF_DYNAMICS) -> StepOutput:
    """``armloop_control_step``: updates ``s`` in place and returns the outputs."""
    s.integral, s.deriv, s.prev, duty, torque, ff = _step(
        f, _ints(s.integral), _ints(s.deriv), _ints(s.prev), _ints(q_meas), _ints(q_des),
        _ints(qd_des), _ints(qdd_des), int(mode), int(ff_flags))
    return StepOutput(duty, torque, ff)


# ----------------------------------------------------------------------------- batches


@dataclass
class BatchState:
    """Many independent states, arrays of shape (vectors, n) int64."""

    integral: np.ndarray
    deriv: np.ndarray
    prev: np.ndarray

    def copy(self) -> BatchState:
        return BatchState(self.integral.copy(), self.deriv.copy(), self.prev.copy())


def _columns(a) -> list[np.ndarray]:
    return list(np.asarray(a, dtype=np.int64).T)


def _stack(cols: list, v: int) -> np.ndarray:
    return np.stack([np.broadcast_to(np.asarray(c, dtype=np.int64), (v,)) for c in cols],
                    axis=1)


def gravity_batch(f: Formats, q_q8: np.ndarray) -> np.ndarray:
    """:func:`gravity` of many poses: q_q8 (V, n) -> torque (V, n)."""
    q = np.asarray(q_q8, dtype=np.int64)
    return _stack(_gravity(f, _columns(q)), q.shape[0])


def control_enable_batch(f: Formats, q_meas, torque, ff) -> BatchState:
    """:func:`control_enable` of many vectors, each argument (V, n)."""
    q = np.asarray(q_meas, dtype=np.int64)
    integral = _stack(_enable(f, _columns(torque), _columns(ff)), q.shape[0])
    return BatchState(integral, np.zeros_like(q), q.copy())


def control_step_batch(f: Formats, s: BatchState, q_meas, q_des, qd_des, qdd_des, mode,
                       ff_flags) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`control_step` of many vectors; ``mode`` and ``ff_flags`` per vector (V,).

    Updates ``s`` in place; returns (duty, torque, ff), each (V, n).
    """
    q_meas = np.asarray(q_meas, dtype=np.int64)
    v = q_meas.shape[0]
    res = _step(f, _columns(s.integral), _columns(s.deriv), _columns(s.prev),
                _columns(q_meas), _columns(q_des), _columns(qd_des), _columns(qdd_des),
                np.asarray(mode, dtype=np.int64), np.asarray(ff_flags, dtype=np.int64))
    s.integral[:], s.deriv[:], s.prev[:], duty, torque, ff = (_stack(c, v) for c in res)
    return duty, torque, ff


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
    "control_enable_batch",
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
