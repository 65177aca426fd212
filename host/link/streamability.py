"""Whether a move can be streamed without an underrun on a clean line, checked before START.

The board's queue holds ``depth`` pieces, the running one included. When a piece ends the
tick frees its slot and the board reports it (``CREDITS``); the host then sends the piece
that takes the slot, and it must be committed before the tick that ends the piece before
it. So the slot of piece *i* (*i* ≥ depth) is free for the run time of pieces
*i*−depth+1 … *i*−1 only, and in that time the report must reach the host and the piece's
frames the board. :func:`check_streamable` steps through the move piece by piece — bytes
on each direction of the wire at the baud rate, a worst-case round trip, the host's wire
busy with earlier pieces — and says, for the first piece that would come late, which
pieces are too short, by how much, and what fixes it.

The round trip (:data:`WORST_ROUND_TRIP_S`) is that of a USB serial adapter at its
defaults: the FTDI latency timer holds a short board→host frame up to 16 ms, a host→board
frame waits for the next 1 ms USB frame, and the host's streamer reads its port every
``POLL_S`` (2 ms). Wire times come on top of it: the board's ``CREDITS`` may queue behind
one telemetry report (``JOINTS`` frames and a ``STATUS``), and the piece's ``PIECE`` frames
take ``bytes · 10 / baud`` s each way (8N1). The board's own envelope check of a piece is
not counted: natively it takes microseconds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from armloop.host.link.messages import (
    BAUD,
    BITS_PER_BYTE,
    Credits,
    Joints,
    Status,
    piece_messages,
    wire_size,
)
from armloop.host.model.errors import ArmloopError

if TYPE_CHECKING:
    from armloop.codegen.pieces_fixed import FixedPiece

#: FTDI's default latency timer: a short board→host frame may wait this long (s).
ADAPTER_LATENCY_S = 0.016
#: A host→board frame waits for the next USB full-speed frame (s).
USB_FRAME_S = 0.001
#: The streamer's read period (armloop.host.link.session.POLL_S), s.
HOST_POLL_S = 0.002
#: The round trip a clean line may take besides the wire times (s).
WORST_ROUND_TRIP_S = ADAPTER_LATENCY_S + USB_FRAME_S + HOST_POLL_S


class UnstreamableMoveError(ArmloopError):
    """A move the board's queue and the link cannot keep fed: it would underrun."""


@dataclass(frozen=True)
class Streamability:
    """The check's figures: ``slack_s[i]`` is how long before its deadline piece *i*'s
    last frame reaches the board (s; None for the pieces queued before START),
    ``worst`` the piece of the least slack (None: the whole move fits the queue)."""

    pieces: int
    depth: int
    rate_hz: float
    baud: int
    round_trip_s: float
    slack_s: tuple[float | None, ...]
    worst: int | None

    @property
    def ok(self) -> bool:
        return self.worst is None or (self.slack_s[self.worst] or 0.0) >= 0.0

    @property
    def min_slack_s(self) -> float | None:
        return None if self.worst is None else self.slack_s[self.worst]


def _telemetry_backlog(n_joints: int) -> int:
    """Wire bytes that may be ahead of a CREDITS in the board's transmit ring: one JOINTS
    report (as many frames as the joints need) and one STATUS."""
    frames, first = 0, 0
    while first < n_joints:
        k = min(Joints.MAX, n_joints - first)
        frames += wire_size(Joints(0, first, ((0, 0, 0),) * k))
        first += k
    return frames + wire_size(Status(0, 0, 0, 0, 0))


def streamability(pieces: Sequence[FixedPiece], depth: int, rate_hz: float,
                  baud: int = BAUD, round_trip_s: float = WORST_ROUND_TRIP_S
                  ) -> Streamability:
    """Step the stream of ``pieces`` on a clean line (see the module); time 0 is the tick
    START runs the move at, with the first ``depth`` pieces queued (the streamer starts
    only with the queue full or holding the whole move)."""
    if depth < 1:
        raise ArmloopError(f"a queue of {depth} slots holds no piece")
    byte_s = BITS_PER_BYTE / baud
    n_joints = len(pieces[0].diffs) if pieces else 0
    report_s = (_telemetry_backlog(n_joints) + wire_size(Credits(0, 0))) * byte_s
    ends = []  # run tick of each piece's last output
    total = 0
    for p in pieces:
        total += p.ticks
        ends.append(total - 1)
    slack: list[float | None] = [None] * min(depth, len(pieces))
    wire_free = 0.0
    worst: int | None = None
    for i in range(depth, len(pieces)):
        frames = piece_messages(pieces[i], last=i == len(pieces) - 1)
        send_s = sum(wire_size(m) for m in frames) * byte_s
        freed = ends[i - depth] / rate_hz  # the tick that ends piece i - depth frees it
        sent = max(freed + report_s + round_trip_s, wire_free)
        wire_free = sent + send_s
        deadline = ends[i - 1] / rate_hz  # the tick that ends piece i - 1 needs piece i
        slack.append(deadline - wire_free)
        if worst is None or slack[-1] < slack[worst]:  # type: ignore[operator]
            worst = i
    return Streamability(len(pieces), depth, rate_hz, baud, round_trip_s, tuple(slack), worst)


def check_streamable(pieces: Sequence[FixedPiece], depth: int, rate_hz: float,
                     baud: int = BAUD, round_trip_s: float = WORST_ROUND_TRIP_S
                     ) -> Streamability:
    """:func:`streamability`, raising :class:`UnstreamableMoveError` for a move that would
    underrun: it names the late piece, the short pieces before it, the queue depth, the
    time missing and the fixes."""
    s = streamability(pieces, depth, rate_hz, baud, round_trip_s)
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
    raise UnstreamableMoveError(
        f"the move cannot be streamed without an underrun: {where}, and the credits report, "
        f"a {1e3 * round_trip_s:.0f} ms round trip (a USB serial adapter's) and the piece's "
        f"frames at {baud} baud take {1e3 * (ticks / rate_hz - (s.min_slack_s or 0.0)):.1f} ms"
        f" (short by {-1e3 * (s.min_slack_s or 0.0):.1f} ms). Fix: plan the move with longer "
        f"pieces (fewer or farther-apart waypoints, a coarser planned CSV), a lower control "
        f"rate, or a board with a deeper piece queue")
