"""Link messages: one dataclass per message of docs/protocol.md, packed with ``struct``.

Codes, layouts and sizes come from the protocol table (:mod:`armloop.codegen.protocol`);
the dataclasses here are the Python API over it.

Every message has ``pack() -> bytes`` (its payload), ``unpack(payload)`` (a clear
:class:`ProtocolError` on a wrong length or reserved bits) and ``encode(seq, flags)``
(the wire frame). :func:`decode_message` turns a good :class:`Frame` into its message.
Also here: the protocol's constants and codes, the conversion of fixed-point pieces
into ``PIECE`` frames, the handshake check and the bandwidth budget.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from armloop.codegen import protocol as P
from armloop.codegen.pieces_fixed import quantize_trajectory
from armloop.host.link.framing import (
    FLAGS_DEFINED,
    MAX_PAYLOAD,
    Frame,
    Header,
    ProtocolError,
    encode_frame,
)
from armloop.host.model.arm import load_model
from armloop.host.model.errors import ArmloopError
from armloop.host.model.resources import example
from armloop.host.model.trajectory.planner import plan_move
from armloop.host.model.trajectory.sync import plan_joint_move

if TYPE_CHECKING:
    from armloop.codegen.pieces_fixed import FixedPiece
    from armloop.host.model.arm import ArmModel

PROTOCOL_VERSION = P.PROTOCOL_VERSION
PROTOCOL_HASH_BYTES = P.PROTOCOL_HASH_BYTES

BAUD = P.CONSTANTS_BY_NAME["BAUD"]
BITS_PER_BYTE = 10  # 8N1: start, 8 data bits, stop
WINDOW = 8  # sequenced frames in flight
RTO_MIN_S = 0.025  # USB serial adapters hold bytes up to 16 ms
RTO_MAX_S = 0.25  # half the link timeout: a retransmission always comes before it
RTO_INITIAL_S = 0.1
RETRY_LIMIT = 60  # a 66-byte frame at 2 % byte faults: p(lost 60 times) < 1e-6
HEARTBEAT_PERIOD_S = 0.05  # host; ten chances per 500 ms link timeout
LINK_TIMEOUT_S = P.CONSTANTS_BY_NAME["LINK_TIMEOUT_MS"] / 1000
HELLO_PERIOD_S = 0.25
HANDSHAKE_TIMEOUT_S = 3.0
ESTOP_REPEAT = 3
JOINTS_PERIOD_S = P.CONSTANTS_BY_NAME["JOINTS_PERIOD_MS"] / 1000  # default telemetry periods
STATUS_PERIOD_S = P.CONSTANTS_BY_NAME["STATUS_PERIOD_MS"] / 1000
LIMP_CONFIRM = P.CONSTANTS_BY_NAME["LIMP_CONFIRM"]  # ASCII "LIMP", little-endian
MODEL_HASH_BYTES = P.MODEL_HASH_BYTES
MAX_DEGREE = 5
PIECE_HEADER = P.message("PIECE").size  # bytes before the differences in a PIECE payload
PIECE_FLAG_LAST = P.CONSTANTS_BY_NAME["PIECE_FLAG_LAST"]
SEQ_MOD = 1 << 16

MsgType = IntEnum("MsgType", [(m.name, m.code) for m in P.MESSAGES], module=__name__)
MsgType.__doc__ = "Message codes (the protocol table's)."
State = IntEnum("State", P.codes("State"), module=__name__)
State.__doc__ = "Board states."
AckStatus = IntEnum("AckStatus", P.codes("AckStatus"), module=__name__)
AckStatus.__doc__ = "ACK status codes."
NakReason = IntEnum("NakReason", P.codes("NakReason"), module=__name__)
NakReason.__doc__ = "NAK reasons."
FaultCode = IntEnum("FaultCode", P.codes("FaultCode"), module=__name__)
FaultCode.__doc__ = "Fault codes (FAULT, STATUS)."
BoardKind = IntEnum("BoardKind", P.codes("BoardKind"), module=__name__)
BoardKind.__doc__ = "BANNER board kinds."


class HandshakeError(ArmloopError):
    """The board's firmware does not match this host or this model; says how to fix it."""


