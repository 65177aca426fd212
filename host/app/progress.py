"""A progress bar for a streamed move, on the terminal.

:meth:`Progress.update` has the signature of the streamer's progress callback
(:data:`armloop.host.link.streamer.ProgressCallback`): pass ``bar.update`` to
``stream_move`` and call :meth:`Progress.close` when the move is over.
"""

from __future__ import annotations

import sys
from typing import Any


class Progress:
    """A one-line progress bar on a terminal; silent when ``stream`` is not a tty."""

    def __init__(self, stream: Any = None, width: int = 30) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.width = width
        self._last = ""

    def update(self, sent: int, total: int, done_ticks: int, ticks: int, state: str) -> None:
        """Show ``sent``/``total`` pieces queued and ``done_ticks``/``ticks`` run."""
        if not self.enabled:
            return
        frac = min(done_ticks / ticks, 1.0) if ticks else 1.0
        bar = "#" * round(frac * self.width)
        line = (f"\r[{bar:<{self.width}}] {100 * frac:5.1f} %  pieces {sent}/{total}  "
                f"{state:<8}")
        if line != self._last:
            self.stream.write(line)
            self.stream.flush()
            self._last = line

    def interject(self, text: str) -> None:
        """Print a line of ``text`` below the bar (ending the bar's line first); the bar
        goes on beneath it."""
        self.close()
        self._last = ""
        self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line (nothing if nothing was shown)."""
        if self.enabled and self._last:
            self.stream.write("\n")
            self.stream.flush()
