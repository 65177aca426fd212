"""Link messages: one dataclass per message of docs/protocol.md, packed with ``struct``.

Every message has ``pack() -> bytes`` (its payload), ``unpack(payload)`` (a clear
:class:`ProtocolError` on a wrong length or reserved bits) and ``encode(seq, flags)``
(the wire frame). :func:`decode_message` turns a good :class:`Frame` into its message.
Also here: the protocol's constants and codes, the conversion of fixed-point pieces
into ``PIECE`` frames, the handshake check and the bandwidth budget.
"""

from __future__ import annotations

import dataclasses
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Any, ClassVar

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

PROTOCOL_VERSION = 1

BAUD = 250000
BITS_PER_BYTE = 10  # 8N1: start, 8 data bits, stop
WINDOW = 8  # sequenced frames in flight
RTO_MIN_S = 0.025  # USB serial adapters hold bytes up to 16 ms
RTO_MAX_S = 0.25  # half the link timeout: a retransmission always comes before it
RTO_INITIAL_S = 0.1
RETRY_LIMIT = 60  # a 66-byte frame at 2 % byte faults: p(lost 60 times) < 1e-6
HEARTBEAT_PERIOD_S = 0.05  # host; ten chances per 500 ms link timeout
LINK_TIMEOUT_S = 0.5
HELLO_PERIOD_S = 0.25
HANDSHAKE_TIMEOUT_S = 3.0
START_LEAD_S = 0.25
ESTOP_REPEAT = 3
JOINTS_PERIOD_S = 0.02  # default telemetry periods
STATUS_PERIOD_S = 0.1
LIMP_CONFIRM = 0x504D494C  # ASCII "LIMP", little-endian
MODEL_HASH_BYTES = 16
MAX_DEGREE = 5
PIECE_HEADER = 10  # bytes before the differences in a PIECE payload
PIECE_FLAG_LAST = 0x01
SEQ_MOD = 1 << 16


class MsgType(IntEnum):
    HELLO = 0x01
    HEARTBEAT = 0x02
    ESTOP = 0x03
    PIECE = 0x10
    START = 0x11
    STOP = 0x12
    LIMP = 0x13
    CLEAR_FAULT = 0x14
    TELEMETRY_RATE = 0x15
    PIL_STEP = 0x16
    BANNER = 0x81
    ACK = 0x82
    NAK = 0x83
    BOARD_HEARTBEAT = 0x84
    STATUS = 0x85
    JOINTS = 0x86
    FAULT = 0x87
    PIL_RESULT = 0x88


class State(IntEnum):
    LIMP = 0
    HOLD = 1
    RUN = 2
    STOPPING = 3
    FAULT = 4


class AckStatus(IntEnum):
    OK = 0
    BAD_MESSAGE = 1
    BAD_STATE = 2
    BAD_PIECE = 3
    DISCONTINUOUS = 4
    NOT_AT_START = 5
    BAD_CONFIRM = 6


class NakReason(IntEnum):
    GAP = 1
    QUEUE_FULL = 2
    NO_SESSION = 3


class FaultCode(IntEnum):
    NONE = 0
    UNDERRUN = 1
    LINK_LOSS = 2
    OVERRUN = 3
    POSITION_LIMIT = 4
    TRACKING = 5
    ESTOP = 6
    ENCODER = 7
    WATCHDOG_RESET = 8


class BoardKind(IntEnum):
    UNO = 1
    NATIVE = 2
    SIMAVR = 3


class HandshakeError(ArmloopError):
    """The board's firmware does not match this host or this model; says how to fix it."""


# ----------------------------------------------------------------------------- messages


class Message:
    """Base of all messages: ``TYPE``, whether it is ``SEQUENCED``, pack/unpack/encode."""

    TYPE: ClassVar[int]
    SEQUENCED: ClassVar[bool] = False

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
    """A message with one fixed ``struct`` layout ``FORMAT`` over its dataclass fields."""

    FORMAT: ClassVar[str] = ""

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
    FORMAT = "HH"
    version: int = PROTOCOL_VERSION
    session: int = 1


@dataclass(frozen=True)
class HostHeartbeat(_Fixed):
    TYPE = MsgType.HEARTBEAT
    FORMAT = "I"
    host_ms: int = 0