# ----------------------------------------------------------------------------- messages


class Message:
    """Base of all messages: ``TYPE``, whether it is ``SEQUENCED``, pack/unpack/encode.

    ``SPEC`` is the message's entry in the protocol table; ``SEQUENCED`` comes from it.
    """

    TYPE: ClassVar[int]
    SEQUENCED: ClassVar[bool] = False
    SPEC: ClassVar[P.Message]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "TYPE" in cls.__dict__:
            cls.SPEC = P.message(MsgType(cls.TYPE).name)
            cls.SEQUENCED = cls.SPEC.sequenced

    def pack(self) -> bytes:
        raise NotImplementedError

    @classmethod
    def unpack(cls, payload: bytes) -> Message:
        raise NotImplementedError

    def encode(self, seq: int = 0, flags: int = 0) -> bytes:
        """The wire frame of this message (COBS, delimiter included)."""
        return encode_frame(Header(int(self.TYPE), flags, seq), self.pack())

    @classmethod
    def _name(cls) -> str:
        return MsgType(cls.TYPE).name


class _Fixed(Message):
    """A message with one fixed ``struct`` layout ``FORMAT`` (the table's) over its
    dataclass fields."""

    FORMAT: ClassVar[str] = ""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "TYPE" in cls.__dict__:
            cls.FORMAT = cls.SPEC.format

    def pack(self) -> bytes:
        values = [getattr(self, f.name) for f in dataclasses.fields(self)]  # type: ignore
        values = [int(v) if isinstance(v, (bool, IntEnum)) else v for v in values]
        try:
            return struct.pack("<" + self.FORMAT, *values)
        except struct.error as exc:
            raise ProtocolError(f"{self._name()}: a field is out of range: {exc}") from None

    @classmethod
    def unpack(cls, payload: bytes) -> Message:
        size = struct.calcsize("<" + cls.FORMAT)
        if len(payload) != size:
            raise ProtocolError(f"{cls._name()} payload must be {size} bytes, got "
                                f"{len(payload)}")
        return cls(*struct.unpack("<" + cls.FORMAT, payload))  # type: ignore[call-arg]


@dataclass(frozen=True)
class Hello(_Fixed):
    TYPE = MsgType.HELLO
    version: int = PROTOCOL_VERSION
    session: int = 1


@dataclass(frozen=True)
class HostHeartbeat(_Fixed):
    TYPE = MsgType.HEARTBEAT
    host_ms: int = 0


@dataclass(frozen=True)
class EStop(_Fixed):
    TYPE = MsgType.ESTOP


@dataclass(frozen=True)
class Start(_Fixed):
    TYPE = MsgType.START


@dataclass(frozen=True)
class Stop(_Fixed):
    TYPE = MsgType.STOP


@dataclass(frozen=True)
class Limp(_Fixed):
    TYPE = MsgType.LIMP
    confirm: int = LIMP_CONFIRM


@dataclass(frozen=True)
class ClearFault(_Fixed):
    TYPE = MsgType.CLEAR_FAULT
    code: int = 0


@dataclass(frozen=True)
class Home(_Fixed):
    """Homing: ``joints`` bit j = joint j; ``action`` 0 search (each joint's method), 1 the
    rest joints are at rest now (armloop.codegen.homing)."""

    TYPE = MsgType.HOME
    joints: int = 0
    action: int = 0


@dataclass(frozen=True)
class TelemetryRate(_Fixed):
    """Control ticks between reports; 0 switches a report off."""

    TYPE = MsgType.TELEMETRY_RATE
    joints_period: int = 0
    status_period: int = 0


