"""Homing: how the board learns the pose of its quadrature joints, and the constants.

A quadrature encoder counts edges from power-up, so after every boot the board knows a
quadrature joint's pose only when the user said where it powers up (``method = "rest"``)
or once it has found a reference (``firmware/src/runtime/homing.c``; the reference is
:class:`armloop.codegen.runtime_ref.Runtime`). Until then the joint is *unhomed*: the board
holds it where it is and refuses START (``UNHOMED``). Potentiometer joints are absolute.

At boot the board sets each quadrature joint's count to :attr:`JointHoming.boot_counts`:
the rest angle for ``rest``, else the count nearest 0 inside the limits (a number, not a
pose: the joint is held where it is, and every clamp of a hold pose leaves it alone).

The search (``HOME`` with action 0, state HOMING), one joint at a time in index order,
the others holding with gravity feedforward:

* the joint's setpoint moves at ``step_q8`` (counts Q8 per tick, the sign is the
  direction) but never more than ``lead_q8`` ahead of or behind the measured position, so
  a blocked joint is pushed by a bounded error; its torque (and duty) is clamped to
  ``torque``/``duty``; the drive watch leaves that joint alone (the stall below is its
  watch);
* ``switch``/``index``: when the input reads active, the count becomes ``position``
  (counts, nearest): the latch is at a tick start, so it is late by at most one tick of
  motion, ``|step_q8|/256 <= 1/2`` count by default; a joint already on the switch first
  moves the other way until it is off;
* ``hard_stop``: when the joint has moved by no more than one count for ``stall_ticks``
  ticks, the count becomes ``position``;
* a stall during a switch search (an obstacle), or no reference within ``travel_ticks``
  (the whole range plus 10°, at the search speed), latches fault ``HOMING`` with the
  joint; the joint stays unhomed.

Defaults: speed ``min(v_max / 4, 1/2 count per tick)`` but at least 3 counts per stall
time (so a free joint never looks stalled); torque the larger of a quarter of the torque
limit and 1.2 × (the gravity bound of the joint + its static friction), at most the
limit. The gravity bound is the torque of every outboard mass at full lever arm. The lead
is half the tracking bound, but at least the error at which the P term reaches that
torque plus the gravity bound (:func:`push_lead_q8`): the feedforward of an unhomed
joint is the gravity of the pose its count claims, which may push the wrong way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from armloop.codegen.monitor import monitor
from armloop.codegen.quantize import Formats
from armloop.host.model.arm import ArmModel

#: ``method`` codes of rt_home_joint_t.
METHODS = {"none": 0, "rest": 1, "switch": 2, "index": 3, "hard_stop": 4}
#: The HOME message's ``action``.
ACTION_SEARCH, ACTION_AT_REST = 0, 1
TRAVEL_EXTRA_DEG = 10.0
MIN_STALL_COUNTS = 3  # counts a free search moves in one stall time, at least


@dataclass(frozen=True)
class JointHoming:
    """One joint's homing constants (``RT_HOMING_JOINTS``, rt_home_joint_t)."""

    method: int  # METHODS; potentiometer joints 0 (absolute, homed at boot)
    position: int  # counts at the reference (the rest pose, the switch, the stop)
    boot_counts: int  # the count set at boot
    step_q8: int  # setpoint motion per tick, counts Q8, signed (the direction)
    lead_q8: int  # the setpoint's largest distance from the measured position, counts Q8
    torque: int  # torque clamp during the search, torque Q (the control step's)
    duty: int  # the duty of that torque (±PWM_TOP)
    stall_ticks: int  # ticks within one count that make a stall
    travel_ticks: int  # ticks of search before fault HOMING
    active: int  # the input level on the switch
    absolute: bool  # a potentiometer: homed at boot


