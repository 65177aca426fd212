"""Build the whole firmware for a board: generated sources + the static runtime.

The static sources are ``firmware/src``'s generic runtime and link layer and the AVR port
(``firmware/src/avr``), compiled together.

``build_firmware(model, board)`` renders the model's control code (``armloop.codegen.render``)
and the runtime header ``armloop_runtime.h`` (pins, pin-change groups, PWM timers,
limits, deceleration, queue depth: all from the model and the board file
``firmware/boards/<board>.toml``; the bytes the piece pass keeps of each forward
difference, ``armloop.codegen.pieces_fixed.fd_widths``), compiles everything with avr-gcc
``-Wall -Wextra -Werror -Os -flto``, writes ELF + Intel hex, reads ``avr-size`` and raises
:class:`BudgetError` when flash or static RAM exceed the board's budget.

``check_isr_code(elf)`` walks the call graph of the control tick in the disassembly
and lists every float or division routine it reaches. Running a build on simavr (its
worst tick, ``armloop.hil.runtime_sim.measure_isr``) is the HIL layer's work.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import os
import re
import shutil
import tempfile
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from armloop.codegen.envelope import Envelope, velocity_limits
from armloop.codegen.homing import boot_homed, homing
from armloop.codegen.monitor import RUNAWAY_TICKS, monitor
from armloop.codegen.pieces_fixed import FD_FRAC_BITS, fd_widths
from armloop.codegen.protocol import (
    CONSTANTS_BY_NAME,
    MAX_PAYLOAD,
    MAX_WIRE,
    MIN_FRAME,
    PROTOCOL_HEADER,
    render_protocol_header,
)
from armloop.codegen.quantize import quantize
from armloop.codegen.render import render
from armloop.codegen.toolchain import (
    FIRMWARE_DIR,
    FIRMWARE_SRC,
    FIRMWARE_TEST,
    BuildError,
    cache_key,
    cached_build,
    parse_size,
    require,
    run,
    tool_identity,
    write_generated,
)
from armloop.host.model.arm import ArmModel, Joint, PinRef
from armloop.host.model.errors import ArmloopError
from armloop.host.model.files import default_mode

BOARDS_DIR = FIRMWARE_DIR / "boards"
RUNTIME_DIR = FIRMWARE_SRC / "runtime"
LINK_DIR = FIRMWARE_SRC / "link"
#: The AVR port of the board interface (firmware/src/board.h): Timer1 and the tick's
#: vector, the encoder/ADC/PWM HAL, boot and main loop.
AVR_DIR = FIRMWARE_SRC / "avr"
#: The serial link layer and its codec, part of every firmware unless a test leaves it out.
LINK_SOURCES = tuple(LINK_DIR / f"{s}.c" for s in ("crc16", "cobs", "frame", "uart", "linklayer"))
#: Static sources of the firmware besides the runtime and AVR port folders.
CORE_SOURCES = ("pieces.c", "trig.c")
#: Generated sources compiled into the firmware (the float version is for the host only).
GENERATED_C = ("armloop_control.c",)
#: -flto: the control step, the piece pass and the safety checks are inlined into the
#: tick across files, with the addresses of its static inputs and outputs known (about
#: 5 % of the six-joint tick; same results, the ISR checks read the linked ELF).
FIRMWARE_FLAGS = ("-Os", "-flto", "-Wall", "-Wextra", "-Werror", "-std=c11",
                  "-ffunction-sections", "-fdata-sections", "-Wl,--gc-sections")
SLOT_OVERHEAD = 7  # bytes of a queue slot besides its pieces: start_tick, ticks, flags
PIECE_BYTES = 49  # pieces_fd_t: six uint64 differences and the degree
#: Bytes of RAM each slot of the ring adds besides the slot: its ``place`` byte (queue.c).
SLOT_INDEX_BYTES = 1
#: The deepest queue built: past it more slots only add latency to a STOP's flush.
QUEUE_MAX_DEPTH = 16
LIMIT_MARGIN_DEG = 2.0  # measured position beyond a limit by more than this: fault
#: The product firmware's worst control tick while a move streams, measured on simavr with
#: the arm at the pins (``armloop bench --only avr_product``, docs/firmware.md; the first n
#: joints of six_joint_arm at 1 kHz on the Uno and the Mega): exclusive of nested
#: interrupts, the line with the slope from one joint to six (918 cycles a joint) raised
#: to lie on or above every measured count (1,389 at one joint, 3,597 at three, 5,976 at
#: six on the Mega; the Uno's 1-4 below it); and the interrupts that nest in a streaming
#: tick (the UART's receive and transmit, pin changes): at most 920 cycles, six joints on
#: the ATmega2560.
TICK_CYCLES_ONE_JOINT = 1761
TICK_CYCLES_PER_JOINT = 918
NESTED_UART_CYCLES = 920
#: The share of the control period beyond which ``armloop build`` refuses the rate: the
#: main loop serves the link and checks the queued pieces in what the tick leaves.
TICK_SHARE_REFUSED = 0.80
#: The share the tick is meant to stay within (a warning beyond it, not a refusal).
TICK_SHARE_TARGET = 0.40
#: Routines that must never run in the control tick: float arithmetic and division.
FORBIDDEN_IN_ISR = re.compile(
    r"^(__(u?divmod|u?div|u?mod)\w*|__fp\w*|__\w+sf\d?\w*|__\w*sf[23]|"
    r"(sin|cos|tan|sqrt|atan2?|exp|log|pow|floor|ceil|fabs|round)f?|malloc|free|calloc|realloc)$"
)
FORBIDDEN_ANYWHERE = ("malloc", "free", "calloc", "realloc")


class BoardError(ArmloopError):
    """Unknown board or a broken board file."""


class PinConflict(ArmloopError):
    """The model's pins do not fit the board (reserved, missing feature, used twice)."""


