"""Builds of the C link codec (``firmware/src/link``) and a ctypes view of it.

Three builds, each cached under ``<build dir>/link-<kind>-<key>/`` where the key hashes
the compiler, the flags and every source, so an unchanged build is reused (build dir:
the build cache, see ``armloop.host.model.resources.cache_dir``):

* :func:`build_shared` — host gcc shared library for :class:`NativeLink` (ctypes);
* :func:`build_sanitized` — ASan/UBSan executable with ``decode`` and ``fuzz`` modes;
* :func:`build_avr` — avr-gcc objects for the ATmega328P and their sizes.

All builds use ``-Wall -Wextra -Werror`` and the build cache of :mod:`armloop.codegen.toolchain`; a
missing compiler raises its :class:`~armloop.codegen.toolchain.ToolMissing` naming it.
"""

from __future__ import annotations

import ctypes
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from armloop.codegen.protocol import PROTOCOL_HEADER, render_protocol_header
from armloop.codegen.toolchain import (
    cache_key,
    cached_build,
    require,
    run,
    tool_identity,
    write_generated,
)
from armloop.host.link.framing import Outcome
from armloop.host.model.resources import firmware_dir

SRC = firmware_dir() / "src"
LINK_SRC = SRC / "link"
DRIVER = firmware_dir() / "test" / "link_native.c"

WARN = ("-Wall", "-Wextra", "-Werror", "-std=c11")
SHARED_FLAGS = (*WARN, "-O2", "-fPIC", "-shared")
SANITIZE_FLAGS = (*WARN, "-O2", "-g", "-fsanitize=address,undefined",
                  "-fno-sanitize-recover=all", "-fno-omit-frame-pointer", "-DLINK_NATIVE_MAIN")
AVR_FLAGS = (*WARN, "-mmcu=atmega328p", "-DF_CPU=16000000UL", "-Os")


#: The frame codec; the link layer beside it (uart.c, linklayer.c) needs the firmware.
CODEC = ("cobs", "crc16", "frame")


def _sources() -> list[Path]:
    return [LINK_SRC / f"{name}.c" for name in CODEC]


def _compiler(name: str) -> str:
    return require(name, "Debian: apt-get install "
                   + ("gcc-avr avr-libc" if name.startswith("avr") else "gcc"))


def _key(cc: str, flags: Sequence[str], files: Sequence[Path]) -> str:
    return cache_key([tool_identity(cc), *flags], files, [render_protocol_header()])


def _generated(tmp: Path) -> str:
    """Write the generated protocol header into ``tmp/gen``; the ``-I`` flag for it."""
    return f"-I{write_generated(tmp, {PROTOCOL_HEADER: render_protocol_header()})}"


def _cached(kind: str, key: str, build) -> Path:
    return cached_build(f"link-{kind}", key, build)[0]


def _headers() -> list[Path]:
    return [LINK_SRC / f"{name}.h" for name in CODEC]


def build_shared() -> Path:
    """``liblink_native.so``: the codec and the ``ln_*`` entry points of the driver."""
    cc = _compiler("gcc")
    files = [*_sources(), *_headers(), DRIVER]

    def build(tmp: Path) -> None:
        run([cc, *SHARED_FLAGS, _generated(tmp), f"-I{SRC}", str(DRIVER), *map(str, _sources()),
              "-o", str(tmp / "liblink_native.so")])

    return _cached("shared", _key(cc, SHARED_FLAGS, files), build) / "liblink_native.so"


def build_sanitized() -> Path:
    """``link_native``: the driver's ``decode`` and ``fuzz`` modes under ASan and UBSan."""
    cc = _compiler("gcc")
    files = [*_sources(), *_headers(), DRIVER]

    def build(tmp: Path) -> None:
        run([cc, *SANITIZE_FLAGS, _generated(tmp), f"-I{SRC}", str(DRIVER), *map(str, _sources()),
              "-o", str(tmp / "link_native")])

    return _cached("asan", _key(cc, SANITIZE_FLAGS, files), build) / "link_native"


@dataclass(frozen=True)
class AvrSize:
    """Sizes on the ATmega328P (bytes): the codec's flash (.text + .data of its objects)
    and its RAM (.data + .bss, none: all state is the caller's ``link_decoder_t``), and
    ``sizeof(link_decoder_t)`` there."""

    flash: int
    ram: int
    decoder_bytes: int
    objects: dict[str, int]


def _avr_size(objs: Sequence[Path]) -> dict[str, tuple[int, int, int]]:
    out = run([_compiler("avr-size"), *map(str, objs)])
    sizes = {}
    for line in out.splitlines()[1:]:
        text, data, bss, *_rest, name = line.split()
        sizes[Path(name).stem] = (int(text), int(data), int(bss))
    return sizes


_PROBE = """#include "link/frame.h"
const char link_decoder_size[sizeof(link_decoder_t)] = {0};
"""


def build_avr() -> AvrSize:
    """Compile each codec source with avr-gcc for the ATmega328P and measure it."""
    cc = _compiler("avr-gcc")
    files = [*_sources(), *_headers()]

    def build(tmp: Path) -> None:
        gen = _generated(tmp)
        for src in _sources():
            run([cc, *AVR_FLAGS, gen, f"-I{SRC}", "-c", str(src), "-o",
                  str(tmp / f"{src.stem}.o")])
        probe = tmp / "probe.c"
        probe.write_text(_PROBE)
        run([cc, *AVR_FLAGS, gen, f"-I{SRC}", "-c", str(probe), "-o", str(tmp / "probe.o")])

    out = _cached("avr", _key(cc, AVR_FLAGS, files), build)
    sizes = _avr_size(sorted(out.glob("*.o")))
    probe = sizes.pop("probe")
    flash = sum(t + d for t, d, _ in sizes.values())
    ram = sum(d + b for _, d, b in sizes.values())
    return AvrSize(flash=flash, ram=ram, decoder_bytes=probe[0] + probe[1],
                   objects={k: t + d for k, (t, d, _) in sizes.items()})


