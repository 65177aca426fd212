"""A fault-injection proxy for the serial link: a bad cable between host and board.

:class:`FaultProxy` opens the board's port (a pty slave such as the native board's or
the emulated Uno's) and offers a new pty whose slave (:attr:`FaultProxy.port`) the host
opens instead. Bytes are forwarded both ways; in each direction, independently and
with a fixed-seed RNG, each byte may be dropped, corrupted (XOR with a random non-zero
value), duplicated, or delayed (the stream stalls behind it for ``delay_s``, so order
is kept, as on a real line whose adapter buffers). :meth:`FaultProxy.pull_cable` —
or ``cut_at_s`` after the start, or ``cut_after_start_s`` after the host's first
``START`` frame went through — stops all forwarding for good, as pulling the cable;
``worse`` faults replace both directions' ``worse_after_start_s`` after that ``START``
(a cable that gets worse mid-move).

Rates are probabilities per byte; the counters (:attr:`FaultProxy.counts`) say what
was done to each direction.
"""

from __future__ import annotations

import os
import random
import select
import termios
import threading
import time
import tty
from dataclasses import dataclass, field

from armloop.host.link.framing import FrameDecoder
from armloop.host.link.messages import MsgType
from armloop.host.model.errors import ArmloopError


@dataclass(frozen=True)
class Faults:
    """Per-byte probabilities for one direction, and the stall length of a delay (s)."""

    drop: float = 0.0
    corrupt: float = 0.0
    duplicate: float = 0.0
    delay: float = 0.0
    delay_s: float = 0.02

    def __post_init__(self) -> None:
        for name in ("drop", "corrupt", "duplicate", "delay"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ArmloopError(f"fault rate {name} must be within 0..1, got {v}")
        if self.delay_s < 0:
            raise ArmloopError(f"delay_s must be >= 0, got {self.delay_s}")


@dataclass
class DirectionCounts:
    forwarded: int = 0
    dropped: int = 0
    corrupted: int = 0
    duplicated: int = 0
    delayed: int = 0
    cut: int = 0  # bytes lost after the cable was pulled


class _Direction:
    """One direction's fault model: turns incoming bytes into the bytes to deliver."""

    def __init__(self, faults: Faults, seed: int) -> None:
        self.f = faults
        self.rng = random.Random(seed)
        self.counts = DirectionCounts()
        self.backlog = bytearray()
        self.hold_from: int | None = None  # index of the stalled byte in the backlog
        self.stall_until = 0.0

    def mangle(self, data: bytes, now: float) -> None:
        """Apply this direction's faults to ``data`` and queue what survives."""
        f, rng, c = self.f, self.rng, self.counts
        for b in data:
            r = rng.random()
            if r < f.drop:
                c.dropped += 1
                continue
            r -= f.drop
            if r < f.corrupt:
                b ^= rng.randrange(1, 256)
                c.corrupted += 1
            elif r < f.corrupt + f.duplicate:
                self.backlog.append(b)
                c.duplicated += 1
            elif r < f.corrupt + f.duplicate + f.delay:
                c.delayed += 1
                if self.hold_from is None:  # this byte and all behind it wait
                    self.hold_from = len(self.backlog)
                    self.stall_until = now + f.delay_s
            self.backlog.append(b)

    def ready(self, now: float) -> bytes:
        """Bytes that may be delivered now (those before a stalled byte, during a stall)."""
        if self.hold_from is not None and now < self.stall_until:
            out = bytes(self.backlog[:self.hold_from])
            del self.backlog[:self.hold_from]
            self.hold_from = 0
            return out
        self.hold_from = None
        out = bytes(self.backlog)
        self.backlog.clear()
        return out


def _open_raw(path: str) -> int:
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as exc:
        raise ArmloopError(f"fault proxy: cannot open {path}: {exc}") from None
    try:
        tty.setraw(fd)
    except termios.error:
        pass  # not a terminal (a pipe or socket in tests): nothing to configure
    return fd


@dataclass
class FaultProxy:
    """Forward bytes between a new pty (:attr:`port`, the host's side) and ``board_port``.

    ``to_board`` / ``to_host``: the faults of each direction; ``seed``: the RNG seed
    (each direction derives its own). Use as a context manager, or :meth:`start` and
    :meth:`close`.
    """

    board_port: str
    to_board: Faults = field(default_factory=Faults)
    to_host: Faults = field(default_factory=Faults)
    seed: int = 1
    cut_at_s: float | None = None
    cut_after_start_s: float | None = None
    worse: Faults | None = None
    worse_after_start_s: float = 0.0

    def __post_init__(self) -> None:
        self._down = _Direction(self.to_board, self.seed * 2 + 1)
        self._up = _Direction(self.to_host, self.seed * 2 + 2)
        self._cut = threading.Event()
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self._watch = FrameDecoder()
        self._start_seen: float | None = None
        self.port = ""
        self.cut_time: float | None = None

    @property
    def counts(self) -> dict[str, DirectionCounts]:
        return {"to_board": self._down.counts, "to_host": self._up.counts}

    def start(self) -> FaultProxy:
        self._board = _open_raw(self.board_port)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self._master)
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="fault-proxy", daemon=True)
        self._thread.start()
        return self

    def pull_cable(self) -> None:
        """Stop forwarding in both directions, for good."""
        if not self._cut.is_set():
            self.cut_time = time.monotonic() - self._t0
            self._cut.set()

    @property
    def cable_pulled(self) -> bool:
        return self._cut.is_set()

    def close(self) -> None:
        self._halt.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for fd in (getattr(self, "_board", None), getattr(self, "_master", None),
                   getattr(self, "_slave", None)):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass

    def __enter__(self) -> FaultProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _watch_start(self, data: bytes, now: float) -> None:
        if (self.cut_after_start_s is None and self.worse is None) or self._start_seen is not None:
            return
        for frame in self._watch.feed(data):
            if frame.header.type == MsgType.START:
                self._start_seen = now
                return

    def _run(self) -> None:
        pairs = ((self._master, self._board, self._down), (self._board, self._master, self._up))
        while not self._halt.is_set():
            try:
                r, _, _ = select.select([self._master, self._board], [], [], 0.001)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            t = now - self._t0
            if self.cut_at_s is not None and t >= self.cut_at_s:
                self.pull_cable()
            if (self._start_seen is not None and self.cut_after_start_s is not None
                    and now - self._start_seen >= self.cut_after_start_s):
                self.pull_cable()
            if (self._start_seen is not None and self.worse is not None
                    and now - self._start_seen >= self.worse_after_start_s):
                self._down.f = self._up.f = self.worse
            for src, dst, d in pairs:
                if src in r:
                    try:
                        data = os.read(src, 4096)
                    except (BlockingIOError, InterruptedError):
                        data = b""
                    except OSError:  # the other side closed (EIO on a pty)
                        data = b""
                        time.sleep(0.005)
                    if data and self._cut.is_set():
                        d.counts.cut += len(data)
                        data = b""
                    if data:
                        if d is self._down:
                            self._watch_start(data, now)
                        d.mangle(data, now)
                out = d.ready(now)
                if out and not self._cut.is_set():
                    self._write_all(dst, out)
                    d.counts.forwarded += len(out)
                elif out:
                    d.counts.cut += len(out)

    def _write_all(self, fd: int, data: bytes) -> None:
        view = memoryview(data)
        while view and not self._halt.is_set():
            try:
                n = os.write(fd, view)
                view = view[n:]
            except BlockingIOError:
                select.select([], [fd], [], 0.01)
            except OSError:
                return  # the reader went away: the bytes are lost, as on a cut line