@dataclass(frozen=True)
class Banner(_Fixed):
    """Boot banner and answer to HELLO. ``rate_mhz``: control rate in mHz;
    ``protocol_hash``: the board's :func:`armloop.codegen.protocol.protocol_hash` (bytes)."""

    TYPE = MsgType.BANNER
    version: int
    session: int
    boot_id: int
    model_hash: bytes
    board: int
    rate_mhz: int
    n_joints: int
    queue_depth: int
    max_payload: int
    state: int
    reset_cause: int
    protocol_hash: bytes = P.protocol_hash_bytes()

    def pack(self) -> bytes:
        for name, want in (("model_hash", MODEL_HASH_BYTES),
                           ("protocol_hash", PROTOCOL_HASH_BYTES)):
            if len(getattr(self, name)) != want:  # struct would pad or cut silently
                raise ProtocolError(f"BANNER {name} must be {want} bytes, got "
                                    f"{len(getattr(self, name))}")
        return super().pack()

    @classmethod
    def unpack(cls, payload: bytes) -> Message:
        """A BANNER of another protocol version has another layout: :class:`HandshakeError`
        saying how to fix it, instead of a length error."""
        version = struct.unpack_from("<H", payload)[0] if len(payload) >= 2 else 0
        if 1 <= version != PROTOCOL_VERSION and len(payload) != cls.SPEC.size:
            raise HandshakeError(_version_refusal(version))
        return super().unpack(payload)


@dataclass(frozen=True)
class Ack(_Fixed):
    TYPE = MsgType.ACK
    seq: int
    credits: int
    status: int = AckStatus.OK
    state: int = State.HOLD


@dataclass(frozen=True)
class Nak(_Fixed):
    TYPE = MsgType.NAK
    expected: int
    reason: int
    credits: int


@dataclass(frozen=True)
class BoardHeartbeat(_Fixed):
    TYPE = MsgType.BOARD_HEARTBEAT
    boot_id: int
    tick: int
    state: int


@dataclass(frozen=True)
class Status(_Fixed):
    """Board status; the u16 counters wrap, ``isr_worst_cycles`` saturates."""

    TYPE = MsgType.STATUS
    tick: int
    state: int
    fault: int
    queue_used: int
    credits: int
    overruns: int = 0
    isr_worst_cycles: int = 0
    underruns: int = 0
    rx_ok: int = 0
    rx_bad_cobs: int = 0
    rx_bad_crc: int = 0
    rx_too_long: int = 0
    rx_too_short: int = 0
    rx_gaps: int = 0
    rx_dups: int = 0
    rx_bad_message: int = 0
    homed: int = 0  # bit j: joint j's pose is known
    seq: int = 0  # the last sequence number accepted: ``credits`` count after it


@dataclass(frozen=True)
class Credits(_Fixed):
    """Free piece slots, sent when the board's tick frees one (and repeated while slots
    stay free in RUN); ``credits`` count after sequence number ``seq``, the last the
    board accepted."""

    TYPE = MsgType.CREDITS
    seq: int
    credits: int
    state: int = State.RUN


@dataclass(frozen=True)
class Fault(_Fixed):
    TYPE = MsgType.FAULT
    code: int
    joint: int
    state: int
    tick: int
    detail: int = 0


def _count_checked(name: str, n: int, limit: int) -> None:
    if not 0 <= n <= limit:
        raise ProtocolError(f"{name} carries at most {limit} values, got {n}")


