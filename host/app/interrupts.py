"""Ctrl-C as a count instead of an exception, while a move runs.

A ``KeyboardInterrupt`` raised wherever the main thread happens to be (half-way through
writing a frame, inside the transport's bookkeeping) would leave the link in a state
nobody can reason about. :class:`InterruptCounter` replaces the SIGINT handler for the
time of a ``with`` block: each Ctrl-C adds one, and the streamer looks at the count
between two polls of the link (:func:`armloop.host.link.streamer.stream_move`).
"""

from __future__ import annotations

import signal
import threading
from typing import Any


class InterruptCounter:
    """Counts SIGINTs while installed (``with``); calling it returns the count.

    Outside the main thread (where no signal handler can be set) it installs nothing and
    counts nothing: Ctrl-C then stays a ``KeyboardInterrupt``.
    """

    def __init__(self) -> None:
        self.count = 0
        self._previous: Any = None
        self._installed = False

    def __call__(self) -> int:
        return self.count

    def _handler(self, signum: int, frame: Any) -> None:
        self.count += 1

    def __enter__(self) -> InterruptCounter:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
            self._installed = True
        return self

    def __exit__(self, *exc: object) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)
            self._installed = False
