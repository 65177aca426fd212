"""Opening the board's serial port: for one process at a time, and without a reset if asked.

:func:`open_port` opens a port with pyserial (8N1) under an exclusive lock where pyserial
supports one (POSIX: ``flock(LOCK_EX | LOCK_NB)``), so two programs never read the same
board's bytes. A port another process holds is refused with :class:`PortInUseError`,
"PORT is in use by PID N (COMMAND)": :func:`port_holders` finds the holder by the links
in ``/proc/*/fd`` to the port's device (a symlink or a pty path resolves to the same
device number), preferring the descriptor that carries the lock. On Linux the lock is
looked up in ``/proc/locks`` before the port is opened at all: opening it would raise
DTR, and the emulated Uno resets at every open as an Uno does.

``no_reset``: the Uno resets whenever DTR is raised. On Windows DTR and RTS are kept low
from the start (set before the port opens). On Linux and macOS the kernel raises DTR at
every open, whatever the program asks afterwards; what can be avoided is the drop at
close (the ``HUPCL`` flag), so the port keeps DTR raised and the *next* open makes no
edge and no reset. Lowering DTR after the open, as on Windows, would make one at every
open. docs/serial-port.md says more, and how to disable the auto-reset in hardware.
"""

from __future__ import annotations

import errno
import os
import stat
import termios
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import serial

from armloop.host.link.errors import LinkError

#: Where the kernel lists processes and their locks (Linux); tests point it elsewhere.
PROC = Path("/proc")
#: pyserial's exclusive lock is flock(), POSIX only.
EXCLUSIVE_SUPPORTED = os.name == "posix"
#: On Windows DTR/RTS can be kept low from the open on; on POSIX the kernel raises them.
DTR_BEFORE_OPEN = os.name == "nt"


class PortInUseError(LinkError):
    """Another process holds the port: ``who`` says "PORT is in use by PID N (COMMAND)",
    ``holders`` is what :func:`port_holders` found."""

    def __init__(self, who: str, holders: list[Holder]) -> None:
        self.who = who
        self.holders = holders
        super().__init__(f"{who}: stop it, or wait for it to finish")


@dataclass(frozen=True)
class Holder:
    """A process with the port open: ``pid``, its command line, whether it holds the lock."""

    pid: int
    command: str
    locked: bool

    def describe(self) -> str:
        return f"PID {self.pid} ({self.command})"


def _device(port: str) -> os.stat_result | None:
    try:
        st = os.stat(os.path.realpath(port))
    except OSError:
        return None
    return st if stat.S_ISCHR(st.st_mode) else None


def _command(pid: int) -> str:
    """A short command line of ``pid``: the program (or the script an interpreter runs) by
    its file name, then the arguments."""
    try:
        argv = (PROC / str(pid) / "cmdline").read_bytes().split(b"\0")
        args = [a.decode(errors="replace") for a in argv if a]
    except OSError:
        args = []
    if not args:
        try:
            return (PROC / str(pid) / "comm").read_text().strip() or "?"
        except OSError:
            return "?"
    if Path(args[0]).name.startswith("python") and len(args) > 1:
        args = args[1:]
        if args[0] == "-m" and len(args) > 1:
            args = args[1:]
    text = " ".join([Path(args[0]).name, *args[1:]])
    return text if len(text) <= 80 else text[:77] + "..."


def _fd_locked(pid: str, fd: str) -> bool:
    try:
        info = (PROC / pid / "fdinfo" / fd).read_text()
    except OSError:
        return False
    return any(line.startswith("lock:") and "FLOCK" in line for line in info.splitlines())