@dataclass(frozen=True)
class PieceMessage(Message):
    """Part of one trajectory piece: forward differences of joints ``joint_first..``.

    ``diffs[j]`` = D0..D_degree of joint ``joint_first + j`` (int64, encoder counts with
    40 fractional bits); ``ticks`` outputs from trajectory tick ``start_tick``.
    """

    TYPE = MsgType.PIECE
    start_tick: int
    ticks: int
    degree: int
    joint_first: int
    diffs: tuple[tuple[int, ...], ...]
    last: bool = False

    _HEAD: ClassVar[struct.Struct] = struct.Struct("<" + P.message("PIECE").format)
    _ITEM: ClassVar[str] = P.message("PIECE").item_format
    _ITEM_SIZE: ClassVar[int] = P.message("PIECE").item_size

    def pack(self) -> bytes:
        count = len(self.diffs)
        if not 0 <= self.degree <= MAX_DEGREE:
            raise ProtocolError(f"PIECE degree {self.degree} is outside 0..{MAX_DEGREE}")
        if count < 1 or self.ticks < 1:
            raise ProtocolError(f"PIECE needs at least one joint and one tick, got {count} "
                                f"joints and {self.ticks} ticks")
        if any(len(d) != self.degree + 1 for d in self.diffs):
            raise ProtocolError(f"PIECE of degree {self.degree} needs {self.degree + 1} "
                                f"differences per joint")
        size = PIECE_HEADER + self._ITEM_SIZE * count * (self.degree + 1)
        if size > MAX_PAYLOAD:
            raise ProtocolError(f"PIECE of {count} joints of degree {self.degree} needs "
                                f"{size} bytes > {MAX_PAYLOAD}: at most "
                                f"{joints_per_frame(self.degree)} joints per frame")
        flat = [int(v) for d in self.diffs for v in d]
        try:
            return self._HEAD.pack(self.start_tick, self.ticks, self.degree, self.joint_first,
                                   count, PIECE_FLAG_LAST if self.last else 0
                                   ) + struct.pack(f"<{len(flat)}{self._ITEM}", *flat)
        except struct.error as exc:
            raise ProtocolError(f"PIECE: a field is out of range: {exc}") from None

    @classmethod
    def unpack(cls, payload: bytes) -> PieceMessage:
        if len(payload) < PIECE_HEADER:
            raise ProtocolError(f"PIECE payload must be at least {PIECE_HEADER} bytes, got "
                                f"{len(payload)}")
        start, ticks, degree, first, count, flags = cls._HEAD.unpack(payload[:PIECE_HEADER])
        if flags & ~PIECE_FLAG_LAST:
            raise ProtocolError(f"PIECE flags 0x{flags:02x} set reserved bits")
        want = PIECE_HEADER + cls._ITEM_SIZE * count * (degree + 1)
        if len(payload) != want:
            raise ProtocolError(f"PIECE of {count} joints of degree {degree} must be {want} "
                                f"bytes, got {len(payload)}")
        flat = struct.unpack(f"<{count * (degree + 1)}{cls._ITEM}", payload[PIECE_HEADER:])
        k = degree + 1
        diffs = tuple(tuple(flat[j * k:(j + 1) * k]) for j in range(count))
        return cls(start, ticks, degree, first, diffs, bool(flags & PIECE_FLAG_LAST))


class _Variable(Message):
    """A message of a fixed part (``SPEC.fields``, its last field the item count) and that
    many items (``SPEC.items``), all laid out by the table."""

    HEAD: ClassVar[struct.Struct]
    ITEM: ClassVar[struct.Struct]
    MAX: ClassVar[int]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "TYPE" in cls.__dict__:
            cls.HEAD = struct.Struct("<" + cls.SPEC.format)
            cls.ITEM = struct.Struct("<" + cls.SPEC.item_format)
            cls.MAX = cls.SPEC.max_items

    def _pack(self, head: Sequence[int], items: Sequence[Sequence[int]]) -> bytes:
        _count_checked(self._name(), len(items), self.MAX)
        try:
            return self.HEAD.pack(*head, len(items)) + b"".join(self.ITEM.pack(*i)
                                                                for i in items)
        except struct.error as exc:
            raise ProtocolError(f"{self._name()}: a field is out of range: {exc}") from None

    @classmethod
    def _unpack(cls, payload: bytes) -> tuple[tuple[int, ...], list[tuple[int, ...]]]:
        """The fixed fields but the count, and the items."""
        if len(payload) < cls.HEAD.size:
            raise ProtocolError(f"{cls._name()} payload must be at least {cls.HEAD.size} "
                                f"bytes, got {len(payload)}")
        *head, count = cls.HEAD.unpack_from(payload)
        if len(payload) != cls.HEAD.size + cls.ITEM.size * count:
            raise ProtocolError(f"{cls._name()} payload of {len(payload)} bytes does not "
                                f"match its count {count}")
        return tuple(head), [cls.ITEM.unpack_from(payload, cls.HEAD.size + cls.ITEM.size * j)
                             for j in range(count)]


