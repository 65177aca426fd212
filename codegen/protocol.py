"""The link protocol, declared once: messages, codes and constants (docs/protocol.md).

This table is the source of the protocol. The firmware's ``armloop_protocol.h`` is
rendered from it (:func:`render_protocol_header`), the host's messages
(``armloop.host.link.messages``) take their codes, layouts and sizes from it, and the
board prediction (``armloop.hil.prediction``) its state and fault codes.

A message has a fixed part (``fields``) and, if it is variable, a run of ``items``
(each ``item`` fields) after it, as many as a count field of the fixed part says.
All integers are little-endian; ``bytes`` fields are ``count`` raw bytes.
:func:`protocol_hash` is a short hash of the canonical table: the board reports it in
its BANNER and the host refuses a board whose hash differs.
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import asdict, dataclass

PROTOCOL_VERSION = 4
#: Bytes of :func:`protocol_hash` carried in the BANNER.
PROTOCOL_HASH_BYTES = 8

# ----------------------------------------------------------------------------- types

#: Field types: (``struct`` code, C type, bytes).
TYPES: dict[str, tuple[str, str, int]] = {
    "u8": ("B", "uint8_t", 1),
    "u16": ("H", "uint16_t", 2),
    "u32": ("I", "uint32_t", 4),
    "i16": ("h", "int16_t", 2),
    "i32": ("i", "int32_t", 4),
    "i64": ("q", "int64_t", 8),
    "bytes": ("s", "uint8_t", 1),
}


@dataclass(frozen=True)
class Field:
    """One payload field: ``name``, ``type`` (a key of :data:`TYPES`), ``count`` bytes for
    ``bytes``."""

    name: str
    type: str
    count: int = 1

    @property
    def size(self) -> int:
        return TYPES[self.type][2] * self.count

    @property
    def format(self) -> str:
        code = TYPES[self.type][0]
        return f"{self.count}s" if self.type == "bytes" else code


@dataclass(frozen=True)
class Message:
    """One message: ``code`` (bit 7 set: board to host), ``sequenced`` (reliable, in
    order), the fixed ``fields`` and, for a variable message, the ``items`` after them."""

    name: str
    code: int
    sequenced: bool
    fields: tuple[Field, ...] = ()
    items: tuple[Field, ...] = ()

    @property
    def direction(self) -> str:
        """``"board"`` (board to host) or ``"host"`` (host to board)."""
        return "board" if self.code & 0x80 else "host"

    @property
    def variable(self) -> bool:
        return bool(self.items)

    @property
    def format(self) -> str:
        """``struct`` format of the fixed part (no byte-order prefix)."""
        return "".join(f.format for f in self.fields)

    @property
    def item_format(self) -> str:
        return "".join(f.format for f in self.items)

    @property
    def size(self) -> int:
        """Bytes of the fixed part (the whole payload of a fixed message)."""
        return sum(f.size for f in self.fields)

    @property
    def item_size(self) -> int:
        return sum(f.size for f in self.items)

    @property
    def max_items(self) -> int:
        """Items that fit one frame (0 for a fixed message)."""
        return (MAX_PAYLOAD - self.size) // self.item_size if self.items else 0

    def offsets(self) -> dict[str, int]:
        """Byte offset of each fixed field in the payload."""
        return _offsets(self.fields)

    def item_offsets(self) -> dict[str, int]:
        """Byte offset of each item field within one item."""
        return _offsets(self.items)


def _offsets(fields: tuple[Field, ...]) -> dict[str, int]:
    out, at = {}, 0
    for f in fields:
        out[f.name] = at
        at += f.size
    return out


@dataclass(frozen=True)
class Codes:
    """A code enum: ``name`` (the Python enum), ``c_prefix`` of its C names, members."""

    name: str
    c_prefix: str
    members: tuple[tuple[str, int], ...]


@dataclass(frozen=True)
class Constant:
    """A protocol constant: Python ``name``, C ``c_name``, integer ``value``; ``hex`` to
    print it in hex."""

    name: str
    c_name: str
    value: int
    hex: bool = False


# ----------------------------------------------------------------------------- frames

HEADER_SIZE = 4  # type u8, flags u8, seq u16
CRC_SIZE = 2
MAX_FRAME = 64  # decoded bytes: header + payload + CRC
MIN_FRAME = HEADER_SIZE + CRC_SIZE
MAX_PAYLOAD = MAX_FRAME - MIN_FRAME  # 58
MAX_ENCODED = MAX_FRAME + 1  # COBS adds one byte per started 254-byte block
MAX_WIRE = MAX_ENCODED + 1  # with the delimiter
FLAG_RETX = 0x01
MODEL_HASH_BYTES = 16

CONSTANTS: tuple[Constant, ...] = (
    Constant("PROTOCOL_VERSION", "LINK_PROTOCOL_VERSION", PROTOCOL_VERSION),
    Constant("PROTOCOL_HASH_BYTES", "LINK_PROTOCOL_HASH_BYTES", PROTOCOL_HASH_BYTES),
    Constant("HEADER_SIZE", "LINK_HEADER_SIZE", HEADER_SIZE),
    Constant("CRC_SIZE", "LINK_CRC_SIZE", CRC_SIZE),
    Constant("MAX_FRAME", "LINK_MAX_FRAME", MAX_FRAME),
    Constant("MIN_FRAME", "LINK_MIN_FRAME", MIN_FRAME),
    Constant("MAX_PAYLOAD", "LINK_MAX_PAYLOAD", MAX_PAYLOAD),
    Constant("MAX_ENCODED", "LINK_MAX_ENCODED", MAX_ENCODED),
    Constant("MAX_WIRE", "LINK_MAX_WIRE", MAX_WIRE),
    Constant("FLAG_RETX", "LINK_FLAG_RETX", FLAG_RETX, hex=True),
    Constant("MODEL_HASH_BYTES", "LINK_MODEL_HASH_BYTES", MODEL_HASH_BYTES),
    Constant("BAUD", "LINK_DEFAULT_BAUD", 250000),  # 8N1; exact at 16 MHz
    Constant("PIECE_FLAG_LAST", "RT_PIECE_LAST", 0x01, hex=True),
    Constant("LIMP_CONFIRM", "RT_LIMP_CONFIRM", 0x504D494C, hex=True),  # "LIMP", LE
    Constant("PIL_RESET", "LINK_PIL_RESET", 0x10000, hex=True),  # PIL_STEP control word
    # board timing in ms (the firmware rounds each up to control ticks)
    Constant("BOARD_HEARTBEAT_MS", "LINK_HEARTBEAT_MS", 100),
    Constant("LINK_TIMEOUT_MS", "LINK_TIMEOUT_MS", 500),
    Constant("JOINTS_PERIOD_MS", "LINK_JOINTS_PERIOD_MS", 20),
    Constant("STATUS_PERIOD_MS", "LINK_STATUS_PERIOD_MS", 100),
    # a CREDITS report is repeated this often while slots stay free in RUN (the first
    # one may be lost) and the queued move has not reached its LAST piece
    Constant("CREDITS_REPEAT_MS", "LINK_CREDITS_REPEAT_MS", 10),
)

# ----------------------------------------------------------------------------- codes

CODES: tuple[Codes, ...] = (
    Codes("State", "RT_STATE_",
          (("LIMP", 0), ("HOLD", 1), ("RUN", 2), ("STOPPING", 3), ("FAULT", 4),
           ("HOMING", 5))),
    Codes("AckStatus", "LINK_ACK_",
          (("OK", 0), ("BAD_MESSAGE", 1), ("BAD_STATE", 2), ("BAD_PIECE", 3),
           ("DISCONTINUOUS", 4), ("NOT_AT_START", 5), ("BAD_CONFIRM", 6), ("LIMIT", 7),
           ("SPEED", 8), ("ACCEL", 9), ("UNHOMED", 10), ("NO_HOMING", 11),
           ("CHECKING", 12))),
    Codes("NakReason", "LINK_NAK_", (("GAP", 1), ("QUEUE_FULL", 2), ("NO_SESSION", 3))),
    Codes("FaultCode", "RT_FAULT_",
          (("NONE", 0), ("UNDERRUN", 1), ("LINK_LOSS", 2), ("OVERRUN", 3),
           ("POSITION_LIMIT", 4), ("TRACKING", 5), ("ESTOP", 6), ("ENCODER", 7),
           ("WATCHDOG_RESET", 8), ("STUCK", 9), ("RUNAWAY", 10), ("HOMING", 11),
           ("ESTOP_INPUT", 12))),
    Codes("BoardKind", "LINK_BOARD_", (("UNO", 1), ("NATIVE", 2), ("SIMAVR", 3))),
    Codes("Outcome", "LINK_OUTCOME_",
          (("OK", 0), ("EMPTY", 1), ("TOO_LONG", 2), ("BAD_COBS", 3), ("TOO_SHORT", 4),
           ("BAD_CRC", 5))),
)

# ----------------------------------------------------------------------------- messages


def _f(spec: str) -> tuple[Field, ...]:
    """Fields from ``"name:type name:bytes*16 ..."``."""
    out = []
    for word in spec.split():
        name, kind = word.split(":")
        kind, _, count = kind.partition("*")
        out.append(Field(name, kind, int(count or 1)))
    return tuple(out)


MESSAGES: tuple[Message, ...] = (
    # host -> board
    Message("HELLO", 0x01, False, _f("version:u16 session:u16")),
    Message("HEARTBEAT", 0x02, False, _f("host_ms:u32")),
    Message("ESTOP", 0x03, False),
    # items: D0..D_degree of each joint in turn, count joints
    Message("PIECE", 0x10, True,
            _f("start_tick:u32 ticks:u16 degree:u8 joint_first:u8 count:u8 flags:u8"),
            _f("diff:i64")),
    Message("START", 0x11, True),
    Message("STOP", 0x12, True),
    Message("LIMP", 0x13, True, _f("confirm:u32")),
    Message("CLEAR_FAULT", 0x14, True, _f("code:u8")),
    Message("TELEMETRY_RATE", 0x15, True, _f("joints_period:u16 status_period:u16")),
    Message("PIL_STEP", 0x16, True, _f("count:u8"), _f("input:i32")),
    # joints: bit j = joint j; action: 0 search (the joint's method), 1 at rest now
    Message("HOME", 0x17, True, _f("joints:u8 action:u8")),
    # board -> host
    Message("BANNER", 0x81, False,
            _f("version:u16 session:u16 boot_id:u32 model_hash:bytes*16 board:u16 "
               "rate_mhz:u32 n_joints:u8 queue_depth:u8 max_payload:u8 state:u8 "
               f"reset_cause:u8 protocol_hash:bytes*{PROTOCOL_HASH_BYTES}")),
    Message("ACK", 0x82, False, _f("seq:u16 credits:u8 status:u8 state:u8")),
    Message("NAK", 0x83, False, _f("expected:u16 reason:u8 credits:u8")),
    Message("BOARD_HEARTBEAT", 0x84, False, _f("boot_id:u32 tick:u32 state:u8")),
    Message("STATUS", 0x85, False,
            _f("tick:u32 state:u8 fault:u8 queue_used:u8 credits:u8 overruns:u16 "
               "isr_worst_cycles:u16 underruns:u16 rx_ok:u16 rx_bad_cobs:u16 rx_bad_crc:u16 "
               "rx_too_long:u16 rx_too_short:u16 rx_gaps:u16 rx_dups:u16 "
               "rx_bad_message:u16 homed:u8 seq:u16")),
    Message("JOINTS", 0x86, False, _f("tick:u32 joint_first:u8 count:u8"),
            _f("q:i32 q_des:i32 effort:i16")),
    Message("FAULT", 0x87, False, _f("code:u8 joint:u8 state:u8 tick:u32 detail:i32")),
    Message("PIL_RESULT", 0x88, False, _f("seq:u16 cycles:u16 count:u8"), _f("output:i32")),
    # free piece slots, sent unsolicited when the control tick frees one; seq: the last
    # sequence number accepted, which the credits count after
    Message("CREDITS", 0x89, False, _f("seq:u16 credits:u8 state:u8")),
)

BY_NAME: dict[str, Message] = {m.name: m for m in MESSAGES}
CODES_BY_NAME: dict[str, Codes] = {c.name: c for c in CODES}
CONSTANTS_BY_NAME: dict[str, int] = {c.name: c.value for c in CONSTANTS}


def message(name: str) -> Message:
    """The table's entry of message ``name`` (``"BANNER"``)."""
    return BY_NAME[name]


