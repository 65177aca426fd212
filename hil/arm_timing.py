"""The scenarios' times, derived from the arm: how long its loop takes to settle, how long
its moves take, when to block, pull the cable or stop, and for how long (docs/hil.md,
"Scenarios derived from the arm").

* ``settle_s``: the 2 % settling time of each joint's sampled closed loop
  (:func:`armloop.host.model.analysis.discrete_closed_loop`: ZOH plant linearised at the
  start pose, the firmware's PID, the computation delay) from an initial position error,
  the slowest joint's, and at least :data:`MIN_SETTLE_TICKS` ticks. Every "at rest" and
  "holds" check is judged after it, within :data:`~armloop.hil.scenarios.HOLD_COUNTS` plus
  :func:`hold_band_counts` (the error half a duty step of proportional torque leaves).
* ``stop_s``: the longest a joint takes to decelerate from the joint move's peak speed at
  its ``a_max`` (STOP, UNDERRUN and LINK_LOSS brake so).
* The block of ``blocked-release`` starts a quarter into the joint move and lasts half the
  shorter of the drive watch's two times: the time the first joint's setpoint needs at the
  move's peak speed to leave the following-error bound (so TRACKING never starts counting)
  and the stuck time (so STUCK never latches).
* The cable is pulled, and STOP is sent, part-way into the move (:data:`PULL_FRACTION`,
  :data:`STOP_FRACTION` of its duration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from armloop.codegen.monitor import monitor
from armloop.codegen.quantize import quantize
from armloop.hil.moves import joint_move, start_pose
from armloop.host.model.analysis import discrete_closed_loop, joint_gains, linear_plant
from armloop.host.model.arm import ArmModel
from armloop.host.model.closed_loop import Block, simulate
from armloop.host.model.dynamics import gravity_torque
from armloop.host.model.errors import ArmloopError
from armloop.host.model.plant import default_nonideal
from armloop.host.model.trajectory.pieces import PiecewisePolynomial

SETTLE_BAND = 0.02  # settled: the response to an initial error stays within 2 % of it
MIN_SETTLE_TICKS = 20
#: Beyond this the loop is judged never to settle within a scenario (emulated s).
MAX_SETTLE_S = 30.0
BLOCK_AT_FRACTION = 0.25  # of the joint move, from its start
PULL_FRACTION = 0.4  # of the joint move, wall time after START
STOP_FRACTION = 0.5  # of the joint move
LINK_WATCHDOG_S = 0.5  # the board's link watchdog (docs/protocol.md)


class ArmCannotSettle(ArmloopError):
    """A joint's sampled loop is unstable, or settles slower than a scenario can wait."""


def require_holdable(model: ArmModel, poses: np.ndarray, what: str) -> None:
    """:class:`ArmCannotSettle` naming the joint and the torques if gravity at any of
    ``poses`` (rad, one per row) needs more than a joint's ``drive.torque_limit``."""
    for q in np.atleast_2d(poses):
        g = gravity_torque(model, q)
        for j, jt in enumerate(model.joints):
            if abs(g[j]) >= jt.drive.torque_limit:
                raise ArmCannotSettle(
                    f"joint '{jt.name}' cannot hold the arm {what}: gravity needs "
                    f"{abs(g[j]):.3g} N·m at {np.degrees(q).round(1).tolist()}°, its "
                    f"torque_limit is {jt.drive.torque_limit:.3g} N·m (a stronger drive, "
                    "or a lighter link)")


def _settled_after(m: np.ndarray, s: np.ndarray, steps: int) -> int | None:
    """Steps until the position (state 0) of ``s`` under ``m`` stays within
    :data:`SETTLE_BAND` of its largest excursion; None if not within ``steps``."""
    qs = np.empty(steps)
    for k in range(steps):
        s = m @ s
        qs[k] = s[0]
    peak = np.max(np.abs(qs))
    if peak == 0.0:
        return 0
    out = np.nonzero(np.abs(qs) > SETTLE_BAND * peak)[0]
    last = int(out[-1]) + 1 if out.size else 0
    # still outside within the last tenth of the run: not settled in the time looked at
    return None if last > 0.9 * steps else last


def loop_settling_time(model: ArmModel, joint: int, q: np.ndarray) -> float:
    """Settling time (s) of ``joint``'s sampled closed loop at pose ``q`` from an initial
    position error, until it stays within :data:`SETTLE_BAND` of it; ``inf`` if unstable
    or slower than :data:`MAX_SETTLE_S`."""
    dt = model.control.dt
    gains = joint_gains(model, joint)
    m = discrete_closed_loop(linear_plant(model, joint, q), gains, dt,
                             model.control.computation_delay / dt)
    if np.max(np.abs(np.linalg.eigvals(m))) >= 1.0 - 1e-12:
        return math.inf
    steps = int(MAX_SETTLE_S / dt)
    error = np.zeros(m.shape[0])
    error[0] = error[3] = 1.0  # one unit away, the controller's last sample there too
    k = _settled_after(m, error, steps)
    return math.inf if k is None else (k + 1) * dt


def hold_band_counts(model: ArmModel, joint: int) -> float:
    """Counts a held joint may sit from its setpoint with the drive unmoved: the error whose
    proportional torque is half a duty step, ``0.5 / (duty per N·m · kp)`` rad (a finer error
    does not change the duty; the integral closes it only in its own time)."""
    f = quantize(model)
    kp = model.joints[joint].gains.kp
    if kp <= 0:
        return math.inf
    duty_per_nm = f.pwm_top * f.joints[joint].duty_per_nm
    return 0.5 / (duty_per_nm * kp) * model.joints[joint].encoder.counts / (2 * math.pi)