@dataclass(frozen=True)
class Joints(_Variable):
    """Joint telemetry: per joint (q, q_des, effort) — counts Q8, counts Q8, ±32767."""

    TYPE = MsgType.JOINTS
    tick: int
    joint_first: int
    joints: tuple[tuple[int, int, int], ...]

    def pack(self) -> bytes:
        return self._pack((self.tick, self.joint_first), self.joints)

    @classmethod
    def unpack(cls, payload: bytes) -> Joints:
        (tick, first), items = cls._unpack(payload)
        return cls(tick, first, tuple(items))  # type: ignore[arg-type]


@dataclass(frozen=True)
class PilStep(_Variable):
    """Inputs of one control step (int32, in the generated step's signature order)."""

    TYPE = MsgType.PIL_STEP
    inputs: tuple[int, ...]

    def pack(self) -> bytes:
        return self._pack((), [(v,) for v in self.inputs])

    @classmethod
    def unpack(cls, payload: bytes) -> PilStep:
        _, items = cls._unpack(payload)
        return cls(tuple(v for (v,) in items))


@dataclass(frozen=True)
class PilResult(_Variable):
    """Outputs of one control step and its measured cycles."""

    TYPE = MsgType.PIL_RESULT
    seq: int
    cycles: int
    outputs: tuple[int, ...]

    def pack(self) -> bytes:
        return self._pack((self.seq, self.cycles), [(v,) for v in self.outputs])

    @classmethod
    def unpack(cls, payload: bytes) -> PilResult:
        (seq, cycles), items = cls._unpack(payload)
        return cls(seq, cycles, tuple(v for (v,) in items))


MESSAGES: dict[int, type[Message]] = {
    int(cls.TYPE): cls
    for cls in (Hello, HostHeartbeat, EStop, PieceMessage, Start, Stop, Limp, ClearFault, Home,
                TelemetryRate, PilStep, Banner, Ack, Nak, BoardHeartbeat, Status, Joints,
                Fault, PilResult, Credits)
}


def decode_message(frame: Frame) -> Message:
    """The message in a good frame; :class:`ProtocolError` if it is malformed."""
    cls = MESSAGES.get(frame.header.type)
    if cls is None:
        raise ProtocolError(f"unknown message type 0x{frame.header.type:02x}")
    if frame.header.flags & ~FLAGS_DEFINED:
        raise ProtocolError(f"{cls._name()}: header flags 0x{frame.header.flags:02x} set "
                            f"reserved bits")
    return cls.unpack(frame.payload)


# ----------------------------------------------------------------------------- rules


def seq_relation(seq: int, expected: int) -> str:
    """The board's rule for a sequenced frame: ``"next"``, ``"gap"`` or ``"duplicate"``."""
    d = (seq - expected) % SEQ_MOD
    if d == 0:
        return "next"
    return "gap" if d < SEQ_MOD // 2 else "duplicate"


def joints_per_frame(degree: int) -> int:
    """How many joints' differences of ``degree`` fit one PIECE frame (6, 3, 2, 1, 1, 1)."""
    return (MAX_PAYLOAD - PIECE_HEADER) // (8 * (degree + 1))


def piece_messages(piece: FixedPiece, last: bool = False,
                   tick_offset: int = 0) -> list[PieceMessage]:
    """The PIECE frames of one fixed-point piece: joints in order, as many per frame as fit."""
    per = joints_per_frame(piece.degree)
    out = []
    for first in range(0, len(piece.diffs), per):
        diffs = tuple(tuple(int(v) for v in d) for d in piece.diffs[first:first + per])
        out.append(PieceMessage(piece.start_tick + tick_offset, piece.ticks, piece.degree, first,
                         diffs, last))
    return out


def move_messages(pieces: Sequence[FixedPiece], tick_offset: int = 0) -> list[PieceMessage]:
    """All PIECE frames of a move; the frames of its final piece carry ``LAST``."""
    out: list[PieceMessage] = []
    for i, p in enumerate(pieces):
        out += piece_messages(p, last=i == len(pieces) - 1, tick_offset=tick_offset)
    return out


def model_hash_prefix(model: ArmModel) -> bytes:
    """The 16 bytes of the model hash the firmware reports in its BANNER."""
    return bytes.fromhex(model.model_hash())[:MODEL_HASH_BYTES]


def rate_mhz(rate_hz: float) -> int:
    """A control rate in the BANNER's unit (mHz)."""
    return round(rate_hz * 1000)


