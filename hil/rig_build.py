"""Builds for the simavr HIL rig: the harness (``hil/rig/*.c`` against libsimavr), the
Optiboot bootloader of the emulated Uno, and the rig's small test firmware.

All three live in the build cache of :mod:`armloop.codegen.toolchain` (keyed on compiler, flags
and sources, reused when unchanged).

Optiboot: Debian's ``arduino-core-avr`` ships ``optiboot_atmega328.hex``, but that
hex was rebuilt with gcc 5.4 and no longer fits: 532 bytes of code from 0x7E00 run
past the end of the 32 KiB flash, and its version word at 0x7FFE lands on code.
The package also ships the source and Makefile, so the rig builds Optiboot from
them with the Makefile's ``atmega328`` flags, only without the three LED flashes
at start (``LED_START_FLASHES=0``), which brings it to 496 bytes inside the
512-byte boot section. :func:`optiboot_hex` refuses any image that does not fit.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from armloop.codegen.toolchain import (
    HIL_DIR,
    SIMAVR_INCLUDE,
    ToolMissing,
    cache_key,
    cached_build,
    require,
    run,
    tool_identity,
)
from armloop.host.model.errors import ArmloopError

RIG_DIR = HIL_DIR / "rig"
RIG_SOURCES = ("rig.c", "plant_pins.c", "stimulus.c")
RIG_FLAGS = ("-O2", "-Wall", "-Wextra", "-Werror", "-std=gnu11")
RIG_LIBS = ("-lsimavrparts", "-lsimavr", "-lelf", "-lm", "-lpthread")
TEST_FIRMWARE = RIG_DIR / "testfw.c"

OPTIBOOT_DIR = Path("/usr/share/arduino/hardware/arduino/avr/bootloaders/optiboot")
BOOT_START = 0x7E00
FLASH_SIZE = 0x8000
#: The Makefile's atmega328 target, less the LED flashes (see the module docstring).
OPTIBOOT_FLAGS = ("-g", "-Wall", "-Os", "-fno-inline-small-functions", "-fno-split-wide-types",
                  "-mshort-calls", "-mmcu=atmega328p", "-DF_CPU=16000000L",
                  "-DBAUD_RATE=115200", "-DLED_START_FLASHES=0")
OPTIBOOT_LDFLAGS = ("-Wl,--section-start=.text=0x7e00", "-Wl,--section-start=.version=0x7ffe",
                    "-Wl,--relax", "-Wl,--gc-sections", "-nostartfiles", "-nostdlib")
AVR_TEST_FLAGS = ("-mmcu=atmega328p", "-DF_CPU=16000000UL", "-Os", "-Wall", "-Wextra",
                  "-Werror", "-std=c11")


class BootloaderError(ArmloopError):
    """The bootloader image is missing or does not fit the boot section."""


def build_rig() -> Path:
    """The rig executable (``hil/rig/``), linked against libsimavr and its parts."""
    gcc = require("gcc", "install the host C compiler")
    if not (SIMAVR_INCLUDE / "sim_avr.h").exists():
        raise ToolMissing("simavr headers (/usr/include/simavr)", "install libsimavr-dev")
    if not (SIMAVR_INCLUDE / "parts" / "uart_pty.h").exists():
        raise ToolMissing("simavr parts headers (/usr/include/simavr/parts)",
                          "install libsimavr-dev")
    srcs = [RIG_DIR / s for s in RIG_SOURCES]
    headers = sorted(RIG_DIR.glob("*.h"))
    key = cache_key(["simavr-rig", tool_identity(gcc), *RIG_FLAGS, *RIG_LIBS], srcs + headers)

    def build(tmp: Path) -> None:
        run([gcc, *RIG_FLAGS, "-isystem", str(SIMAVR_INCLUDE), "-isystem",
              str(SIMAVR_INCLUDE / "parts"), f"-I{RIG_DIR}", *map(str, srcs), "-o",
              str(tmp / "rig"), *RIG_LIBS])

    out, _ = cached_build("simavr-rig", key, build)
    return out / "rig"


def hex_ranges(path: Path) -> list[tuple[int, int]]:
    """The merged (start, end) byte ranges an Intel hex file writes (extended addresses too)."""
    spans: list[tuple[int, int]] = []
    base = 0
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        if not line.startswith(":"):
            raise BootloaderError(f"{path}:{lineno}: not an Intel hex record")
        rec = bytes.fromhex(line[1:])
        n, addr, kind = rec[0], (rec[1] << 8) | rec[2], rec[3]
        if kind == 0 and n:
            spans.append((base + addr, base + addr + n))
        elif kind == 2:
            base = ((rec[4] << 8) | rec[5]) << 4
        elif kind == 4:
            base = ((rec[4] << 8) | rec[5]) << 16
        elif kind == 1:
            break
    spans.sort()
    merged: list[tuple[int, int]] = []
    for a, b in spans:
        if merged and a <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], b))
        else:
            merged.append((a, b))
    return merged


def check_bootloader(path: Path) -> None:
    """Raise :class:`BootloaderError` unless every byte of ``path`` is in 0x7E00..0x7FFF."""
    ranges = hex_ranges(path)
    if not ranges:
        raise BootloaderError(f"{path} holds no data")
    for a, b in ranges:
        if a < BOOT_START or b > FLASH_SIZE:
            raise BootloaderError(
                f"{path} writes 0x{a:04X}..0x{b - 1:04X}, outside the Uno's 512-byte boot "
                f"section 0x{BOOT_START:04X}..0x{FLASH_SIZE - 1:04X}")


def optiboot_hex(source_dir: Path = OPTIBOOT_DIR) -> Path:
    """Optiboot for the ATmega328P at 16 MHz and 115200 baud, built from Debian's source."""
    src = source_dir / "optiboot.c"
    if not src.exists():
        raise ToolMissing(f"Optiboot source ({src})", "install arduino-core-avr")
    gcc = require("avr-gcc", "install gcc-avr and avr-libc")
    objcopy = require("avr-objcopy", "install binutils-avr")
    deps = [src] + sorted(source_dir.glob("*.h"))
    key = cache_key(["optiboot", tool_identity(gcc), *OPTIBOOT_FLAGS, *OPTIBOOT_LDFLAGS], deps)

    def build(tmp: Path) -> None:
        work = tmp / "src"
        work.mkdir()
        for f in deps:
            shutil.copy(f, work / f.name)
        elf = tmp / "optiboot_atmega328.elf"
        run([gcc, *OPTIBOOT_FLAGS, *OPTIBOOT_LDFLAGS, str(work / "optiboot.c"), "-o", str(elf)])
        hexf = tmp / "optiboot_atmega328.hex"
        run([objcopy, "-j", ".text", "-j", ".data", "-j", ".version", "--set-section-flags",
              ".version=alloc,load", "-O", "ihex", str(elf), str(hexf)])
        check_bootloader(hexf)

    out, _ = cached_build("optiboot", key, build)
    return out / "optiboot_atmega328.hex"


@dataclass(frozen=True)
class TestFirmware:
    elf: Path
    hex: Path


def build_test_firmware(defines: Sequence[str] = (), name: str = "testfw") -> TestFirmware:
    """``hil/rig/testfw.c`` built for the ATmega328P with ``-D`` ``defines`` (see the source)."""
    gcc = require("avr-gcc", "install gcc-avr and avr-libc")
    objcopy = require("avr-objcopy", "install binutils-avr")
    flags = [*AVR_TEST_FLAGS, *(f"-D{d}" for d in defines)]
    key = cache_key(["rig-testfw", tool_identity(gcc), *flags], [TEST_FIRMWARE])

    def build(tmp: Path) -> None:
        elf = tmp / f"{name}.elf"
        run([gcc, *flags, str(TEST_FIRMWARE), "-o", str(elf)])
        run([objcopy, "-O", "ihex", "-R", ".eeprom", str(elf), str(tmp / f"{name}.hex")])

    out, _ = cached_build(f"rig-{name}", key, build)
    return TestFirmware(out / f"{name}.elf", out / f"{name}.hex")