def gravity_bound(model: ArmModel, i: int) -> float:
    """An upper bound of joint ``i``'s gravity torque over every pose (N·m): each outboard
    mass (link at mid-link, tip masses at the tip) at its full distance from the joint."""
    g = model.gravity
    total, reach = 0.0, 0.0
    for j in model.joints[i:]:
        total += j.link.mass * (reach + j.link.length / 2)
        reach += j.link.length
    return g * (total + (model.tip.gripper_mass + model.tip.payload_mass) * reach)


def search_torque(model: ArmModel, i: int) -> float:
    """The search's torque clamp of joint ``i`` (N·m): the TOML's, else the default."""
    j = model.joints[i]
    if j.homing.torque is not None:
        return j.homing.torque
    need = 1.2 * (gravity_bound(model, i) + max(j.plant.static, j.plant.coulomb))
    return min(j.drive.torque_limit, max(j.drive.torque_limit / 4, need))


def search_speed(model: ArmModel, i: int) -> float:
    """The search speed of joint ``i`` (rad/s): the TOML's, else the default."""
    j = model.joints[i]
    cpr = j.encoder.counts / (2 * math.pi)
    rate = model.control.rate_hz
    if j.homing.speed is not None:
        return j.homing.speed
    floor = MIN_STALL_COUNTS / (j.safety.stuck_time * cpr)
    return max(floor, min(j.limits.v_max / 4, 0.5 * rate / cpr))


def push_lead_q8(model: ArmModel, i: int) -> int:
    """The lead (counts Q8) at which the P term alone reaches the search's torque clamp
    against the largest gravity feedforward: an unhomed joint's feedforward is computed
    at the pose its count claims, not the one it is at, and may push up to the gravity
    bound the wrong way; a shorter lead lets it and the true gravity hold the joint off
    the stop (or push it away), and the search latches a stall that is not the stop."""
    j = model.joints[i]
    if j.gains.kp <= 0:
        return 0
    cpr = j.encoder.counts / (2 * math.pi)
    return math.ceil((search_torque(model, i) + gravity_bound(model, i)) / j.gains.kp
                     * cpr * 256)


def homing(model: ArmModel, formats: Formats) -> tuple[JointHoming, ...]:
    """Every joint's :class:`JointHoming` for ``model`` in ``formats``."""
    rate = model.control.rate_hz
    out = []
    for i, (j, jf, mon) in enumerate(zip(model.joints, formats.joints, monitor(model, formats),
                                         strict=True)):
        cpr = j.encoder.counts / (2 * math.pi)
        h = j.homing
        absolute = j.encoder.kind == "potentiometer"
        position = round(h.position * cpr)
        lo, hi = math.ceil(j.limits.q_min * cpr), math.floor(j.limits.q_max * cpr)
        boot = position if h.method == "rest" else min(hi, max(lo, 0))
        step = max(1, round(search_speed(model, i) / rate * cpr * 256))
        tq = min(jf.torque_limit, math.floor(search_torque(model, i) / j.drive.torque_limit
                                              * jf.torque_limit))
        span = (j.limits.q_max - j.limits.q_min + math.radians(TRAVEL_EXTRA_DEG)) * cpr * 256
        out.append(JointHoming(
            method=0 if absolute else METHODS[h.method], position=position,
            boot_counts=0 if absolute else boot, step_q8=step * h.direction,
            lead_q8=max(256, mon.error_q8 // 2, push_lead_q8(model, i)), torque=tq,
            duty=min(formats.pwm_top, abs(jf.duty.apply(tq))),
            stall_ticks=mon.stuck_ticks, travel_ticks=math.ceil(span / step),
            active=h.active, absolute=absolute))
    return tuple(out)


def boot_homed(model: ArmModel) -> int:
    """Joints homed at boot (bits): potentiometers and ``rest`` joints."""
    return sum(1 << i for i, j in enumerate(model.joints)
               if j.encoder.kind == "potentiometer" or j.homing.method == "rest")


__all__ = ["ACTION_AT_REST", "ACTION_SEARCH", "METHODS", "JointHoming", "boot_homed",
           "gravity_bound", "homing", "push_lead_q8", "search_speed", "search_torque"]