class BudgetError(ArmloopError):
    """The firmware does not fit the board's flash or RAM budget."""


# ----------------------------------------------------------------------------- boards


@dataclass(frozen=True)
class BoardPin:
    number: int
    name: str  # as printed on the board: "13", "A0"
    port: str | None  # "B".."L", None: analog input only
    bit: int | None
    pcint: tuple[int, int] | None  # (PCMSK index, bit)
    pwm: str | None  # "OC0A" ...
    adc: int | None
    use: str | None  # owned by something else (UART)

    @property
    def label(self) -> str:
        where = f" (P{self.port}{self.bit})" if self.port else ""
        return f"pin {self.name}{where}"


@dataclass(frozen=True)
class Board:
    name: str
    description: str
    mcu: str
    f_cpu: int
    flash: int  # bytes available to the application
    ram: int
    stack_reserve: int
    control_timer: int
    pwm_timers: tuple[int, ...]
    pins: dict[int, BoardPin] = field(repr=False)

    @property
    def ram_budget(self) -> int:
        """Static RAM (.data + .bss) allowed: the RAM less the stack reserve."""
        return self.ram - self.stack_reserve

    def pin(self, ref: PinRef, what: str) -> BoardPin:
        """The board pin for a model reference (13, "A0", "D13")."""
        if isinstance(ref, str):
            if ref.startswith("D"):
                ref = int(ref[1:])
            else:
                for p in self.pins.values():
                    if p.name == ref:
                        return p
                raise PinConflict(f"{what}: the {self.name} has no pin {ref}")
        if ref not in self.pins:
            raise PinConflict(f"{what}: the {self.name} has no pin {ref} "
                              f"(pins 0-{max(self.pins)})")
        return self.pins[ref]


def board_names() -> list[str]:
    return sorted(p.stem for p in BOARDS_DIR.glob("*.toml"))


def load_board(name: str) -> Board:
    """The board described by ``firmware/boards/<name>.toml``; :class:`BoardError` if none."""
    path = BOARDS_DIR / f"{name}.toml"
    if not path.is_file():
        raise BoardError(f"unknown board {name!r}: choose one of {', '.join(board_names())}")
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    pins = {}
    for key, p in data["pin"].items():
        n = int(key)
        pc = p.get("pcint")
        pins[n] = BoardPin(n, p.get("name", str(n)), p.get("port"), p.get("bit"),
                           tuple(pc) if pc else None, p.get("pwm"), p.get("adc"), p.get("use"))
    return Board(data["name"], data["description"], data["mcu"], data["f_cpu"], data["flash"],
                 data["ram"], data["stack_reserve"], data["control_timer"],
                 tuple(data["pwm_timers"]), pins)


#: The boards an arm's wiring is tried on, in order, when no board is named.
WIRING_BOARD_ORDER = ("uno", "nano", "mega")


def wired_board(model: ArmModel) -> str:
    """The board the arm's pins are wired for: the first of :data:`WIRING_BOARD_ORDER` on
    which every pin the model names (joints, homing, e-stop) resolves; ``uno`` for an arm
    without pins. :class:`PinConflict` (the Uno's complaint) if none takes them."""
    first: PinConflict | None = None
    for name in WIRING_BOARD_ORDER:
        try:
            resolve_pins(model, load_board(name))
            return name
        except PinConflict as exc:
            first = first or exc
    assert first is not None
    raise first


# ----------------------------------------------------------------------------- wiring


@dataclass(frozen=True)
class JointWiring:
    """One joint's resolved pins (None: not wired; the runtime then uses a RAM sink)."""

    kind: str
    encoder_a: BoardPin | None = None
    encoder_b: BoardPin | None = None
    analog: BoardPin | None = None
    pwm: BoardPin | None = None
    dir: BoardPin | None = None


def resolve_pins(model: ArmModel, board: Board) -> list[JointWiring]:
    """Check every joint's pins against the board; :class:`PinConflict` naming the pins."""
    used: dict[int, str] = {}
    out = []
    for i, j in enumerate(model.joints):
        out.append(_resolve_joint(i, j, board, used))
    resolve_inputs(model, board, used)
    return out


@dataclass(frozen=True)
class InputWiring:
    """The digital inputs: each joint's homing switch or index pin (None: none), and the
    e-stop input's pin (None: none)."""

    homing: tuple[BoardPin | None, ...]
    estop: BoardPin | None


def resolve_inputs(model: ArmModel, board: Board,
                   used: dict[int, str] | None = None) -> InputWiring:
    """The homing and e-stop input pins on ``board``; :class:`PinConflict` for a pin that
    is not a digital input or is already used (``used``: the joints' pins, else resolved
    here)."""
    if used is None:
        used = {}
        for i, j in enumerate(model.joints):
            _resolve_joint(i, j, board, used)

    def one(ref, what: str) -> BoardPin:
        p = board.pin(ref, what)
        if p.use:
            raise PinConflict(f"{what}: {p.label} is the {board.name}'s {p.use}; "
                              "choose another pin")
        if p.port is None:
            raise PinConflict(f"{what}: {p.label} is an analog input only")
        if p.number in used:
            raise PinConflict(f"{what}: {p.label} is already {used[p.number]}")
        used[p.number] = what
        return p

    homing = tuple(None if j.homing.pin is None else one(j.homing.pin,
                                                          f"joint '{j.name}' homing.pin")
                   for j in model.joints)
    estop = None if model.estop is None else one(model.estop.pin, "estop.pin")
    return InputWiring(homing, estop)


