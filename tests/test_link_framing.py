"""Frames: CRC-16/CCITT-FALSE, COBS framing, the streaming decoder and its counters."""

from __future__ import annotations

import binascii
import random

import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.host.link.crc import CHECK, crc16, crc16_bitwise
from armloop.host.link.framing import (
    MAX_ENCODED,
    MAX_PAYLOAD,
    MAX_WIRE,
    Frame,
    FrameDecoder,
    Header,
    Outcome,
    ProtocolError,
    classify,
    decode_frame,
    encode_frame,
    frame_body,
)

headers = st.builds(Header, st.integers(0, 255), st.integers(0, 255), st.integers(0, 65535))
payloads = st.binary(max_size=MAX_PAYLOAD)


def invariant(dec: FrameDecoder) -> None:
    assert dec.delimiters == sum(dec.counts.values())


# ----------------------------------------------------------------------------- CRC


@pytest.mark.parametrize(("data", "crc"), [
    (b"123456789", 0x29B1),  # the catalogue check value of CRC-16/CCITT-FALSE
    (b"", 0xFFFF),
    (b"\x00", 0xE1F0),
    (b"A", 0xB915),
    (b"\xff" * 4, 0x1D0F),
])
def test_crc_known_values(data, crc):
    assert crc16(data) == crc
    assert CHECK == 0x29B1


@settings(derandomize=True, max_examples=300)
@given(st.binary(max_size=200))
def test_crc_table_equals_bitwise_and_binascii(data):
    # binascii.crc_hqx is the same polynomial, unreflected, with a given initial value
    assert crc16(data) == crc16_bitwise(data) == binascii.crc_hqx(data, 0xFFFF)


@settings(derandomize=True, max_examples=100)
@given(st.binary(max_size=60), st.binary(max_size=60))
def test_crc_continues(a, b):
    assert crc16(b, crc16(a)) == crc16(a + b)


# ----------------------------------------------------------------------------- frames


def test_known_frame_bytes():
    # header 10 00 05 00, payload 00 'hello' 00; CRC over both is 0x7dd1 (little-endian)
    body = bytes.fromhex("10000500") + b"\x00hello\x00"
    assert crc16(body) == 0x7DD1
    wire = encode_frame(Header(0x10, 0, 5), b"\x00hello\x00")
    assert wire == bytes.fromhex("02100205010668656c6c6f03d17d00")
    assert decode_frame(wire) == Frame(Header(0x10, 0, 5), b"\x00hello\x00")


def test_sizes():
    assert MAX_PAYLOAD == 58 and MAX_ENCODED == 65 and MAX_WIRE == 66
    assert len(encode_frame(Header(1), b"\x01" * MAX_PAYLOAD)) == MAX_WIRE
    assert len(encode_frame(Header(1), bytes(MAX_PAYLOAD))) == MAX_WIRE


@settings(derandomize=True, max_examples=300)
@given(headers, payloads)
def test_round_trip(header, payload):
    wire = encode_frame(header, payload)
    assert wire[-1] == 0 and 0 not in wire[:-1]
    assert len(wire) == len(payload) + 8  # COBS adds one byte to frames this short
    assert decode_frame(wire) == Frame(header, payload)
    assert classify(wire[:-1]) == (Outcome.OK, Frame(header, payload))


@settings(derandomize=True, max_examples=150)
@given(st.lists(st.tuples(headers, payloads), min_size=1, max_size=6), st.randoms())
def test_stream_in_any_chunks(frames, rnd):
    stream = b"".join(encode_frame(h, p) for h, p in frames)
    dec = FrameDecoder()
    got, i = [], 0
    while i < len(stream):
        n = rnd.randint(1, 40)
        got += dec.feed(stream[i:i + n])
        i += n
    assert got == [Frame(h, p) for h, p in frames]
    assert dec.counts[Outcome.OK] == len(frames) == dec.delimiters
    assert dec.pending == 0


