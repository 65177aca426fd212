"""Messages: layouts, round trips, refusals, piece conversion, handshake and budget."""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.codegen.pieces_fixed import quantize_trajectory
from armloop.codegen.protocol import message, protocol_hash, protocol_hash_bytes
from armloop.host.link.framing import (
    MAX_PAYLOAD,
    MAX_WIRE,
    Frame,
    FrameDecoder,
    Header,
    ProtocolError,
)
from armloop.host.link.messages import (
    MESSAGES,
    PROTOCOL_VERSION,
    Ack,
    Banner,
    BoardHeartbeat,
    ClearFault,
    Credits,
    EStop,
    Fault,
    HandshakeError,
    Hello,
    HostHeartbeat,
    Joints,
    Limp,
    MsgType,
    Nak,
    PieceMessage,
    PilResult,
    PilStep,
    Start,
    Status,
    Stop,
    TelemetryRate,
    budget_table,
    check_banner,
    decode_message,
    joints_per_frame,
    link_budget,
    model_hash_prefix,
    move_messages,
    piece_messages,
    rate_mhz,
    seq_relation,
)
from armloop.host.model.trajectory.planner import plan_move

u8, u16, u32 = st.integers(0, 255), st.integers(0, 65535), st.integers(0, 2**32 - 1)
i32, i16 = st.integers(-2**31, 2**31 - 1), st.integers(-2**15, 2**15 - 1)
i64 = st.integers(-2**63, 2**63 - 1)


@st.composite
def pieces(draw):
    degree = draw(st.integers(0, 5))
    count = draw(st.integers(1, joints_per_frame(degree)))
    diffs = tuple(tuple(draw(st.lists(i64, min_size=degree + 1, max_size=degree + 1)))
                  for _ in range(count))
    return PieceMessage(draw(u32), draw(st.integers(1, 65535)), degree, draw(u8), diffs,
                 draw(st.booleans()))


messages = st.one_of(
    st.builds(Hello, u16, u16),
    st.builds(HostHeartbeat, u32),
    st.just(EStop()), st.just(Start()), st.just(Stop()),
    st.builds(Limp, u32), st.builds(ClearFault, u8), st.builds(TelemetryRate, u16, u16),
    st.builds(PilStep, st.lists(i32, max_size=PilStep.MAX).map(tuple)),
    st.builds(Banner, u16, u16, u32, st.binary(min_size=16, max_size=16), u16, u32, u8, u8,
              u8, u8, u8),
    st.builds(Ack, u16, u8, u8, u8), st.builds(Nak, u16, u8, u8),
    st.builds(BoardHeartbeat, u32, u32, u8),
    st.builds(Status, u32, u8, u8, u8, u8, *([u16] * 11)),
    st.builds(Joints, u32, u8, st.lists(st.tuples(i32, i32, i16), max_size=Joints.MAX)
              .map(tuple)),
    st.builds(Fault, u8, u8, u8, u32, i32),
    st.builds(PilResult, u16, u16, st.lists(i32, max_size=PilResult.MAX).map(tuple)),
    pieces(),
)


@settings(derandomize=True, max_examples=500)
@given(messages, u16, st.sampled_from([0, 1]))
def test_round_trip_through_frames(msg, seq, flags):
    wire = msg.encode(seq=seq, flags=flags)
    assert len(wire) <= MAX_WIRE
    (frame,) = FrameDecoder().feed(wire)
    assert frame.header == Header(int(msg.TYPE), flags, seq)
    assert decode_message(frame) == msg


def test_every_type_is_registered_once():
    assert set(MESSAGES) == {int(t) for t in MsgType}
    host_side = [t for t in MsgType if not t & 0x80]
    assert all(MESSAGES[t].SEQUENCED == (t >= 0x10) for t in host_side)
    assert not any(MESSAGES[t].SEQUENCED for t in MsgType if t & 0x80)


