"""The C link codec against the Python one: same bytes, same decisions, same counters."""

from __future__ import annotations

import random

import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.host.link.c_codec import NativeLink, build_avr, run_sanitized
from armloop.host.link.crc import crc16
from armloop.host.link.framing import MAX_PAYLOAD, FrameDecoder, Header, Outcome, encode_frame


@pytest.fixture(scope="module")
def c() -> NativeLink:
    return NativeLink()


@pytest.mark.native
def test_crc_check_value(c):
    assert c.crc16(b"123456789") == 0x29B1


@pytest.mark.native
@settings(derandomize=True, max_examples=300)
@given(st.binary(max_size=300))
def test_crc_equals_python(c, data):
    assert c.crc16(data) == crc16(data)


@settings(derandomize=True, max_examples=300)
@given(st.one_of(st.binary(max_size=700),
                 st.binary(min_size=250, max_size=520).map(lambda b: b.replace(b"\0", b"\1"))))
@pytest.mark.native
def test_cobs_equals_python(c, data):
    enc = c.cobs_encode(data)
    assert enc == cobs.encode(data)  # runs of 254 non-zero bytes included
    assert c.cobs_decode(enc) == data


@pytest.mark.native
@settings(derandomize=True, max_examples=500)
@given(st.binary(max_size=80).map(lambda b: b.replace(b"\0", b"\x03")))
def test_cobs_decode_accepts_and_rejects_as_python(c, candidate):
    try:
        want = cobs.decode(candidate)
    except cobs.DecodeError:
        want = None
    assert c.cobs_decode(candidate) == want


@settings(derandomize=True, max_examples=400)
@given(st.integers(0, 255), st.integers(0, 255), st.integers(0, 65535),
       st.binary(max_size=MAX_PAYLOAD))
@pytest.mark.native
def test_frame_encode_is_byte_identical(c, t, flags, seq, payload):
    assert c.frame_encode(t, flags, seq, payload) == encode_frame(Header(t, flags, seq), payload)


@pytest.mark.native
def test_frame_encode_refuses_long_payloads(c):
    assert c.frame_encode(1, 0, 0, bytes(MAX_PAYLOAD + 1)) == b""


def _stream(rnd: random.Random, n: int) -> bytes:
    """Frames, corrupted frames, garbage and overlong runs, in a random order."""
    parts = []
    for _ in range(n):
        w = bytearray(encode_frame(Header(rnd.randrange(256), rnd.randrange(2),
                                          rnd.randrange(65536)),
                                   rnd.randbytes(rnd.randrange(MAX_PAYLOAD + 1))))
        kind = rnd.randrange(8)
        if kind == 1:
            w[rnd.randrange(len(w))] ^= 1 << rnd.randrange(8)
        elif kind == 2:
            del w[rnd.randrange(len(w) - 1)]
        elif kind == 3:
            w = bytearray(rnd.randbytes(rnd.randrange(120)))
        elif kind == 4:
            w = bytearray(rnd.randrange(1, 256) for _ in range(rnd.randrange(60, 200)))
        elif kind == 5:
            w = bytearray(w[: rnd.randrange(len(w))])  # cut short: merges with the next
        elif kind == 6:
            w = bytearray(b"\x00")  # an empty frame, as a sender's flush
        elif kind == 7:
            w = bytearray(cobs.encode(rnd.randbytes(rnd.randrange(6))) + b"\x00")  # short
        parts.append(bytes(w))
    return b"".join(parts)


def _python_outcomes(data: bytes, chunks: list[int]) -> tuple[list, list, dict]:
    dec, outcomes, frames, i = FrameDecoder(), [], [], 0
    for n in chunks:
        before = dict(dec.counts)
        got = dec.feed(data[i:i + n])
        frames += [f.header.pack() + f.payload for f in got]
        outcomes += [o for o in Outcome for _ in range(dec.counts[o] - before[o])]
        i += n
    table = {"delimiters": dec.delimiters}
    table.update({o.name.lower(): dec.counts[o] for o in Outcome})
    return outcomes, frames, table


def _in_order(data: bytes) -> list[Outcome]:
    """Python's outcome of every delimiter in order: one feed per delimiter."""
    cuts = [k + 1 for k, b in enumerate(data) if b == 0]
    return _python_outcomes(data, [b - a for a, b in zip([0, *cuts], cuts, strict=False)])[0]


@pytest.mark.native
@pytest.mark.parametrize("seed", range(6))
def test_decoder_decides_as_python(c, seed):
    rnd = random.Random(seed)
    data = _stream(rnd, 400)
    c.reset()
    chunks = []
    total = 0
    while total < len(data):
        chunks.append(min(rnd.randint(1, 100), len(data) - total))
        total += chunks[-1]
    outcomes, frames, i = [], [], 0
    for n in chunks:
        o, f, table = c.feed(data[i:i + n])
        outcomes += o
        frames += [x[:-2] for x in f]  # without the CRC, as the Python frames
        i += n
    py_outcomes, py_frames, py_table = _python_outcomes(data, [len(data)])
    assert table == py_table
    assert sum(v for k, v in table.items() if k != "delimiters") == table["delimiters"]
    assert frames == py_frames
    assert outcomes == _in_order(data)  # the order of decisions, not only their totals
    assert table["ok"] >= 15 and all(table[o.name.lower()] > 0 for o in Outcome)


@pytest.mark.native
def test_last_frame_fields(c):
    c.reset()
    wire = encode_frame(Header(0x85, 1, 0xBEEF), b"\x00status\x00")
    outcomes, frames, _ = c.feed(b"junk" + b"\x00" + wire)
    assert outcomes == [Outcome.BAD_COBS, Outcome.OK]
    assert c.last_frame() == (0x85, 1, 0xBEEF, b"\x00status\x00")


@pytest.mark.native
def test_sanitized_decoder_prints_the_same_decisions():
    data = _stream(random.Random(99), 300)
    proc = run_sanitized(["decode"], stdin=data, timeout=60)
    assert proc.returncode == 0, proc.stderr.decode()
    assert b"runtime error" not in proc.stderr and b"Sanitizer" not in proc.stderr
    lines = proc.stdout.decode().split("\n")
    *per, counts, _ = lines
    dec = FrameDecoder()
    frames = dec.feed(data)
    assert [int(x.split()[0]) for x in per] == [int(o) for o in _in_order(data)]
    good = [bytes.fromhex(x.split()[1])[:-2] for x in per if x.startswith("0 ")]
    assert good == [f.header.pack() + f.payload for f in frames]
    assert counts.split()[1:] == [str(dec.delimiters)] + [str(dec.counts[o]) for o in Outcome]


@pytest.mark.avr
def test_builds_for_the_atmega328p():
    size = build_avr()  # -mmcu=atmega328p -Os -Wall -Wextra -Werror
    assert set(size.objects) == {"cobs", "crc16", "frame"}
    assert size.ram == 0  # no static state: the caller owns the decoder
    # 64-byte frame buffer, 7 bytes of state, 7 uint32 counters
    assert size.decoder_bytes == 64 + 6 + 28
    assert 0 < size.flash <= 2048  # of 31.5 KiB of flash