def port_holders(port: str, exclude_self: bool = False) -> list[Holder]:
    """The processes that have ``port``'s device open (from ``/proc/*/fd``), lock holders
    first; empty where there is no ``/proc`` or the port is not a device."""
    dev = _device(port)
    if dev is None or not PROC.is_dir():
        return []
    found: dict[int, bool] = {}
    me = os.getpid()
    for proc in PROC.iterdir():
        if not proc.name.isdigit() or (exclude_self and int(proc.name) == me):
            continue
        try:
            fds = list((proc / "fd").iterdir())
        except OSError:
            continue  # gone, or not ours to look at
        for fd in fds:
            try:
                st = os.stat(fd)
            except OSError:
                continue
            if stat.S_ISCHR(st.st_mode) and st.st_rdev == dev.st_rdev:
                pid = int(proc.name)
                found[pid] = found.get(pid, False) or _fd_locked(proc.name, fd.name)
    holders = [Holder(pid, _command(pid), locked) for pid, locked in found.items()]
    return sorted(holders, key=lambda h: (not h.locked, h.pid))


def _lock_pids(port: str) -> list[int]:
    """PIDs of the flock() locks on ``port``'s device node (``/proc/locks``), if any."""
    dev = _device(port)
    if dev is None:
        return []
    try:
        lines = (PROC / "locks").read_text().splitlines()
    except OSError:
        return []
    node = f"{os.major(dev.st_dev):02x}:{os.minor(dev.st_dev):02x}:{dev.st_ino}"
    pids = []
    for line in lines:
        parts = line.split()
        # "1: FLOCK  ADVISORY  WRITE 1234 00:1b:3 0 EOF" (blocked waiters start with "->")
        if len(parts) >= 6 and parts[1] == "FLOCK" and parts[5] == node:
            try:
                pids.append(int(parts[4]))
            except ValueError:
                continue
    return pids


def in_use_message(port: str, holders: list[Holder], lock_pids: Sequence[int] = ()) -> str:
    """``PORT is in use by PID N (COMMAND)``: the lock holders if known, else every holder."""
    locked = [h for h in holders if h.locked]
    if not locked and lock_pids:
        locked = [h for h in holders if h.pid in lock_pids] or [
            Holder(pid, _command(pid), True) for pid in lock_pids]
    shown = locked or holders
    if not shown:
        return f"{port} is in use by another process (it holds the port's lock)"
    return f"{port} is in use by {' and '.join(h.describe() for h in shown)}"


def check_free(port: str) -> None:
    """Raise :class:`PortInUseError` if a process holds ``port``'s lock, without opening it."""
    pids = _lock_pids(port)
    if pids:
        holders = port_holders(port)
        raise PortInUseError(in_use_message(port, holders, pids), holders)


def keep_dtr_on_close(ser: Any) -> bool:
    """Clear ``HUPCL`` on an open POSIX port: closing it then leaves DTR (and the board)
    alone. False where the port has no termios (not a terminal)."""
    fd = getattr(ser, "fd", None)
    if fd is None:
        return False
    try:
        attrs = termios.tcgetattr(fd)
        if attrs[2] & termios.HUPCL:
            attrs[2] &= ~termios.HUPCL
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except termios.error:
        return False
    return True


def open_port(port: str, baud: int, timeout: float, no_reset: bool = False,
              exclusive: bool = True) -> Any:
    """Open ``port`` with pyserial (8N1, ``timeout`` s reads); exclusive unless told not to.

    A port another process holds raises :class:`PortInUseError`; any other failure a clear
    :class:`LinkError`. ``no_reset``: see the module's doc.
    """
    if exclusive:
        check_free(port)
    ser = serial.Serial()
    try:
        ser.port = port
        ser.baudrate = baud
        ser.timeout = timeout
        ser.write_timeout = 2.0
        if exclusive and EXCLUSIVE_SUPPORTED:
            ser.exclusive = True
        if no_reset and DTR_BEFORE_OPEN:
            ser.dtr = False
            ser.rts = False
        ser.open()
    except serial.SerialException as exc:
        if exclusive and exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
            holders = port_holders(port, exclude_self=False)
            raise PortInUseError(in_use_message(port, holders, _lock_pids(port)),
                                 holders) from None
        raise LinkError(f"cannot open serial port {port}: {exc}") from None
    except (OSError, ValueError) as exc:
        raise LinkError(f"cannot open serial port {port}: {exc}") from None
    if no_reset and not DTR_BEFORE_OPEN:
        keep_dtr_on_close(ser)
    return ser