# payload sizes of docs/protocol.md section 2
@pytest.mark.parametrize(("msg", "size"), [
    (Hello(), 4), (HostHeartbeat(), 4), (EStop(), 0), (Start(), 0), (Stop(), 0),
    (Limp(), 4), (ClearFault(), 1), (TelemetryRate(), 4),
    (Banner(1, 0, 0, bytes(16), 1, 200000, 2, 8, 58, 1, 1), 43),
    (Ack(1, 2), 5), (Nak(1, 1, 0), 4), (BoardHeartbeat(0, 0, 0), 9),
    (Status(0, 0, 0, 0, 0), 33), (Fault(1, 0, 4, 0), 11), (Credits(0, 0), 4),
    (Joints(0, 0, ((0, 0, 0),) * 5), 56), (PilStep((0,) * 14), 57),
    (PilResult(0, 0, (0,) * 13), 57),
])
def test_payload_sizes(msg, size):
    assert len(msg.pack()) == size <= MAX_PAYLOAD


def test_known_layouts():
    assert Hello(1, 0x1234).pack() == bytes.fromhex("01003412")
    assert Limp().pack() == b"LIMP"
    assert Ack(0x0102, 3, 0, 2).pack() == bytes.fromhex("0201030002")
    assert Nak(0xFFFE, 1, 7).pack() == bytes.fromhex("feff0107")
    p = PieceMessage(0x01020304, 500, 1, 2, ((-1, 2), (3, -(2**63))), last=True)
    assert p.pack() == (bytes.fromhex("04030201" "f401" "01" "02" "02" "01")
                        + struct.pack("<4q", -1, 2, 3, -(2**63)))
    b = Banner(1, 7, 0xDEADBEEF, bytes(range(16)), 1, 200000, 2, 8, 58, 1, 2)
    raw = b.pack()
    assert raw[4:8] == bytes.fromhex("efbeadde") and raw[8:24] == bytes(range(16))
    assert raw[26:30] == (200000).to_bytes(4, "little") and raw[30:35] == bytes([2, 8, 58, 1, 2])
    assert raw[35:] == protocol_hash_bytes()


def _frame(t: int, payload: bytes, flags: int = 0) -> Frame:
    return Frame(Header(t, flags, 0), payload)


@pytest.mark.parametrize("cls", [m for m in MESSAGES.values() if hasattr(m, "FORMAT")])
def test_wrong_length_is_refused(cls):
    size = struct.calcsize("<" + cls.FORMAT)
    for n in (size - 1, size + 1):
        if n < 0:
            continue
        with pytest.raises(ProtocolError, match=f"{MsgType(cls.TYPE).name} payload must be"):
            decode_message(_frame(int(cls.TYPE), bytes(n)))


def test_malformed_variable_messages_are_refused():
    good = PieceMessage(0, 10, 2, 0, ((1, 2, 3),)).pack()
    for bad in (good[:-1], good + b"\0", good[:9]):
        with pytest.raises(ProtocolError, match="PIECE"):
            decode_message(_frame(MsgType.PIECE, bad))
    with pytest.raises(ProtocolError, match="reserved"):
        decode_message(_frame(MsgType.PIECE, good[:9] + b"\x02" + good[10:]))
    with pytest.raises(ProtocolError, match="JOINTS"):
        decode_message(_frame(MsgType.JOINTS, Joints(0, 0, ((1, 2, 3),)).pack()[:-1]))
    with pytest.raises(ProtocolError, match="PIL_STEP"):
        decode_message(_frame(MsgType.PIL_STEP, b""))
    with pytest.raises(ProtocolError, match="PIL_RESULT"):
        decode_message(_frame(MsgType.PIL_RESULT, PilResult(1, 2, (3,)).pack() + b"\0"))


def test_unknown_type_and_reserved_flags_are_refused():
    with pytest.raises(ProtocolError, match="unknown message type 0x7f"):
        decode_message(_frame(0x7F, b""))
    with pytest.raises(ProtocolError, match="reserved"):
        decode_message(_frame(MsgType.START, b"", flags=0x80))


