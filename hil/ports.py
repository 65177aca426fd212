"""Which serial port the board is on: real boards by USB id, or the emulated board.

:func:`find_boards` lists the ports whose USB vendor/product id is an Arduino's or a
common USB-serial bridge's (CH340, FTDI, CP210x) via ``serial.tools.list_ports``.
:func:`board_port` resolves a ``--port`` value for ``armloop stream`` and
``armloop monitor``: a path is used as given; ``emulated`` starts the simavr rig's
emulated board for as long as the context lasts, paced to real time: the chip of the
board the arm is wired for (``armloop.codegen.firmware_build.wired_board``), running
what ``armloop flash`` stored for it (the Uno and the Nano: the ATmega328P in board mode,
booting its flash file through Optiboot; the Mega: the ATmega2560 in application mode,
the stored hex run from reset, the rig having no bootloader for it), with the arm
co-simulated at its pins (:class:`EmulatedArm`) when the command gives the model, else
the chip alone (reset when the port opens); without a value, the one real board found,
else the emulated board if its program exists, else a clear error.

Each command powers its emulated board up: the boot banner it reads is that power-up,
expected, not a restart to warn about (:func:`powered_up_here`).
"""

from __future__ import annotations

import math
import statistics
import tempfile
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from serial.tools import list_ports

from armloop.codegen.firmware_build import Board, load_board
from armloop.hil.cosim import CosimError, PinLoop, PinPlant, start_rig
from armloop.hil.moves import start_pose
from armloop.hil.simavr_rig import (
    BOARD_MODE_MCU,
    EMULATED_LINK_TIMEOUT_S,
    RigError,
    RigOptions,
    SimavrRig,
    default_flash_file,
)
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError

EMULATED = "emulated"

#: USB vendor ids whose every product is an Arduino board.
ARDUINO_VIDS = {0x2341: "Arduino", 0x2A03: "Arduino (arduino.org)", 0x1B4F: "SparkFun"}
#: USB-serial bridges found on Uno/Nano clones: (vid, pid) -> name.
BRIDGES = {
    (0x1A86, 0x7523): "CH340",
    (0x1A86, 0x5523): "CH341",
    (0x1A86, 0x55D4): "CH9102",
    (0x0403, 0x6001): "FTDI FT232R",
    (0x0403, 0x6015): "FTDI FT231X",
    (0x0403, 0x6014): "FTDI FT232H",
    (0x10C4, 0xEA60): "Silicon Labs CP210x",
}


@dataclass(frozen=True)
class BoardPort:
    """A serial port that looks like a board: ``device`` path, what it is, USB ids."""

    device: str
    kind: str
    description: str = ""
    vid: int | None = None
    pid: int | None = None


def classify_usb(vid: int | None, pid: int | None) -> str | None:
    """What a USB id is (``"Arduino"``, ``"CH340"``, ...), or None if not a board's."""
    if vid is None:
        return None
    if vid in ARDUINO_VIDS:
        return ARDUINO_VIDS[vid]
    return BRIDGES.get((vid, pid if pid is not None else -1))


def find_boards(ports: list | None = None) -> list[BoardPort]:
    """Ports with a known board or bridge USB id (``ports``: list_ports entries, for tests)."""
    if ports is None:

        ports = list(list_ports.comports())
    out = []
    for p in ports:
        kind = classify_usb(getattr(p, "vid", None), getattr(p, "pid", None))
        if kind is not None:
            out.append(BoardPort(p.device, kind, getattr(p, "description", "") or "",
                                 p.vid, p.pid))
    return sorted(out, key=lambda b: b.device)


def emulated_flash_file(board: str = "uno") -> Path:
    """The emulated ``board``'s stored program (``armloop flash`` writes it): the Uno's flash
    image, the Mega's hex (:func:`armloop.hil.simavr_rig.default_flash_file`)."""

    return default_flash_file(load_board(board).mcu)


def link_options(port: str) -> dict:
    """Options for :meth:`BoardLink.open` on ``port``: an emulated board started here gets
    the longer silence timeout and the host's timers on its emulated clock (the rig's
    ``--clock-file``, as the rig's sessions run: the chip and its plant may run slower
    than real time on a loaded machine, and on wall time the host would time out a board
    that had no time to answer)."""
    if port in _EMULATED_PTYS:

        return {"link_timeout": EMULATED_LINK_TIMEOUT_S, "clock": _EMULATED_PTYS[port]}
    return {}


def powered_up_here(port: str) -> bool:
    """Whether ``port`` is an emulated board this process powered up (:func:`board_port`):
    its boot at the port's open is the power-up, not a restart."""
    return port in _EMULATED_PTYS


#: pty of each emulated board started here -> its emulated clock (s)
_EMULATED_PTYS: dict[str, Callable[[], float]] = {}


