"""The integer reference of the firmware runtime's control tick (``firmware/src/runtime``).

:class:`Runtime` has exactly the integer semantics of ``isr.c`` and ``safety.c``: boot hold,
the piece queue evaluated by forward differences (:class:`Slot`,
:func:`armloop.codegen.pieces_fixed.fd_step`), the setpoint clamp, the STOP deceleration
pieces, underrun, link loss, ESTOP, LIMP, the position-limit fault, and
:func:`armloop.codegen.intref.control_step` in the mode the runtime picks. Positions are
encoder counts (measured) and counts Q8 (setpoints), duties ±PWM_TOP. What calls it between
ticks (the main loop) and the plant it drives are the HIL's (``armloop.hil.prediction``).

Homing (``homing.c``, :mod:`armloop.codegen.homing`) and the digital inputs are modelled;
not modelled: encoder faults and overruns.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from armloop.codegen import protocol as P
from armloop.codegen.envelope import velocity_limits
from armloop.codegen.fixed import wrap
from armloop.codegen.homing import METHODS, boot_homed, homing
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
LIMP, HOLD, RUN, STOPPING, FAULT, HOMING = "LIMP", "HOLD", "RUN", "STOPPING", "FAULT", "HOMING"
if {LIMP, HOLD, RUN, STOPPING, FAULT, HOMING} != set(_STATE):
    raise ImportError(f"the runtime's states {sorted(_STATE)} are not the reference's")
FAULT_NONE, UNDERRUN, LINK_LOSS = _FAULT["NONE"], _FAULT["UNDERRUN"], _FAULT["LINK_LOSS"]
OVERRUN, POSITION_LIMIT, TRACKING = _FAULT["OVERRUN"], _FAULT["POSITION_LIMIT"], _FAULT["TRACKING"]
ESTOP, ENCODER, WATCHDOG_RESET = _FAULT["ESTOP"], _FAULT["ENCODER"], _FAULT["WATCHDOG_RESET"]
STUCK, RUNAWAY = _FAULT["STUCK"], _FAULT["RUNAWAY"]
HOMING_FAULT, ESTOP_INPUT = _FAULT["HOMING"], _FAULT["ESTOP_INPUT"]
OK, BAD_STATE, NOT_AT_START = _ACK["OK"], _ACK["BAD_STATE"], _ACK["NOT_AT_START"]
UNHOMED, NO_HOMING = _ACK["UNHOMED"], _ACK["NO_HOMING"]
_SEARCHES = (METHODS["switch"], METHODS["index"], METHODS["hard_stop"])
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

    :meth:`tick` takes the encoder counts since power-up at the tick start (what the
    chip's decoder counted; the firmware's own shifts of them, homing, are the reference's
    :attr:`offset`) and returns the duty written; the ``cmd_*`` methods are the main
    loop's ``rt_cmd_*`` (taken at the next tick). :attr:`inputs` (per joint: its homing
    input reads active) and :attr:`estop_input` are the digital inputs at the tick start.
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
        self.home = homing(self.model, f)
        self.quadrature = [j.encoder.kind != "potentiometer" for j in self.model.joints]
        self.homed = 0
        self.offset = [0] * n  # counts the firmware added to each decoder's count
        self.home_joint = self.home_pending = 0
        self.home_leaving = False
        self.home_left = self.home_stall = self.home_anchor = 0
        self.req_home = (0, 0)
        self.inputs = [False] * n
        self.estop_input = False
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
        if self.homed != (1 << self.formats.n) - 1:
            return UNHOMED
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

    def cmd_clear_fault(self) -> int:
        if self.estop_input:
            return BAD_STATE
        self.requests.add("clear")
        return OK

    def cmd_home(self, joints: int, action: int) -> int:
        """``rt_cmd_home``: action 0 searches ``joints`` (bits), 1 states the rest joints
        among them are at rest now."""
        n = self.formats.n
        if joints == 0 or joints >> n or action > 1:
            return NO_HOMING
        for j in range(n):
            if joints >> j & 1:
                m = self.home[j].method
                if not (m in _SEARCHES if action == 0 else m == METHODS["rest"]):
                    return NO_HOMING
        if self.state != HOLD:
            return BAD_STATE
        self.req_home = (joints, action)
        self.requests.add("home")
        return OK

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
        raw = [wrap(int(q) << 8, 32) for q in q_meas]
        self.hold_q8 = [c if self.homed >> j & 1 else r
                        for j, (c, r) in enumerate(zip(self._clamp(raw), raw, strict=True))]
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
        self._homing_abort(None)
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
            self._homing_boot(q_meas)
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
                if self.cut or self.fault in (TRACKING, STUCK, RUNAWAY, HOMING_FAULT):
                    self._hold_measured(q_meas)
                self.cut = 0
                self.state = HOLD
            if self.state == HOLD:
                self.fault, self.fault_joint = FAULT_NONE, 0xFF
        if "home" in req and self.state == HOLD:
            self._homing_take(*self.req_home, q_meas)
        if "start" in req and self.state == HOLD and self.queue and self._at_start(self.queue[0]):
            self.piece_left = self.queue[0].ticks
            self.state = RUN
        req.clear()
        if self.state == LIMP:
            return
        if self.estop_input:
            self._estop_input()
        bad = self._limit_check(q_meas)
        if bad and (self.homed != (1 << self.formats.n) - 1 or self.state == HOMING):
            m = [h.boot_counts if not self.homed >> j & 1 or (
                self.state == HOMING and j == self.home_joint) else q
                for j, (q, h) in enumerate(zip(q_meas, self.home, strict=True))]
            bad = self._limit_check(m)
        if bad and self.fault != POSITION_LIMIT:
            self._fault(POSITION_LIMIT, bad - 1)

    def _limit_check(self, q_meas: Sequence[int]) -> int:
        """``RT_LIMIT_CHECK``: the lowest joint beyond its limit by the margin, + 1."""
        bad = 0
        for i in reversed(range(self.formats.n)):
            lo, hi = self.limits[i]
            if q_meas[i] < lo or q_meas[i] > hi:
                bad = i + 1
        return bad

    def _estop_input(self) -> None:
        if self.model.estop is not None and self.model.estop.reaction == "limp":
            self.cut = (1 << self.formats.n) - 1
        if self.fault != ESTOP_INPUT:
            self._homing_abort(None)
            if self.state == STOPPING:
                self.state = HOLD
            self.fault = FAULT_NONE
            self._fault(ESTOP_INPUT)

    # -- homing (homing.c) -----------------------------------------------------------------

    def _set_count(self, j: int, want: int, q_meas: list[int]) -> None:
        d = wrap(want - q_meas[j], 32)
        self.offset[j] = wrap(self.offset[j] + d, 32)
        q_meas[j] = want
        d8 = wrap(d << 8, 32)
        self.ctl.prev[j] = wrap(self.ctl.prev[j] + d, 32)
        self.hold_q8[j] = wrap(self.hold_q8[j] + d8, 32)
        self.setpoint_q8[j] = wrap(self.setpoint_q8[j] + d8, 32)
        self.mon_prev[j] = wrap(self.mon_prev[j] + d, 32)
        self.mon_anchor[j] = wrap(self.mon_anchor[j] + d, 32)

    def _homing_boot(self, q_meas: list[int]) -> None:
        for j, h in enumerate(self.home):
            if self.quadrature[j]:  # the power-up pose is the boot count
                self._set_count(j, wrap(q_meas[j] + h.boot_counts, 32), q_meas)
        self.homed = boot_homed(self.model)
        self.home_pending = 0

    def _home_start_joint(self) -> None:
        j = (self.home_pending & -self.home_pending).bit_length() - 1
        self.home_joint = j
        self.home_leaving = (self.home[j].method != METHODS["hard_stop"]
                             and bool(self.inputs[j]))
        self.home_left = self.home[j].travel_ticks
        self.home_stall = 0

    def _homing_take(self, joints: int, action: int, q_meas: list[int]) -> None:
        if action:
            for j, h in enumerate(self.home):
                if joints >> j & 1 and h.method == METHODS["rest"]:
                    self._set_count(j, h.position, q_meas)
                    self.homed |= 1 << j
            return
        self.home_pending = sum(1 << j for j, h in enumerate(self.home)
                                if joints >> j & 1 and h.method in _SEARCHES)
        if self.home_pending:
            self._home_start_joint()
            self.state = HOMING

    def _hold_searched(self, q_meas: Sequence[int]) -> None:
        j = self.home_joint
        self.hold_q8[j] = wrap(int(q_meas[j]) << 8, 32)
        self.setpoint_q8[j] = self.hold_q8[j]

    def _home_found(self, q_meas: list[int]) -> None:
        j = self.home_joint
        self._set_count(j, self.home[j].position, q_meas)
        self._hold_searched(q_meas)
        self.hold_q8 = self._clamp(self.hold_q8)
        self.ctl.integral[j] = 0
        self.homed |= 1 << j
        self.home_pending &= ~(1 << j)
        if self.home_pending:
            self._home_start_joint()
        else:
            self.state = HOLD

    def _home_failed(self, q_meas: Sequence[int]) -> None:
        self._hold_searched(q_meas)
        self.home_pending = 0
        self.state = HOLD
        self._fault(HOMING_FAULT, self.home_joint)

    def _homing_abort(self, q_meas: Sequence[int] | None) -> None:
        if self.state == HOMING:
            self._hold_searched(self._q_meas if q_meas is None else q_meas)
            self.home_pending = 0
            self.state = HOLD

    def _homing_step(self, q_meas: list[int]) -> None:
        j = self.home_joint
        h = self.home[j]
        if self.home_left == 0:
            self._home_failed(q_meas)
            return
        self.home_left -= 1
        if h.method != METHODS["hard_stop"]:
            on = bool(self.inputs[j])
            if self.home_leaving:
                self.home_leaving = on
            elif on:
                self._home_found(q_meas)
                return
        step = -h.step_q8 if self.home_leaving else h.step_q8
        x = wrap(self.hold_q8[j] + step, 32)
        meas8 = wrap(q_meas[j] << 8, 32)
        if wrap(x - meas8, 32) > h.lead_q8:
            x = wrap(meas8 + h.lead_q8, 32)
        elif wrap(x - meas8, 32) < -h.lead_q8:
            x = wrap(meas8 - h.lead_q8, 32)
        self.hold_q8[j] = x

    def _homing_watch(self, q_meas: list[int]) -> None:
        j = self.home_joint
        moved = wrap(q_meas[j] - self.home_anchor, 32)
        if self.home_stall == 0 or abs(moved) > 1:
            self.home_anchor = q_meas[j]
            self.home_stall = 1
        else:
            self.home_stall += 1
            if self.home_stall >= self.home[j].stall_ticks:
                self.home_stall = 0
                if self.home[j].method == METHODS["hard_stop"]:
                    self._home_found(q_meas)
                else:
                    self._home_failed(q_meas)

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
        q_meas = [wrap(int(q) + o, 32) for q, o in zip(q_meas, self.offset, strict=True)]
        self._q_meas = q_meas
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
        elif self.state == HOMING:
            self._homing_step(q_meas)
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
        if self.state == HOMING:  # homing_limit
            h = self.home[self.home_joint]
            t = self.last_torque
            t[self.home_joint] = max(-h.torque, min(h.torque, t[self.home_joint]))
            duty[self.home_joint] = max(-h.duty, min(h.duty, duty[self.home_joint]))
        self._monitor(q_meas, self.last_torque)
        return duty

    def _monitor(self, q_meas: list[int], torque: list[int]) -> None:
        """``safety_monitor``: TRACKING, STUCK and RUNAWAY (armloop.codegen.monitor)."""
        if self.state == LIMP:
            return
        for j, c in enumerate(self.monitor):
            q = q_meas[j]
            if self.state == HOMING and j == self.home_joint:
                self.mon_prev[j] = q
                continue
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
        if self.state == HOMING:
            self._homing_watch(q_meas)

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
    "ESTOP_INPUT",
    "FAULT_NONE",
    "HOLD",
    "HOMING",
    "HOMING_FAULT",
    "LIMIT_MARGIN_DEG",
    "LIMP",
    "LINK_LOSS",
    "NO_HOMING",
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
    "UNHOMED",
    "WATCHDOG_RESET",
]