@dataclass(frozen=True)
class EStop(_Fixed):
    TYPE = MsgType.ESTOP
    FORMAT = ""


@dataclass(frozen=True)
class Start(_Fixed):
    TYPE = MsgType.START
    SEQUENCED = True
    FORMAT = ""


@dataclass(frozen=True)
class Stop(_Fixed):
    TYPE = MsgType.STOP
    SEQUENCED = True
    FORMAT = ""


@dataclass(frozen=True)
class Limp(_Fixed):
    TYPE = MsgType.LIMP
    SEQUENCED = True
    FORMAT = "I"
    confirm: int = LIMP_CONFIRM


@dataclass(frozen=True)
class ClearFault(_Fixed):
    TYPE = MsgType.CLEAR_FAULT
    SEQUENCED = True
    FORMAT = "B"
    code: int = 0


@dataclass(frozen=True)
class TelemetryRate(_Fixed):
    """Control ticks between reports; 0 switches a report off."""

    TYPE = MsgType.TELEMETRY_RATE
    SEQUENCED = True
    FORMAT = "HH"
    joints_period: int = 0
    status_period: int = 0


@dataclass(frozen=True)
class Banner(_Fixed):
    """Boot banner and answer to HELLO. ``rate_mhz``: control rate in mHz."""

    TYPE = MsgType.BANNER
    FORMAT = "HHI16sHIBBBBB"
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

    def pack(self) -> bytes:
        if len(self.model_hash) != MODEL_HASH_BYTES:  # struct would pad or cut silently
            raise ProtocolError(f"BANNER model_hash must be {MODEL_HASH_BYTES} bytes, got "
                                f"{len(self.model_hash)}")
        return super().pack()


@dataclass(frozen=True)
class Ack(_Fixed):
    TYPE = MsgType.ACK
    FORMAT = "HBBB"
    seq: int
    credits: int
    status: int = AckStatus.OK
    state: int = State.HOLD


@dataclass(frozen=True)
class Nak(_Fixed):
    TYPE = MsgType.NAK
    FORMAT = "HBB"
    expected: int
    reason: int
    credits: int


@dataclass(frozen=True)
class BoardHeartbeat(_Fixed):
    TYPE = MsgType.BOARD_HEARTBEAT
    FORMAT = "IIB"
    boot_id: int
    tick: int
    state: int


@dataclass(frozen=True)
class Status(_Fixed):
    """Board status; the u16 counters wrap, ``isr_worst_cycles`` saturates."""

    TYPE = MsgType.STATUS
    FORMAT = "IBBBB" + "H" * 11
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


@dataclass(frozen=True)
class Fault(_Fixed):
    TYPE = MsgType.FAULT
    FORMAT = "BBBIi"
    code: int
    joint: int
    state: int
    tick: int
    detail: int = 0


def _count_checked(name: str, n: int, limit: int) -> None:
    if not 0 <= n <= limit:
        raise ProtocolError(f"{name} carries at most {limit} values, got {n}")


@dataclass(frozen=True)
class Piece(Message):
    """Part of one trajectory piece: forward differences of joints ``joint_first..``.

    ``diffs[j]`` = D0..D_degree of joint ``joint_first + j`` (int64, encoder counts with
    40 fractional bits); ``ticks`` outputs from trajectory tick ``start_tick``.
    """

    TYPE = MsgType.PIECE
    SEQUENCED = True
    start_tick: int
    ticks: int
    degree: int
    joint_first: int
    diffs: tuple[tuple[int, ...], ...]
    last: bool = False

    _HEAD: ClassVar[struct.Struct] = struct.Struct("<IHBBBB")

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
        size = PIECE_HEADER + 8 * count * (self.degree + 1)
        if size > MAX_PAYLOAD:
            raise ProtocolError(f"PIECE of {count} joints of degree {self.degree} needs "
                                f"{size} bytes > {MAX_PAYLOAD}: at most "
                                f"{joints_per_frame(self.degree)} joints per frame")
        flat = [int(v) for d in self.diffs for v in d]
        try:
            return self._HEAD.pack(self.start_tick, self.ticks, self.degree, self.joint_first,
                                   count, PIECE_FLAG_LAST if self.last else 0
                                   ) + struct.pack(f"<{len(flat)}q", *flat)
        except struct.error as exc:
            raise ProtocolError(f"PIECE: a field is out of range: {exc}") from None

    @classmethod
    def unpack(cls, payload: bytes) -> Piece:
        if len(payload) < PIECE_HEADER:
            raise ProtocolError(f"PIECE payload must be at least {PIECE_HEADER} bytes, got "
                                f"{len(payload)}")
        start, ticks, degree, first, count, flags = cls._HEAD.unpack(payload[:PIECE_HEADER])
        if flags & ~PIECE_FLAG_LAST:
            raise ProtocolError(f"PIECE flags 0x{flags:02x} set reserved bits")
        want = PIECE_HEADER + 8 * count * (degree + 1)
        if len(payload) != want:
            raise ProtocolError(f"PIECE of {count} joints of degree {degree} must be {want} "
                                f"bytes, got {len(payload)}")
        flat = struct.unpack(f"<{count * (degree + 1)}q", payload[PIECE_HEADER:])
        k = degree + 1
        diffs = tuple(tuple(flat[j * k:(j + 1) * k]) for j in range(count))
        return cls(start, ticks, degree, first, diffs, bool(flags & PIECE_FLAG_LAST))


