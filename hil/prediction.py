"""The Python prediction of a closed loop at the pins: the firmware runtime's control tick
in integers, driving the same plant the co-simulation drives.

The tick is :class:`armloop.codegen.runtime_ref.Runtime`, the integer reference of
``firmware/src/runtime``. A driver plays the part of the main loop between ticks
(:class:`ProbeDriver`: the test link hook ``firmware/test/runtime_probe.c``;
:class:`RecordedDriver`: the inputs the emulated board's ticks found). :func:`predict` then
runs the loop exactly as :func:`armloop.hil.cosim.cosimulate` does: the same
:class:`armloop.hil.cosim.PinPlant`, the firmware's
tick timing (its first tick and each tick's computation delay: sensors read at the tick
start, PWM written in the same tick), the same duty and sensor quantisation.

Not modelled: encoder errors (edges too fast to count: the plant's edges are always
valid; a dead encoder, :class:`armloop.hil.wiring.Wiring`, gives none at all, which both
runs see alike) and overruns (the emulated run reports none; the scenarios check).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from armloop.codegen import protocol as P
from armloop.codegen.firmware_build import load_board, resolve_inputs
from armloop.codegen.pieces_fixed import FixedPiece
from armloop.codegen.runtime_ref import HOLD, Runtime, Slot
from armloop.hil.cosim import (
    CosimResult,
    LimitSwitch,
    PinPlant,
    build_result,
    firmware_counts,
    power_up_values,
)
from armloop.hil.wiring import Wiring
from armloop.host.model.arm import ArmModel
from armloop.host.model.closed_loop import Block
from armloop.host.model.plant import HardStop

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
#: board state code -> name, from the protocol table
STATE_CODES = {code: name for name, code in P.codes("State").items()}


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
    def decode(cls, mem: Sequence[int], depth: int = 128) -> TickInputs:
        """From the watched bytes; ``depth``: the queue's slots (its head and tail count
        modulo twice the depth, ``queue.c``)."""
        if len(mem) != sum(w[2] for w in RAM_WATCH):
            raise ValueError(f"{len(mem)} watched bytes, {sum(w[2] for w in RAM_WATCH)} "
                             "expected (RAM_WATCH)")
        req = frozenset(r for r, b in zip(_REQUESTS, mem[:6], strict=True) if b)
        tick = int.from_bytes(bytes(mem[8:12]), "little")
        used = (mem[6] - mem[7]) % (2 * depth)
        return cls(req, used, tick, STATE_CODES.get(mem[12], "?"), mem[13])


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
    given tick counts; HOME at ``home_at``'s tick (a move then waits for every joint
    homed)."""

    pieces: Sequence[FixedPiece] = ()
    depth: int = 8
    last: bool = True
    stop_at: int | None = None
    estop_at: int | None = None
    limp_at: int | None = None
    home_at: tuple[int, int, int] | None = None  # (tick, joints, action): PROBE_HOME_AT
    start_result: int | None = None
    home_result: int | None = None
    next_piece: int = 0

    def after_tick(self, rt: Runtime) -> None:
        t = rt.tick_count
        if self.home_at is not None and t == self.home_at[0]:
            self.home_result = rt.cmd_home(self.home_at[1], self.home_at[2])
        homed = self.home_at is None or (t > self.home_at[0] + 1
                                         and rt.homed == (1 << rt.formats.n) - 1)
        if self.pieces:
            while self.next_piece < len(self.pieces) and len(rt.queue) < self.depth:
                k = self.next_piece
                rt.queue.append(Slot.from_piece(self.pieces[k],
                                                self.last and k == len(self.pieces) - 1))
                self.next_piece += 1
            if self.start_result is None and rt.state == HOLD and homed and (
                    self.next_piece == len(self.pieces) or len(rt.queue) == self.depth):
                self.start_result = rt.cmd_start()
        if t == self.stop_at:
            rt.cmd_stop()
        if t == self.estop_at:
            rt.cmd_estop()
        if t == self.limp_at:
            rt.cmd_limp()


# ----------------------------------------------------------------------------- the inputs


@dataclass(frozen=True)
class InputPins:
    """The firmware's digital inputs on a board: per joint its homing input (Arduino pin
    number, active level) or None, and the e-stop input's."""

    homing: tuple[tuple[int, int] | None, ...]
    estop: tuple[int, int] | None


