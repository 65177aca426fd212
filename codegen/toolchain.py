"""The toolchain, in one place: the compilers (avr-gcc, host gcc), their flags, where the
firmware's sources are, and the build cache every build of armloop goes through.

Public: :func:`require` (a tool on PATH, or :class:`ToolMissing` naming its Debian
package), :func:`run` (a command; :class:`BuildError` with its output when it fails),
:func:`cache_key`, :func:`tool_identity` and :func:`cached_build` (the cache), the flag
sets (``AVR_FLAGS``, ``NATIVE_LIB_FLAGS``, ``SANITIZE_FLAGS``), and the builds of the
integer kernels: :func:`build_avr`, :func:`build_native_lib`, :func:`build_native_exe`.
The product firmware's build is :mod:`armloop.codegen.firmware_build`, the rig's
:mod:`armloop.hil.rig_build`; both use these.

Every build lands in ``<build dir>/<name>-<key>/`` where the key hashes the
compiler, the flags and the content of every source and header involved, so an
unchanged build is reused. The build folder is the cache folder of
:func:`armloop.host.model.resources.cache_dir`. Builds are written to a temporary folder
and renamed into place, so an interrupted build never leaves a half cache entry.
A missing tool raises :class:`ToolMissing` naming it.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from armloop.codegen.trig import render_table_c
from armloop.host.model.errors import ArmloopError
from armloop.host.model.resources import cache_dir, firmware_dir, package_path

FIRMWARE_DIR = firmware_dir()
FIRMWARE_SRC = FIRMWARE_DIR / "src"
FIRMWARE_TEST = FIRMWARE_DIR / "test"
#: The ports of the board interface (firmware/src/board.h, board_rom.h) beside the generic code.
PORT_DIRS = (FIRMWARE_SRC / "avr", FIRMWARE_SRC / "native")
HIL_DIR = package_path("armloop.hil")
SIMAVR_INCLUDE = Path("/usr/include/simavr")

AVR_FLAGS = ("-mmcu=atmega328p", "-DF_CPU=16000000UL", "-Os", "-Wall", "-Wextra", "-Werror",
             "-std=c11")
NATIVE_LIB_FLAGS = ("-std=c11", "-fPIC", "-shared", "-O2", "-Wall", "-Wextra", "-Werror")
SANITIZE_FLAGS = ("-std=c11", "-O1", "-g", "-fsanitize=address,undefined",
                  "-fno-sanitize-recover=all", "-fno-omit-frame-pointer", "-Wall", "-Wextra",
                  "-Werror")
RUNNER_FLAGS = ("-O2", "-Wall", "-Wextra", "-Werror")
RUNNER_LIBS = ("-lsimavrparts", "-lsimavr", "-lelf")

#: The firmware sources that hold the integer code under test.
CORE_SOURCES = ("pieces.c", "trig.c")

ATMEGA328P_FLASH = 32 * 1024 - 512  # bytes, less the bootloader
ATMEGA328P_RAM = 2048


class ToolMissing(ArmloopError):
    """A compiler or simulator this build needs is not installed."""

    def __init__(self, tool: str, hint: str = "") -> None:
        self.tool = tool
        super().__init__(f"{tool} not found on PATH{': ' + hint if hint else ''}")


class BuildError(ArmloopError):
    """The compiler rejected the sources; the message carries its output."""


@dataclass(frozen=True)
class AvrBuild:
    """An AVR program: ELF and Intel hex; flash = .text + .data, RAM = .data + .bss (bytes)."""

    elf: Path
    hex: Path
    flash: int
    ram: int
    cached: bool


def build_dir() -> Path:
    return cache_dir()


def require(tool: str, hint: str = "") -> str:
    """Path of ``tool`` on PATH, or :class:`ToolMissing`."""
    path = shutil.which(tool)
    if path is None:
        raise ToolMissing(tool, hint)
    return path


def tool_identity(path: str) -> str:
    """A compiler's identity for cache keys: its path, size and modification time."""
    st = os.stat(path)
    return f"{path}:{st.st_size}:{st.st_mtime_ns}"


def cache_key(parts: Sequence[str], files: Sequence[Path], extra: Sequence[str] = ()) -> str:
    """16 hex digits hashing ``parts`` (tool, flags), the path and content of each file in
    the order given, and ``extra`` (generated text). Order counts: with ``-flto`` the code
    gcc emits depends on the order of the sources, so a reordering is a new build."""
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode() + b"\0")
    for f in dict.fromkeys(files):
        h.update(str(f).encode() + b"\0" + f.read_bytes() + b"\0")
    for e in extra:
        h.update(e.encode() + b"\0")
    return h.hexdigest()[:16]


def firmware_headers() -> list[Path]:
    """The firmware's shared headers (generic, ports, test programs), for cache keys."""
    ports = [h for d in PORT_DIRS for h in sorted(d.glob("*.h"))]
    return sorted(FIRMWARE_SRC.glob("*.h")) + ports + sorted(FIRMWARE_TEST.glob("*.h"))