class NativeLink:
    """ctypes view of the shared build: the same codec the board runs."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = path or build_shared()
        lib = ctypes.CDLL(str(self.path))
        u8p = ctypes.POINTER(ctypes.c_uint8)
        u32p = ctypes.POINTER(ctypes.c_uint32)
        u16p = ctypes.POINTER(ctypes.c_uint16)
        lib.ln_crc16.restype = ctypes.c_uint16
        lib.ln_crc16.argtypes = [u8p, ctypes.c_uint32]
        lib.ln_cobs_encode.restype = ctypes.c_uint32
        lib.ln_cobs_encode.argtypes = [u8p, ctypes.c_uint32, u8p, ctypes.c_uint32]
        lib.ln_cobs_decode.restype = ctypes.c_int32
        lib.ln_cobs_decode.argtypes = [u8p, ctypes.c_uint32, u8p, ctypes.c_uint32]
        lib.ln_frame_encode.restype = ctypes.c_uint32
        lib.ln_frame_encode.argtypes = [ctypes.c_uint8, ctypes.c_uint8, ctypes.c_uint16, u8p,
                                        ctypes.c_uint32, u8p, ctypes.c_uint32]
        lib.ln_reset.restype = None
        lib.ln_decoder_size.restype = ctypes.c_uint32
        lib.ln_feed.restype = ctypes.c_uint32
        lib.ln_feed.argtypes = [u8p, ctypes.c_uint32, u8p, ctypes.c_uint32, u8p,
                                ctypes.c_uint32, u32p, u32p]
        lib.ln_last_frame.restype = None
        lib.ln_last_frame.argtypes = [u8p, u8p, u16p, u8p, u8p]
        self._lib = lib
        lib.ln_reset()

    @staticmethod
    def _buf(data: bytes) -> ctypes.Array:
        return (ctypes.c_uint8 * max(1, len(data))).from_buffer_copy(data or b"\0")

    def crc16(self, data: bytes) -> int:
        return self._lib.ln_crc16(self._buf(data), len(data))

    def cobs_encode(self, data: bytes) -> bytes:
        cap = len(data) + 2 + len(data) // 254
        out = (ctypes.c_uint8 * cap)()
        n = self._lib.ln_cobs_encode(self._buf(data), len(data), out, cap)
        return bytes(out[:n])

    def cobs_decode(self, data: bytes, cap: int = 4096) -> bytes | None:
        """Decoded bytes, or None where the C rejects the input."""
        out = (ctypes.c_uint8 * cap)()
        n = self._lib.ln_cobs_decode(self._buf(data), len(data), out, cap)
        return None if n < 0 else bytes(out[:n])

    def frame_encode(self, type_: int, flags: int, seq: int, payload: bytes) -> bytes:
        """Wire bytes (delimiter included); b"" where the C refuses (payload too long)."""
        out = (ctypes.c_uint8 * 80)()
        n = self._lib.ln_frame_encode(type_, flags, seq, self._buf(payload), len(payload),
                                      out, 80)
        return bytes(out[:n])

    def reset(self) -> None:
        self._lib.ln_reset()

    @property
    def decoder_size(self) -> int:
        """``sizeof(link_decoder_t)`` on this host (bytes)."""
        return self._lib.ln_decoder_size()

    def feed(self, data: bytes) -> tuple[list[Outcome], list[bytes], dict[str, int]]:
        """Feed bytes one at a time to the persistent decoder.

        Returns the outcome of every delimiter in ``data``, the decoded bytes (header,
        payload, CRC) of every good frame, and the decoder's counters so far
        (``delimiters`` and one entry per :class:`Outcome`).
        """
        n = len(data)
        outcomes = (ctypes.c_uint8 * max(1, n))()
        cap = 1 + 65 * bytes(data).count(0)  # a length byte + at most 64 per frame
        frames = (ctypes.c_uint8 * cap)()
        flen = ctypes.c_uint32()
        counts = (ctypes.c_uint32 * (1 + len(Outcome)))()
        seen = self._lib.ln_feed(self._buf(data), n, outcomes, n, frames, cap,
                                 ctypes.byref(flen), counts)
        got, i, raw = [], 0, bytes(frames[: flen.value])
        while i < len(raw):
            got.append(raw[i + 1 : i + 1 + raw[i]])
            i += 1 + raw[i]
        table = {"delimiters": counts[0]}
        table.update({o.name.lower(): counts[1 + o.value] for o in Outcome})
        return [Outcome(outcomes[k]) for k in range(min(seen, n))], got, table

    def last_frame(self) -> tuple[int, int, int, bytes]:
        """(type, flags, seq, payload) of the last good frame, via link_decoder_frame()."""
        t, f, plen = ctypes.c_uint8(), ctypes.c_uint8(), ctypes.c_uint8()
        seq = ctypes.c_uint16()
        payload = (ctypes.c_uint8 * 64)()
        self._lib.ln_last_frame(ctypes.byref(t), ctypes.byref(f), ctypes.byref(seq), payload,
                                ctypes.byref(plen))
        return t.value, f.value, seq.value, bytes(payload[: plen.value])


def run_sanitized(args: Sequence[str], stdin: bytes = b"", timeout: float = 120.0
                  ) -> subprocess.CompletedProcess:
    """Run the ASan/UBSan executable; the caller checks ``returncode`` and output."""
    exe = build_sanitized()
    return subprocess.run([str(exe), *args], input=stdin, capture_output=True,
                          timeout=timeout)
