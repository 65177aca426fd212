"""The board's watch on every joint's drive, each tick: the constants and their derivation.

After the control step of every tick but in LIMP (``firmware/src/runtime/safety.c``,
``safety_monitor``; the reference is :meth:`armloop.codegen.runtime_ref.Runtime.tick`):

* **TRACKING** -- the following error ``|q_des - q_meas|`` above ``error_q8`` for
  ``track_ticks`` ticks in a row. The bound is the error at which the P term alone asks
  for half the torque limit, ``torque_limit / (2 kp)``, at least 8 counts and at most 10°,
  and never less than :data:`LAG_TICKS` ticks of motion at ``v_max`` (the error of a
  perfect actuator: the count a tick reads is where the previous tick's setpoint took
  the joint, and the drive's torque acts a tick after it is computed -- a smaller bound
  faults a move the arm follows exactly) (``[joint.safety] tracking_error_deg``
  overrides it); the time ``tracking_time``
  (0.1 s). Reaction: a controlled stop (in RUN), then hold, fault latched with the joint.
* **STUCK** -- the torque at its limit for ``stuck_ticks`` ticks (``stuck_time``, 0.25 s)
  while the joint moves by no more than one count: a blocked joint, a dead or unplugged
  encoder.
* **RUNAWAY** -- the error beyond ``error_q8`` while at least a quarter of the torque
  limit pushes to reduce it, and the joint's count moving against that torque on
  :data:`RUNAWAY_TICKS` ticks with no tick between them moving with it (a tick whose count
  did not change neither counts nor ends the run: a runaway slower than a count a tick,
  a low-resolution sensor at a high rate, is caught as well): a motor (or an encoder)
  wired reversed, caught a few ticks after the error passes the bound (a knock that moves
  the joint for one tick, which the drive then pushes back, is not one).

STUCK and RUNAWAY take the joint's ``on_drive_fault`` reaction: ``limp`` (that joint's
drive cut, the others holding) or ``hold``; both latch the fault with the joint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from armloop.codegen.quantize import Formats
from armloop.host.model.arm import ArmModel

MIN_ERROR_COUNTS = 8
#: Ticks a joint's count must move against the torque that should close its error, with no
#: tick moving with it in between.
RUNAWAY_TICKS = 3
MAX_ERROR_DEG = 10.0
#: Ticks of motion at v_max the derived following-error bound always covers: one of
#: read-back (the count read at a tick's start is where the previous tick's setpoint took
#: the joint at best) and one of the drive's lag (the torque acts during the next tick).
LAG_TICKS = 2


@dataclass(frozen=True)
class JointMonitor:
    """One joint's constants (``RT_MONITOR_JOINTS``, rt_monitor_joint_t)."""

    error_q8: int  # following error bound, counts Q8
    track_ticks: int
    stuck_ticks: int
    torque_limit: int  # torque Q (the control step's clamp)
    push: int  # a quarter of it
    limp: bool  # on_drive_fault = "limp"


def lag_error(joint, rate_hz: float) -> float:
    """The following error (rad) of a perfect actuator at ``v_max``: :data:`LAG_TICKS`
    ticks of motion at ``rate_hz``."""
    return LAG_TICKS * joint.limits.v_max / rate_hz


def tracking_error(joint, rate_hz: float) -> float:
    """The following-error bound of ``joint`` at ``rate_hz``, rad (the TOML's, else
    derived; see the module docstring)."""
    if joint.safety.tracking_error is not None:
        return joint.safety.tracking_error
    cpr = joint.encoder.counts / (2 * math.pi)
    derived = (joint.drive.torque_limit / (2 * joint.gains.kp) if joint.gains.kp > 0
               else math.inf)
    bound = min(max(derived, MIN_ERROR_COUNTS / cpr), math.radians(MAX_ERROR_DEG))
    return max(bound, lag_error(joint, rate_hz))


def monitor(model: ArmModel, formats: Formats) -> tuple[JointMonitor, ...]:
    """Every joint's :class:`JointMonitor` for ``model`` in ``formats``."""
    rate = model.control.rate_hz
    out = []
    for j, jf in zip(model.joints, formats.joints, strict=True):
        cpr = j.encoder.counts / (2 * math.pi)
        out.append(JointMonitor(
            error_q8=min((1 << 31) - 1,
                         max(256, round(tracking_error(j, rate) * cpr * 256))),
            track_ticks=min(0xFFFF, max(1, math.ceil(j.safety.tracking_time * rate))),
            stuck_ticks=min(0xFFFF, max(2, math.ceil(j.safety.stuck_time * rate))),
            torque_limit=jf.torque_limit,
            push=max(1, jf.torque_limit // 4),
            limp=j.safety.on_drive_fault == "limp"))
    return tuple(out)


__all__ = ["LAG_TICKS", "RUNAWAY_TICKS", "JointMonitor", "lag_error", "monitor", "tracking_error"]