FLASH_FIX = "rebuild and flash the firmware with this armloop: `armloop flash ARM.toml`"


def _version_refusal(version: int) -> str:
    return (f"the board's firmware speaks link protocol v{version}, this host "
            f"v{PROTOCOL_VERSION}: {FLASH_FIX}")


def check_banner(banner: Banner, model: ArmModel, model_name: str = "the model") -> None:
    """Refuse a board whose firmware does not match this host and this model.

    Checks protocol version, protocol hash, model hash, joint count and control rate, in
    this order; raises :class:`HandshakeError` saying how to fix it.
    """
    if banner.version != PROTOCOL_VERSION:
        raise HandshakeError(_version_refusal(banner.version))
    if banner.protocol_hash != P.protocol_hash_bytes():
        raise HandshakeError(
            f"the board's firmware was built for link protocol {banner.protocol_hash.hex()}, "
            f"this host speaks {P.protocol_hash()} (same version v{PROTOCOL_VERSION}, another "
            f"table): {FLASH_FIX}")
    want = model_hash_prefix(model)
    if banner.model_hash != want:
        raise HandshakeError(
            f"the board's firmware was generated from model {banner.model_hash.hex()}, but "
            f"{model_name} hashes to {want.hex()}: regenerate the firmware from "
            f"{model_name} and flash it")
    if banner.n_joints != model.n:
        raise HandshakeError(f"the board drives {banner.n_joints} joints, {model_name} has "
                             f"{model.n}: regenerate the firmware and flash it")
    if banner.rate_mhz != rate_mhz(model.control.rate_hz):
        raise HandshakeError(
            f"the board runs its control loop at {banner.rate_mhz / 1000:g} Hz, {model_name} "
            f"at {model.control.rate_hz:g} Hz: regenerate the firmware and flash it")


# ----------------------------------------------------------------------------- budget


def wire_size(msg: Message) -> int:
    """Bytes on the wire for one frame of ``msg`` (COBS and delimiter included)."""
    return len(msg.encode())


def _joints_frames(n: int) -> list[Joints]:
    out, first = [], 0
    while first < n:
        k = min(Joints.MAX, n - first)
        out.append(Joints(0, first, ((0, 0, 0),) * k))
        first += k
    return out


def _case(name: str, pp: Any, n: int, counts_per_rad: float, rate_hz: float,
          capacity: float) -> dict[str, Any]:

    fixed = quantize_trajectory(pp, counts_per_rad, rate_hz)
    frames = move_messages(fixed)
    piece_bytes = sum(wire_size(m) for m in frames)
    duration = pp.duration
    hb = wire_size(HostHeartbeat()) / HEARTBEAT_PERIOD_S
    ack = wire_size(Ack(0, 0))
    joints = sum(wire_size(m) for m in _joints_frames(n)) / JOINTS_PERIOD_S
    status = wire_size(Status(0, 0, 0, 0, 0)) / STATUS_PERIOD_S
    credits = len(fixed) * wire_size(Credits(0, 0)) / duration  # one per slot freed
    down = piece_bytes / duration + hb
    up = len(frames) * ack / duration + joints + status + credits
    return {
        "name": name,
        "joints": n,
        "rate_hz": rate_hz,
        "duration_s": duration,
        "pieces": len(fixed),
        "frames": len(frames),
        "piece_bytes": piece_bytes,
        "host_to_board_bytes_per_s": down,
        "board_to_host_bytes_per_s": up,
        "credits_bytes_per_s": credits,
        "host_to_board_utilisation": down / capacity,
        "board_to_host_utilisation": up / capacity,
        "fixed_pieces": fixed,
        "messages": frames,
    }


def _encode_cost(frames: Sequence[PieceMessage], pieces: int) -> tuple[float, float]:
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(20):
            for m in frames:
                m.encode(seq=1)
        best = min(best, (time.perf_counter() - t0) / 20)
    return best / pieces * 1e6, best / len(frames) * 1e6


