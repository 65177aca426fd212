"""Whether a move can be streamed without an underrun on a clean line, checked before START.

The simulation is the planner's own (``armloop.codegen.streaming.streamability``): the
board's queue of ``depth`` pieces, the ``CREDITS`` report of a freed slot behind one
telemetry report, the round trip of a USB serial adapter
(``armloop.codegen.streaming.WORST_ROUND_TRIP_S``: its 16 ms latency timer, the next 1 ms
USB frame, the streamer's 2 ms poll), the ``PIECE`` frames at the port's baud rate and
the board's envelope check of each piece. Every move armloop plans passes it by
construction (the planner accepts a merged move only if it does); :func:`check_streamable`
refuses any other move that would underrun, naming the late piece, the short pieces
before it, the time missing and the fixes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from armloop.codegen.streaming import (
    BAUD,
    WORST_ROUND_TRIP_S,
    Streamability,
    StreamingError,
    min_piece_ticks,
    streamability,
)
from armloop.host.model.errors import ArmloopError

if TYPE_CHECKING:
    from armloop.codegen.pieces_fixed import FixedPiece


class UnstreamableMoveError(ArmloopError):
    """A move the board's queue and the link cannot keep fed: it would underrun."""


def check_streamable(pieces: Sequence[FixedPiece], depth: int, rate_hz: float,
                     baud: int = BAUD, round_trip_s: float = WORST_ROUND_TRIP_S,
                     held: bool = False) -> Streamability:
    """:func:`streamability`, raising :class:`UnstreamableMoveError` for a move that would
    underrun (``held``: the board keeps frames arriving during a check,
    ``armloop.codegen.streaming.holds_frames``): it names the late piece, the short
    pieces before it, the queue depth, the time missing and the fixes."""
    s = streamability(pieces, depth, rate_hz, baud, round_trip_s, held)
    if s.ok:
        return s
    i = s.worst
    assert i is not None
    short = range(i - depth + 1, i)
    ticks = sum(pieces[k].ticks for k in short)
    if depth == 1:
        where = (f"a 1-slot queue must hold piece {i + 1} of {len(pieces)} before piece {i} "
                 f"ends, but the slot frees only then")
    else:
        names = (f"piece {short[0] + 1}" if len(short) == 1 else
                 f"pieces {short[0] + 1}-{short[-1] + 1}")
        where = (f"with a {depth}-slot queue the slot for piece {i + 1} of {len(pieces)} frees "
                 f"only {ticks} ticks ({1e3 * ticks / rate_hz:.1f} ms at {rate_hz:g} Hz, "
                 f"{names}) before the board needs it")
    n_joints = len(pieces[0].diffs)
    try:
        need = min_piece_ticks(depth, rate_hz, n_joints, held)
        aim = (f"pieces of at least {need} ticks, which armloop's planner makes "
               f"(armloop.host.link.streamer.fixed_pieces merges short pieces and splits "
               f"long ones)")
    except StreamingError as exc:
        aim = f"fewer pieces than the queue holds ({exc})"
    raise UnstreamableMoveError(
        f"the move cannot be streamed without an underrun: {where}, and the credits report, "
        f"a {1e3 * round_trip_s:.0f} ms round trip (a USB serial adapter's), the piece's "
        f"frames at {baud} baud and the board's check of it take "
        f"{1e3 * (ticks / rate_hz - (s.min_slack_s or 0.0)):.1f} ms"
        f" (short by {-1e3 * (s.min_slack_s or 0.0):.1f} ms). Fix: stream {aim}; plan the "
        f"move with longer pieces (fewer or farther-apart waypoints, a coarser planned CSV), "
        f"a lower control rate, or a board with a deeper piece queue")