#: Step (s) of the float simulation that judges whether the arm can follow a move.
FOLLOW_STEP_S = 5e-4
_FOLLOWS: dict[tuple[str, str], float | str] = {}


def _longest_run(flags: np.ndarray) -> int:
    """The longest run of True in ``flags``."""
    edges = np.diff(np.concatenate(([0], np.asarray(flags, dtype=np.int8), [0])))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    return int((ends - starts).max()) if starts.size else 0


def require_followable(model: ArmModel, traj: PiecewisePolynomial, what: str,
                       block: Block | None = None) -> None:
    """:class:`ArmCannotSettle` naming the joint if the model's own closed loop
    (:func:`armloop.host.model.closed_loop.simulate`: the firmware's controller, the arm's
    non-idealities with the drive's saturation, from the start pose) leaves the drive
    watch's following-error bound on ``traj``: the board would stop the move with TRACKING
    and the scenario's expectations would not hold. ``block``: links held still meanwhile
    (times from the move's start), and the run goes on to the settling time after the
    release. Cached per model, move and block."""
    key = (model.model_hash(), what + ("" if block is None else repr(block)))
    if key not in _FOLLOWS:
        extra = MIN_SETTLE_TICKS * model.control.dt
        if block is not None:
            extra += block.end - block.start
        r = simulate(model, traj, traj.duration + extra,
                     q0=start_pose(model), step=FOLLOW_STEP_S, block=block,
                     nonideal=sorted(default_nonideal(model) | {"saturation"}))
        err = np.abs(r.q_des - r.q)
        f = quantize(model)
        mon = monitor(model, f)
        _FOLLOWS[key] = ""
        for j, jt in enumerate(model.joints):
            bound = mon[j].error_q8 / 256.0 / f.joints[j].counts_per_rad
            beyond = err[:, j] > bound
            # the blocked joint may be beyond the bound while it catches up, for less than
            # the tracking time; any other joint beyond it may already be a RUNAWAY
            allowed = (mon[j].track_ticks * model.control.dt
                       if block is not None and j in block.joints else 0.0)
            if _longest_run(beyond) * FOLLOW_STEP_S > allowed:
                _FOLLOWS[key] = (
                    f"joint '{jt.name}' cannot follow {what}: the model's closed loop lags "
                    f"{math.degrees(err[:, j].max()):.3g}° behind, beyond the drive watch's "
                    f"{math.degrees(bound):.3g}° (its drive of {jt.drive.torque_limit:.3g} "
                    f"N·m is short of the move's v_max and a_max: lower [joint.limits] a_max "
                    f"or v_max, or a stronger drive)")
                break
    if _FOLLOWS[key]:
        raise ArmCannotSettle(str(_FOLLOWS[key]))


@dataclass(frozen=True)
class ArmTiming:
    """The arm's scenario times (s; ``block_*`` from the move's start)."""

    settle_s: float
    settle_by_joint: tuple[float, ...]
    move_s: float
    stop_s: float
    block_start_s: float
    block_s: float
    pull_after_s: float
    stop_at_s: float

    def as_dict(self) -> dict[str, float | list[float]]:
        return {k: (round(v, 4) if isinstance(v, float) else [round(x, 4) for x in v])
                for k, v in self.__dict__.items()}

    def require_settling(self, model: ArmModel) -> None:
        """:class:`ArmCannotSettle` naming the joint, unless every loop settles."""
        for j, t in enumerate(self.settle_by_joint):
            if not math.isfinite(t):
                raise ArmCannotSettle(
                    f"joint '{model.joints[j].name}''s sampled loop at "
                    f"{model.control.rate_hz:g} Hz is unstable or settles slower than "
                    f"{MAX_SETTLE_S:g} s (`armloop analyze` shows its margins): holds and moves "
                    "cannot be judged; change its gains or control.rate_hz")


def arm_timing(model: ArmModel) -> ArmTiming:
    """:class:`ArmTiming` of ``model`` (see the module's doc)."""
    q0 = start_pose(model)
    rate = model.control.rate_hz
    by_joint = tuple(loop_settling_time(model, j, q0) for j in range(model.n))
    settle = max(max(by_joint), MIN_SETTLE_TICKS / rate)
    move = joint_move(model)
    t = np.linspace(0.0, move.duration, max(2, int(move.duration * rate) + 1))
    v_peak = np.abs(move.sample(t).qd).max(axis=0)
    stop = float(np.max(v_peak / model.a_max))
    mon = monitor(model, quantize(model))[0]
    cpr = model.joints[0].encoder.counts / (2 * math.pi)
    bound = mon.error_q8 / 256.0 / cpr
    leave = bound / v_peak[0] if v_peak[0] > 0 else math.inf
    block = 0.5 * min(leave, mon.track_ticks / rate + leave, mon.stuck_ticks / rate)
    return ArmTiming(settle_s=settle, settle_by_joint=by_joint, move_s=move.duration,
                     stop_s=stop, block_start_s=BLOCK_AT_FRACTION * move.duration,
                     block_s=block, pull_after_s=PULL_FRACTION * move.duration,
                     stop_at_s=STOP_FRACTION * move.duration)


__all__ = ["ArmCannotSettle", "ArmTiming", "arm_timing", "hold_band_counts",
           "loop_settling_time", "require_followable", "require_holdable"]
