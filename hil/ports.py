"""Which serial port the board is on: real boards by USB id, or the emulated Uno.

:func:`find_boards` lists the ports whose USB vendor/product id is an Arduino's or a
common USB-serial bridge's (CH340, FTDI, CP210x) via ``serial.tools.list_ports``.
:func:`board_port` resolves a ``--port`` value for ``armloop stream`` and
``armloop monitor``: a path is used as given; ``emulated`` starts the simavr rig's
emulated Uno (``armloop.hil.simavr_rig``, board mode, paced to real time — the firmware is
what ``armloop flash`` wrote to its flash file) for as long as the context lasts, with
the arm co-simulated at its pins (:class:`EmulatedArm`) when the command gives the model,
else the chip alone (reset when the port opens); without a value, the one real board
found, else the emulated Uno if its flash file exists, else a clear error.
"""

from __future__ import annotations

import math
import statistics
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from serial.tools import list_ports

from armloop.hil.cosim import CosimError, PinLoop, PinPlant, start_rig
from armloop.hil.moves import start_pose
from armloop.hil.simavr_rig import (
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


def emulated_flash_file() -> Path:
    """The emulated Uno's flash image (``armloop flash`` writes it)."""

    return default_flash_file()


def link_options(port: str) -> dict:
    """Options for :meth:`BoardLink.open` on ``port``: an emulated board started here gets
    the longer wall-clock silence timeout (its heartbeats count emulated time)."""
    if port in _EMULATED_PTYS:

        return {"link_timeout": EMULATED_LINK_TIMEOUT_S}
    return {}


_EMULATED_PTYS: set[str] = set()


class EmulatedArm:
    """The emulated Uno with the arm at its pins, running: the rig in board mode (the
    firmware ``armloop flash`` wrote) paced to real time, in lockstep with the plant of
    ``model`` (:class:`armloop.hil.cosim.PinPlant`, powered up at
    :func:`armloop.hil.moves.start_pose`) served by a :class:`armloop.hil.cosim.PinLoop` in
    a thread of its own, as the rig's closed-loop scenarios run it. The board powers up
    when this starts, which is what a Uno's reset at the port's open does.
    """

    def __init__(self, model: ArmModel, flash_file: Path) -> None:
        self.model = model
        self.plant = PinPlant(model, start_pose(model))
        self.rig = start_rig(model, None, self.plant, flash_file=flash_file,
                             rig_options={"realtime": True})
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
        return {"plant": "co-simulated at the pins", "ticks": self.loop.k,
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
        if self.loop.error is not None and not isinstance(self.loop.error, RigError):
            raise CosimError(f"the emulated arm: {self.loop.error}")


#: Ticks the emulated arm serves at most (a day at 1 kHz; it runs until closed).
EMULATED_TICKS = 86_400_000
KEEP_TICKS = 1000  # per-tick records the emulated arm keeps


def _flash_file(flash_file: str | Path | None) -> Path:
    flash = Path(flash_file) if flash_file else emulated_flash_file()
    if not flash.is_file():
        raise ArmloopError(f"the emulated Uno has no firmware yet ({flash} is missing): "
                           f"flash it with `armloop flash ARM.toml`")
    return flash


@contextmanager
def emulated_board(flash_file: str | Path | None = None, model: ArmModel | None = None,
                   on_start: Callable[[EmulatedArm], None] | None = None) -> Iterator[str]:
    """Start the emulated Uno; its pty. With ``model``: the arm at its pins
    (:class:`EmulatedArm`, ``on_start`` is given it); without: the chip alone (board mode,
    real time, a DTR reset when the port opens, as a Uno)."""

    flash = _flash_file(flash_file)
    if model is not None:
        arm = EmulatedArm(model, flash)
        _EMULATED_PTYS.add(arm.pty)
        try:
            if on_start is not None:
                on_start(arm)
            yield arm.pty
        finally:
            _EMULATED_PTYS.discard(arm.pty)
            arm.close()
        return
    with SimavrRig(board=True, flash_file=flash,
                   options=RigOptions(realtime=True, reset_on_open=True)) as rig:
        _EMULATED_PTYS.add(rig.pty)
        try:
            yield rig.pty
        finally:
            _EMULATED_PTYS.discard(rig.pty)


@contextmanager
def board_port(port: str | None, ports: list | None = None, model: ArmModel | None = None,
               on_emulated: Callable[[EmulatedArm], None] | None = None) -> Iterator[str]:
    """Resolve ``--port``: a path as given, ``emulated``, or the default (see module doc).
    ``model``: the emulated board runs with this arm at its pins (None: the chip alone);
    ``on_emulated`` is given the :class:`EmulatedArm` once it runs."""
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
        if not emulated_flash_file().is_file():
            raise ArmloopError("no board found (no Arduino, CH340, FTDI or CP210x USB serial "
                               "port): connect one and pass --port PORT, or flash the "
                               "emulated Uno with `armloop flash ARM.toml` and pass "
                               "--port emulated")
    with emulated_board(model=model, on_start=on_emulated) as pty:
        yield pty
