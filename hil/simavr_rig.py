"""The simavr HIL rig from Python: start the emulated Uno or Mega (``RigOptions.mcu``), find
its serial port, drive it through the control channel and read its reports.

The rig (``hil/rig/rig.c``, built by :func:`armloop.hil.rig_build.build_rig`) prints one JSON
object per line on stdout and takes one command per line on stdin (docs/hil.md).
:class:`SimavrRig` runs it as a child process: a reader thread collects the events,
:meth:`SimavrRig.wait_event` waits for one, and the last event, ``exit``, becomes a
:class:`RigReport` (status, exit code, cycles, tick statistics).

Two modes: an application ELF (or Intel hex) run from reset (``elf=``, either chip), or a board
(``board=True``, the Uno only): Optiboot as the reset vector and the flash kept in
``flash_file`` across restarts, flashed with avrdude over the pty (:mod:`armloop.hil.flash`).
"""

from __future__ import annotations

import json
import mmap
import os
import struct
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from armloop.codegen.toolchain import build_dir
from armloop.hil.rig_build import build_rig, optiboot_hex
from armloop.host.model.errors import ArmloopError

#: Wall seconds of silence before a host calls an *emulated* board lost. The emulator
#: runs slower or faster than real time depending on the machine's load, while the
#: board's heartbeats count emulated time; the board's own watchdog still counts its
#: 500 ms in emulated time, as on a real chip.
EMULATED_LINK_TIMEOUT_S = 3.0
F_CPU = 16_000_000
#: Exit statuses of the rig (rig.c) that mean the firmware failed.
FAILURES = {"crash": "crashed", "halted": "halted (sleep with interrupts off)", "hang": "hung",
            "watchdog": "was reset by its watchdog", "done": "ended with a non-zero code"}
START_TIMEOUT = 30.0
#: The chip board mode emulates: the Uno with Optiboot (hil/rig_build.py).
BOARD_MODE_MCU = "atmega328p"


class RigError(ArmloopError):
    """The rig could not start, or stopped answering."""


class RigFailure(RigError):
    """The firmware under test crashed, hung or was reset by its watchdog."""

    def __init__(self, report: RigReport) -> None:
        self.report = report
        super().__init__(f"the firmware {report.describe()}")


@dataclass(frozen=True)
class RigReport:
    """The rig's final ``exit`` event. Cycles at 16 MHz; tick figures in CPU cycles."""

    status: str  # "ok", "done", "crash", "halted", "hang", "watchdog"
    rc: int
    reason: str
    cycles: int
    tick: dict[str, Any]
    spans: dict[int, dict[str, Any]]
    resets: dict[str, int]
    raw: dict[str, Any] = field(repr=False)

    @property
    def ok(self) -> bool:
        return self.rc == 0

    @property
    def seconds(self) -> float:
        """Emulated time (s)."""
        return self.cycles / F_CPU

    @property
    def peeks(self) -> dict[int, int | None]:
        """``--peek`` address -> its data-space byte at the end (None if simavr had already
        freed the core: a halt)."""
        return {int(k): v for k, v in self.raw.get("peek", {}).items()}

    @property
    def stack_bytes(self) -> int:
        """The application's deepest stack (bytes below the top of RAM) over the run: the
        rig reads SP after every instruction (0 if the application never ran)."""
        return int(self.raw.get("stack", {}).get("depth", 0))

    def describe(self) -> str:
        what = FAILURES.get(self.status, self.status)
        extra = self.reason or (f"exit code {self.raw.get('exit_code')}"
                                if "exit_code" in self.raw else "")
        pc = self.raw.get("pc")
        where = f" at pc 0x{pc:04X}" if isinstance(pc, int) else ""
        return f"{what}{where} after {self.seconds:.4f} s emulated" + (
            f" ({extra})" if extra else "")

    @classmethod
    def from_event(cls, ev: dict[str, Any]) -> RigReport:
        return cls(ev.get("status", "?"), int(ev.get("rc", -1)), ev.get("reason", ""),
                   int(ev.get("cycles", 0)), ev.get("tick", {}),
                   {int(k): v for k, v in ev.get("spans", {}).items()}, ev.get("resets", {}), ev)