def _resolve_joint(i: int, j: Joint, board: Board, used: dict[int, str]) -> JointWiring:
    if j.pins is None:
        return JointWiring(j.encoder.kind)
    got: dict[str, BoardPin] = {}
    for role in ("encoder_a", "encoder_b", "analog", "pwm", "dir"):
        ref = getattr(j.pins, role)
        if ref is None:
            continue
        what = f"joint '{j.name}' pins.{role}"
        p = board.pin(ref, what)
        if p.use:
            raise PinConflict(f"{what}: {p.label} is the {board.name}'s {p.use}; "
                              "choose another pin")
        if p.number in used:
            raise PinConflict(f"{what}: {p.label} is already {used[p.number]}")
        if role == "pwm":
            if p.pwm is None:
                pwm_pins = ", ".join(q.name for q in board.pins.values()
                                     if q.pwm and int(q.pwm[2]) in board.pwm_timers)
                raise PinConflict(f"{what}: {p.label} has no PWM output; on the {board.name} "
                                  f"use one of {pwm_pins}")
            if int(p.pwm[2]) == board.control_timer:
                raise PinConflict(
                    f"{what}: {p.label} is {p.pwm} of Timer{board.control_timer}, the control "
                    "timer, which cannot also make PWM; choose a pin of another timer")
        if role in ("encoder_a", "encoder_b") and p.pcint is None:
            ok = ", ".join(q.name for q in board.pins.values() if q.pcint and not q.use)
            raise PinConflict(f"{what}: {p.label} has no pin-change interrupt; on the "
                              f"{board.name} encoders need one of {ok}")
        if role == "analog" and p.adc is None:
            raise PinConflict(f"{what}: {p.label} is not an analog input")
        if role in ("pwm", "dir", "encoder_a", "encoder_b") and p.port is None:
            raise PinConflict(f"{what}: {p.label} is an analog input only")
        used[p.number] = f"joint '{j.name}' pins.{role}"
        got[role] = p
    a, b = got.get("encoder_a"), got.get("encoder_b")
    if a and b and a.port != b.port:
        raise PinConflict(
            f"joint '{j.name}': encoder {a.label} and {b.label} are on different ports; "
            "A and B must share a port so one read sees both")
    return JointWiring(j.encoder.kind, **got)


# ----------------------------------------------------------------------------- runtime header


def slot_bytes(n_joints: int) -> int:
    """Bytes of RAM of one queue slot (``rt_slot_t``) of ``n_joints`` joints."""
    return n_joints * PIECE_BYTES + SLOT_OVERHEAD


def slot_ram(n_joints: int) -> int:
    """Bytes of RAM one more slot of the ring costs: the slot and its index byte."""
    return slot_bytes(n_joints) + SLOT_INDEX_BYTES


@dataclass(frozen=True)
class QueueRam:
    """How the queue depth was chosen (bytes): the static RAM of the firmware built with
    one slot (avr-size), what each further slot adds, the board's budget for static RAM
    (its RAM less the stack reserve), and the depth: the most slots that fit it."""

    board: str
    one_slot_ram: int
    per_slot: int
    ram_budget: int
    depth: int

    @property
    def ram(self) -> int:
        """Static RAM of the firmware with :attr:`depth` slots."""
        return self.one_slot_ram + (self.depth - 1) * self.per_slot


_QUEUE_RAM: dict[tuple[str, str], QueueRam] = {}


