"""The integer reference of the firmware runtime's control tick (``firmware/src/runtime``).

:class:`Runtime` has exactly the integer semantics of ``isr.c`` and ``safety.c``: boot hold,
the piece queue evaluated by forward differences (:class:`Slot`,
:func:`armloop.codegen.pieces_fixed.fd_step`), the setpoint clamp, the STOP deceleration
pieces, underrun, link loss, ESTOP, LIMP, the position-limit fault, and
:func:`armloop.codegen.intref.control_step` in the mode the runtime picks. Positions are
encoder counts (measured) and counts Q8 (setpoints), duties ±PWM_TOP. What calls it between
ticks (the main loop) and the plant it drives are the HIL's (``armloop.hil.prediction``).

Not modelled: encoder faults and overruns.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from armloop.codegen import protocol as P
from armloop.codegen.envelope import velocity_limits
from armloop.codegen.fixed import wrap
from armloop.codegen.intref import (
    FF_DYNAMICS,
    FF_GRAVITY,
    MODE_HOLD,
    MODE_LIMP,
    MODE_TRACK,
    control_reset,
    control_step,
)
from armloop.codegen.monitor import RUNAWAY_TICKS, monitor
from armloop.codegen.pieces_fixed import FixedPiece, fd_step, setpoint_q8
from armloop.codegen.quantize import Formats, quantize
from armloop.host.model.arm import ArmModel

# board states by name; fault codes and command results (ACK status): the protocol table's
_STATE, _FAULT, _ACK = P.codes("State"), P.codes("FaultCode"), P.codes("AckStatus")
LIMP, HOLD, RUN, STOPPING, FAULT = "LIMP", "HOLD", "RUN", "STOPPING", "FAULT"
if {LIMP, HOLD, RUN, STOPPING, FAULT} != set(_STATE):
    raise ImportError(f"the runtime's states {sorted(_STATE)} are not the reference's")
FAULT_NONE, UNDERRUN, LINK_LOSS = _FAULT["NONE"], _FAULT["UNDERRUN"], _FAULT["LINK_LOSS"]
OVERRUN, POSITION_LIMIT, TRACKING = _FAULT["OVERRUN"], _FAULT["POSITION_LIMIT"], _FAULT["TRACKING"]
ESTOP, ENCODER, WATCHDOG_RESET = _FAULT["ESTOP"], _FAULT["ENCODER"], _FAULT["WATCHDOG_RESET"]
STUCK, RUNAWAY = _FAULT["STUCK"], _FAULT["RUNAWAY"]
OK, BAD_STATE, NOT_AT_START = _ACK["OK"], _ACK["BAD_STATE"], _ACK["NOT_AT_START"]
LIMIT_MARGIN_DEG = 2.0  # armloop.codegen.firmware_build.LIMIT_MARGIN_DEG


def _fd_bits(d: int, shift: int) -> int:
    """``RT_FD_BITS``: ``(int32_t)(D >> shift)`` of a signed 64-bit difference."""
    return wrap(d >> shift, 32)


@dataclass
class Slot:
    """One queue slot: per joint the forward differences ``[D0, ..., Dd]`` (int64 values)."""

    joints: list[list[int]]
    ticks: int
    last: bool

    @classmethod
    def from_piece(cls, p: FixedPiece, last: bool) -> Slot:
        return cls([[wrap(int(v), 64) for v in (list(d) + [0] * (p.degree + 1))[:p.degree + 1]]
                    for d in p.diffs], p.ticks, last)


@dataclass
class Runtime:
    """The firmware's control tick in Python integers (``rt_tick``, ``safety_*``).

    :meth:`tick` takes the counts read at the tick start and returns the duty written;
    the ``cmd_*`` methods are the main loop's ``rt_cmd_*`` (taken at the next tick).
    """

    model: ArmModel
    formats: Formats | None = None
    state: str = LIMP
    fault: int = FAULT_NONE
    fault_joint: int = 0xFF
    tick_count: int = 0
    queue: list[Slot] = field(default_factory=list)

    def __post_init__(self) -> None:
        f = self.formats = self.formats or quantize(self.model)
        n = f.n
        self.booted = False
        self.hold_q8 = [0] * n
        self.setpoint_q8 = [0] * n
        self.ctl = control_reset(f, [0] * n)
        self.piece_left = 0
        self.stop: list[list[int]] = [[0, 0, 0] for _ in range(n)]
        self.stop_moving = 0
        self.stop_negative = 0
        self.fault_after_stop = FAULT_NONE
        self.fault_after_stop_joint = 0xFF
        self.cut = 0
        self.monitor = monitor(self.model, f)
        self.qd_limit = velocity_limits(self.model, f)
        self.mon_track = [0] * n
        self.mon_sat = [0] * n
        self.mon_anchor = [0] * n
        self.mon_prev = [0] * n
        self.mon_run = [0] * n
        self.requests: set[str] = set()
        self.last_torque = [0] * n
        rate = self.model.control.rate_hz
        self.decel = []
        self.clamp = []
        self.limits = []
        for j in self.model.joints:  # armloop.codegen.firmware_build.render_runtime_header
            cpr = j.encoder.counts / (2 * math.pi)
            self.decel.append(round(j.limits.a_max * cpr * 2**40 / rate**2))
            self.clamp.append((math.ceil(j.limits.q_min * cpr * 256),
                               math.floor(j.limits.q_max * cpr * 256)))
            margin = max(4, math.ceil(math.radians(LIMIT_MARGIN_DEG) * cpr))
            self.limits.append((math.floor(j.limits.q_min * cpr) - margin,
                                math.ceil(j.limits.q_max * cpr) + margin))

    # -- commands (main loop) --------------------------------------------------------------

    def _at_start(self, s: Slot) -> bool:
        return all(abs(wrap(setpoint_q8(d[0]) - h, 32)) <= 256
                   for d, h in zip(s.joints, self.hold_q8, strict=True))

    def cmd_start(self) -> int:
        if self.state != HOLD:
            return BAD_STATE
        if not self.queue or not self._at_start(self.queue[0]):
            return NOT_AT_START
        self.requests.add("start")
        return OK

    def cmd_stop(self) -> int:
        self.requests.add("stop")
        return OK

    def cmd_estop(self) -> None:
        self.requests.add("estop")

    def cmd_limp(self) -> None:
        self.requests.add("limp")

    def cmd_link_lost(self) -> None:
        self.requests.add("link_lost")

    def cmd_clear_fault(self) -> None:
        self.requests.add("clear")

    # -- safety ----------------------------------------------------------------------------

    def _fault(self, code: int, joint: int = 0xFF) -> None:
        if self.fault == FAULT_NONE:
            self.fault, self.fault_joint = code, joint
        if self.state != LIMP:
            self.hold_q8 = list(self.setpoint_q8)
            self.state = FAULT
        self.queue.clear()

    def _clamp(self, q8: Sequence[int]) -> list[int]:
        """``RT_CLAMP_SETPOINTS``: into the position limits, counts Q8."""
        return [lo if q < lo else hi if q > hi else q
                for q, (lo, hi) in zip(q8, self.clamp, strict=True)]

    def _hold_measured(self, q_meas: Sequence[int]) -> None:
        self.ctl = control_reset(self.formats, q_meas)
        self.hold_q8 = self._clamp([wrap(int(q) << 8, 32) for q in q_meas])
        self.setpoint_q8 = list(self.hold_q8)
        self.mon_track = [0] * self.formats.n
        self.mon_sat = [0] * self.formats.n
        self.mon_run = [0] * self.formats.n
        self.mon_prev = [int(q) for q in q_meas]

    def _begin_stop(self, src: list[list[int]] | None, fault: int) -> None:
        self.stop_moving = self.stop_negative = 0
        for j in range(self.formats.n):
            a = self.decel[j]
            v = src[j][1] if src is not None and len(src[j]) > 1 else 0
            d0 = src[j][0] if src is not None else wrap(self.setpoint_q8[j] << 32, 64)
            if v < 0:
                d2 = a
                self.stop_negative |= 1 << j
            else:
                d2 = wrap(-a, 64)
            self.stop[j] = [d0, v, d2]
            if v != 0:
                self.stop_moving |= 1 << j
            else:
                self.hold_q8[j] = setpoint_q8(d0)
        if self.stop_moving != (1 << self.formats.n) - 1:
            self.hold_q8 = self._clamp(self.hold_q8)
        self.fault_after_stop = fault
        self.fault_after_stop_joint = 0xFF
        self.state = STOPPING
        self.queue.clear()

    def _stop_now_or_latch(self, fault: int) -> None:
        if self.state == RUN:
            self._begin_stop(self.queue[0].joints if self.queue else None, fault)
        elif self.state == STOPPING:
            if fault != FAULT_NONE and self.fault_after_stop == FAULT_NONE:
                self.fault_after_stop = fault
                self.fault_after_stop_joint = 0xFF
        elif fault != FAULT_NONE:
            if self.fault == FAULT_NONE:
                self.fault, self.fault_joint = fault, 0xFF
            if self.state == HOLD:
                self.state = FAULT
            self.queue.clear()
        else:
            self.queue.clear()

    def _begin_tick(self, q_meas: Sequence[int]) -> None:
        if not self.booted:
            self.booted = True
            self._hold_measured(q_meas)
            self.state = HOLD
        req = self.requests
        if "estop" in req:
            if self.state == STOPPING:
                self.state = HOLD
            self._fault(ESTOP)
        if "limp" in req:
            self.queue.clear()
            self.state = LIMP
        if "link_lost" in req:
            self._stop_now_or_latch(LINK_LOSS)
        if "stop" in req:
            self._stop_now_or_latch(FAULT_NONE)
        if "clear" in req:
            if self.state == LIMP:
                self._hold_measured(q_meas)
                self.cut = 0
                self.state = HOLD
            elif self.state == FAULT:
                if self.cut or self.fault in (TRACKING, STUCK, RUNAWAY):
                    self._hold_measured(q_meas)
                self.cut = 0
                self.state = HOLD
            if self.state == HOLD:
                self.fault, self.fault_joint = FAULT_NONE, 0xFF
        if "start" in req and self.state == HOLD and self.queue and self._at_start(self.queue[0]):
            self.piece_left = self.queue[0].ticks
            self.state = RUN
        req.clear()
        if self.state == LIMP:
            return
        bad = 0
        for i in reversed(range(self.formats.n)):
            lo, hi = self.limits[i]
            if q_meas[i] < lo or q_meas[i] > hi:
                bad = i + 1
        if bad and self.fault != POSITION_LIMIT:
            self._fault(POSITION_LIMIT, bad - 1)

    def _piece_done(self, s: Slot, q_out: list[int]) -> None:
        if s.last:
            q_out[:] = self._clamp(q_out)
            self.hold_q8 = list(q_out)
            self.queue.pop(0)
            self.state = HOLD
            return
        if len(self.queue) > 1:
            self.queue.pop(0)
            self.piece_left = self.queue[0].ticks
            return
        self._begin_stop(s.joints, UNDERRUN)

    # -- the tick --------------------------------------------------------------------------

    def tick(self, q_meas: Sequence[int]) -> list[int]:
        """One control tick on the counts read at its start; the duty written (±PWM_TOP)."""
        f = self.formats
        n = f.n
        q_meas = [int(q) for q in q_meas]
        self.tick_count += 1
        self._begin_tick(q_meas)
        q_des, qd_des, qdd_des = [0] * n, [0] * n, [0] * n
        if self.state == RUN:
            s = self.queue[0]
            for j, d in enumerate(s.joints):
                qd_des[j] = _fd_bits(d[1], 40 - f.velocity_bits) if len(d) > 1 else 0
                qdd_des[j] = _fd_bits(d[2], 40 - f.accel_bits) if len(d) > 2 else 0
                q_des[j] = fd_step(d)
            self.piece_left -= 1
            if self.piece_left == 0:
                self._piece_done(s, q_des)
        elif self.state == STOPPING:
            self._stop_step(q_des, qd_des, qdd_des)
        if self.state in (RUN, STOPPING):
            q_des = self._clamp(q_des)
            qd_des = [max(-b, min(b, v)) for v, b in zip(qd_des, self.qd_limit, strict=True)]
            mode, ff = MODE_TRACK, FF_GRAVITY | FF_DYNAMICS
        else:
            q_des, qd_des, qdd_des = list(self.hold_q8), [0] * n, [0] * n
            mode, ff = (MODE_LIMP if self.state == LIMP else MODE_HOLD), FF_GRAVITY
        self.setpoint_q8 = list(q_des)
        out = control_step(f, self.ctl, q_meas, q_des, qd_des, qdd_des, mode, ff)
        duty = list(out.duty)
        self.last_torque = list(out.torque)
        for j in range(n):
            if self.state == LIMP or self.cut >> j & 1:
                duty[j] = 0
                self.last_torque[j] = 0
            else:
                duty[j] = max(-f.pwm_top, min(f.pwm_top, duty[j]))
        self._monitor(q_meas, self.last_torque)
        return duty

    def _monitor(self, q_meas: list[int], torque: list[int]) -> None:
        """``safety_monitor``: TRACKING, STUCK and RUNAWAY (armloop.codegen.monitor)."""
        if self.state == LIMP:
            return
        for j, c in enumerate(self.monitor):
            q = q_meas[j]
            e = wrap(self.setpoint_q8[j] - wrap(q << 8, 32), 32)
            t = torque[j]
            dq = wrap(q - self.mon_prev[j], 32)
            self.mon_prev[j] = q
            if abs(e) > c.error_q8:
                if (e > 0 and t >= c.push) or (e < 0 and t <= -c.push):
                    if (dq < 0) if e > 0 else (dq > 0):
                        self.mon_run[j] += 1
                        if self.mon_run[j] >= RUNAWAY_TICKS:
                            self.mon_run[j] = self.mon_track[j] = self.mon_sat[j] = 0
                            self._drive_fault(RUNAWAY, j)
                            continue
                    elif dq != 0:  # moving with the torque; a still tick keeps the run
                        self.mon_run[j] = 0
                else:
                    self.mon_run[j] = 0
                self.mon_track[j] = min(0xFFFF, self.mon_track[j] + 1)
                if self.mon_track[j] >= c.track_ticks:
                    self.mon_track[j] = 0
                    self._tracking_fault(j)
            else:
                self.mon_track[j] = self.mon_run[j] = 0
            if t >= c.torque_limit or t <= -c.torque_limit:
                moved = wrap(q - self.mon_anchor[j], 32)
                if self.mon_sat[j] == 0 or abs(moved) > 1:
                    self.mon_anchor[j] = q
                    self.mon_sat[j] = 1
                else:
                    self.mon_sat[j] += 1
                    if self.mon_sat[j] >= c.stuck_ticks:
                        self.mon_sat[j] = 0
                        self._drive_fault(STUCK, j)
            else:
                self.mon_sat[j] = 0

    def _tracking_fault(self, j: int) -> None:
        if self.state == RUN:
            self._begin_stop(self.queue[0].joints if self.queue else None, TRACKING)
            self.fault_after_stop_joint = j
        elif self.state == STOPPING:
            if self.fault_after_stop == FAULT_NONE:
                self.fault_after_stop, self.fault_after_stop_joint = TRACKING, j
        else:
            self._fault(TRACKING, j)

    def _drive_fault(self, code: int, j: int) -> None:
        if self.monitor[j].limp:
            self.cut |= 1 << j
        if self.state == STOPPING:
            self.state = HOLD
        self._fault(code, j)

    def _stop_step(self, q_des: list[int], qd_des: list[int], qdd_des: list[int]) -> None:
        f = self.formats
        rest = 0
        for j in range(f.n):
            bit = 1 << j
            p = self.stop[j]
            if self.stop_moving & bit:
                qd_des[j] = _fd_bits(p[1], 40 - f.velocity_bits)
                qdd_des[j] = _fd_bits(p[2], 40 - f.accel_bits)
                q_des[j] = fd_step(p)
                neg = p[1] < 0
                if p[1] == 0 or neg != bool(self.stop_negative & bit):
                    rest |= bit
            else:
                q_des[j], qd_des[j], qdd_des[j] = self.hold_q8[j], 0, 0
        if rest or self.stop_moving == 0:  # stop_joints_rest: the holds are clamped poses
            q_des[:] = self._clamp(q_des)
            self.stop_moving &= ~rest
            for j in range(f.n):
                if rest >> j & 1:
                    self.hold_q8[j] = q_des[j]
        if self.stop_moving == 0:
            self.state = HOLD
            if self.fault_after_stop != FAULT_NONE:
                self._fault(self.fault_after_stop, self.fault_after_stop_joint)
                self.fault_after_stop = FAULT_NONE
                self.hold_q8 = list(q_des)


__all__ = [
    "BAD_STATE",
    "ENCODER",
    "ESTOP",
    "FAULT",
    "FAULT_NONE",
    "HOLD",
    "LIMIT_MARGIN_DEG",
    "LIMP",
    "LINK_LOSS",
    "NOT_AT_START",
    "OK",
    "OVERRUN",
    "POSITION_LIMIT",
    "RUN",
    "Runtime",
    "RUNAWAY",
    "STOPPING",
    "STUCK",
    "Slot",
    "TRACKING",
    "UNDERRUN",
    "WATCHDOG_RESET",
]
