"""The pre-start streamability check (host/link/streamability.py, the simulation of
codegen/streaming.py): a move the queue and a clean line cannot keep fed is refused, with
the piece, its length, the queue depth and the fix; the figures are checked by hand on a
small case, with the frames' sizes from the link's own messages."""

from __future__ import annotations

import pytest

from armloop.codegen.firmware_build import tick_cycles_estimate
from armloop.codegen.pieces_fixed import FixedPiece
from armloop.codegen.streaming import (
    WORST_ROUND_TRIP_S,
    streamability,
)
from armloop.host.link import session
from armloop.host.link.messages import (
    BITS_PER_BYTE,
    Credits,
    Joints,
    Status,
    piece_messages,
    wire_size,
)
from armloop.host.link.streamability import UnstreamableMoveError, check_streamable


def hold(k: int, ticks: int) -> FixedPiece:
    """A degree-0 piece of two joints (one 34-byte frame)."""
    return FixedPiece(start_tick=k, ticks=ticks, degree=0, diffs=((0,), (0,)))


def test_the_round_trip_is_a_usb_adapters():
    # the adapter's latency timer, the next USB frame, the streamer's own poll period
    assert WORST_ROUND_TRIP_S == pytest.approx(0.016 + 0.001 + 0.002)
    assert session.POLL_S == 0.002


def test_a_move_the_queue_holds_needs_nothing_from_the_link():
    s = streamability([hold(0, 1), hold(1, 1)], depth=2, rate_hz=1000.0)
    assert s.ok and s.worst is None and s.slack_s == (None, None)


def test_slack_by_hand():
    """Depth 2 at 200 Hz: piece 2's slot frees at the tick that ends piece 0 (tick 9) and
    piece 2 is needed by the tick that ends piece 1 (tick 9 + n1): it gets n1 ticks for the
    CREDITS (behind a JOINTS and a STATUS), the round trip, its own frame and the board's
    check (one tick behind, then its two joints at its first and last states: degree 0)."""
    pieces = [hold(0, 10), hold(10, 8), hold(18, 10)]
    byte_s = BITS_PER_BYTE / 250000
    report = (wire_size(Joints(0, 0, ((0, 0, 0),) * 2)) + wire_size(Status(0, 0, 0, 0, 0))
              + wire_size(Credits(0, 0))) * byte_s
    frame = sum(wire_size(m) for m in piece_messages(pieces[2], last=True)) * byte_s
    # 1,900 cycles a joint-state beside the 2-joint tick's estimate in a 200 Hz period
    check = 1 / 200 + 2 * 2 * 1900 / (16e6 * (1 - tick_cycles_estimate(2) * 200 / 16e6))
    s = streamability(pieces, depth=2, rate_hz=200.0)
    want = 17 / 200 - (9 / 200 + report + WORST_ROUND_TRIP_S + frame + check)
    assert s.worst == 2 and s.slack_s[2] == pytest.approx(want)
    assert s.ok  # 40 ms cover about 35 ms


def test_a_sliver_on_a_two_slot_queue_is_refused_with_the_piece_and_the_fix():
    pieces = [hold(0, 40), hold(40, 4), hold(44, 40)]  # 4 ticks at 1 kHz: 4 ms
    with pytest.raises(UnstreamableMoveError) as exc:
        check_streamable(pieces, depth=2, rate_hz=1000.0)
    text = str(exc.value)
    assert "with a 2-slot queue the slot for piece 3 of 3 frees only 4 ticks (4.0 ms at " \
           "1000 Hz, piece 2) before the board needs it" in text
    assert "19 ms round trip" in text and "250000 baud" in text and "short by" in text
    assert "Fix: stream pieces of at least " in text and "fixed_pieces" in text
    assert "plan the move with longer pieces" in text
    # the same pieces with a deeper queue: the slot is free for two pieces' time
    assert check_streamable(pieces + [hold(84, 40)], depth=3, rate_hz=1000.0).ok


def test_the_wire_backs_up_behind_short_pieces():
    """Many pieces each just long enough alone: at a low baud rate their frames queue on
    the wire and the late ones miss their slot."""
    pieces = [hold(10 * k, 10) for k in range(40)]
    assert streamability(pieces, 2, 200.0, baud=250000).ok
    s = streamability(pieces, 2, 200.0, baud=9600)
    assert not s.ok and s.min_slack_s < 0


def test_a_one_slot_queue_streams_only_one_piece():
    assert check_streamable([hold(0, 100)], depth=1, rate_hz=200.0).ok
    with pytest.raises(UnstreamableMoveError, match="a 1-slot queue must hold piece 2"):
        check_streamable([hold(0, 100), hold(100, 100)], depth=1, rate_hz=200.0)
