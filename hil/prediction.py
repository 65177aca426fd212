"""The Python prediction of a closed loop at the pins: the firmware runtime's control tick
in integers, driving the same plant the co-simulation drives.

:class:`Runtime` is the integer reference of ``firmware/src/runtime`` (``isr.c`` and
``safety.c``): boot hold, the piece queue evaluated by forward differences, the setpoint
clamp, the STOP deceleration pieces, underrun, link loss, ESTOP, LIMP, the position-limit
fault, and :func:`armloop.codegen.intref.control_step` in the mode the runtime picks. A driver
plays the part of the main loop between ticks (:class:`ProbeDriver`: the test link hook
``firmware/test/runtime_probe.c``). :func:`predict` then runs the loop exactly as
:func:`armloop.hil.cosim.cosimulate` does: the same :class:`armloop.hil.cosim.PinPlant`, the
firmware's
tick timing (its first tick and each tick's computation delay: sensors read at the tick
start, PWM written in the same tick), the same duty and sensor quantisation.

Not modelled: encoder faults (the plant's edges are always valid) and overruns (the
emulated run reports none; the scenarios check).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from armloop.codegen import protocol as P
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
from armloop.codegen.pieces_fixed import FixedPiece, fd_step, setpoint_q8
from armloop.codegen.quantize import Formats, quantize
from armloop.hil.cosim import CosimResult, PinPlant, build_result, firmware_counts, power_up_values
from armloop.host.model.arm import ArmModel
from armloop.host.model.closed_loop import Block

# board states by name; fault codes and command results (ACK status): the protocol table's
_STATE, _FAULT, _ACK = P.codes("State"), P.codes("FaultCode"), P.codes("AckStatus")
LIMP, HOLD, RUN, STOPPING, FAULT = "LIMP", "HOLD", "RUN", "STOPPING", "FAULT"
if {LIMP, HOLD, RUN, STOPPING, FAULT} != set(_STATE):
    raise ImportError(f"the runtime's states {sorted(_STATE)} are not the prediction's")
FAULT_NONE, UNDERRUN, LINK_LOSS = _FAULT["NONE"], _FAULT["UNDERRUN"], _FAULT["LINK_LOSS"]
OVERRUN, POSITION_LIMIT, TRACKING = _FAULT["OVERRUN"], _FAULT["POSITION_LIMIT"], _FAULT["TRACKING"]
ESTOP, ENCODER, WATCHDOG_RESET = _FAULT["ESTOP"], _FAULT["ENCODER"], _FAULT["WATCHDOG_RESET"]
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

    def _hold_measured(self, q_meas: Sequence[int]) -> None:
        self.ctl = control_reset(self.formats, q_meas)
        self.hold_q8 = [wrap(int(q) << 8, 32) for q in q_meas]
        self.setpoint_q8 = list(self.hold_q8)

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
        self.fault_after_stop = fault
        self.state = STOPPING
        self.queue.clear()

    def _stop_now_or_latch(self, fault: int) -> None:
        if self.state == RUN:
            self._begin_stop(self.queue[0].joints if self.queue else None, fault)
        elif self.state == STOPPING:
            if fault != FAULT_NONE and self.fault_after_stop == FAULT_NONE:
                self.fault_after_stop = fault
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
                self.state = HOLD
            elif self.state == FAULT:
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
            for j, (lo, hi) in enumerate(self.clamp):
                q_des[j] = lo if q_des[j] < lo else hi if q_des[j] > hi else q_des[j]
            mode, ff = MODE_TRACK, FF_GRAVITY | FF_DYNAMICS
        else:
            q_des, qd_des, qdd_des = list(self.hold_q8), [0] * n, [0] * n
            mode, ff = (MODE_LIMP if self.state == LIMP else MODE_HOLD), FF_GRAVITY
        self.setpoint_q8 = list(q_des)
        out = control_step(f, self.ctl, q_meas, q_des, qd_des, qdd_des, mode, ff)
        duty = list(out.duty)
        self.last_torque = list(out.torque)
        for j in range(n):
            if self.state == LIMP:
                duty[j] = 0
                self.last_torque[j] = 0
            else:
                duty[j] = max(-f.pwm_top, min(f.pwm_top, duty[j]))
        return duty

    def _stop_step(self, q_des: list[int], qd_des: list[int], qdd_des: list[int]) -> None:
        f = self.formats
        for j in range(f.n):
            bit = 1 << j
            p = self.stop[j]
            if self.stop_moving & bit:
                qd_des[j] = _fd_bits(p[1], 40 - f.velocity_bits)
                qdd_des[j] = _fd_bits(p[2], 40 - f.accel_bits)
                q_des[j] = fd_step(p)
                neg = p[1] < 0
                if p[1] == 0 or neg != bool(self.stop_negative & bit):
                    self.stop_moving &= ~bit
                    self.hold_q8[j] = q_des[j]
            else:
                q_des[j], qd_des[j], qdd_des[j] = self.hold_q8[j], 0, 0
        if self.stop_moving == 0:
            self.state = HOLD
            if self.fault_after_stop != FAULT_NONE:
                self._fault(self.fault_after_stop)
                self.fault_after_stop = FAULT_NONE
                self.hold_q8 = list(q_des)


# ----------------------------------------------------------------------------- drivers


class Driver:
    """The main loop between two ticks: called before the first tick and after every tick
    with the runtime."""

    def before_first_tick(self, rt: Runtime) -> None:
        pass

    def after_tick(self, rt: Runtime) -> None:  # pragma: no cover - interface
        pass


#: The firmware's main-loop inputs to the tick, as the rig's ``--watch`` reports them at each
#: tick start (the control vector's first instruction, before the tick reads anything):
#: (source file, symbol, bytes, offset into the symbol). The six one-byte requests of
#: ``safety.c``, the queue's ``head``/``tail`` (``queue.c``), ``rt_tick_count`` and
#: ``rt_s.state``/``rt_s.fault`` (negative offset: from the end of ``rt_safety_t``, whose
#: last nine members are bytes, ``state`` first; avr-gcc packs structs without padding).
RAM_WATCH: tuple[tuple[str | None, str, int, int], ...] = (
    ("safety.c", "req_start", 1, 0), ("safety.c", "req_stop", 1, 0),
    ("safety.c", "req_estop", 1, 0), ("safety.c", "req_limp", 1, 0),
    ("safety.c", "req_clear", 1, 0), ("safety.c", "req_link_lost", 1, 0),
    ("queue.c", "head", 1, 0), ("queue.c", "tail", 1, 0),
    (None, "rt_tick_count", 4, 0), (None, "rt_s", 2, -9),
)
_REQUESTS = ("start", "stop", "estop", "limp", "clear", "link_lost")
STATE_CODES = {0: LIMP, 1: HOLD, 2: RUN, 3: STOPPING, 4: FAULT}


@dataclass(frozen=True)
class TickInputs:
    """What the firmware's tick k found at its start (:data:`RAM_WATCH`): the pending
    requests, the committed queue slots, its tick counter (= k), and the state and fault
    the previous tick left."""

    requests: frozenset[str]
    queue_used: int
    tick: int
    state: str
    fault: int

    @classmethod
    def decode(cls, mem: Sequence[int]) -> TickInputs:
        if len(mem) != sum(w[2] for w in RAM_WATCH):
            raise ValueError(f"{len(mem)} watched bytes, {sum(w[2] for w in RAM_WATCH)} "
                             "expected (RAM_WATCH)")
        req = frozenset(r for r, b in zip(_REQUESTS, mem[:6], strict=True) if b)
        tick = int.from_bytes(bytes(mem[8:12]), "little")
        return cls(req, (mem[6] - mem[7]) & 0xFF, tick, STATE_CODES.get(mem[12], "?"), mem[13])


@dataclass
class RecordedDriver(Driver):
    """The main loop as the emulated board ran it: before tick k the runtime gets the
    requests the firmware's tick k found pending, and the pieces the link committed since
    (``pieces``: every piece the host sent, in order, with its LAST flag), so the queue
    holds what the firmware's held. Any disagreement (a queue longer than the firmware's,
    a tick counter off) is recorded in :attr:`mismatches`: the prediction is then not the
    same run."""

    pieces: Sequence[tuple[FixedPiece, bool]]
    inputs: Sequence[TickInputs]
    next_piece: int = 0
    mismatches: list[str] = field(default_factory=list)
    start_ticks: list[int] = field(default_factory=list)

    def before_first_tick(self, rt: Runtime) -> None:
        self._apply(rt, 0)

    def after_tick(self, rt: Runtime) -> None:
        self._apply(rt, rt.tick_count)

    def _apply(self, rt: Runtime, k: int) -> None:
        if k >= len(self.inputs):
            return
        x = self.inputs[k]
        if x.tick != k and len(self.mismatches) < 20:
            self.mismatches.append(f"tick {k}: the firmware's tick counter is {x.tick}")
        while len(rt.queue) < x.queue_used and self.next_piece < len(self.pieces):
            p, last = self.pieces[self.next_piece]
            rt.queue.append(Slot.from_piece(p, last))
            self.next_piece += 1
        if len(rt.queue) != x.queue_used and len(self.mismatches) < 20:
            self.mismatches.append(f"tick {k}: the firmware's queue holds {x.queue_used} "
                                   f"pieces, the prediction's {len(rt.queue)}")
        if "start" in x.requests:
            self.start_ticks.append(k)
        rt.requests |= set(x.requests)


@dataclass
class ProbeDriver(Driver):
    """``firmware/test/runtime_probe.c``: after each tick, fill free queue slots with the
    move's pieces (``last``: the final piece carries LAST, else PROBE_NO_LAST), request
    START once in HOLD with the queue full or every piece in, and STOP/ESTOP/LIMP at the
    given tick counts."""

    pieces: Sequence[FixedPiece] = ()
    depth: int = 8
    last: bool = True
    stop_at: int | None = None
    estop_at: int | None = None
    limp_at: int | None = None
    start_result: int | None = None
    next_piece: int = 0

    def after_tick(self, rt: Runtime) -> None:
        if self.pieces:
            while self.next_piece < len(self.pieces) and len(rt.queue) < self.depth:
                k = self.next_piece
                rt.queue.append(Slot.from_piece(self.pieces[k],
                                                self.last and k == len(self.pieces) - 1))
                self.next_piece += 1
            if self.start_result is None and rt.state == HOLD and (
                    self.next_piece == len(self.pieces) or len(rt.queue) == self.depth):
                self.start_result = rt.cmd_start()
        t = rt.tick_count
        if t == self.stop_at:
            rt.cmd_stop()
        if t == self.estop_at:
            rt.cmd_estop()
        if t == self.limp_at:
            rt.cmd_limp()


# ----------------------------------------------------------------------------- the loop


def predict(model: ArmModel, ticks: int, first_tick_cycle: int, delays: int | Sequence[int],
            driver: Driver | None = None, *, q0: Sequence[float] | None = None,
            nonideal: Any = None, form: str = "full", step: float | None = None,
            block: Block | None = None, disturbance: Any = None,
            q_des: Callable[[np.ndarray], np.ndarray] | None = None,
            target: Sequence[float] | None = None, reference_end: float = 0.0) -> CosimResult:
    """The predicted closed loop over ``ticks`` ticks.

    Timing as the firmware has it: tick 0 starts at CPU cycle ``first_tick_cycle`` after
    reset; tick k writes its PWM ``delays[k]`` cycles (or a constant ``delays``) after its
    start. The first reading is the power-up one (count 0, ADC mid-scale), as on the rig.
    Other arguments as :func:`armloop.hil.cosim.cosimulate`.
    """
    pp = PinPlant(model, q0, nonideal, form, step, block, disturbance)
    rt = Runtime(model, pp.formats)
    drv = driver or Driver()
    rec: dict[str, Any] = {"counts": [], "duty": [], "applied": [], "delay": [], "state": [],
                           "setpoint_q8": [], "first_tick_cycle": first_tick_cycle}
    rec["status"] = {"first_read_plant": pp.power_up(first_tick_cycle)}
    values = power_up_values(model, pp.q_boot)
    drv.before_first_tick(rt)
    for k in range(ticks):
        d = int(delays if isinstance(delays, (int, np.integer)) else delays[k])
        counts = firmware_counts(model, values)
        duty = rt.tick(counts)
        rec["counts"].append(counts)
        rec["duty"].append(duty)
        rec["state"].append(rt.state)
        rec["setpoint_q8"].append(list(rt.setpoint_q8))
        rec["delay"].append(d)
        drv.after_tick(rt)
        applied, values = pp.tick(duty, pp.steps_of(d))
        rec["applied"].append(applied.tolist())
    rec["status"].update({"state": rt.state, "fault": rt.fault, "fault_joint": rt.fault_joint,
                          "torque": rt.last_torque})
    return build_result(pp, q_des, target, reference_end, "integer reference (Python)", rec)


__all__ = [
    "Driver",
    "ProbeDriver",
    "RAM_WATCH",
    "RecordedDriver",
    "Runtime",
    "STATE_CODES",
    "TickInputs",
    "Slot",
    "predict",
]
