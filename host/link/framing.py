"""Link frames: header, CRC-16, COBS with a 0x00 delimiter, and a streaming decoder.

Decoded frame: ``type u8 | flags u8 | seq u16 | payload (0..58 bytes) | crc u16``, all
little-endian, CRC-16/CCITT-FALSE over header and payload. On the wire: the COBS
encoding of that, then one 0x00. ``docs/protocol.md`` section 1 is the contract;
``firmware/src/link/frame.c`` implements the same decoder in C.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntEnum

from cobs import cobs

from armloop.codegen import protocol as P
from armloop.host.link.crc import crc16
from armloop.host.model.errors import ArmloopError

# sizes and flags: the protocol table's (armloop.codegen.protocol)
HEADER_SIZE = P.HEADER_SIZE
CRC_SIZE = P.CRC_SIZE
MAX_FRAME = P.MAX_FRAME  # decoded bytes: header + payload + CRC
MAX_PAYLOAD = P.MAX_PAYLOAD  # 58
MIN_FRAME = P.MIN_FRAME  # 6
MAX_ENCODED = P.MAX_ENCODED  # COBS adds one byte per started 254-byte block: 65
MAX_WIRE = P.MAX_WIRE  # with the delimiter: 66

FLAG_RETX = P.FLAG_RETX
FLAGS_DEFINED = FLAG_RETX

_HEADER = struct.Struct("<BBH")


class ProtocolError(ArmloopError):
    """A frame or message that breaks the link protocol (docs/protocol.md)."""


Outcome = IntEnum("Outcome", P.codes("Outcome"), module=__name__)
Outcome.__doc__ = ("What the receiver made of one delimited candidate (the table's codes, "
                   "which the C uses too).")


@dataclass(frozen=True)
class Header:
    """Frame header: message ``type`` (bit 7: from the board), ``flags``, ``seq`` (u16)."""

    type: int
    flags: int = 0
    seq: int = 0

    def pack(self) -> bytes:
        try:
            return _HEADER.pack(self.type, self.flags, self.seq)
        except struct.error:
            raise ProtocolError(
                f"header out of range: type {self.type} and flags {self.flags} must be "
                f"0..255, seq {self.seq} 0..65535") from None

    @classmethod
    def unpack(cls, data: bytes) -> Header:
        if len(data) != HEADER_SIZE:
            raise ProtocolError(f"a header is {HEADER_SIZE} bytes, got {len(data)}")
        return cls(*_HEADER.unpack(data))


@dataclass(frozen=True)
class Frame:
    """A frame that passed COBS, length and CRC checks."""

    header: Header
    payload: bytes


def frame_body(header: Header, payload: bytes) -> bytes:
    """The decoded frame: header, payload and CRC (little-endian), before COBS."""
    payload = bytes(payload)
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds the maximum of "
                            f"{MAX_PAYLOAD}")
    raw = header.pack() + payload
    return raw + struct.pack("<H", crc16(raw))


def encode_frame(header: Header, payload: bytes = b"") -> bytes:
    """Wire bytes of one frame: COBS(header | payload | crc16) followed by 0x00."""
    return cobs.encode(frame_body(header, payload)) + b"\x00"


def classify(candidate: bytes) -> tuple[Outcome, Frame | None]:
    """Decide one candidate (the bytes between two delimiters, without them).

    The checks run in the order of docs/protocol.md: empty, too long, bad COBS, too
    short, bad CRC; only ``Outcome.OK`` comes with a frame.
    """
    if not candidate:
        return Outcome.EMPTY, None
    if len(candidate) > MAX_ENCODED:
        return Outcome.TOO_LONG, None
    try:
        raw = cobs.decode(candidate)
    except cobs.DecodeError:
        return Outcome.BAD_COBS, None
    if len(raw) < MIN_FRAME:
        return Outcome.TOO_SHORT, None
    body, (crc,) = raw[:-CRC_SIZE], struct.unpack("<H", raw[-CRC_SIZE:])
    if crc16(body) != crc:
        return Outcome.BAD_CRC, None
    return Outcome.OK, Frame(Header.unpack(body[:HEADER_SIZE]), bytes(body[HEADER_SIZE:]))


def decode_frame(wire: bytes) -> Frame:
    """Decode exactly one frame (with or without its trailing 0x00); raise if it is bad."""
    wire = bytes(wire)
    if wire.endswith(b"\x00"):
        wire = wire[:-1]
    if b"\x00" in wire:
        raise ProtocolError("more than one frame: a 0x00 inside the bytes")
    outcome, frame = classify(wire)
    if frame is None:
        raise ProtocolError(f"not a good frame: {outcome.name.lower()}")
    return frame


@dataclass
class FrameDecoder:
    """Streaming receiver: feed it arbitrary chunks, get the good frames back.

    Every 0x00 ends one candidate and counts one :class:`Outcome` in ``counts``, so
    ``delimiters == sum(counts.values())`` always holds. Bytes after a candidate has
    grown past :data:`MAX_ENCODED` are discarded up to the next 0x00 (resynchronisation).
    """

    counts: dict[Outcome, int] = field(default_factory=lambda: dict.fromkeys(Outcome, 0))
    delimiters: int = 0
    _buf: bytearray = field(default_factory=bytearray)
    _overflow: bool = False

    def feed(self, data: bytes) -> list[Frame]:
        """Consume ``data``; return the good frames it completed, in order."""
        out: list[Frame] = []
        parts = bytes(data).split(b"\x00")
        for i, part in enumerate(parts):
            if not self._overflow:
                self._buf += part
                if len(self._buf) > MAX_ENCODED:
                    self._overflow = True
                    self._buf.clear()
            if i == len(parts) - 1:
                break  # no delimiter after the last part yet
            if self._overflow:
                outcome, frame = Outcome.TOO_LONG, None
            else:
                outcome, frame = classify(bytes(self._buf))
            self._buf.clear()
            self._overflow = False
            self.delimiters += 1
            self.counts[outcome] += 1
            if frame is not None:
                out.append(frame)
        return out

    @property
    def pending(self) -> int:
        """Bytes of the candidate in progress (0 once it has overflowed)."""
        return len(self._buf)

    @property
    def rejected(self) -> int:
        """Candidates rejected for any reason (empty ones are not rejections)."""
        return sum(n for o, n in self.counts.items() if o not in (Outcome.OK, Outcome.EMPTY))