def cached_build(name: str, key: str, build) -> tuple[Path, bool]:
    """The cache folder for (name, key) and whether it was there already; if absent,
    ``build(tmp)`` fills a temporary folder that is then renamed into place."""
    out = build_dir() / f"{name}-{key}"
    if (out / ".complete").exists():
        return out, True
    build_dir().mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=build_dir()))
    try:
        build(tmp)
        (tmp / ".complete").write_text("ok\n")
        try:
            tmp.rename(out)
        except OSError:  # built concurrently by someone else: keep theirs
            if not (out / ".complete").exists():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out, False


def run(cmd: Sequence[str]) -> str:
    """Run a build command; its stdout, or :class:`BuildError` with its stderr."""
    proc = subprocess.run(list(cmd), capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError(f"{Path(cmd[0]).name} failed ({proc.returncode}):\n"
                         f"  {' '.join(map(str, cmd))}\n{proc.stderr.strip()}")
    return proc.stdout


def write_generated(folder: Path, files: dict[str, str]) -> Path:
    """Write generated sources (file name -> text) into ``folder/gen``; that folder."""
    gen = folder / "gen"
    gen.mkdir(exist_ok=True)
    for name, text in files.items():
        (gen / name).write_text(text, encoding="utf-8")
    return gen


def _write_generated(folder: Path) -> None:
    write_generated(folder, {"trig_table.inc": render_table_c()})


def _sources(test_sources: Sequence[str]) -> list[Path]:
    return [FIRMWARE_SRC / s for s in CORE_SOURCES] + [FIRMWARE_TEST / s for s in test_sources]


def build_avr(name: str = "avr_bench", test_sources: Sequence[str] = ("avr_bench.c",),
              flags: Sequence[str] = ()) -> AvrBuild:
    """Compile the core sources plus ``test_sources`` for the ATmega328P (elf + hex + size)."""
    gcc = require("avr-gcc", "install gcc-avr and avr-libc")
    objcopy = require("avr-objcopy", "install binutils-avr")
    size = require("avr-size", "install binutils-avr")
    srcs = _sources(test_sources)
    all_flags = [*AVR_FLAGS, *flags]
    key = cache_key(["avr", tool_identity(gcc), *all_flags], srcs + firmware_headers(),
                    [render_table_c()])

    def build(tmp: Path) -> None:
        _write_generated(tmp)
        elf = tmp / f"{name}.elf"
        run([gcc, *all_flags, f"-I{FIRMWARE_SRC}", f"-I{tmp / 'gen'}", *map(str, srcs),
              "-o", str(elf)])
        run([objcopy, "-O", "ihex", "-R", ".eeprom", str(elf), str(tmp / f"{name}.hex")])
        (tmp / "size.txt").write_text(run([size, "-A", str(elf)]))

    out, cached = cached_build(name, key, build)
    sections = parse_size((out / "size.txt").read_text())
    flash = sections.get(".text", 0) + sections.get(".data", 0)
    ram = sections.get(".data", 0) + sections.get(".bss", 0) + sections.get(".noinit", 0)
    return AvrBuild(out / f"{name}.elf", out / f"{name}.hex", flash, ram, cached)


def parse_size(text: str) -> dict[str, int]:
    out = {}
    for line in text.splitlines():
        m = re.match(r"^(\.\S+)\s+(\d+)\s+\d+", line)
        if m:
            out[m.group(1)] = int(m.group(2))
    return out


def build_native_lib(sanitize: bool = False) -> Path:
    """Shared library of the core sources + ``native_api.c`` for ctypes (host gcc)."""
    if sanitize:
        raise ValueError("sanitized builds are executables: use build_native_exe()")
    gcc = require("gcc", "install the host C compiler")
    srcs = _sources(["native_api.c"])
    key = cache_key(["native-lib", tool_identity(gcc), *NATIVE_LIB_FLAGS],
                    srcs + firmware_headers(), [render_table_c()])

    def build(tmp: Path) -> None:
        _write_generated(tmp)
        run([gcc, *NATIVE_LIB_FLAGS, f"-I{FIRMWARE_SRC}", f"-I{FIRMWARE_TEST}",
              f"-I{tmp / 'gen'}", *map(str, srcs), "-o", str(tmp / "libarmloop_native.so")])

    out, _ = cached_build("native-lib", key, build)
    return out / "libarmloop_native.so"


def build_native_exe() -> Path:
    """ASan/UBSan executable of the core sources + ``native_api.c`` + ``native_main.c``."""
    gcc = require("gcc", "install the host C compiler")
    srcs = _sources(["native_api.c", "native_main.c"])
    key = cache_key(["native-asan", tool_identity(gcc), *SANITIZE_FLAGS],
                    srcs + firmware_headers(), [render_table_c()])

    def build(tmp: Path) -> None:
        _write_generated(tmp)
        run([gcc, *SANITIZE_FLAGS, f"-I{FIRMWARE_SRC}", f"-I{FIRMWARE_TEST}",
              f"-I{tmp / 'gen'}", *map(str, srcs), "-o", str(tmp / "native_asan")])

    out, _ = cached_build("native-asan", key, build)
    return out / "native_asan"