def codes(name: str) -> dict[str, int]:
    """Members of code enum ``name`` (``"FaultCode"``): member name -> value."""
    return dict(CODES_BY_NAME[name].members)


def code_name(name: str, value: int) -> str:
    """The member of code enum ``name`` with ``value`` (``"code 42"`` for none)."""
    for member, v in CODES_BY_NAME[name].members:
        if v == value:
            return member
    return f"code {value}"


def struct_size(fmt: str) -> int:
    """Bytes of a little-endian ``struct`` format."""
    return struct.calcsize("<" + fmt)


# ----------------------------------------------------------------------------- hash


def canonical() -> str:
    """The table as canonical JSON (sorted keys, no spaces): what :func:`protocol_hash`
    hashes."""
    table = {
        "messages": [asdict(m) for m in MESSAGES],
        "codes": [asdict(c) for c in CODES],
        "constants": [{"name": c.name, "value": c.value} for c in CONSTANTS],
    }
    return json.dumps(table, sort_keys=True, separators=(",", ":"))


def protocol_hash() -> str:
    """Short hash of the canonical table: the first :data:`PROTOCOL_HASH_BYTES` bytes of
    its SHA-256, as hex."""
    return hashlib.sha256(canonical().encode()).hexdigest()[:2 * PROTOCOL_HASH_BYTES]


