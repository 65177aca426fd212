"""Flashing through the bootloader with avrdude: a real board on a serial port, or the
emulated Uno of the simavr rig, which runs Optiboot and takes avrdude over its pty
exactly as a real Uno takes it over USB. The rig has no bootloader for the emulated Mega
(application mode only): its program is stored as the Intel hex the rig runs from reset
(:func:`store_emulated`).

``avrdude -c arduino -p m328p -b 115200 -P PORT -U flash:w:FILE:i`` writes the hex
and reads it back to verify (avrdude's own verify). On a real Uno opening the port
pulses DTR, which resets the board into Optiboot; on the rig, the open of the pty
does the same (``--reset-on-open``, docs/hil.md). avrdude's DTR ioctl fails on a pty
("Inappropriate ioctl for device"), harmlessly.
"""

from __future__ import annotations

import re
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from armloop.codegen.toolchain import require
from armloop.hil.rig_build import hex_ranges
from armloop.hil.simavr_rig import BOARD_MODE_MCU, RigOptions, SimavrRig, default_flash_file
from armloop.host.model.errors import ArmloopError
from armloop.host.model.files import write_text_atomic

UNO_BAUD = 115200  # Optiboot on the Uno
UNO_MCU = "m328p"
PROGRAMMER = "arduino"
AVRDUDE_TIMEOUT = 120.0
EMULATED_ATTEMPTS = 2  # avrdude may miss the bootloader's window on a loaded machine


class FlashError(ArmloopError):
    """avrdude could not write or verify the flash."""


@dataclass(frozen=True)
class FlashResult:
    port: str
    hex: Path
    bytes_written: int
    bytes_verified: int
    seconds: float
    emulated: bool
    log: str = field(repr=False)
    flash_file: Path | None = None

    @property
    def verified(self) -> bool:
        return self.bytes_verified > 0 and self.bytes_verified == self.bytes_written

    def as_dict(self) -> dict[str, Any]:
        return {"port": self.port, "hex": str(self.hex), "bytes_written": self.bytes_written,
                "bytes_verified": self.bytes_verified, "verified": self.verified,
                "seconds": round(self.seconds, 2), "emulated": self.emulated,
                "flash_file": str(self.flash_file) if self.flash_file else None}


def avrdude_command(hex_file: str | Path, port: str, baud: int = UNO_BAUD, mcu: str = UNO_MCU,
                    programmer: str = PROGRAMMER, verify: bool = True) -> list[str]:
    """The avrdude command line that writes ``hex_file`` through the bootloader on ``port``."""
    cmd = [require("avrdude", "install avrdude"), "-c", programmer, "-p", mcu, "-b", str(baud),
           "-P", port]
    if not verify:
        cmd.append("-V")
    return cmd + ["-U", f"flash:w:{Path(hex_file)}:i"]


def _check_hex(hex_file: str | Path) -> Path:
    path = Path(hex_file)
    if not path.is_file():
        raise FlashError(f"no such hex file: {path}")
    head = path.read_text(errors="replace")[:1]
    if head != ":":
        raise FlashError(f"{path} is not an Intel hex file (it must start with ':')")
    return path


def _avrdude(cmd: list[str], timeout: float) -> tuple[int, str]:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as e:
        out = (e.stderr or b"")
        text = out.decode(errors="replace") if isinstance(out, bytes) else out
        return -1, text + f"\navrdude did not finish within {timeout:.0f} s"
    return proc.returncode, proc.stdout + proc.stderr


def _parse(log: str) -> tuple[int, int]:
    w = re.search(r"(\d+) bytes of flash written", log)
    v = re.search(r"(\d+) bytes of flash verified", log)
    return (int(w.group(1)) if w else 0), (int(v.group(1)) if v else 0)


def _result(port: str, hex_path: Path, rc: int, log: str, t0: float, emulated: bool,
            flash_file: Path | None = None) -> FlashResult:
    written, verified = _parse(log)
    res = FlashResult(port, hex_path, written, verified, time.monotonic() - t0, emulated, log,
                      flash_file)
    if rc != 0 or not res.verified:
        tail = "\n".join(line for line in log.strip().splitlines()[-8:])
        raise FlashError(f"avrdude failed to {'verify' if rc == 0 else 'flash'} {hex_path} on "
                         f"{port} (exit {rc}):\n{tail}")
    return res