def queue_ram(model: ArmModel, board: Board) -> QueueRam:
    """The queue depth of ``model`` on ``board`` and the RAM behind it: the firmware is
    built with one slot (the build cache keeps it) and measured with avr-size; the depth
    is the most slots (up to :data:`QUEUE_MAX_DEPTH`) whose RAM, with the rest of the
    firmware's, stays within the board's budget, and at least 1 (a firmware that does
    not fit with one slot is refused by :func:`build_firmware`)."""
    key = (model.model_hash(), board.name)
    if key not in _QUEUE_RAM:
        one = _compile(model, board, 1, "queue-ram")[3]
        per = slot_ram(model.n)
        depth = max(1, min(QUEUE_MAX_DEPTH, 1 + (board.ram_budget - one) // per))
        _QUEUE_RAM[key] = QueueRam(board.name, one, per, board.ram_budget, depth)
    return _QUEUE_RAM[key]


def queue_depth(model: ArmModel, board: Board) -> int:
    """Piece slots of ``model`` on ``board``: :func:`queue_ram`'s depth."""
    return queue_ram(model, board).depth


#: Bytes of the transmit ring (firmware/src/link/uart.h) and what the main loop keeps free
#: in it before it takes a frame: the answers to that frame, at most a PIL_STEP's (the
#: largest frame and an ACK; linklayer.c ANSWER_ROOM; other frames need 25 bytes).
UART_TX_BYTES = 128
ANSWER_ROOM_BYTES = MAX_WIRE + MIN_FRAME + 5 + 2  # + the ACK's 5-byte payload, COBS, 0x00
#: Boards with at least this much RAM get the larger receive ring and the frame hold.
LINK_BIG_RAM = 4096
#: Of the RAM, at most, for the frames held during a piece check (linklayer.c).
HOLD_RAM_SHARE = 0.06
HELD_FRAME_BYTES = 5 + MAX_PAYLOAD  # type, flags, length, seq and the payload
LINK_WINDOW = 8  # the host's sequenced frames in flight (docs/protocol.md)
LINK_BAUD = CONSTANTS_BY_NAME["BAUD"]
#: Joint-states the piece check runs per rt_env_run call on the AVR (envelope.h): one, so
#: the link layer's check_poll (linklayer.c) can serve the receive ring after every state:
#: a state near a position limit costs thousands of cycles, five of them (the former
#: budget on the Mega) outlasted the 128-byte ring at 250000 baud and dropped bytes.
ENV_STATES_PER_CALL = 1


def uart_rx_size(model: ArmModel, board: Board) -> int:
    """Bytes of the UART receive ring: what arrives at the link's baud rate while the main
    loop does not read, which is while the transmit ring lacks room for the answers to a
    frame (the ring drains ANSWER_ROOM_BYTES at the same rate) plus one control tick of
    the model's joints. A power of two of 64 or 128 (the ring's one-byte indices); 64 on
    boards with less than :data:`LINK_BIG_RAM` of RAM, where the bytes cost the queue."""
    cycles_per_byte = 10 * board.f_cpu / LINK_BAUD
    tick = tick_cycles_estimate(model.n)
    needed = ANSWER_ROOM_BYTES + math.ceil(tick / cycles_per_byte)
    size = 64
    while size < needed and size < 128 and board.ram >= LINK_BIG_RAM:
        size *= 2
    return size


def hold_frames(board: Board) -> int:
    """Sequenced frames the link layer keeps while a piece is checked instead of dropping
    them (linklayer.c): the host's window less the frame being checked, as far as
    :data:`HOLD_RAM_SHARE` of the RAM holds them; 0 on boards under :data:`LINK_BIG_RAM`
    (frames that arrive during a check are dropped and resent after a NAK(GAP))."""
    if board.ram < LINK_BIG_RAM:
        return 0
    return min(LINK_WINDOW - 1, int(HOLD_RAM_SHARE * board.ram) // HELD_FRAME_BYTES)


def link_flags(model: ArmModel, board: Board) -> list[str]:
    """The link layer's build settings for the model on the board (``-D`` flags)."""
    return [f"-DUART_RX_SIZE={uart_rx_size(model, board)}u",
            f"-DLINK_HOLD_FRAMES={hold_frames(board)}",
            f"-DRT_ENV_STATES_PER_RUN={ENV_STATES_PER_CALL}u"]


def tick_cycles_estimate(joints: int) -> int:
    """Cycles: the worst streaming tick of ``joints`` joints, nested UART interrupts
    included, from the measured figures above."""
    return TICK_CYCLES_ONE_JOINT + TICK_CYCLES_PER_JOINT * (joints - 1) + NESTED_UART_CYCLES


def cpu_budget(model: ArmModel, board: Board, measured_worst: int | None = None) -> dict:
    """The tick's share of the control period on ``board``: from ``measured_worst`` (the
    tick on simavr, without the link's interrupts, which are added) when given, else from
    :func:`tick_cycles_estimate`. :class:`BudgetError` beyond :data:`TICK_SHARE_REFUSED`,
    naming the highest rate that fits and the fix."""
    period = board.f_cpu / model.control.rate_hz
    source = "measured on simavr" if measured_worst is not None else "estimated"
    cycles = (measured_worst + NESTED_UART_CYCLES if measured_worst is not None
              else tick_cycles_estimate(model.n))
    share = cycles / period
    out = {"tick_cycles": cycles, "period_cycles": round(period), "share": share,
           "source": source, "target_share": TICK_SHARE_TARGET}
    if share > TICK_SHARE_REFUSED:
        best = board.f_cpu * TICK_SHARE_REFUSED / cycles
        raise BudgetError(
            f"control.rate_hz = {model.control.rate_hz:g}: the control tick of {model.n} "
            f"joint{'s' * (model.n > 1)} on the {board.name} takes about {cycles} cycles "
            f"({source}, the link's interrupts included), {share:.0%} of the "
            f"{round(period)}-cycle period, more than the {TICK_SHARE_REFUSED:.0%} the "
            f"main loop leaves room for; lower control.rate_hz to {best:.0f} Hz or less "
            f"(at most {board.f_cpu * TICK_SHARE_TARGET / cycles:.0f} Hz keeps it within "
            f"{TICK_SHARE_TARGET:.0%}), or drive fewer joints from this board")
    return out


def _ocr(pwm: str) -> str:
    timer, ch = int(pwm[2]), pwm[3]
    return f"OCR{timer}{ch}" if timer in (0, 2) else f"OCR{timer}{ch}L"


def render_runtime_header(model: ArmModel, board: Board, depth: int | None = None) -> str:
    """``armloop_runtime.h``: every board- and model-specific constant of the runtime;
    the queue of ``depth`` slots (default :func:`queue_depth`)."""
    wiring = resolve_pins(model, board)
    f = quantize(model)
    rate = model.control.rate_hz
    L = [
        "/* armloop_runtime.h -- GENERATED by armloop build (codegen/firmware_build.py), "
        "do not edit.",
        f" * Model: {model.name}  hash {model.model_hash()}",
        f" * Board: {board.name} ({board.description}) */",
        "#ifndef ARMLOOP_RUNTIME_CONFIG_H",
        "#define ARMLOOP_RUNTIME_CONFIG_H",
        "",
        f'#define RT_BOARD_NAME "{board.name}"',
        f"#define RT_QUEUE_DEPTH {queue_depth(model, board) if depth is None else depth}",
        "",
    ]
    # sensors: every joint gets a quadrature slot unless it is a wired potentiometer
    quad: list[tuple[int, JointWiring]] = []
    pots: list[tuple[int, JointWiring]] = []
    for i, w in enumerate(wiring):
        (pots if w.analog is not None else quad).append((i, w))
    L += [f"#define RT_N_QUAD {len(quad)}", f"#define RT_N_POT {len(pots)}"]
    groups: dict[int, list[str]] = {0: [], 1: [], 2: []}
    masks = [0, 0, 0]
    all_q, pullups, reads = [], {}, []
    for q, (i, w) in enumerate(quad):
        reads.append(f"(m)[{i}] = hal_quad_count[{q}];")
        if w.encoder_a is None:
            continue
        a, b = w.encoder_a, w.encoder_b
        x = f"X({q}, PIN{a.port}, {a.bit}, {b.bit})"
        groups[a.pcint[0]].append(x)
        all_q.append(x)
        for p in (a, b):
            masks[p.pcint[0]] |= 1 << p.pcint[1]
            pullups[p.port] = pullups.get(p.port, 0) | 1 << p.bit
    pcicr = sum(1 << g for g in range(3) if masks[g])
    L += [f"#define RT_PCICR_BITS 0x{pcicr:02x}"]
    L += [f"#define RT_PCMSK{g}_BITS 0x{masks[g]:02x}" for g in range(3)]
    L += [f"#define RT_PCINT{g}_DECODE(X) {' '.join(groups[g])}".rstrip() for g in range(3)]
    L += [f"#define RT_QUAD_ALL(X) {' '.join(all_q)}".rstrip()]
    didr = [0, 0]
    chans = []
    for k, (i, w) in enumerate(pots):
        bits = model.joints[i].encoder.bits
        sh = f"<< {bits - 10}" if bits >= 10 else f">> {10 - bits}"
        reads.append(f"(m)[{i}] = ((int32_t)hal_pot_raw[{k}] - 512) {sh};")
        chans.append(str(w.analog.adc))
        didr[w.analog.adc // 8] |= 1 << (w.analog.adc % 8)
    L += [f"#define RT_POT_CHANNELS {{ {', '.join(chans)} }}" if chans else
          "#define RT_POT_CHANNELS { 0 }",
          f"#define RT_DIDR0_BITS 0x{didr[0]:02x}", f"#define RT_DIDR2_BITS 0x{didr[1]:02x}"]
    init = [f"PORT{port} |= 0x{bits:02x};" for port, bits in sorted(pullups.items())]
    L += [f"#define RT_SENSOR_PINS_INIT() do {{ {' '.join(init)} }} while (0)"]
    reads.sort(key=lambda s: int(s.split("[")[1].split("]")[0]))
    L += ["/* m[j] = position of joint j, counts (interrupts off) */",
          "#define RT_READ_SENSORS(m) do { " + " ".join(reads) + " } while (0)", ""]

    # actuators
    drives, ddr, com = [], {}, {}
    for i, w in enumerate(wiring):
        if w.pwm is None:
            drives.append(f"HAL_DRIVE((d)[{i}], hal_pwm_sink[{2 * i}], hal_pwm_sink[{2 * i + 1}],"
                          " 0);")
            continue
        drives.append(f"HAL_DRIVE((d)[{i}], {_ocr(w.pwm.pwm)}, PORT{w.dir.port}, {w.dir.bit});")
        for p in (w.pwm, w.dir):
            ddr[p.port] = ddr.get(p.port, 0) | 1 << p.bit
        t = int(w.pwm.pwm[2])
        com.setdefault(t, []).append(w.pwm.pwm[3])
    pwm_init = [f"DDR{port} |= 0x{bits:02x};" for port, bits in sorted(ddr.items())]
    for t, chs in sorted(com.items()):
        coms = " | ".join(f"_BV(COM{t}{c}1)" for c in sorted(chs))
        zero = " ".join(f"OCR{t}{c} = 0;" for c in sorted(chs))
        # phase-correct 8-bit PWM (TOP 0xFF), no prescaler: F_CPU / 510 = 31.4 kHz
        pwm_init.append(f"{zero} TCCR{t}A = _BV(WGM{t}0) | {coms}; TCCR{t}B = _BV(CS{t}0);")
    L += ["#define RT_PWM_INIT() do { " + " ".join(pwm_init) + " } while (0)",
          "#define RT_WRITE_ACTUATORS(d) do { " + " ".join(drives) + " } while (0)", ""]

    # limits and deceleration
    clamps, checks, decel = [], [], []
    for i, j in enumerate(model.joints):
        cpr = j.encoder.counts / (2 * math.pi)
        lo8, hi8 = math.ceil(j.limits.q_min * cpr * 256), math.floor(j.limits.q_max * cpr * 256)
        margin = max(4, math.ceil(math.radians(LIMIT_MARGIN_DEG) * cpr))
        lo, hi = math.floor(j.limits.q_min * cpr) - margin, math.ceil(j.limits.q_max * cpr) + margin
        # within [lo8, hi8] in one unsigned compare of q - lo8 (wrapping in 32 bits, also
        # where unsigned long is wider), the common case; the rare clamp reads q again
        # (the barrier), so q needs no second register copy
        within = f"(uint32_t)((uint32_t)(q)[{i}] + {-lo8 & 0xFFFFFFFF}UL) <= {hi8 - lo8}UL"
        clamps.append(f"if (!({within})) {{ " '__asm__ __volatile__("" ::: "memory"); '
                      f"(q)[{i}] = (q)[{i}] < {lo8}L ? {lo8}L : {hi8}L; }}")
        checks.append(f"if ((m)[{i}] < {lo}L || (m)[{i}] > {hi}L) bad = {i + 1};")
        decel.append(round(j.limits.a_max * cpr * 2**40 / rate**2))
    checks.reverse()  # the lowest violating joint is reported
    widths = fd_widths(model)
    # the STOP pieces' D2 is a_max: within W_2 by fd_widths' margin
    assert all(abs(a) < 1 << (8 * widths[1] - 1) for a in decel), (decel, widths)
    assert FD_FRAC_BITS == 40 and list(widths) == sorted(widths, reverse=True)
    L += ["/* trajectory setpoints clamped into the position limits (counts Q8) */",
          "#define RT_CLAMP_SETPOINTS(q) do { " + " ".join(clamps) + " } while (0)",
          f"/* measured beyond a limit by more than {LIMIT_MARGIN_DEG:g} deg (counts): "
          "bad = joint + 1 */",
          "#define RT_LIMIT_CHECK(m, bad) do { " + " ".join(checks) + " } while (0)",
          "/* a_max per joint, counts per tick^2 Q40: the STOP deceleration, D2 of joint j's "
          "stop piece",
          " * [j][0] moving up (-a_max), [j][1] moving down (+a_max) */",
          f"#define RT_DECEL_STOP_Q40 {{ {', '.join(f'{{ {-a}LL, {a}LL }}' for a in decel)} }}",
          "/* bytes of D1..D5 that count (armloop.codegen.pieces_fixed.fd_widths): "
          "Dk is the signed "
          "number in its low",
          " * RT_FD_BYTES_k bytes, the AVR's piece pass never touches the bytes above; D0 "
          "has all 8 */",
          *(f"#define RT_FD_BYTES_{k} {w}" for k, w in enumerate(widths, 1)),
          *_envelope_lines(model),
          *_homing_lines(model, board, quad),
          f"#define RT_TICK_CYCLES {f.cycles_per_tick}UL",
          "", "#endif", ""]
    return "\n".join(L)


def _envelope_lines(model: ArmModel) -> list[str]:
    """``RT_ENV_JOINTS``: the envelope check's constants per joint (rt_env_joint_t,
    firmware/src/runtime/envelope.h), from :class:`armloop.codegen.envelope.Envelope`."""
    env = Envelope.of(model)
    rows = [f"{{ {e.v_lim}L, {e.a_lim}L, {e.lo8}L, {e.hi8}L, "
            f"{e.half_decel}L, {e.brake_zone}L, {e.slack8}L, {e.cont_q8}L, {e.cont_v}L, "
            f"{e.brake_mul}UL, {e.v_shift}, {e.brake_shift} }}" for e in env.joints]
    f = quantize(model)
    vel = []
    for i, bound in enumerate(velocity_limits(model, f)):
        vel.append(f"if ((uint32_t)((uint32_t)(v)[{i}] + {bound}UL) > {2 * bound}UL) "
                   f"(v)[{i}] = (v)[{i}] < 0 ? -{bound}L : {bound}L;")
    mon = [f"{{ {m.error_q8}L, {m.torque_limit}L, {m.push}L, {m.track_ticks}u, "
           f"{m.stuck_ticks}u, {int(m.limp)} }}" for m in monitor(model, f)]
    return ["/* the envelope check of loaded pieces (armloop.codegen.envelope) */",
            f"#define RT_ENV_JOINTS {{ {', '.join(rows)} }}",
            "/* desired velocities (the feedforward's) clamped into the envelope's bound */",
            "#define RT_CLAMP_VELOCITIES(v) do { " + " ".join(vel) + " } while (0)",
            "/* the drive watch (armloop.codegen.monitor): rt_monitor_joint_t per joint */",
            f"#define RT_RUNAWAY_TICKS {RUNAWAY_TICKS}u",
            f"#define RT_MONITOR_JOINTS {{ {', '.join(mon)} }}",
            "/* the same numbers as constants, for the unrolled watch: X(joint, error_q8, "
            "torque_limit, push, track_ticks, stuck_ticks) */",
            "#define RT_MONITOR_ALL(X) " + " ".join(
                f"X({j}, {m.error_q8}L, {m.torque_limit}L, {m.push}L, {m.track_ticks}u, "
                f"{m.stuck_ticks}u)" for j, m in enumerate(monitor(model, f)))]


def _homing_lines(model: ArmModel, board: Board, quad: list[tuple[int, JointWiring]]
                  ) -> list[str]:
    """Homing (armloop.codegen.homing) and the digital inputs: ``RT_HOMING_JOINTS``
    (rt_home_joint_t), the joints homed at boot, the count shift and the input reads."""
    f = quantize(model)
    inputs = resolve_inputs(model, board)
    quad_joints = {i for i, _ in quad}
    absolute = sum(1 << i for i in range(model.n) if i not in quad_joints)
    rows = [f"{{ {h.position}L, {h.boot_counts}L, {h.step_q8}L, {h.lead_q8}L, {h.torque}L, "
            f"{h.travel_ticks}UL, {h.duty}, {h.stall_ticks}u, {h.method}u }}"
            for h in homing(model, f)]
    shifts = [f"case {i}: hal_quad_count[{q}] += (d); break;" for q, (i, _) in enumerate(quad)]
    reads, pins = [], []
    for i, (j, p) in enumerate(zip(model.joints, inputs.homing, strict=True)):
        if p is not None:
            reads.append(f"case {i}: (v) = BOARD_PIN_READ({p.port}, {p.bit}) == "
                         f"{j.homing.active}u; break;")
            pins.append(f"X({p.port}, {p.bit}, {j.homing.active})")
    e = inputs.estop
    if e is not None:
        pins.append(f"X({e.port}, {e.bit}, {model.estop.active})")
    estop = ("0" if e is None else f"(BOARD_PIN_READ({e.port}, {e.bit}) == "
             f"{model.estop.active}u)")
    return ["/* homing (armloop.codegen.homing): rt_home_joint_t per joint */",
            f"#define RT_HOMING_JOINTS {{ {', '.join(rows)} }}",
            f"#define RT_BOOT_HOMED 0x{boot_homed(model):02x}u",
            f"#define RT_ABSOLUTE_JOINTS 0x{absolute:02x}u",
            "/* the count of quadrature joint j moved by d (interrupts off) */",
            "#define RT_SHIFT_COUNT(j, d) do { switch (j) { " + " ".join(shifts)
            + " default: break; } } while (0)",
            "/* v = joint j's homing input reads active (0 without one) */",
            "#define RT_HOME_INPUT(j, v) do { switch (j) { " + " ".join(reads)
            + " default: (v) = 0; break; } } while (0)",
            "/* the digital inputs: X(port, bit, active level) */",
            f"#define RT_INPUT_PINS(X) {' '.join(pins)}".rstrip(),
            "/* the e-stop input reads active; its reaction limp (1) or hold (0) */",
            f"#define RT_ESTOP_ACTIVE() {estop}",
            f"#define RT_ESTOP_LIMP {int(e is not None and model.estop.reaction == 'limp')}"]


# ----------------------------------------------------------------------------- build


@dataclass(frozen=True)
class FirmwareBuild:
    """A built firmware: ELF, hex, sizes against the board's budget (bytes)."""

    board: str
    elf: Path
    hex: Path
    flash: int
    ram: int
    flash_budget: int
    ram_budget: int
    queue_depth: int
    out_dir: Path
    cached: bool

    def as_dict(self) -> dict:
        return {
            "board": self.board, "elf": str(self.elf), "hex": str(self.hex),
            "flash_bytes": self.flash, "flash_budget": self.flash_budget,
            "flash_share": round(self.flash / self.flash_budget, 4),
            "ram_bytes": self.ram, "ram_budget": self.ram_budget,
            "ram_share": round(self.ram / self.ram_budget, 4),
            "queue_depth": self.queue_depth,
        }


def generated_files(model: ArmModel, board: Board, depth: int | None = None
                    ) -> dict[str, str]:
    """Every generated file for this model and board (a queue of ``depth`` slots, default
    :func:`queue_depth`): name -> text."""
    files = render(model)
    files["armloop_runtime.h"] = render_runtime_header(model, board, depth)
    files[PROTOCOL_HEADER] = render_protocol_header()
    return files


def static_sources(link: bool = True) -> list[Path]:
    # by file name across the two folders: the link-time optimiser's input order, which
    # the tick's code depends on (avr/isr_vector.c is named to follow runtime/isr.c)
    core = (sorted([*RUNTIME_DIR.glob("*.c"), *AVR_DIR.glob("*.c")], key=lambda p: p.name)
            + [FIRMWARE_SRC / s for s in CORE_SOURCES])
    return core + list(LINK_SOURCES) if link else core


def _static_headers(link: bool = True) -> list[Path]:
    headers = (sorted(RUNTIME_DIR.glob("*.h")) + sorted(AVR_DIR.glob("*.h"))
               + sorted(FIRMWARE_SRC.glob("*.h")))
    return headers + sorted(LINK_DIR.glob("*.h")) if link else headers


def build_firmware(model: ArmModel, board: Board | str, out_dir: str | Path | None = None,
                   extra_sources: Sequence[Path] = (), extra_flags: Sequence[str] = (),
                   name: str = "armloop", extra_files: dict[str, str] | None = None,
                   link: bool = True) -> FirmwareBuild:
    """Generate and compile the firmware; :class:`BudgetError` if it does not fit.

    Without ``out_dir`` the build lives in the build cache (reused when nothing
    changed); with it, the generated sources, ELF, hex and size report are copied
    there once the build has succeeded and fits (:func:`publish_firmware`), so a
    failed build leaves ``out_dir`` as it was. ``extra_sources``, ``extra_flags`` and
    ``extra_files`` (more generated files) serve test variants; ``link=False`` leaves the
    serial link layer out (for test programs that provide their own ``rt_link_*`` hooks).
    """
    if isinstance(board, str):
        board = load_board(board)
    folder, cached, flash, ram = _compile(model, board, None, name, extra_sources,
                                          extra_flags, extra_files, link)
    problems = []
    if flash > board.flash:
        problems.append(f"flash {flash} bytes > {board.flash} available")
    if ram > board.ram_budget:
        problems.append(f"static RAM {ram} bytes > {board.ram_budget} ({board.ram} less "
                        f"{board.stack_reserve} kept for the stack)")
    if problems:
        raise BudgetError(f"the firmware for '{model.name}' does not fit the {board.name}: "
                          + "; ".join(problems) + " (fewer joints, or a bigger board: "
                          + ", ".join(board_names()) + ")")
    fw = FirmwareBuild(board.name, folder / f"{name}.elf", folder / f"{name}.hex", flash, ram,
                       board.flash, board.ram_budget, queue_depth(model, board), folder, cached)
    return fw if out_dir is None else publish_firmware(fw, Path(out_dir))


def _compile(model: ArmModel, board: Board, depth: int | None, name: str,
             extra_sources: Sequence[Path] = (), extra_flags: Sequence[str] = (),
             extra_files: dict[str, str] | None = None, link: bool = True
             ) -> tuple[Path, bool, int, int]:
    """Compile in the build cache: (folder, cached, flash bytes, static RAM bytes)."""
    gcc = require("avr-gcc", "install gcc-avr and avr-libc")
    objcopy = require("avr-objcopy", "install binutils-avr")
    size = require("avr-size", "install binutils-avr")
    files = generated_files(model, board, depth) | (extra_files or {})
    srcs = static_sources(link) + [Path(p) for p in extra_sources if Path(p) not in LINK_SOURCES]
    flags = [f"-mmcu={board.mcu}", f"-DF_CPU={board.f_cpu}UL", *FIRMWARE_FLAGS,
             *(link_flags(model, board) if link else []), *extra_flags]
    headers = _static_headers(link) + (sorted(FIRMWARE_TEST.glob("*.h")) if extra_sources else [])
    key = cache_key(["firmware", board.name, tool_identity(gcc), *flags], srcs + headers,
                    [f"{k}\0{v}" for k, v in sorted(files.items())])

    def build(tmp: Path) -> None:
        gen = write_generated(tmp, files)
        elf = tmp / f"{name}.elf"
        run([gcc, *flags, f"-I{gen}", f"-I{FIRMWARE_SRC}", f"-I{RUNTIME_DIR}",
              f"-I{LINK_DIR}", f"-I{AVR_DIR}", f"-I{FIRMWARE_TEST}", *map(str, srcs),
              *(str(gen / g) for g in GENERATED_C), "-o", str(elf)])
        run([objcopy, "-O", "ihex", "-R", ".eeprom", str(elf), str(tmp / f"{name}.hex")])
        (tmp / "size.txt").write_text(run([size, "-A", str(elf)]))

    folder, cached = cached_build(f"fw-{name}-{board.name}", key, build)
    sections = parse_size((folder / "size.txt").read_text())
    flash = sections.get(".text", 0) + sections.get(".data", 0)
    ram = sections.get(".data", 0) + sections.get(".bss", 0) + sections.get(".noinit", 0)
    return folder, cached, flash, ram


def publish_firmware(fw: FirmwareBuild, out: str | Path) -> FirmwareBuild:
    """Copy a build into ``out`` (generated sources flat beside the ELF); the build there.

    Everything is first copied into a temporary folder beside ``out``, which then becomes
    ``out`` (or whose files replace those of the same name in it): a failed copy leaves
    ``out`` as it was, and a missing ``out`` is not created.
    """
    out = Path(out)
    folder = fw.out_dir
    items = [p for p in (folder / "gen").iterdir()] + [
        p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")]
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    except OSError as exc:
        raise ArmloopError(f"cannot create output folder {out}: {exc.strerror}") from None
    try:
        for src in items:
            shutil.copyfile(src, stage / src.name)
        if out.is_dir():
            for src in items:
                os.replace(stage / src.name, out / src.name)
        else:
            os.chmod(stage, default_mode(folder=True))
            os.replace(stage, out)
    except OSError as exc:
        raise ArmloopError(f"cannot write the build into {out}: {exc.strerror}") from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return dataclasses.replace(fw, elf=out / fw.elf.name, hex=out / fw.hex.name, out_dir=out)


# ----------------------------------------------------------------------------- ISR checks


#: Suffixes gcc gives clones and link-time-optimised copies of a function.
CLONE_SUFFIX = re.compile(r"(\.(constprop|lto_priv|isra|part|cold)(\.\d+)?)+$")


def _functions(disassembly: str) -> dict[str, set[str]]:
    """Function name -> names it calls or jumps to (direct calls only).

    Targets are resolved by address to the function that contains them (objdump may
    label an address with any symbol of that value, such as a linker constant), and
    clone suffixes (``.constprop.3``, ``.lto_priv.9``) are dropped from names.
    """
    starts: list[tuple[int, str]] = []
    for line in disassembly.splitlines():
        m = re.match(r"^([0-9a-f]+) <([^>]+)>:$", line)
        if m:
            starts.append((int(m.group(1), 16), CLONE_SUFFIX.sub("", m.group(2))))
    starts.sort()
    addrs = [a for a, _ in starts]

    def owner(addr: int) -> str | None:
        i = bisect.bisect_right(addrs, addr) - 1
        return starts[i][1] if i >= 0 else None

    graph: dict[str, set[str]] = {name: set() for _, name in starts}
    cur = None
    for line in disassembly.splitlines():
        m = re.match(r"^[0-9a-f]+ <([^>]+)>:$", line)
        if m:
            cur = CLONE_SUFFIX.sub("", m.group(1))
            continue
        if cur is None:
            continue
        m = re.search(r"\s(r?call|r?jmp)\s.*;\s*0x([0-9a-f]+)", line)
        if m:
            target = owner(int(m.group(2), 16))
            if target is not None and target != cur:
                graph[cur].add(target)
        if re.search(r"\s(e?icall|e?ijmp)\b", line):
            graph[cur].add("<indirect call>")
    return graph


def isr_findings(disassembly: str, symbols: set[str], root: str = "rt_tick") -> dict:
    """Routines reachable from ``root`` in an ``avr-objdump -d`` listing, and the bad ones.

    Returns ``{"reachable": [...], "forbidden": [...], "indirect": bool,
    "allocators": [...]}``; ``allocators`` lists malloc & co. among ``symbols``.
    """
    graph = _functions(disassembly)
    if root not in graph:
        raise BuildError(f"the program has no function {root}")
    seen, todo = set(), [root]
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        todo.extend(graph.get(f, ()))
    return {
        "reachable": sorted(seen - {"<indirect call>"}),
        "forbidden": sorted(f for f in seen if FORBIDDEN_IN_ISR.match(f)),
        "indirect": "<indirect call>" in seen,
        "allocators": sorted(s for s in symbols if s in FORBIDDEN_ANYWHERE),
    }


def check_isr_code(elf: Path, root: str = "rt_tick") -> dict:
    """:func:`isr_findings` of a firmware ELF (avr-objdump and avr-nm)."""
    objdump = require("avr-objdump", "install binutils-avr")
    nm = require("avr-nm", "install binutils-avr")
    symbols = {ln.split()[-1] for ln in run([nm, str(elf)]).splitlines() if ln.strip()}
    return isr_findings(run([objdump, "-d", str(elf)]), symbols, root)