@dataclass
class RigOptions:
    """Command-line options of the rig (see docs/hil.md); None leaves the rig's default."""

    #: the chip: ``atmega328p`` (the Uno, the rig's default) or ``atmega2560`` (the Mega;
    #: application mode only), as a board file's ``mcu`` names it
    mcu: str | None = None
    realtime: bool = False
    hold: bool = False
    reset_on_open: bool = False
    tick_span: int | None = None
    period: int | None = None  # cycles; None: from Timer1's registers
    hang_periods: int | None = None
    first_tick_cycles: int | None = None
    stall_cycles: int | None = None
    max_cycles: int | None = None
    allow_watchdog: bool = False
    joints: Sequence[str] = ()
    #: pin ("K0") -> (group, bit) of its pin-change interrupt, from the board file; the rig
    #: raises those simavr does not model (the ATmega2560's ports E0, J and K)
    pcint: Mapping[str, tuple[int, int]] = field(default_factory=dict)
    lockstep: bool = False
    edge_cycles: int | None = None
    uart_log: Path | None = None
    #: the rig keeps its emulated time (cycles, uint64 LE) in this file: :meth:`SimavrRig.clock`
    clock_file: Path | None = None
    watch: Sequence[str] = ()  # "ADDR:LEN" data-space ranges reported at each tick start
    #: digital inputs driven from outside (limit switches): "B0" (port letter + bit) -> the
    #: level from power-up; changed by ``pins``/``sensors`` (:func:`sensors_command`)
    inputs: Mapping[str, int] = field(default_factory=dict)
    # scripted stimulus (hil/rig/stimulus.h)
    adc: Mapping[int, int] = field(default_factory=dict)  # channel -> millivolts (AVcc 5000)
    #: (port, bit A, bit B, steps, period cycles, first step's cycle); steps < 0: backwards
    quad: Sequence[tuple[str, int, int, int, int, int]] = ()
    peek: Sequence[int] = ()  # data-space addresses reported in the exit event

    def argv(self) -> list[str]:
        out: list[str] = [] if self.mcu is None else ["--mcu", self.mcu]
        for flag, on in (("--realtime", self.realtime), ("--hold", self.hold),
                         ("--reset-on-open", self.reset_on_open),
                         ("--allow-watchdog", self.allow_watchdog),
                         ("--lockstep", self.lockstep)):
            if on:
                out.append(flag)
        for flag, v in (("--tick-span", self.tick_span), ("--period", self.period),
                        ("--hang-periods", self.hang_periods),
                        ("--first-tick-cycles", self.first_tick_cycles),
                        ("--stall-cycles", self.stall_cycles), ("--max-cycles", self.max_cycles),
                        ("--edge-cycles", self.edge_cycles), ("--uart-log", self.uart_log),
                        ("--clock-file", self.clock_file)):
            if v is not None:
                out += [flag, str(v)]
        for j in self.joints:
            out += ["--joint", j]
        for w in self.watch:
            out += ["--watch", w]
        for pin, (group, bit) in self.pcint.items():
            out += ["--pcint", f"{pin}={group}:{bit}"]
        for pin, level in self.inputs.items():
            out += ["--input", f"{pin}={int(level)}"]
        for ch, mv in self.adc.items():
            out += ["--adc", f"{ch}:{mv}"]
        for q in self.quad:
            out += ["--quad", ":".join(map(str, q))]
        for a in self.peek:
            out += ["--peek", str(a)]
        return out


def pin_levels(levels: Mapping[str, int]) -> str:
    """``B0=1 C2=0``: the levels of ``--input`` pins as the rig's commands take them."""
    return " ".join(f"{pin}={int(level)}" for pin, level in levels.items())


def sensors_command(values: Sequence[int], levels: Mapping[str, int] | None = None) -> str:
    """The lockstep answer: ``sensors V0 V1 ... [B0=L ...]`` (sensor values in joint order,
    then ``--input`` levels). The levels change at once, before the chip resumes; the
    firmware reads them from the next tick's start on, as it reads the counts."""
    words = ["sensors", *(str(int(v)) for v in values)]
    if levels:
        words.append(pin_levels(levels))
    return " ".join(words)