def test_refuses_to_build_bad_frames():
    with pytest.raises(ProtocolError, match="exceeds"):
        encode_frame(Header(1), bytes(MAX_PAYLOAD + 1))
    with pytest.raises(ProtocolError, match="out of range"):
        encode_frame(Header(256), b"")
    with pytest.raises(ProtocolError, match="out of range"):
        encode_frame(Header(1, 0, 65536), b"")
    with pytest.raises(ProtocolError, match="not a good frame"):
        decode_frame(b"\x01\x00")
    with pytest.raises(ProtocolError, match="more than one"):
        decode_frame(encode_frame(Header(1)) * 2)


# ----------------------------------------------------------------------------- rejects


def _good() -> bytes:
    return encode_frame(Header(0x86, 0, 7), bytes(range(1, 30)))


@pytest.mark.parametrize(("candidate", "outcome"), [
    (b"", Outcome.EMPTY),
    (b"\x07" * (MAX_ENCODED + 1), Outcome.TOO_LONG),
    (b"\x07" * MAX_ENCODED, Outcome.BAD_COBS),  # same length, in bounds: a COBS question
    (b"\x05\x01", Outcome.BAD_COBS),  # the group runs past the end
    (b"\xff" + b"\x01" * 40, Outcome.BAD_COBS),
    (b"\x01", Outcome.TOO_SHORT),  # decodes to nothing
    (cobs.encode(b"\x01\x00\x00\x00\xff"), Outcome.TOO_SHORT),  # 5 bytes
    (cobs.encode(frame_body(Header(1), b"")[:-1] + b"\x00"), Outcome.BAD_CRC),
])
def test_outcome_of_known_candidates(candidate, outcome):
    assert 0 not in candidate
    assert classify(candidate)[0] == outcome
    dec = FrameDecoder()
    assert dec.feed(candidate + b"\x00") == []
    assert dec.counts[outcome] == 1 and dec.delimiters == 1


def test_every_single_bit_error_in_data_is_caught():
    wire = _good()[:-1]
    codes, i = set(), 0
    while i < len(wire):  # COBS code bytes: each one says where the next is
        codes.add(i)
        i += wire[i]
    checked = 0
    for pos in range(len(wire)):
        if pos in codes:
            continue
        for bit in range(8):
            b = wire[pos] ^ (1 << bit)
            if b == 0:
                continue
            bad = wire[:pos] + bytes([b]) + wire[pos + 1:]
            assert classify(bad)[0] == Outcome.BAD_CRC
            checked += 1
    assert checked > 200


def test_overlong_candidate_is_one_reject_and_then_resync():
    dec = FrameDecoder()
    assert dec.feed(b"\x09" * 500) == []
    assert dec.pending == 0  # the overflow is discarded, not buffered
    got = dec.feed(b"\x00" + _good())
    assert got == [decode_frame(_good())]
    assert dec.counts[Outcome.TOO_LONG] == 1 and dec.counts[Outcome.OK] == 1
    invariant(dec)


@settings(derandomize=True, max_examples=300)
@given(st.binary(max_size=300), headers, payloads)
def test_resync_after_garbage(garbage, header, payload):
    dec = FrameDecoder()
    frame = encode_frame(header, payload)
    got = dec.feed(garbage + b"\x00" + frame)
    invariant(dec)
    assert got[-1] == Frame(header, payload)
    # without a zero before it, the first copy may be lost in the garbage; the next is not
    dec2 = FrameDecoder()
    got2 = dec2.feed(garbage.replace(b"\x00", b"\x01") + frame + frame)
    assert got2[-1] == Frame(header, payload)
    assert dec2.counts[Outcome.OK] == len(got2) >= 1
    invariant(dec2)


def test_random_corruption_keeps_counters_consistent():
    rnd = random.Random(1234)
    dec = FrameDecoder()
    sent = 0
    for _ in range(2000):
        w = bytearray(encode_frame(Header(rnd.randrange(256), 0, rnd.randrange(65536)),
                                   rnd.randbytes(rnd.randrange(MAX_PAYLOAD + 1))))
        sent += 1
        for _ in range(rnd.randrange(3)):
            w[rnd.randrange(len(w))] = rnd.randrange(256)
        dec.feed(bytes(w))
    invariant(dec)
    assert dec.counts[Outcome.OK] + dec.rejected + dec.counts[Outcome.EMPTY] == dec.delimiters
    assert dec.counts[Outcome.OK] > 500 and dec.counts[Outcome.BAD_CRC] > 100