def flash_port(hex_file: str | Path, port: str, baud: int = UNO_BAUD, mcu: str = UNO_MCU,
               programmer: str = PROGRAMMER, timeout: float = AVRDUDE_TIMEOUT) -> FlashResult:
    """Write and verify ``hex_file`` on the board at ``port`` (a real Uno: 115200 baud)."""
    hex_path = _check_hex(hex_file)
    t0 = time.monotonic()
    rc, log = _avrdude(avrdude_command(hex_path, port, baud, mcu, programmer), timeout)
    return _result(port, hex_path, rc, log, t0, emulated=False)


def flash_emulated(hex_file: str | Path, flash_file: str | Path | None = None,
                   timeout: float = AVRDUDE_TIMEOUT) -> FlashResult:
    """Write and verify ``hex_file`` on the rig's emulated Uno (flash kept in ``flash_file``).

    The rig runs in board mode paced to real time (Optiboot's 1 s window is then as
    long as on a real Uno) with reset-on-open; after avrdude leaves the bootloader
    the rig waits for Optiboot's watchdog reset into the application and for the
    flash file to be written, then stops.
    """
    hex_path = _check_hex(hex_file)
    flash = Path(flash_file) if flash_file else default_flash_file()
    flash.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    opts = RigOptions(realtime=True, reset_on_open=True)
    last_rc, last_log = -1, ""
    with SimavrRig(board=True, flash_file=flash, options=opts) as rig:
        for _ in range(EMULATED_ATTEMPTS):
            last_rc, last_log = _avrdude(avrdude_command(hex_path, rig.pty), timeout)
            written, verified = _parse(last_log)
            if last_rc == 0 and verified and verified == written:
                break
        else:
            return _result(rig.pty, hex_path, last_rc, last_log, t0, True, flash)
        # Optiboot leaves through a 16 ms watchdog reset into the application.
        while True:
            ev = rig.wait_event("reset", 30.0)
            if ev is None:
                raise FlashError("the emulated Uno did not leave its bootloader after flashing")
            if ev.get("cause") == "watchdog":
                break
        report = rig.quit()  # writes the flash file if it changed
        if not report.ok or not flash.is_file():
            raise FlashError(f"the emulated Uno failed after flashing: {report.describe()}")
        return _result(rig.pty, hex_path, last_rc, last_log, t0, True, flash)


def store_emulated(hex_file: str | Path, mcu: str, flash_bytes: int,
                   program_file: str | Path | None = None) -> FlashResult:
    """Store ``hex_file`` as the program of the emulated ``mcu`` that runs applications only
    (the Mega: no bootloader in the rig): written atomically to ``program_file`` (default
    :func:`armloop.hil.simavr_rig.default_flash_file` of ``mcu``) and read back, every data
    byte within the board's ``flash_bytes``. The emulated port runs it from reset."""
    if mcu == BOARD_MODE_MCU:
        raise FlashError(f"the emulated {mcu} is flashed through its bootloader: "
                         "flash_emulated")
    hex_path = _check_hex(hex_file)
    t0 = time.monotonic()
    ranges = hex_ranges(hex_path)
    size = sum(b - a for a, b in ranges)
    if not ranges or ranges[-1][1] > flash_bytes:
        raise FlashError(f"{hex_path} does not fit the {mcu}'s {flash_bytes} bytes of "
                         "application flash" if ranges else f"{hex_path} holds no data")
    target = Path(program_file) if program_file else default_flash_file(mcu)
    target.parent.mkdir(parents=True, exist_ok=True)
    text = hex_path.read_text()
    write_text_atomic(target, text)
    verified = size if target.read_text() == text else 0
    return FlashResult("emulated", hex_path, size, verified, time.monotonic() - t0, True,
                       f"stored as {target}", target)