class SimavrRig:
    """One emulated board (the Uno unless ``options.mcu`` says otherwise). Use as a context
    manager; :attr:`pty` is its serial port.

    ``elf``: run that application (an ELF, or an Intel hex by its ``.hex`` suffix) from
    reset. ``board=True``: Optiboot + the flash in
    ``flash_file`` (created erased when absent). Raises :class:`RigError` if the rig
    does not come up.
    """

    def __init__(self, elf: str | Path | None = None, *, board: bool = False,
                 flash_file: str | Path | None = None, bootloader: str | Path | None = None,
                 options: RigOptions | None = None, **kw: Any) -> None:
        if (elf is None) == (not board):
            raise ValueError("give an application ELF or board=True, not both")
        if board and flash_file is None:
            raise ValueError("board mode needs a flash_file")
        self.options = options or RigOptions(**kw)
        if board and self.options.mcu not in (None, BOARD_MODE_MCU):
            raise RigError(f"the emulated {self.options.mcu} runs application ELFs only: "
                           "board mode (flashing through a bootloader) is for the Uno "
                           f"({BOARD_MODE_MCU}); run the ELF instead")
        self.elf = Path(elf) if elf else None
        self.board = board
        self.flash_file = Path(flash_file) if flash_file else None
        self.bootloader = Path(bootloader) if bootloader else None
        self.events: list[dict[str, Any]] = []
        self.pty: str = ""
        self.pid = 0
        self.report: RigReport | None = None
        self._cursor = 0
        self._cond = threading.Condition()
        self._proc: subprocess.Popen[str] | None = None
        self._stderr = tempfile.TemporaryFile(mode="w+")
        self._reader: threading.Thread | None = None
        self._clock: mmap.mmap | None = None

    # -- life cycle ---------------------------------------------------------------------

    def argv(self) -> list[str]:
        cmd = [str(build_rig())]
        if self.board:
            boot = self.bootloader or optiboot_hex()
            cmd += ["--board", "--bootloader", str(boot), "--flash", str(self.flash_file)]
        else:
            assert self.elf is not None
            cmd += ["--hex" if self.elf.suffix.lower() == ".hex" else "--elf", str(self.elf)]
        return cmd + self.options.argv()

    def start(self) -> SimavrRig:
        cmd = self.argv()
        # A process group of its own: a Ctrl-C at the terminal goes to armloop alone, which
        # still needs the emulated board to stop the move (the end of stdin ends the rig).
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      stderr=self._stderr, text=True, bufsize=1,
                                      process_group=0)
        self._reader = threading.Thread(target=self._read, name="simavr-rig", daemon=True)
        self._reader.start()
        ready = self.wait_event("ready", START_TIMEOUT, fail_on_exit=False)
        if ready is None:
            self.close()
            raise RigError(f"the simavr rig did not start: {self.stderr_tail() or 'no output'}")
        self.pty, self.pid = ready["pty"], ready["pid"]
        return self

    def __enter__(self) -> SimavrRig:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _read(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        for line in self._proc.stdout:
            line = line.strip()
            if not line:
                continue
            try:
                ev = json.loads(line)
            except json.JSONDecodeError:
                ev = {"event": "text", "text": line}
            with self._cond:
                self.events.append(ev)
                if ev.get("event") == "exit":
                    self.report = RigReport.from_event(ev)
                self._cond.notify_all()
        with self._cond:
            self.events.append({"event": "eof"})
            self._cond.notify_all()

    def stderr_tail(self, n: int = 2000) -> str:
        self._stderr.flush()
        self._stderr.seek(0)
        return self._stderr.read()[-n:].strip()

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    # -- control channel ----------------------------------------------------------------

    def send(self, command: str) -> None:
        """Send one command line (see docs/hil.md); :class:`RigError` if the rig is gone."""
        if not self.running or self._proc is None or self._proc.stdin is None:
            raise RigError(self._gone_message())
        try:
            self._proc.stdin.write(command.rstrip("\n") + "\n")
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError):
            raise RigError(self._gone_message()) from None

    def _gone_message(self) -> str:
        if self.report is not None:
            return f"the simavr rig has stopped: the firmware {self.report.describe()}"
        return f"the simavr rig has stopped: {self.stderr_tail() or 'no output'}"

    def wait_event(self, names: str | Iterable[str], timeout: float,
                   fail_on_exit: bool = True) -> dict[str, Any] | None:
        """The next event (after those already returned) named in ``names``, or None on timeout.

        With ``fail_on_exit`` an ``exit`` event that is not asked for raises
        :class:`RigFailure` (or :class:`RigError` if the firmware did not fail).
        """
        wanted = {names} if isinstance(names, str) else set(names)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                while self._cursor < len(self.events):
                    ev = self.events[self._cursor]
                    self._cursor += 1
                    name = ev.get("event")
                    if name in wanted:
                        return ev
                    if name in ("exit", "eof") and fail_on_exit:
                        self._raise_exit()
                    if name in ("exit", "eof"):
                        return None
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def _raise_exit(self) -> None:
        if self.report is not None and not self.report.ok:
            raise RigFailure(self.report)
        raise RigError(self._gone_message())

    def reset(self) -> None:
        """External reset (EXTRF), as the Uno's DTR line gives when a port opens."""
        self.send("reset")

    def set_inputs(self, levels: Mapping[str, int]) -> None:
        """Set ``--input`` pins (``{"B0": 1}``) at once (``pins``); in lockstep the chip
        stays stopped until ``sensors``."""
        if levels:
            self.send("pins " + pin_levels(levels))

    def clock(self) -> float:
        """Emulated seconds since power-up (to 250 us), from ``options.clock_file``: a host
        whose timers run on it sees the board at its own speed, however fast the emulator
        runs. :class:`RigError` without a clock file."""
        if self._clock is None:
            if self.options.clock_file is None:
                raise RigError("the rig was started without a clock file (RigOptions.clock_file)")
            with open(self.options.clock_file, "rb") as f:
                self._clock = mmap.mmap(f.fileno(), 8, access=mmap.ACCESS_READ)
        return struct.unpack_from("<Q", self._clock, 0)[0] / F_CPU

    def peek(self, addr: int, length: int = 1, timeout: float = 30.0) -> bytes:
        """``length`` (1-64) data-space bytes at ``addr`` now (``peek``)."""
        self.send(f"peek {int(addr)} {int(length)}")
        ev = self.wait_event("peek", timeout)
        if ev is None:
            raise RigError("the simavr rig did not answer 'peek'")
        return bytes(ev["bytes"])

    def clear_stats(self) -> None:
        """Start the rig's span and tick statistics afresh (``clear-stats``)."""
        self.send("clear-stats")

    def stats(self, timeout: float = 30.0) -> dict[str, Any]:
        """The rig's running statistics now (same fields as the exit report)."""
        self.send("stats")
        ev = self.wait_event("stats", timeout)
        if ev is None:
            raise RigError("the simavr rig did not answer 'stats'")
        return ev

    def wait_exit(self, timeout: float) -> RigReport:
        """Wait for the rig to end by itself; :class:`RigError` on timeout."""
        if self._proc is None:
            raise RigError("the simavr rig was not started")
        try:
            self._proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise RigError(f"the simavr rig did not finish within {timeout:.0f} s") from None
        if self._reader is not None:
            self._reader.join(5.0)
        if self.report is None:
            raise RigError(f"the simavr rig ended without a report (exit {self._proc.returncode}):"
                           f" {self.stderr_tail()}")
        return self.report

    def quit(self, timeout: float = 30.0) -> RigReport:
        """Ask the rig to save its flash, report and exit; the report."""
        if self.running:
            try:
                self.send("quit")
            except RigError:
                pass
        return self.wait_exit(timeout)

    def close(self) -> None:
        """Stop the rig (quit, then terminate, then kill)."""
        p = self._proc
        if p is None:
            return
        if p.poll() is None:
            try:
                if p.stdin:
                    p.stdin.write("quit\n")
                    p.stdin.flush()
                    p.stdin.close()
            except OSError:
                pass
            try:
                p.wait(10.0)
            except subprocess.TimeoutExpired:
                p.terminate()
                try:
                    p.wait(5.0)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        if self._reader is not None:
            self._reader.join(5.0)
        for f in (p.stdout, p.stdin):
            try:
                if f:
                    f.close()
            except OSError:
                pass


def run_elf(elf: str | Path, timeout: float = 120.0, **options: Any) -> RigReport:
    """Run ``elf`` until it ends by itself (GPIOR2, --max-cycles, a crash or a hang)."""
    with SimavrRig(elf, **options) as rig:
        return rig.wait_exit(timeout)


def default_flash_file(mcu: str = BOARD_MODE_MCU) -> Path:
    """The emulated board's stored program. The Uno's (board mode) is its flash image:
    ``$ARMLOOP_EMULATED_FLASH``, else emulated-uno/flash.bin in the build cache. Another
    chip's (application mode: no bootloader in the rig) is the Intel hex ``armloop flash``
    stored, which the rig runs from reset: beside the Uno's flash file as
    ``<stem>-<mcu>.hex`` when ``$ARMLOOP_EMULATED_FLASH`` is set, else
    emulated-<mcu>/firmware.hex in the build cache."""
    env = os.environ.get("ARMLOOP_EMULATED_FLASH")
    if mcu == BOARD_MODE_MCU:
        return Path(env) if env else build_dir() / "emulated-uno" / "flash.bin"
    if env:
        return Path(env).with_name(f"{Path(env).stem}-{mcu}.hex")
    return build_dir() / f"emulated-{mcu}" / "firmware.hex"
