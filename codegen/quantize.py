"""Fixed-point formats of the control step, derived from the model's ranges.

Every signal of the generated control step is an integer with a stated scale; every
constant multiplier is a :class:`Gain` stage, ``y = floor(x·k / 2^shift)`` with the
shift a whole number of bytes and k the shortest constant (1 to 3 bytes) within 2^-10
of the ratio: on the AVR an inline-asm routine of hardware MULs over
only the bytes the input's range needs (``codegen/mulstage.py``), no shift loops, no
division, no 64-bit arithmetic. The scales (``docs/codegen.md``):

* position: measured q in encoder counts (int32), desired q in counts Q8 (int32);
  error e = q_des - (q_meas << 8), counts Q8, clamped to ±``e_max``;
* desired velocity counts/tick Q``fv`` (int32, ``D1 >> (40 - fv)``), desired
  acceleration counts/tick² Q``fa`` (``D2 >> (40 - fa)``), fv and fa multiples of 8
  chosen so the clamped inputs fit 16 bits where one LSB is a negligible torque
  (:data:`FEEDFORWARD_LSB_SHARE`), else 24 bits where they can;
* derivative state counts/tick Q8; measured change per tick clamped to ±``dy_max`` counts;
* torque N·m Q``T`` (int32), integral state N·m Q``T + 8`` (torque = state >> 8);
* angles uint16 binary (65536 per turn), sine/cosine Q15 (codegen/trig.py);
* duty int16, ±``PWM_TOP``.

Ranges carry a factor :data:`MARGIN` of headroom. A model whose ranges or gains do not
fit, or whose rate the chip cannot sustain, raises :class:`UnrepresentableModel`
naming the value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from armloop.codegen.mulstage import Shape, c_functions, x_bytes_for
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError

F_CPU = 16_000_000
PWM_TOP = 255  # 8-bit PWM timers: duty resolution 1/255
MARGIN = 2.0  # headroom on every derived range
INT32_MAX = (1 << 31) - 1
TORQUE_BITS_MAX = 24
INTEGRAL_EXTRA_BITS = 8
POSITION_FRAC_BITS = 8  # q_des and the error: counts Q8
DERIV_FRAC_BITS = 8  # derivative state: counts/tick Q8
FD_FRAC_BITS = 40  # forward differences of the pieces (codegen/pieces_fixed.py)
MAX_SHIFT = 40  # largest byte shift of a gain stage
INT24_MAX = (1 << 23) - 1
INT16_MAX = (1 << 15) - 1
#: A desired velocity or acceleration is read as 2 bytes when one LSB of it moves that
#: joint's feedforward by at most this share of its torque limit (else 3 bytes).
FEEDFORWARD_LSB_SHARE = 2.0**-10
#: A stage may use a shorter constant if that costs at most this much (output LSB) at x_max,
CHEAP_STAGE_ERROR_LSB = 0.25
#: or at most this relative error of the factor (a 2-byte constant of at least 2^9): each
#: byte of constant costs one multiply per input byte on the AVR, and 0.1 % of a gain is
#: far below what a model's gains, inertias and masses are known to.
CHEAP_STAGE_REL_ERROR = 2.0**-10
TIMER1_PRESCALERS = ((1, 0b001), (8, 0b010), (64, 0b011), (256, 0b100), (1024, 0b101))
#: Cycles of the generated control step on the ATmega328P: a bound on the worst case
#: measured on simavr by codegen/bench.py (docs/codegen.md has the figures for 1, 2, 4
#: and 6 joints); used to refuse rates the chip cannot run. tests/test_render.py checks
#: that the measured figures stay within it.
STEP_CYCLES_PER_JOINT = 750
STEP_CYCLES_BASE = 100
#: Share of a tick the control step may take; the rest is for the piece evaluation
#: (6 joints, degree 5: 13 %), the link, the HAL and the ISR entry.
STEP_CPU_SHARE = 0.65


class UnrepresentableModel(ArmloopError):
    """The model's ranges, gains or rate do not fit the fixed-point formats or the chip."""