@dataclass(frozen=True)
class Joints(Message):
    """Joint telemetry: per joint (q, q_des, effort) — counts Q8, counts Q8, ±32767."""

    TYPE = MsgType.JOINTS
    tick: int
    joint_first: int
    joints: tuple[tuple[int, int, int], ...]

    MAX: ClassVar[int] = (MAX_PAYLOAD - 6) // 10

    def pack(self) -> bytes:
        _count_checked("JOINTS", len(self.joints), self.MAX)
        try:
            return struct.pack("<IBB", self.tick, self.joint_first, len(self.joints)) + b"".join(
                struct.pack("<iih", *j) for j in self.joints)
        except struct.error as exc:
            raise ProtocolError(f"JOINTS: a field is out of range: {exc}") from None

    @classmethod
    def unpack(cls, payload: bytes) -> Joints:
        if len(payload) < 6:
            raise ProtocolError(f"JOINTS payload must be at least 6 bytes, got {len(payload)}")
        tick, first, count = struct.unpack("<IBB", payload[:6])
        if len(payload) != 6 + 10 * count:
            raise ProtocolError(f"JOINTS of {count} joints must be {6 + 10 * count} bytes, "
                                f"got {len(payload)}")
        return cls(tick, first, tuple(struct.unpack_from("<iih", payload, 6 + 10 * j)
                                      for j in range(count)))


@dataclass(frozen=True)
class PilStep(Message):
    """Inputs of one control step (int32, in the generated step's signature order)."""

    TYPE = MsgType.PIL_STEP
    SEQUENCED = True
    inputs: tuple[int, ...]

    MAX: ClassVar[int] = (MAX_PAYLOAD - 1) // 4

    def pack(self) -> bytes:
        _count_checked("PIL_STEP", len(self.inputs), self.MAX)
        try:
            return struct.pack(f"<B{len(self.inputs)}i", len(self.inputs), *self.inputs)
        except struct.error as exc:
            raise ProtocolError(f"PIL_STEP: an input is out of int32 range: {exc}") from None

    @classmethod
    def unpack(cls, payload: bytes) -> PilStep:
        if not payload or len(payload) != 1 + 4 * payload[0]:
            raise ProtocolError(f"PIL_STEP payload of {len(payload)} bytes does not match "
                                f"its count")
        return cls(struct.unpack(f"<{payload[0]}i", payload[1:]))


@dataclass(frozen=True)
class PilResult(Message):
    """Outputs of one control step and its measured cycles."""

    TYPE = MsgType.PIL_RESULT
    seq: int
    cycles: int
    outputs: tuple[int, ...]

    MAX: ClassVar[int] = (MAX_PAYLOAD - 5) // 4

    def pack(self) -> bytes:
        _count_checked("PIL_RESULT", len(self.outputs), self.MAX)
        try:
            return struct.pack(f"<HHB{len(self.outputs)}i", self.seq, self.cycles,
                               len(self.outputs), *self.outputs)
        except struct.error as exc:
            raise ProtocolError(f"PIL_RESULT: a field is out of range: {exc}") from None

    @classmethod
    def unpack(cls, payload: bytes) -> PilResult:
        if len(payload) < 5 or len(payload) != 5 + 4 * payload[4]:
            raise ProtocolError(f"PIL_RESULT payload of {len(payload)} bytes does not match "
                                f"its count")
        seq, cycles, n = struct.unpack("<HHB", payload[:5])
        return cls(seq, cycles, struct.unpack(f"<{n}i", payload[5:]))