class EmulatedArm:
    """The emulated ``board`` with the arm at its pins, running what ``armloop flash``
    stored (``program``: the Uno's flash file, booted through Optiboot; the Mega's hex, run
    from reset) paced to real time, in lockstep with the plant of ``model``
    (:class:`armloop.hil.cosim.PinPlant`, powered up at :func:`armloop.hil.moves.start_pose`)
    served by a :class:`armloop.hil.cosim.PinLoop` in a thread of its own, as the rig's
    closed-loop scenarios run it. The board powers up when this starts, which is what a
    Uno's reset at the port's open does.
    """

    def __init__(self, model: ArmModel, program: Path, board: str = "uno") -> None:
        self.model = model
        self.board = board
        self.plant = PinPlant(model, start_pose(model), board=board)
        boots = load_board(board).mcu == BOARD_MODE_MCU
        self._tmp = tempfile.TemporaryDirectory(prefix="armloop-emulated-")
        self.rig = start_rig(model, None if boots else program, self.plant, board=board,
                             flash_file=program if boots else None,
                             rig_options={"realtime": True,
                                          "clock_file": Path(self._tmp.name) / "clock"})
        self.loop = PinLoop(model, self.rig, self.plant, EMULATED_TICKS, on_tick=self._trim)
        self._thread = threading.Thread(target=self._serve, name="emulated-arm", daemon=True)
        self._thread.start()

    def _trim(self, k: int, _ev: dict) -> None:
        """Keep the records bounded (a monitor may run for hours): the plant's log to its
        last step, the loop's per-tick records to the last :data:`KEEP_TICKS`."""
        if k % KEEP_TICKS == 0 and k:
            del self.plant.log[:-1]
            del self.plant.tau_log[:-1]
            for rows in self.loop.rec.values():
                if isinstance(rows, list):
                    del rows[:-KEEP_TICKS]

    def _serve(self) -> None:
        try:
            self.loop.run()
        except BaseException:  # kept in loop.error, raised by close()
            pass

    @property
    def pty(self) -> str:
        return self.rig.pty

    def figures(self) -> dict[str, Any]:
        """What the plant loop saw: ticks served, the arm's pose now (deg), the firmware's
        PWM write delay after each tick's start (cycles, min and median over the last
        :data:`KEEP_TICKS` ticks)."""
        delay = self.loop.rec["delay"]
        return {"plant": "co-simulated at the pins", "board": self.board, "ticks": self.loop.k,
                "start_pose_deg": [round(math.degrees(x), 4) for x in self.plant.q_boot],
                "pose_deg": [round(math.degrees(x), 4) for x in self.plant.plant.q],
                "first_tick_cycle": self.loop.rec.get("first_tick_cycle"),
                "tick_delay_cycles": ([int(min(delay)), int(statistics.median(delay))]
                                      if delay else None)}

    def close(self) -> None:
        """Stop the loop at its next exchange, then the rig; a loop error is raised."""
        self.loop.limit = min(self.loop.limit, self.loop.k)
        self.loop.stop()
        self._thread.join(30.0)
        try:
            if self.rig.running:
                self.rig.quit()
        finally:
            self.rig.close()
            self._tmp.cleanup()
        if self.loop.error is not None and not isinstance(self.loop.error, RigError):
            raise CosimError(f"the emulated arm: {self.loop.error}")


#: Ticks the emulated arm serves at most (a day at 1 kHz; it runs until closed).
EMULATED_TICKS = 86_400_000
KEEP_TICKS = 1000  # per-tick records the emulated arm keeps


def _program(flash_file: str | Path | None, b: Board) -> Path:
    program = Path(flash_file) if flash_file else emulated_flash_file(b.name)
    if not program.is_file():
        how = ("flash it" if b.mcu == BOARD_MODE_MCU else
               "store its program (the rig runs the ATmega2560 from reset, no bootloader)")
        raise ArmloopError(f"the emulated {b.name} has no firmware yet ({program} is "
                           f"missing): {how} with `armloop flash ARM.toml`")
    return program


@contextmanager
def emulated_board(flash_file: str | Path | None = None, model: ArmModel | None = None,
                   on_start: Callable[[EmulatedArm], None] | None = None,
                   board: str = "uno") -> Iterator[str]:
    """Start the emulated ``board``; its pty. With ``model``: the arm at its pins
    (:class:`EmulatedArm`, ``on_start`` is given it); without: the chip alone (real time, a
    DTR reset when the port opens, as a Uno)."""

    b = load_board(board)
    program = _program(flash_file, b)
    if model is not None:
        arm = EmulatedArm(model, program, board)
        _EMULATED_PTYS[arm.pty] = arm.rig.clock
        try:
            if on_start is not None:
                on_start(arm)
            yield arm.pty
        finally:
            _EMULATED_PTYS.pop(arm.pty, None)
            arm.close()
        return
    with tempfile.TemporaryDirectory(prefix="armloop-emulated-") as tmp:
        options = RigOptions(mcu=b.mcu, realtime=True, reset_on_open=True,
                             clock_file=Path(tmp) / "clock")
        rig = (SimavrRig(board=True, flash_file=program, options=options)
               if b.mcu == BOARD_MODE_MCU else SimavrRig(program, options=options))
        with rig:
            _EMULATED_PTYS[rig.pty] = rig.clock
            try:
                yield rig.pty
            finally:
                _EMULATED_PTYS.pop(rig.pty, None)


@contextmanager
def board_port(port: str | None, ports: list | None = None, model: ArmModel | None = None,
               on_emulated: Callable[[EmulatedArm], None] | None = None,
               board: str = "uno") -> Iterator[str]:
    """Resolve ``--port``: a path as given, ``emulated``, or the default (see module doc).
    ``model``: the emulated board runs with this arm at its pins (None: the chip alone);
    ``on_emulated`` is given the :class:`EmulatedArm` once it runs; ``board``: the board
    emulated (the one the arm is wired for)."""
    if port and port != EMULATED:
        yield port
        return
    if port is None:
        boards = find_boards(ports)
        if len(boards) == 1:
            yield boards[0].device
            return
        if len(boards) > 1:
            listing = ", ".join(f"{b.device} ({b.kind})" for b in boards)
            raise ArmloopError(f"several boards are connected: {listing}; choose one with "
                               f"--port")
        if not emulated_flash_file(board).is_file():
            raise ArmloopError("no board found (no Arduino, CH340, FTDI or CP210x USB serial "
                               "port): connect one and pass --port PORT, or flash the "
                               f"emulated {board} with `armloop flash ARM.toml` and pass "
                               "--port emulated")
    with emulated_board(model=model, on_start=on_emulated, board=board) as pty:
        yield pty
