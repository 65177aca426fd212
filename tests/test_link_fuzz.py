"""Fuzzing the frame decoders: 10^6 generated inputs through the C under ASan/UBSan, and
mutated streams through the Python decoder.

The C harness (``firmware/test/link_native.c``, mode ``fuzz``) draws every input from a
fixed-seed splitmix64 generator: valid frames, mutated frames (bit flips, replaced,
deleted, inserted and duplicated bytes, truncation), garbage, and garbage followed by
frames. Byte by byte it checks that every delimiter's outcome equals an independent
batch decode (``cobs_decode`` + ``crc16``), that each delimiter counts exactly one
outcome, that the decoder's state stays in bounds, and that a valid frame after
``0x00`` following any garbage is accepted with its payload intact.
"""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.host.link.c_codec import run_sanitized
from armloop.host.link.framing import (
    MAX_PAYLOAD,
    Frame,
    FrameDecoder,
    Header,
    Outcome,
    encode_frame,
)

INPUTS = 1_000_000
SEED = 0x5EED


def _parse(text: str) -> dict[str, int | list[int]]:
    first, second = text.strip().split("\n")
    words = first.split()
    out: dict[str, int | list[int]] = {words[i]: int(words[i + 1])
                                       for i in range(0, len(words), 2)}
    out["counts"] = [int(x) for x in second.split()[1:]]
    return out


@pytest.mark.native
def test_million_inputs_under_sanitizers():
    proc = run_sanitized(["fuzz", str(INPUTS), str(SEED)], timeout=300)
    err = proc.stderr.decode()
    assert proc.returncode == 0, err
    assert "runtime error" not in err and "Sanitizer" not in err
    r = _parse(proc.stdout.decode())
    assert r["inputs"] == INPUTS
    counts = r["counts"]
    assert len(counts) == len(Outcome)
    assert sum(counts) == r["delimiters"]
    assert r["planted"] == r["planted_ok"] > INPUTS // 3
    # every outcome was reached, each many times
    assert all(n > 1000 for n in counts), dict(zip([o.name for o in Outcome], counts,
                                                    strict=True))
    assert r["bytes"] > 50 * INPUTS


@pytest.mark.native
def test_harness_rejects_bad_arguments():
    proc = run_sanitized(["fuzz", "1"], timeout=60)
    assert proc.returncode == 2 and b"usage" in proc.stderr


@st.composite
def mutated_streams(draw):
    rnd = random.Random(draw(st.integers(0, 2**32)))
    frames, data = [], bytearray()
    for _ in range(draw(st.integers(1, 12))):
        h = Header(rnd.randrange(256), 0, rnd.randrange(65536))
        p = rnd.randbytes(rnd.randrange(MAX_PAYLOAD + 1))
        w = bytearray(encode_frame(h, p))
        if rnd.random() < 0.5:
            for _ in range(rnd.randint(1, 4)):
                op = rnd.randrange(3)
                at = rnd.randrange(len(w))
                if op == 0:
                    w[at] = rnd.randrange(256)
                elif op == 1:
                    del w[at]
                else:
                    w[at:at] = rnd.randbytes(rnd.randint(1, 80))
            data += w
        else:
            data += b"\x00" + w  # a clean frame after a flush: must come through
            frames.append(Frame(h, p))
    return bytes(data), frames


@settings(derandomize=True, max_examples=300)
@given(mutated_streams(), st.integers(1, 64))
def test_python_decoder_survives_mutations(case, chunk):
    data, clean = case
    dec = FrameDecoder()
    got = []
    for i in range(0, len(data), chunk):
        got += dec.feed(data[i:i + chunk])
        assert dec.pending <= 65
    assert dec.delimiters == sum(dec.counts.values()) == data.count(0)
    assert dec.counts[Outcome.OK] == len(got)
    # every clean frame arrives, in order (a mutation that passes the CRC may add one)
    it = iter(got)
    assert all(any(f == g for g in it) for f in clean)