def test_refuses_to_pack_out_of_range():
    with pytest.raises(ProtocolError, match="at most 2 joints"):
        PieceMessage(0, 1, 2, 0, ((0, 0, 0),) * 3).pack()
    with pytest.raises(ProtocolError, match="degree 6"):
        PieceMessage(0, 1, 6, 0, ((0,) * 7,)).pack()
    with pytest.raises(ProtocolError, match="differences per joint"):
        PieceMessage(0, 1, 2, 0, ((0, 0),)).pack()
    with pytest.raises(ProtocolError, match="one tick"):
        PieceMessage(0, 0, 0, 0, ((0,),)).pack()
    with pytest.raises(ProtocolError, match="out of range"):
        PieceMessage(0, 1, 0, 0, ((2**63,),)).pack()
    with pytest.raises(ProtocolError, match="out of range"):
        Ack(70000, 0).pack()
    with pytest.raises(ProtocolError, match="model_hash"):
        Banner(1, 0, 0, bytes(32), 1, 0, 2, 8, 58, 1, 1).pack()
    with pytest.raises(ProtocolError, match="at most 14"):
        PilStep((0,) * 15).pack()


# ----------------------------------------------------------------------------- rules


@pytest.mark.parametrize(("seq", "expected", "rel"), [
    (5, 5, "next"), (6, 5, "gap"), (4, 5, "duplicate"), (0, 65535, "gap"),
    (65535, 0, "duplicate"), (5 + 32767, 5, "gap"), (5 + 32768, 5, "duplicate"),
])
def test_seq_relation(seq, expected, rel):
    assert seq_relation(seq, expected) == rel


def test_joints_per_frame():
    assert [joints_per_frame(d) for d in range(6)] == [6, 3, 2, 1, 1, 1]


@pytest.mark.parametrize("profile", ["trapezoid", "scurve", "quintic"])
def test_move_messages_carry_the_fixed_pieces_exactly(seed_model, profile):
    mv = plan_move(seed_model, np.zeros(2), np.radians([90.0, 45.0]), profile=profile)
    fixed = quantize_trajectory(mv.trajectory, 4096 / (2 * math.pi), 1000.0)
    frames = move_messages(fixed, tick_offset=100)
    # reassemble as the board does: consecutive frames of one piece, joints in order
    rebuilt, i = [], 0
    for p in fixed:
        diffs = []
        while len(diffs) < 2:
            m = decode_message(FrameDecoder().feed(frames[i].encode(seq=i + 1))[0])
            assert (m.start_tick, m.ticks, m.degree, m.joint_first) == (
                p.start_tick + 100, p.ticks, p.degree, len(diffs))
            diffs += m.diffs
            i += 1
        rebuilt.append(tuple(diffs))
    assert i == len(frames)
    assert rebuilt == [p.diffs for p in fixed]
    assert [m.last for m in frames].count(True) == len(piece_messages(fixed[-1]))
    assert all(m.last for m in frames[-len(piece_messages(fixed[-1])):])


# ----------------------------------------------------------------------------- handshake


def _banner(model, **changes):
    fields = dict(version=PROTOCOL_VERSION, session=9, boot_id=3,
                  model_hash=model_hash_prefix(model), board=1,
                  rate_mhz=rate_mhz(model.control.rate_hz), n_joints=model.n, queue_depth=8,
                  max_payload=MAX_PAYLOAD, state=1, reset_cause=2)
    fields.update(changes)
    return Banner(**fields)