def input_pins(model: ArmModel, board: str = "uno") -> InputPins:
    """Where ``model``'s homing and e-stop inputs are on ``board``."""
    w = resolve_inputs(model, load_board(board))
    homing = tuple(None if p is None else (p.number, j.homing.active)
                   for j, p in zip(model.joints, w.homing, strict=True))
    return InputPins(homing, None if w.estop is None else (w.estop.number, model.estop.active))


def read_inputs(rt: Runtime, pins: InputPins, levels: dict[int, int]) -> None:
    """The reference's inputs at a tick start from the pins' ``levels`` (a pin nothing
    drives reads its inactive level: pulled up when active low)."""
    rt.inputs = [p is not None and levels.get(p[0], 1 - p[1]) == p[1] for p in pins.homing]
    e = pins.estop
    rt.estop_input = e is not None and levels.get(e[0], 1 - e[1]) == e[1]


# ----------------------------------------------------------------------------- the loop


def predict(model: ArmModel, ticks: int, first_tick_cycle: int, delays: int | Sequence[int],
            driver: Driver | None = None, *, q0: Sequence[float] | None = None,
            nonideal: Any = None, form: str = "full", step: float | None = None,
            block: Block | None = None, disturbance: Any = None,
            q_des: Callable[[np.ndarray], np.ndarray] | None = None,
            target: Sequence[float] | None = None, reference_end: float = 0.0,
            wiring: Wiring | None = None, switches: Sequence[LimitSwitch | tuple] = (),
            hard_stops: Sequence[HardStop | tuple] = (), board: str = "uno") -> CosimResult:
    """The predicted closed loop over ``ticks`` ticks.

    Timing as the firmware has it: tick 0 starts at CPU cycle ``first_tick_cycle`` after
    reset; tick k writes its PWM ``delays[k]`` cycles (or a constant ``delays``) after its
    start. The first reading is the power-up one (count 0, ADC mid-scale, the limit switches'
    power-up levels), as on the rig. The switches' levels each tick reads are in
    ``rec["inputs"]`` (pin -> level) beside its counts, and in the result's ``tick_inputs``.
    Other arguments as :func:`armloop.hil.cosim.cosimulate`.
    """
    pp = PinPlant(model, q0, nonideal, form, step, block, disturbance, wiring,
                  switches=switches, hard_stops=hard_stops, board=board)
    rt = Runtime(model, pp.formats)
    reads = input_pins(model, board)
    drv = driver or Driver()
    rec: dict[str, Any] = {"counts": [], "duty": [], "applied": [], "delay": [], "state": [],
                           "setpoint_q8": [], "torque": [], "inputs": [],
                           "first_tick_cycle": first_tick_cycle}
    rec["status"] = {"first_read_plant": pp.power_up(first_tick_cycle)}
    values = power_up_values(model, pp.q_boot)
    levels = dict(pp.power_up_levels)
    drv.before_first_tick(rt)
    for k in range(ticks):
        d = int(delays if isinstance(delays, (int, np.integer)) else delays[k])
        counts = firmware_counts(model, values)
        rec["inputs"].append(levels)  # what tick k reads at its start, with its counts
        read_inputs(rt, reads, levels)
        duty = rt.tick(counts)
        rec["counts"].append(counts)
        rec["duty"].append(duty)
        rec["state"].append(rt.state)
        rec["setpoint_q8"].append(list(rt.setpoint_q8))
        rec["torque"].append(list(rt.last_torque))
        rec["delay"].append(d)
        drv.after_tick(rt)
        applied, values = pp.tick(duty, pp.steps_of(d))
        levels = pp.input_levels()
        rec["applied"].append(applied.tolist())
    rec["status"].update({"state": rt.state, "fault": rt.fault, "fault_joint": rt.fault_joint,
                          "homed": rt.homed,
                          "torque": rt.last_torque})
    return build_result(pp, q_des, target, reference_end, "integer reference (Python)", rec)


__all__ = [
    "Driver",
    "ProbeDriver",
    "RAM_WATCH",
    "RecordedDriver",
    "STATE_CODES",
    "TickInputs",
    "predict",
]