def protocol_hash_bytes() -> bytes:
    """:func:`protocol_hash` as the bytes the BANNER carries."""
    return bytes.fromhex(protocol_hash())


# ----------------------------------------------------------------------------- C header


def _c_int(value: int, hex_: bool = False) -> str:
    suffix = "UL" if value > 0xFFFF else "u"
    return f"0x{value:02X}{suffix}" if hex_ else f"{value}{suffix}"


def render_protocol_header() -> str:
    """``armloop_protocol.h``: every code, constant, message size and payload offset of
    the table as C defines, and the protocol hash bytes (``LINK_PROTOCOL_HASH_INIT``)."""
    h = protocol_hash()
    out = [
        "/* armloop_protocol.h -- GENERATED from armloop.codegen.protocol, do not edit.",
        f" * Link protocol v{PROTOCOL_VERSION}, hash {h}; docs/protocol.md. */",
        "#ifndef ARMLOOP_PROTOCOL_H",
        "#define ARMLOOP_PROTOCOL_H",
        "",
        "/* constants */",
    ]
    for c in CONSTANTS:
        out.append(f"#define {c.c_name} {_c_int(c.value, c.hex)}")
    out.append(f'#define LINK_PROTOCOL_HASH "{h}"')
    init = ", ".join(f"0x{b:02X}u" for b in bytes.fromhex(h))
    out.append(f"#define LINK_PROTOCOL_HASH_INIT {{ {init} }}")
    for c in CODES:
        out += ["", f"/* {c.name} */"]
        out += [f"#define {c.c_prefix}{n} {_c_int(v)}" for n, v in c.members]
        out.append(f"#define {c.c_prefix}COUNT {_c_int(max(v for _, v in c.members) + 1)}")
    out += ["", "/* messages: code, payload size (of the fixed part), byte offsets",
            " * (LINK_<MSG>_AT_<FIELD>); variable ones: item size, offsets within an item,",
            " * items per frame */"]
    for m in MESSAGES:
        p = f"LINK_{m.name}"
        out.append(f"#define LINK_MSG_{m.name} {_c_int(m.code, True)}")
        out.append(f"#define {p}_SIZE {_c_int(m.size)}")
        out += [f"#define {p}_AT_{n.upper()} {_c_int(at)}" for n, at in m.offsets().items()]
        if m.variable:
            out.append(f"#define {p}_ITEM_SIZE {_c_int(m.item_size)}")
            out += [f"#define {p}_ITEM_AT_{n.upper()} {_c_int(at)}"
                    for n, at in m.item_offsets().items()]
            out.append(f"#define {p}_MAX_ITEMS {_c_int(m.max_items)}")
    seq = [m.code for m in MESSAGES if m.sequenced]
    out += ["", "/* sequenced messages: codes LINK_SEQ_FIRST..LINK_SEQ_LAST */",
            f"#define LINK_SEQ_FIRST {_c_int(min(seq), True)}",
            f"#define LINK_SEQ_LAST {_c_int(max(seq), True)}",
            "", "#endif", ""]
    return "\n".join(out)


PROTOCOL_HEADER = "armloop_protocol.h"