def test_check_banner(seed_model):
    check_banner(_banner(seed_model), seed_model)
    assert model_hash_prefix(seed_model).hex() == seed_model.model_hash()[:32]
    assert rate_mhz(seed_model.control.rate_hz) == 200000
    cases = [
        (dict(version=1), "protocol v1, this host v4: rebuild and flash the firmware with "
                          "this armloop: `armloop flash ARM.toml`"),
        (dict(protocol_hash=bytes(8)), "built for link protocol 0000000000000000, this host "
                                       f"speaks {protocol_hash()}.*`armloop flash ARM.toml`"),
        (dict(model_hash=bytes(16)), "regenerate the firmware from arm.toml and flash it"),
        (dict(n_joints=3), "drives 3 joints"),
        (dict(rate_mhz=1000000), "1000 Hz, arm.toml at 200 Hz"),
    ]
    for change, text in cases:
        with pytest.raises(HandshakeError, match=text):
            check_banner(_banner(seed_model, **change), seed_model, "arm.toml")


def test_banner_of_another_protocol_version_is_refused_with_the_fix(seed_model):
    # a v1 board's 35-byte BANNER: no protocol hash, another layout
    old = struct.pack("<HHI16sHIBBBBB", 1, 9, 3, model_hash_prefix(seed_model), 1,
                      rate_mhz(seed_model.control.rate_hz), seed_model.n, 8, MAX_PAYLOAD, 1, 2)
    with pytest.raises(HandshakeError, match="protocol v1, this host v4: rebuild and flash "
                                             "the firmware with this armloop"):
        decode_message(_frame(int(MsgType.BANNER), old))


def test_message_layouts_are_the_tables():
    for cls in MESSAGES.values():
        spec = message(MsgType(cls.TYPE).name)
        assert cls.SPEC is spec and cls.SEQUENCED == spec.sequenced
        if cls is PieceMessage:
            assert (PieceMessage._HEAD.size, PieceMessage._ITEM_SIZE) == (spec.size, spec.item_size)
        elif spec.variable:
            assert (cls.HEAD.size, cls.ITEM.size) == (spec.size, spec.item_size)
            assert cls.MAX == spec.max_items
        else:
            assert struct.calcsize("<" + cls.FORMAT) == spec.size
            assert [f.name for f in dataclasses.fields(cls)] == [f.name for f in spec.fields]
    assert {int(t) for t in MsgType} == set(MESSAGES)


# ----------------------------------------------------------------------------- budget


def test_link_budget():
    b = link_budget()
    assert b["bytes_per_s"] == 25000
    by = {c["name"]: c for c in b["cases"]}
    seed = by["seed move (trapezoid, 90°, 200 Hz)"]
    # by hand: accel and decel pieces are quadratic (2 joints: 10 + 2*3*8 = 58-byte
    # payloads, 66 on the wire), the cruise is linear (10 + 2*2*8 = 42, so 50 bytes);
    # a 12-byte HEARTBEAT every 100 ms
    assert seed["pieces"] == 3 and seed["piece_bytes"] == 66 + 50 + 66
    assert seed["duration_s"] == pytest.approx(2.0708, abs=1e-4)
    assert seed["host_to_board_bytes_per_s"] == pytest.approx(182 / 2.0708 + 12 / 0.05, rel=1e-4)
    # board to host: a 13-byte ACK per frame, JOINTS (2 joints: 6 + 2*10 payload + 8)
    # every 20 ms, STATUS (33 + 8, the homed bits and the sequence number its credits
    # count after included) every 100 ms, and a CREDITS (4 + 8) per piece, as its slot frees
    assert seed["credits_bytes_per_s"] == pytest.approx(3 * 12 / 2.0708, rel=1e-4)
    assert seed["board_to_host_bytes_per_s"] == pytest.approx(
        3 * 13 / 2.0708 + 34 / 0.02 + 41 / 0.1 + 3 * 12 / 2.0708, rel=1e-4)
    six = [c for c in b["cases"] if c["joints"] == 6]
    assert len(six) == 3 and b["joint_space_within_limit"]
    for c in six:
        assert c["host_to_board_utilisation"] <= 0.30
        assert c["board_to_host_utilisation"] <= 0.30
        assert c["rate_hz"] == 1000.0
    assert b["encode_us_per_piece"] > 0
    assert "6 joints, quintic, 1 kHz" in budget_table(b)