@dataclass(frozen=True)
class Gain:
    """A constant multiplier ``y = floor(x·k / 2^shift)``, shift a multiple of 8.

    ``ratio`` is the real y/x wanted; |x| never exceeds ``x_max``, so the stage reads
    only the low ``x_bytes`` bytes of x (a :class:`armloop.codegen.mulstage.Shape`).
    """

    k: int  # unsigned, k_bytes bytes
    shift: int  # 0, 8, ..., 40
    ratio: float
    x_max: int

    @property
    def value(self) -> float:
        """The ratio actually implemented."""
        return self.k / 2.0**self.shift

    @property
    def p(self) -> int:
        """The exponent of ``value = k·2^(p - 16)`` (how the report prints a stage)."""
        return 16 - self.shift

    @property
    def k_bytes(self) -> int:
        return 1 if self.k < 1 << 8 else 2 if self.k < 1 << 16 else 3

    @cached_property
    def shape(self) -> Shape:
        nx = x_bytes_for(self.x_max)
        sb = self.shift // 8
        # a result below one LSB over the whole input: read more input bytes (same value)
        return Shape(max(nx, sb - self.k_bytes + 1), self.k_bytes, sb)

    def apply(self, x: int) -> int:
        """Integer reference of the C expression."""
        return self.shape.apply(x, self.k) if self.k else 0

    def apply_np(self, x: np.ndarray) -> np.ndarray:
        if self.k == 0:
            return np.zeros_like(np.asarray(x, dtype=np.int64))
        return self.shape.apply_np(x, self.k)

    def with_x_max(self, x_max: int) -> Gain:
        """The same constant for a wider input range (same value wherever both apply)."""
        return Gain(self.k, self.shift, self.ratio, x_max)

    @property
    def y_max(self) -> float:
        return self.value * self.x_max + 1

    def c_expr(self, x: str) -> str:
        """The C expression of this stage applied to ``x`` (an int32 expression)."""
        if self.k == 0:
            return "((int32_t)0)"
        return self.shape.call(x, self.k)


def make_gain(name: str, ratio: float, x_max: int) -> Gain:
    """The stage closest to ``ratio`` (>= 0) for inputs within ±x_max; refuses if none fits.

    k = round(ratio·2^shift) with the smallest byte shift that makes k >= 2^15, so the
    relative error of the constant is at most 2^-16; a constant of fewer bytes (fewer
    multiplies) is taken instead when its error over the whole input range stays within
    :data:`CHEAP_STAGE_ERROR_LSB` of the output.
    """
    if not (math.isfinite(ratio) and ratio >= 0):
        raise UnrepresentableModel(f"{name}: scale factor {ratio} is not a finite value >= 0")
    if ratio == 0:
        return Gain(0, 0, 0.0, x_max)
    shift = next((sh for sh in range(0, MAX_SHIFT + 1, 8) if ratio * 2.0**sh >= 1 << 15),
                 MAX_SHIFT)
    k = round(ratio * 2.0**shift)
    if k < 1 << 15 and (k == 0 or abs(k / 2.0**shift - ratio) * x_max > CHEAP_STAGE_ERROR_LSB):
        raise UnrepresentableModel(f"{name}: factor {ratio:.3g} is too small to represent")
    if k >= 1 << 24:
        raise UnrepresentableModel(
            f"{name}: factor {ratio:.6g} is too large for a 24-bit constant; reduce the gain")
    if x_max >= 1 << 31 or (k / 2.0**shift) * x_max + 1 > INT32_MAX:
        raise UnrepresentableModel(
            f"{name}: factor {ratio:.6g} on inputs up to ±{x_max} would overflow int32; "
            "reduce the gain or the range")
    best = Gain(k, shift, ratio, x_max)
    for sh in range(shift - 8, -1, -8):
        kc = round(ratio * 2.0**sh)
        cand = Gain(kc, sh, ratio, x_max)
        err = abs(cand.value - ratio)
        if kc == 0 or (err * x_max > CHEAP_STAGE_ERROR_LSB and err > ratio * CHEAP_STAGE_REL_ERROR):
            break
        if cand.k_bytes < best.k_bytes:
            best = cand
    return best


