"""The protocol table (armloop.codegen.protocol): consistent, and its C header compiles."""

from __future__ import annotations

import re
import subprocess

import pytest

from armloop.codegen import protocol as P
from armloop.host.link.messages import MESSAGES, MsgType


def test_codes_are_unique():
    codes = [m.code for m in P.MESSAGES]
    assert len(set(codes)) == len(codes)
    assert len({m.name for m in P.MESSAGES}) == len(P.MESSAGES)
    for c in P.CODES:
        values = [v for _, v in c.members]
        assert len(set(values)) == len(values), c.name
        assert len({n for n, _ in c.members}) == len(values), c.name
    assert len({c.name for c in P.CONSTANTS}) == len(P.CONSTANTS)


def test_messages_fit_the_frame():
    for m in P.MESSAGES:
        assert 0 <= m.size <= P.MAX_PAYLOAD, m.name
        assert P.struct_size(m.format) == m.size, m.name
        assert all(f.type in P.TYPES for f in m.fields + m.items), m.name
        if m.variable:
            assert P.struct_size(m.item_format) == m.item_size > 0, m.name
            assert m.max_items >= 1 and m.size + m.item_size * m.max_items <= P.MAX_PAYLOAD
            assert P.Field("count", "u8") in m.fields, m.name
            if m.name != "PIECE":  # PIECE: count joints of degree + 1 items, flags after
                assert m.fields[-1].name == "count", m.name
    assert P.MAX_FRAME == P.HEADER_SIZE + P.MAX_PAYLOAD + P.CRC_SIZE == 64


def test_directions_and_sequenced_range():
    for m in P.MESSAGES:
        assert (m.direction == "board") == bool(m.code & 0x80), m.name
        assert not (m.sequenced and m.direction == "board"), m.name
    seq = {m.code for m in P.MESSAGES if m.sequenced}
    # the firmware tells sequenced messages by one code range
    assert seq == {m.code for m in P.MESSAGES if min(seq) <= m.code <= max(seq)}


def test_host_messages_are_the_table():
    assert {int(t) for t in MsgType} == set(MESSAGES) == {m.code for m in P.MESSAGES}


def test_protocol_hash_is_of_the_table():
    h = P.protocol_hash()
    assert re.fullmatch(r"[0-9a-f]{16}", h) and P.protocol_hash_bytes() == bytes.fromhex(h)
    assert len(P.protocol_hash_bytes()) == P.PROTOCOL_HASH_BYTES
    assert h == P.protocol_hash()  # deterministic
    assert P.message("BANNER").fields[-1] == P.Field("protocol_hash", "bytes",
                                                     P.PROTOCOL_HASH_BYTES)
    assert P.CONSTANTS_BY_NAME["PROTOCOL_VERSION"] == P.PROTOCOL_VERSION == 4


def test_header_declares_every_entry():
    text = P.render_protocol_header()
    names = re.findall(r"^#define (\w+)", text, flags=re.M)
    assert len(names) == len(set(names))  # no name declared twice
    defined = dict(re.findall(r"^#define (\w+) (.+)$", text, flags=re.M))
    assert defined["LINK_PROTOCOL_VERSION"] == f"{P.PROTOCOL_VERSION}u"
    assert defined["LINK_PROTOCOL_HASH"] == f'"{P.protocol_hash()}"'
    for m in P.MESSAGES:
        assert int(defined[f"LINK_MSG_{m.name}"].rstrip("uUL"), 16) == m.code
        assert defined[f"LINK_{m.name}_SIZE"] == f"{m.size}u"
        for name, at in m.offsets().items():
            assert defined[f"LINK_{m.name}_AT_{name.upper()}"] == f"{at}u"
    for c in P.CODES:
        for name, value in c.members:
            assert defined[f"{c.c_prefix}{name}"] == f"{value}u"
    for c in P.CONSTANTS:
        assert int(defined[c.c_name].rstrip("uUL"), 0) == c.value


@pytest.mark.native
def test_header_compiles(tmp_path):
    (tmp_path / P.PROTOCOL_HEADER).write_text(P.render_protocol_header())
    src = tmp_path / "probe.c"
    checks = "\n".join(
        f"_Static_assert(LINK_{m.name}_SIZE == {m.size}, \"{m.name}\");" for m in P.MESSAGES)
    src.write_text('#include <stdint.h>\n#include "armloop_protocol.h"\n'
                   "static const uint8_t hash[LINK_PROTOCOL_HASH_BYTES] = "
                   "LINK_PROTOCOL_HASH_INIT;\n"
                   f"{checks}\n"
                   "int main(void) { return hash[0] == 0 && LINK_MAX_PAYLOAD == 58u; }\n")
    subprocess.run(["gcc", "-std=c11", "-Wall", "-Wextra", "-Werror", f"-I{tmp_path}",
                   str(src), "-o", str(tmp_path / "probe")], check=True)