def link_budget(baud: int = BAUD, limit: float = 0.30) -> dict[str, Any]:
    """Wire bytes per second of motion and link utilisation, from real planned moves.

    Cases: the seed's 90° shoulder move (seed arm, trapezoid, its 200 Hz rate), the
    seed's task-space line, and a 6-joint arm (v_max 1 rad/s, a_max 2 rad/s², j_max
    10 rad/s³, 16-bit encoders) at 1 kHz with each joint-space profile. Each move is
    quantized to the firmware's pieces and packed into PIECE frames. Host → board:
    pieces + a HEARTBEAT every 100 ms; board → host: an ACK per PIECE frame, JOINTS
    every 20 ms, STATUS every 100 ms, a CREDITS per piece. Utilisation is per direction
    (full duplex) of ``baud / 10`` bytes/s; ``within_limit`` compares the joint-space cases with
    ``limit``. Also measures the host's encode cost per 6-joint piece (µs).
    """


    capacity = baud / BITS_PER_BYTE
    seed = load_model(example("seed_arm"))
    seed_cpr = seed.joints[0].encoder.counts / (2 * math.pi)
    cases = []
    mv = plan_move(seed, np.zeros(2), np.array([math.pi / 2, 0.0]), profile="trapezoid")
    cases.append(_case("seed move (trapezoid, 90°, 200 Hz)", mv.trajectory, 2, seed_cpr,
                       seed.control.rate_hz, capacity))
    line = plan_move(seed, np.radians([30.0, 45.0]), np.radians([-30.0, 45.0]), space="task")
    cases.append(_case("seed task-space line (200 Hz)", line.trajectory, 2, seed_cpr,
                       seed.control.rate_hz, capacity))
    q0 = np.zeros(6)
    q1 = np.array([1.5, -1.0, 0.8, -0.5, 1.2, 0.3])
    cpr6 = 65536 / (2 * math.pi)
    for profile in ("trapezoid", "scurve", "quintic"):
        jt = plan_joint_move(q0, q1, 1.0, 2.0, 10.0, profile=profile)
        cases.append(_case(f"6 joints, {profile}, 1 kHz", jt.to_pieces(), 6, cpr6, 1000.0,
                           capacity))
    six = [c for c in cases if c["joints"] == 6]
    heavy = max(six, key=lambda c: c["piece_bytes"] / c["pieces"])
    per_piece_us, per_frame_us = _encode_cost(heavy["messages"], heavy["pieces"])
    for c in cases:
        c["within_limit"] = max(c["host_to_board_utilisation"],
                                c["board_to_host_utilisation"]) <= limit
        del c["fixed_pieces"], c["messages"]
    return {
        "baud": baud,
        "bytes_per_s": capacity,
        "limit": limit,
        "cases": cases,
        "joint_space_within_limit": all(c["within_limit"] for c in cases
                                        if "task-space" not in c["name"]),
        "encode_case": heavy["name"],
        "encode_us_per_piece": per_piece_us,
        "encode_us_per_frame": per_frame_us,
    }


def budget_table(budget: dict[str, Any]) -> str:
    """The budget as a Markdown table (bytes/s and % of one direction of the link)."""
    rows = ["| case | pieces | frames | motion s | host→board B/s (%) | board→host B/s (%) "
            "| of it CREDITS B/s |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    for c in budget["cases"]:
        rows.append(
            f"| {c['name']} | {c['pieces']} | {c['frames']} | {c['duration_s']:.3f} | "
            f"{c['host_to_board_bytes_per_s']:.0f} ({100 * c['host_to_board_utilisation']:.1f}"
            f" %) | {c['board_to_host_bytes_per_s']:.0f} "
            f"({100 * c['board_to_host_utilisation']:.1f} %) | "
            f"{c['credits_bytes_per_s']:.0f} |")
    rows.append("")
    rows.append(f"Link: {budget['baud']} baud = {budget['bytes_per_s']:.0f} bytes/s each way; "
                f"limit {100 * budget['limit']:.0f} %. Host encode cost "
                f"({budget['encode_case']}): {budget['encode_us_per_piece']:.1f} µs per piece, "
                f"{budget['encode_us_per_frame']:.1f} µs per frame.")
    return "\n".join(rows)