@dataclass(frozen=True)
class JointFormat:
    """Everything the control step of one joint needs, in integers."""

    name: str
    bits: int
    counts_per_rad: float
    angle_shift: int  # binary angle = q_des_q8 >> angle_shift (or << -angle_shift)
    e_max: int  # |error| clamp, counts Q8
    dy_max: int  # |measured change per tick| clamp, counts
    qd_max: int  # |desired velocity| clamp, counts/tick Q fv
    qdd_max: int  # |desired acceleration| clamp, counts/tick² Q fa
    alpha: int  # derivative low-pass factor Q16 (0 < alpha < 65536), 0 = filter off
    kp: Gain  # error (counts Q8) -> torque
    ki: Gain  # error (counts Q8) -> integral state (torque Q T+8)
    kd: Gain  # derivative (counts/tick Q8) -> torque
    kd_dy: Gain | None  # filter off: the same stage read from -dy (counts), one byte
    inertia: Gain  # desired acceleration -> torque
    velocity: Gain  # desired velocity -> torque: (viscous + kd)·q̇_des
    gravity: Gain  # cos Q15 of this link's absolute angle -> torque (G of this link)
    duty: Gain  # torque -> duty
    torque_limit: int  # torque Q T
    i_limit: int  # integral state Q T+8
    duty_limit: int  # PWM_TOP
    g_coefficient: float  # N·m: G_m, gravity torque of this link's lever at cos = 1
    duty_per_nm: float  # duty fraction per N·m

    @property
    def duty_within_limit(self) -> bool:
        """The duty of every torque within ±torque_limit is within ±duty_limit already."""
        return max(abs(self.duty.apply(self.torque_limit)),
                   abs(self.duty.apply(-self.torque_limit))) <= self.duty_limit

    @property
    def alpha_stage(self) -> Gain:
        """The low-pass step ``floor(x·alpha / 2^16)`` on x = d_raw - d (|x| <= 2·d_max)."""
        return Gain(self.alpha, 16, self.alpha / 65536.0,
                    2 * (self.dy_max << DERIV_FRAC_BITS))


@dataclass(frozen=True)
class Formats:
    """The whole fixed-point design of one model (see the module docstring)."""

    model_name: str
    model_hash: str
    n: int
    rate_hz: float
    torque_bits: int
    integral_bits: int
    velocity_bits: int  # fv
    accel_bits: int  # fa
    timer1_top: int
    timer1_prescaler: int
    timer1_cs_bits: int
    pwm_top: int
    cycles_estimate: int
    cycles_per_tick: int
    joints: tuple[JointFormat, ...]

    @property
    def torque_lsb(self) -> float:
        return 2.0 ** -self.torque_bits

    def gains_in_c(self) -> list[Gain]:
        """Every stage the generated C applies (the int32-input duty of torque_to_duty too)."""
        out = []
        for j in self.joints:
            out += [j.kp, j.ki, j.kd_dy or j.kd, j.inertia, j.velocity, j.gravity, j.duty,
                    j.duty.with_x_max(INT32_MAX)]
            if j.alpha:
                out.append(j.alpha_stage)
        return [g for g in out if g.k]

    def c_helpers(self) -> str:
        """C definitions of the multiply routines of :meth:`gains_in_c` (codegen/mulstage.py)."""
        return c_functions(g.shape for g in self.gains_in_c())

    def torque_to_int(self, tau: float) -> int:
        return round(tau * 2.0 ** self.torque_bits)

    def torque_from_int(self, t) -> float:
        return t * self.torque_lsb


def gravity_coefficients(model: ArmModel) -> list[float]:
    """G_m (N·m) with g_k(q) = Σ_{m>=k} G_m cos φ_m, φ_m the absolute angle of link m.

    G_m = gravity · (m_m c_m + L_m · (mass of every body beyond link m, tip included)).
    """
    n = model.n
    out = []
    for m in range(n):
        beyond = sum(j.link.mass for j in model.joints[m + 1:]) + model.tip.mass
        jm = model.joints[m]
        out.append(model.gravity * (jm.link.mass * jm.link.com + jm.link.length * beyond))
    return out


def timer1_setting(rate_hz: float) -> tuple[int, int, int]:
    """(TOP, prescaler, CS1 bits) of Timer1 in CTC mode for ``rate_hz`` at 16 MHz, exactly."""
    for pre, cs in TIMER1_PRESCALERS:
        ticks = F_CPU / (pre * rate_hz)
        if ticks <= 65536:
            top = round(ticks) - 1
            if top < 1 or abs((top + 1) - ticks) > 1e-6 * ticks:
                raise UnrepresentableModel(
                    f"control.rate_hz = {rate_hz:g}: Timer1 at 16 MHz cannot produce it exactly "
                    f"(prescaler {pre} gives {F_CPU / (pre * max(top + 1, 1)):.6g} Hz); choose "
                    "a rate that divides 16 MHz, e.g. 200, 250, 500, 1000")
            return top, pre, cs
    raise UnrepresentableModel(f"control.rate_hz = {rate_hz:g} is too low for Timer1")


def _pow2_fit(value: float, candidates: range, limit: int = INT32_MAX) -> int:
    """The largest b in candidates with value·2^b·MARGIN <= limit (-1 if none)."""
    best = -1
    for b in candidates:
        if value * 2.0 ** b * MARGIN <= limit:
            best = b
    return best


