"""Joint feedback: the fixed-period discrete PID (float reference) and the seed's plain form.

:class:`PID` is the controller the firmware runs; its update order is the contract that
codegen implements in fixed point (``docs/control.md``). :class:`PlainPID` is the seed
article's simulation form, kept to reproduce its table exactly. Units: rad, rad/s, N·m, s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from armloop.host.model.errors import ArmloopError

ArrayLike = float | np.ndarray


def _param(name: str, value: ArrayLike, non_negative: bool = True) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.ndim != 1:
        raise ArmloopError(f"PID {name}: expected a scalar or one value per joint")
    if not np.all(np.isfinite(arr)):
        raise ArmloopError(f"PID {name}: values must be finite, got {arr}")
    if non_negative and np.any(arr < 0):
        raise ArmloopError(f"PID {name}: values must be >= 0, got {arr}")
    return arr


def derivative_alpha(dt: ArrayLike, cutoff_hz: ArrayLike) -> np.ndarray:
    """Smoothing factor of the derivative low-pass: dt / (dt + 1/(2π fc)); 1 (off) where fc = 0."""
    dt = np.asarray(dt, dtype=float)
    fc = np.asarray(cutoff_hz, dtype=float)
    with np.errstate(divide="ignore"):
        tau = np.where(fc > 0, 1.0 / (2.0 * math.pi * np.where(fc > 0, fc, 1.0)), 0.0)
    return np.atleast_1d(dt / (dt + tau))


class PID:
    """Fixed-period discrete PID, vectorised over joints (all params scalar or shape (n,)).

    Derivative on measurement with an optional first-order low-pass, integral kept in
    torque units (N·m) and clamped to ±i_limit, conditional integration (no integration
    while the output is saturated in the direction of the error), output clamped to
    ±out_limit. Gains in N·m/rad, N·m/(rad·s), N·m·s/rad; dt in s. The exact update is
    in :meth:`step` and ``docs/control.md``.
    """

    integral: np.ndarray  # N·m: sum of ki·e·dt, clamped to ±i_limit
    last_unsaturated: np.ndarray  # N·m: kp·e + integral + kd·d + ff of the last step, pre-clamp

    def __init__(self, kp: ArrayLike, ki: ArrayLike, kd: ArrayLike, i_limit: ArrayLike,
                 out_limit: ArrayLike, dt: float, derivative_cutoff_hz: ArrayLike = 0.0) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ArmloopError(f"PID dt: must be a positive period in s, got {dt}")
        self.kp = _param("kp", kp)
        self.ki = _param("ki", ki)
        self.kd = _param("kd", kd)
        self.i_limit = _param("i_limit", i_limit)
        self.out_limit = _param("out_limit", out_limit)
        self.derivative_cutoff_hz = _param("derivative_cutoff_hz", derivative_cutoff_hz)
        self.dt = float(dt)
        self.alpha = derivative_alpha(self.dt, self.derivative_cutoff_hz)
        try:
            shape = np.broadcast_shapes(self.kp.shape, self.ki.shape, self.kd.shape,
                                        self.i_limit.shape, self.out_limit.shape,
                                        self.alpha.shape)
        except ValueError:
            raise ArmloopError("PID parameters: per-joint arrays have different lengths") from None
        self.n = shape[0]
        self.integral = np.zeros(self.n)
        self.derivative = np.zeros(self.n)  # filtered derivative state d (rad/s)
        self.prev_measured: np.ndarray | None = None
        self.last_unsaturated = np.zeros(self.n)
        self.last_error = np.zeros(self.n)

    @classmethod
    def from_model(cls, model) -> PID:
        """The PID of every joint of ``model``: its gains, i_limit, torque_limit, control dt."""
        js = model.joints
        return cls(
            kp=np.array([j.gains.kp for j in js]),
            ki=np.array([j.gains.ki for j in js]),
            kd=np.array([j.gains.kd for j in js]),
            i_limit=np.array([j.gains.i_limit for j in js]),
            out_limit=np.array([j.drive.torque_limit for j in js]),
            dt=model.control.dt,
            derivative_cutoff_hz=np.array([j.gains.derivative_cutoff_hz for j in js]),
        )

    def _vec(self, value: ArrayLike, what: str) -> np.ndarray:
        arr = np.asarray(value, dtype=float)
        try:
            return np.broadcast_to(arr, (self.n,)).astype(float)
        except ValueError:
            raise ArmloopError(
                f"PID {what}: expected a scalar or {self.n} values, got shape {arr.shape}"
            ) from None

    def reset(self, measured: ArrayLike) -> None:
        """Integral 0, derivative filter 0, previous measurement = ``measured`` (rad)."""
        self.integral = np.zeros(self.n)
        self.derivative = np.zeros(self.n)
        self.prev_measured = self._vec(measured, "measured").copy()
        self.last_unsaturated = np.zeros(self.n)
        self.last_error = np.zeros(self.n)

    def enable(self, measured: ArrayLike, output: ArrayLike, feedforward: ArrayLike = 0.0) -> None:
        """Bumpless start from a known output (N·m).

        Sets previous measurement = ``measured``, derivative filter 0, and
        integral = clamp(output − feedforward, ±i_limit). The next :meth:`step` with
        target == measured == this ``measured`` and the same ``feedforward`` then has
        e = 0 and d = 0, so it returns clamp(integral + feedforward, ±out_limit), i.e.
        exactly ``output`` whenever |output − feedforward| <= i_limit and |output| <= out_limit.
        """
        self.reset(measured)
        want = self._vec(output, "output") - self._vec(feedforward, "feedforward")
        self.integral = np.clip(want, -self.i_limit, self.i_limit)

    def step(self, target: ArrayLike, measured: ArrayLike,
             feedforward: ArrayLike = 0.0) -> np.ndarray:
        """One control period: returns the clamped torque (N·m), shape (n,).

        Order (the contract of the fixed-point code):
        e = target − measured; d_raw = −(measured − prev)/dt; d += alpha·(d_raw − d);
        prev = measured; u = kp·e + I + kd·d + ff; pushing = (u > L and e > 0) or
        (u < −L and e < 0); if not pushing: I = clamp(I + ki·e·dt, ±i_limit);
        tau = clamp(kp·e + I + kd·d + ff, ±L). Before any reset, the first step resets
        to its own measurement (so d = 0).
        """
        target = self._vec(target, "target")
        measured = self._vec(measured, "measured")
        ff = self._vec(feedforward, "feedforward")
        if self.prev_measured is None:
            self.reset(measured)
        e = target - measured
        d_raw = -(measured - self.prev_measured) / self.dt
        self.derivative = self.derivative + self.alpha * (d_raw - self.derivative)
        self.prev_measured = measured.copy()
        unsaturated = self.kp * e + self.integral + self.kd * self.derivative + ff
        pushing = ((unsaturated > self.out_limit) & (e > 0)) | (
            (unsaturated < -self.out_limit) & (e < 0)
        )
        grown = np.clip(self.integral + self.ki * e * self.dt, -self.i_limit, self.i_limit)
        self.integral = np.where(pushing, self.integral, grown)
        self.last_unsaturated = self.kp * e + self.integral + self.kd * self.derivative + ff
        self.last_error = e
        return np.clip(self.last_unsaturated, -self.out_limit, self.out_limit)


class PlainPID:
    """The seed's plain simulation form: error-based derivative, integrates every step, no clamps.

    integral (rad·s) += e·dt; tau = kp·e + ki·integral + kd·de + ff, where de is
    −measured_velocity when that is given (the seed's ``kd * (0.0 - dq)``), else the
    backward difference of the error (0 on the first step).
    """

    def __init__(self, kp: ArrayLike, ki: ArrayLike, kd: ArrayLike, dt: float) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ArmloopError(f"PID dt: must be a positive period in s, got {dt}")
        self.kp = _param("kp", kp)
        self.ki = _param("ki", ki)
        self.kd = _param("kd", kd)
        self.dt = float(dt)
        self.integral: np.ndarray | float = 0.0  # rad·s, unclamped
        self.prev_error: np.ndarray | None = None

    def reset(self) -> None:
        self.integral = 0.0
        self.prev_error = None

    def step(self, target: ArrayLike, measured: ArrayLike,
             measured_velocity: ArrayLike | None = None,
             feedforward: ArrayLike = 0.0) -> np.ndarray:
        """One period; returns the unclamped torque (N·m), in the seed's float operation order."""
        e = np.asarray(target, dtype=float) - np.asarray(measured, dtype=float)
        self.integral = self.integral + e * self.dt
        if measured_velocity is not None:
            de = 0.0 - np.asarray(measured_velocity, dtype=float)
        else:
            de = np.zeros_like(e) if self.prev_error is None else (e - self.prev_error) / self.dt
        self.prev_error = e
        return np.atleast_1d(self.kp * e + self.ki * self.integral + self.kd * de + feedforward)


# ----------------------------------------------------------------------------- the seed's joint

SEED_INERTIA = 0.02  # kg·m², J
SEED_VISCOUS = 0.05  # N·m·s/rad, b
SEED_TAU_GRAVITY = 1.79  # N·m, constant gravity torque of the horizontal shoulder
SEED_DT = 0.001  # s
SEED_T_END = 2.0  # s
SEED_TARGET = math.radians(90.0)


def seed_joint_simulation(kp: float, ki: float, kd: float, feedforward: float = 0.0, *,
                          inertia: float = SEED_INERTIA, viscous: float = SEED_VISCOUS,
                          tau_gravity: float = SEED_TAU_GRAVITY, dt: float = SEED_DT,
                          t_end: float = SEED_T_END, target: float = SEED_TARGET) -> np.ndarray:
    """The seed's 1-DOF joint J·q̈ = τ − b·q̇ − τ_g under :class:`PlainPID`, semi-implicit Euler.

    Reproduces the seed's ``simulate()`` operation for operation: from q = q̇ = 0, each
    step computes τ from the true velocity, then q̇ += q̈·dt, q += q̇·dt. Returns q (rad)
    after every step, shape (int(t_end/dt),).
    """
    pid = PlainPID(kp, ki, kd, dt)
    q, dq = 0.0, 0.0
    steps = int(t_end / dt)
    log = np.empty(steps)
    for k in range(steps):
        tau = float(pid.step(target, q, measured_velocity=dq, feedforward=feedforward)[0])
        ddq = (tau - viscous * dq - tau_gravity) / inertia
        dq += ddq * dt
        q += dq * dt
        log[k] = q
    return log


@dataclass(frozen=True)
class StepSummary:
    """Final angle, steady-state error (target − final) and overshoot, all in degrees."""

    final_deg: float
    error_deg: float
    overshoot_deg: float


def summarize_step(log: np.ndarray, target: float = SEED_TARGET) -> StepSummary:
    """The seed's table row from a log of q (rad): overshoot = max(0, max q − target)."""
    return StepSummary(
        final_deg=float(np.degrees(log[-1])),
        error_deg=float(np.degrees(target - log[-1])),
        overshoot_deg=float(max(0.0, np.degrees(log.max() - target))),
    )


def seed_joint_run(controller: Callable[[float, float], float], *, target: float = SEED_TARGET,
                   t_end: float = 4.0, control_dt: float = 0.005, plant_dt: float = 0.001,
                   q0: float = 0.0, blocked_until: float = 0.0,
                   inertia: float = SEED_INERTIA, viscous: float = SEED_VISCOUS,
                   tau_gravity: float = SEED_TAU_GRAVITY) -> tuple[np.ndarray, np.ndarray]:
    """Sampled-data run of the seed's 1-DOF joint, optionally blocked at ``q0``.

    ``controller(target, measured)`` is called every ``control_dt`` (s) with the true
    angle and returns τ (N·m), held between calls; the plant integrates at ``plant_dt``
    with semi-implicit Euler. While t < ``blocked_until`` the joint is held at q0 with
    zero velocity (an obstacle). Returns (t, q), sampled after every plant step.
    """
    ratio = control_dt / plant_dt
    per_tick = round(ratio)
    if per_tick < 1 or abs(ratio - per_tick) > 1e-9:
        raise ArmloopError("seed_joint_run: control_dt must be a whole multiple of plant_dt")
    steps = int(round(t_end / plant_dt))
    q, dq, tau = q0, 0.0, 0.0
    ts = np.arange(1, steps + 1) * plant_dt
    qs = np.empty(steps)
    for k in range(steps):
        if k % per_tick == 0:
            tau = float(np.asarray(controller(target, q)).reshape(-1)[0])
        if k * plant_dt < blocked_until:
            q, dq = q0, 0.0
        else:
            ddq = (tau - viscous * dq - tau_gravity) / inertia
            dq += ddq * plant_dt
            q += dq * plant_dt
        qs[k] = q
    return ts, qs