MESSAGES: dict[int, type[Message]] = {
    int(cls.TYPE): cls
    for cls in (Hello, HostHeartbeat, EStop, Piece, Start, Stop, Limp, ClearFault,
                TelemetryRate, PilStep, Banner, Ack, Nak, BoardHeartbeat, Status, Joints,
                Fault, PilResult)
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


def piece_messages(piece: FixedPiece, last: bool = False, tick_offset: int = 0) -> list[Piece]:
    """The PIECE frames of one fixed-point piece: joints in order, as many per frame as fit."""
    per = joints_per_frame(piece.degree)
    out = []
    for first in range(0, len(piece.diffs), per):
        diffs = tuple(tuple(int(v) for v in d) for d in piece.diffs[first:first + per])
        out.append(Piece(piece.start_tick + tick_offset, piece.ticks, piece.degree, first,
                         diffs, last))
    return out


def move_messages(pieces: Sequence[FixedPiece], tick_offset: int = 0) -> list[Piece]:
    """All PIECE frames of a move; the frames of its final piece carry ``LAST``."""
    out: list[Piece] = []
    for i, p in enumerate(pieces):
        out += piece_messages(p, last=i == len(pieces) - 1, tick_offset=tick_offset)
    return out


def model_hash_prefix(model: ArmModel) -> bytes:
    """The 16 bytes of the model hash the firmware reports in its BANNER."""
    return bytes.fromhex(model.model_hash())[:MODEL_HASH_BYTES]


def rate_mhz(rate_hz: float) -> int:
    """A control rate in the BANNER's unit (mHz)."""
    return round(rate_hz * 1000)


def check_banner(banner: Banner, model: ArmModel, model_name: str = "the model") -> None:
    """Refuse a board whose firmware does not match this host and this model.

    Checks protocol version, model hash, joint count and control rate, in this order;
    raises :class:`HandshakeError` saying how to fix it.
    """
    if banner.version != PROTOCOL_VERSION:
        raise HandshakeError(
            f"the board's firmware speaks link protocol v{banner.version}, this host "
            f"v{PROTOCOL_VERSION}: rebuild the firmware with this version of armloop and "
            f"flash it")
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
    down = piece_bytes / duration + hb
    up = len(frames) * ack / duration + joints + status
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
        "host_to_board_utilisation": down / capacity,
        "board_to_host_utilisation": up / capacity,
        "fixed_pieces": fixed,
        "messages": frames,
    }


def _encode_cost(frames: Sequence[Piece], pieces: int) -> tuple[float, float]:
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
    every 20 ms, STATUS every 100 ms. Utilisation is per direction (full duplex) of
    ``baud / 10`` bytes/s; ``within_limit`` compares the joint-space cases with
    ``limit``. Also measures the host's encode cost per 6-joint piece (µs).
    """
    import math

    import numpy as np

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
    rows = ["| case | pieces | frames | motion s | host→board B/s (%) | board→host B/s (%) |",
            "|---|---:|---:|---:|---:|---:|"]
    for c in budget["cases"]:
        rows.append(
            f"| {c['name']} | {c['pieces']} | {c['frames']} | {c['duration_s']:.3f} | "
            f"{c['host_to_board_bytes_per_s']:.0f} ({100 * c['host_to_board_utilisation']:.1f}"
            f" %) | {c['board_to_host_bytes_per_s']:.0f} "
            f"({100 * c['board_to_host_utilisation']:.1f} %) |")
    rows.append("")
    rows.append(f"Link: {budget['baud']} baud = {budget['bytes_per_s']:.0f} bytes/s each way; "
                f"limit {100 * budget['limit']:.0f} %. Host encode cost "
                f"({budget['encode_case']}): {budget['encode_us_per_piece']:.1f} µs per piece, "
                f"{budget['encode_us_per_frame']:.1f} µs per frame.")
    return "\n".join(rows)