def _input_bits(value: float, candidates: range, lsb_ok=lambda b: False) -> int:
    """Fractional bits of a desired-motion input: the largest whose range fits 16 bits
    (a 2-byte multiply) if ``lsb_ok`` accepts its resolution, else the largest whose
    range fits 24 bits (3 bytes), else the largest that fits int32 (-1 if none)."""
    b = _pow2_fit(value, candidates, INT16_MAX - 1)
    if b >= 0 and lsb_ok(b):
        return b
    b = _pow2_fit(value, candidates, INT24_MAX - 1)
    return b if b >= 0 else _pow2_fit(value * MARGIN, candidates)


def quantize(model: ArmModel) -> Formats:
    """Every format and constant for ``model``; raises :class:`UnrepresentableModel`."""
    rate = model.control.rate_hz
    dt = model.control.dt
    top, pre, cs = timer1_setting(rate)
    cycles = STEP_CYCLES_BASE + STEP_CYCLES_PER_JOINT * model.n
    tick = round(F_CPU / rate)
    if cycles > STEP_CPU_SHARE * tick:
        raise UnrepresentableModel(
            f"control.rate_hz = {rate:g}: the control step of {model.n} joints needs about "
            f"{cycles} cycles, more than {STEP_CPU_SHARE:.0%} of the {tick} cycles of a tick "
            f"at 16 MHz; the highest rate for this arm is "
            f"{F_CPU * STEP_CPU_SHARE / cycles:.0f} Hz")

    cpr = [j.encoder.counts / (2 * math.pi) for j in model.joints]
    # desired velocity / acceleration formats: shared by all joints, multiples of 8
    v_counts = max(j.limits.v_max * c * dt for j, c in zip(model.joints, cpr, strict=True))
    a_counts = max(j.limits.a_max * c * dt * dt for j, c in zip(model.joints, cpr, strict=True))

    def lsb_ok(nm_per_unit, ticks_per_s: float):
        """Whether one LSB of an input in counts/tick^k Q b, through the joint's factor
        (N·m per rad/s^k), is within FEEDFORWARD_LSB_SHARE of its torque limit."""
        return lambda b: all(nm_per_unit(j) * ticks_per_s / (c * 2**b)
                             <= FEEDFORWARD_LSB_SHARE * j.drive.torque_limit
                             for j, c in zip(model.joints, cpr, strict=True))

    # (viscous + kd)·q̇_des and inertia·q̈_des
    fv = _input_bits(v_counts, range(0, 33, 8),
                     lsb_ok(lambda j: j.drive.viscous + j.gains.kd, rate))
    fa = _input_bits(a_counts, range(0, 41, 8), lsb_ok(lambda j: j.drive.inertia, rate * rate))
    if fv < 0:
        raise UnrepresentableModel(
            f"joint v_max: {v_counts:.4g} counts per tick does not fit an int32 velocity")
    if fa < 0:
        raise UnrepresentableModel(
            f"joint a_max: {a_counts:.4g} counts per tick² does not fit an int32 acceleration")

    g_coef = gravity_coefficients(model)
    rows = []
    sum_bounds = []
    for i, j in enumerate(model.joints):
        c = cpr[i]
        span = (j.limits.q_max - j.limits.q_min) * c  # counts
        e_max = math.ceil(span * MARGIN * 2**POSITION_FRAC_BITS)
        dy_max = max(16, math.ceil(8 * j.limits.v_max * c * dt))
        qd_max = math.ceil(j.limits.v_max * c * dt * MARGIN * 2**fv)
        qdd_max = math.ceil(j.limits.a_max * c * dt * dt * MARGIN * 2**fa)
        d_max = dy_max << DERIV_FRAC_BITS
        # N·m bounds of each term, for the torque format
        p_nm = j.gains.kp * e_max / (2**POSITION_FRAC_BITS * c)
        d_nm = j.gains.kd * dy_max * rate / c
        ff_nm = (sum(g_coef[i:]) + j.drive.inertia * qdd_max * rate * rate / (c * 2**fa)
                 + (j.drive.viscous + j.gains.kd) * qd_max * rate / (c * 2**fv))
        sum_bounds.append(p_nm + j.gains.i_limit + d_nm + ff_nm + j.drive.torque_limit)
        rows.append((j, c, e_max, dy_max, qd_max, qdd_max, d_max))

    t_sum = _pow2_fit(max(sum_bounds), range(0, TORQUE_BITS_MAX + 1))
    t_int = _pow2_fit(max(j.gains.i_limit for j in model.joints) * 2**INTEGRAL_EXTRA_BITS * 2,
                      range(0, TORQUE_BITS_MAX + 1))
    tb = min(t_sum, t_int)
    worst = max(range(model.n), key=lambda k: sum_bounds[k])
    if tb < 8:
        raise UnrepresentableModel(
            f"joint '{model.joints[worst].name}': the control terms reach "
            f"{sum_bounds[worst]:.4g} N·m at the range limits, too large for a torque format "
            "with 8 fractional bits in int32; reduce kp, kd or the joint range")
    ts = 2.0**tb
    joints = []
    for (j, c, e_max, dy_max, qd_max, qdd_max, d_max), g in zip(rows, g_coef, strict=True):
        nm = j.name
        gains = j.gains
        alpha = 0
        if gains.derivative_cutoff_hz > 0:
            a = dt / (dt + 1.0 / (2 * math.pi * gains.derivative_cutoff_hz))
            alpha = min(65535, max(1, round(a * 65536)))
        if j.motor is not None:
            duty_per_nm = j.motor.winding_resistance / (
                j.motor.gear_ratio * j.motor.torque_constant * j.motor.supply_voltage)
        else:
            duty_per_nm = 1.0 / j.drive.torque_limit
        tl = round(j.drive.torque_limit * ts)
        kd_ratio = gains.kd * rate * ts / (2**DERIV_FRAC_BITS * c)
        kd = make_gain(f"joint '{nm}' kd", kd_ratio, d_max)
        kd_dy = None
        if alpha == 0 and kd.k and dy_max <= 127:
            # d = -dy·256 exactly, so floor(d·k / 2^(s+8)) = floor(-dy·k / 2^s): the stage
            # reads the one-byte change, and the state's stage is the same constant
            kd_dy = make_gain(f"joint '{nm}' kd", kd_ratio * 2**DERIV_FRAC_BITS, dy_max)
            if kd_dy.shift + 8 <= MAX_SHIFT:
                kd = Gain(kd_dy.k, kd_dy.shift + 8, kd_ratio, d_max)
            else:
                kd_dy = None
        joints.append(JointFormat(
            name=nm, bits=j.encoder.bits, counts_per_rad=c,
            angle_shift=j.encoder.bits - POSITION_FRAC_BITS,
            e_max=e_max, dy_max=dy_max, qd_max=qd_max, qdd_max=qdd_max, alpha=alpha,
            kp=make_gain(f"joint '{nm}' kp", gains.kp * ts / (2**POSITION_FRAC_BITS * c), e_max),
            ki=make_gain(f"joint '{nm}' ki", gains.ki * dt * ts * 2**INTEGRAL_EXTRA_BITS
                         / (2**POSITION_FRAC_BITS * c), e_max),
            kd=kd,
            kd_dy=kd_dy,
            inertia=make_gain(f"joint '{nm}' drive.inertia",
                              j.drive.inertia * rate * rate * ts / (2**fa * c), qdd_max),
            velocity=make_gain(f"joint '{nm}' drive.viscous + kd",
                               (j.drive.viscous + gains.kd) * rate * ts / (2**fv * c), qd_max),
            gravity=make_gain(f"joint '{nm}' gravity coefficient", g * ts / 32768.0, 32767),
            duty=make_gain(f"joint '{nm}' torque to duty", duty_per_nm * PWM_TOP / ts, tl),
            torque_limit=tl,
            i_limit=round(gains.i_limit * ts * 2**INTEGRAL_EXTRA_BITS),
            duty_limit=PWM_TOP, g_coefficient=g, duty_per_nm=duty_per_nm,
        ))
    for jf in joints:
        if jf.i_limit + jf.ki.y_max > INT32_MAX / MARGIN:
            raise UnrepresentableModel(
                f"joint '{jf.name}' ki: the integral increment on the largest error "
                f"({jf.ki.y_max:.4g}) plus i_limit does not fit the integral state")
    return Formats(
        model_name=model.name, model_hash=model.model_hash(), n=model.n, rate_hz=rate,
        torque_bits=tb, integral_bits=tb + INTEGRAL_EXTRA_BITS, velocity_bits=fv,
        accel_bits=fa, timer1_top=top, timer1_prescaler=pre, timer1_cs_bits=cs,
        pwm_top=PWM_TOP, cycles_estimate=cycles, cycles_per_tick=tick, joints=tuple(joints),
    )
