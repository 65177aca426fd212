"""The transport alone (host/link/transport.py): fed messages and times, no port, no clock.

Every expected frame, event, counter and timeout is exact: the transport does no I/O,
so each test says what goes out at which time.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from armloop.host.link.errors import LinkError
from armloop.host.link.framing import FLAG_RETX, decode_frame
from armloop.host.link.messages import (
    RTO_INITIAL_S,
    RTO_MAX_S,
    RTO_MIN_S,
    WINDOW,
    Ack,
    AckStatus,
    Credits,
    Nak,
    NakReason,
    PieceMessage,
    Start,
    State,
    Status,
    TelemetryRate,
    decode_message,
)
from armloop.host.link.transport import (
    CREDIT_PROBE_S,
    LOSS_FOR_COPIES,
    Acked,
    GaveUp,
    NoSession,
    Refused,
    RtoEstimator,
    Transport,
)


def wire(frames):
    """(seq, RETX flag, message) of each encoded frame."""
    out = []
    for f in frames:
        fr = decode_frame(f)
        out.append((fr.header.seq, bool(fr.header.flags & FLAG_RETX), decode_message(fr)))
    return out


def seqs(frames):
    return [(seq, retx) for seq, retx, _ in wire(frames)]


def acked_ns(events):
    assert all(isinstance(e, Acked) for e in events)
    return [e.entry.n for e in events]


def piece(k: int) -> PieceMessage:
    return PieceMessage(start_tick=10 * k, ticks=10, degree=0, joint_first=0, diffs=((k,),))


def fast_transport(**kw) -> Transport:
    """A transport whose RTO sits on its 25 ms floor (one 1 ms round trip sampled)."""
    t = Transport(**kw)
    t.reset(credits=4)
    t.queue(TelemetryRate(1, 1))
    t.transmit(0.0)
    assert acked_ns(t.receive(Ack(1, 4), 0.001)) == [1]
    assert (t.rto.srtt, t.rto.rttvar) == (0.001, 0.0005)
    assert t.rto.rto == RTO_MIN_S
    return t


# -- the window ------------------------------------------------------------------------


def test_window_full_refuses_a_ninth_frame_until_an_ack():
    t = Transport()
    t.reset(credits=4)
    ns = [t.queue(TelemetryRate(k, k)) for k in range(WINDOW)]
    assert ns == [1, 2, 3, 4, 5, 6, 7, 8]
    assert t.transmit(0.0) and t.in_flight == WINDOW == 8
    assert not t.can_send(False) and not t.can_send(True)
    with pytest.raises(LinkError, match="window full"):
        t.queue(Start())
    assert acked_ns(t.receive(Ack(3, 4), 0.010)) == [1, 2, 3]
    assert t.in_flight == 5 and t.can_send(False)
    assert t.queue(Start()) == 9
    assert seqs(t.transmit(0.011)) == [(9, False)]
    assert t.stats.sequenced_sent == 9 and t.stats.acks == 1


def test_unsequenced_messages_are_refused():
    with pytest.raises(ValueError, match="Ack is not a sequenced message"):
        Transport().queue(Ack(1, 1))


def test_frames_go_out_once_in_order_with_their_sequence_numbers():
    t = Transport()
    t.reset(credits=4)
    t.queue(piece(0), "PIECE 1", opens_slot=True)
    t.queue(Start())
    sent = wire(t.transmit(0.5))
    assert sent == [(1, False, piece(0)), (2, False, Start())]
    assert t.transmit(0.6) == []  # nothing due until an RTO passes
    assert [(e.n, e.label, e.sent, e.first_sent) for e in t.window] == [
        (1, "PIECE 1", 1, 0.5), (2, "START", 1, 0.5)]


# -- the adaptive timeout --------------------------------------------------------------


def test_rto_floor_is_25_ms_and_backoff_doubles_up_to_250_ms():
    r = RtoEstimator()
    assert r.rto == RTO_INITIAL_S == 0.1
    for _ in range(50):
        r.sample(0.0005)
    assert r.rto == RTO_MIN_S == 0.025
    steps = []
    for _ in range(5):
        r.backoff()
        steps.append(r.rto)
    assert steps == [0.05, 0.1, 0.2, RTO_MAX_S, RTO_MAX_S] and RTO_MAX_S == 0.25
    assert r.backoffs == 4  # the fifth backoff is past the ceiling: not counted
    r.sample(0.0005)
    assert r.backoffs == 0 and r.rto == 0.025


def test_timeout_retransmits_with_backoff_from_the_floor():
    t = fast_transport()
    t.queue(Start())
    assert seqs(t.transmit(1.0)) == [(2, False)]
    assert t.service(1.024) == ([], [])  # 24 ms: under the 25 ms floor
    frames, events = t.service(1.026)
    assert seqs(frames) == [(2, True)] and events == []
    assert t.rto.rto == 0.05 and t.stats.timeouts == 1 and t.stats.retransmissions == 1
    assert t.service(1.075) == ([], [])  # 49 ms after the retransmission
    assert seqs(t.service(1.077)[0]) == [(2, True)]
    assert t.rto.rto == 0.1
    # Karn: the ACK of a retransmitted frame is no sample, but ends the backoff.
    assert acked_ns(t.receive(Ack(2, 4), 1.080)) == [2]
    assert t.rto.samples == 1 and t.stats.rtt_samples == [0.001]
    assert t.rto.backoffs == 0 and t.rto.rto == 0.025


def test_timeout_goes_back_n_from_the_oldest_frame():
    t = fast_transport()
    for k in range(3):
        t.queue(TelemetryRate(k, k))
    t.transmit(1.0)
    assert seqs(t.service(1.030)[0]) == [(2, True), (3, True), (4, True)]
    assert [e.timeouts for e in t.window] == [1, 0, 0]


def test_a_frame_timed_out_past_the_retry_limit_gives_up():
    t = fast_transport(retry_limit=2)
    t.queue(Start(), "START")
    t.transmit(0.0)
    now = 0.0
    for rto in (0.025, 0.05):
        now += rto + 0.001
        assert seqs(t.service(now)[0]) == [(2, True)]
    frames, events = t.service(now + 0.101)
    assert frames == [] and len(events) == 1 and isinstance(events[0], GaveUp)
    assert (events[0].entry.n, events[0].entry.label, events[0].retries) == (2, "START", 2)
    assert t.stats.timeouts == 3 and t.stats.retransmissions == 2


# -- ACK and NAK -----------------------------------------------------------------------


def test_nak_gap_retransmits_from_the_gap():
    t = Transport()
    t.reset(credits=4)
    for k in range(5):
        t.queue(TelemetryRate(k, k))
    t.transmit(0.0)
    events = t.receive(Nak(3, NakReason.GAP, 3), 0.004)
    assert acked_ns(events) == [1, 2]  # everything before `expected` was accepted
    assert t.acked(2) and not t.acked(3) and t.credits == 3
    assert wire(t.transmit(0.005)) == [(3, True, TelemetryRate(2, 2)),
                                       (4, True, TelemetryRate(3, 3)),
                                       (5, True, TelemetryRate(4, 4))]
    assert t.stats.naks == {"GAP": 1} and t.stats.acks == 0
    assert t.stats.retransmissions == 3 and t.stats.timeouts == 0
    assert t.stats.rtt_samples == [0.004]  # seq 2 was sent once: a sample


def test_duplicate_and_stray_acks_change_nothing_but_counters():
    t = Transport()
    t.reset(credits=4)
    for k in range(3):
        t.queue(TelemetryRate(k, k))
    t.transmit(0.0)
    assert acked_ns(t.receive(Ack(2, 3), 0.002)) == [1, 2]
    assert t.receive(Ack(2, 5), 0.003) == []  # the same ACK again: newest credits kept
    assert t.credits == 5
    assert t.receive(Ack(1, 9), 0.004) == []  # an older one: its credits are stale
    assert t.credits == 5
    assert t.receive(Ack(7, 9), 0.005) == []  # never sent
    assert (t.stats.acks, t.stats.duplicate_acks, t.stats.bad_messages) == (4, 2, 1)
    assert t.in_flight == 1 and t.stats.rtt_samples == [0.002]


def test_a_refusal_is_an_event_with_the_frame_and_the_status():
    t = Transport()
    t.reset(credits=4)
    t.queue(piece(0), "PIECE 1/1", opens_slot=True)
    t.transmit(0.0)
    events = t.receive(Ack(1, 4, AckStatus.NOT_AT_START, State.HOLD), 0.003)
    assert len(events) == 1 and isinstance(events[0], Refused)
    ev = events[0]
    assert (ev.entry.label, ev.status, ev.state) == ("PIECE 1/1", AckStatus.NOT_AT_START,
                                                      State.HOLD)
    assert t.in_flight == 0


def test_nak_no_session_is_reported_and_touches_nothing():
    t = Transport()
    t.reset(credits=4)
    t.queue(Start())
    t.transmit(0.0)
    assert t.receive(Nak(1, NakReason.NO_SESSION, 0), 0.003) == [NoSession()]
    assert t.in_flight == 1 and t.credits == 4 and t.transmit(0.004) == []
    assert t.stats.naks == {"NO_SESSION": 1}


# -- credits ---------------------------------------------------------------------------


def test_credits_limit_the_pieces_sent():
    t = Transport()
    t.reset(credits=2)
    for k in range(2):
        assert t.can_send(True)
        t.queue(piece(k), opens_slot=True)
    assert not t.can_send(True) and t.can_send(False)  # START may still go
    assert seqs(t.transmit(0.0)) == [(1, False), (2, False)]
    assert t.free_slots() == 0
    t.queue(piece(2), opens_slot=True)  # past the credits: it waits ...
    t.queue(Start())  # ... and what follows it waits too, to keep the order
    assert t.transmit(0.001) == []
    assert acked_ns(t.receive(Ack(2, 1), 0.010)) == [1, 2]  # one slot free again
    assert wire(t.transmit(0.011)) == [(3, False, piece(2)), (4, False, Start())]
    assert t.free_slots() == 0  # that slot is taken by piece 3, in flight


def test_reports_count_credits_after_the_sequence_they_name():
    """STATUS and CREDITS count, while frames are in flight, from the frame they name on:
    the slots opened by later frames are taken off, and a lost ACK holds nothing up."""
    t = Transport()
    t.reset(credits=2)
    for k in range(2):
        t.queue(piece(k), opens_slot=True)
    t.transmit(0.0)
    status = Status(tick=1, state=State.RUN, fault=0, queue_used=0, credits=2, seq=0)
    assert t.receive(status, 0.001) == []  # before either piece: both may have reached it
    assert t.credits == 2 and t.free_slots() == 0
    t.receive(replace(status, credits=1, seq=1), 0.002)  # after piece 1 (its ACK lost)
    assert t.credits == 1 and t.free_slots() == 0  # piece 2 still takes the other
    t.receive(Credits(seq=2, credits=1), 0.003)  # the tick freed a slot after piece 2
    assert t.free_slots() == 1 and t.can_send(True) and t.stats.credit_reports == 1
    assert acked_ns(t.receive(Ack(1, 0), 0.004)) == [1]  # a late count of an older frame:
    assert t.credits == 1 and t.free_slots() == 1  # the credits stay the newer report's
    t.receive(Credits(seq=7, credits=4), 0.005)  # names a frame never sent: from before
    assert t.credits == 1  # this session (the handshake reads it), not a count of it
    t.queue(piece(2), opens_slot=True)
    assert seqs(t.transmit(0.006)) == [(3, False)]
    assert t.free_slots() == 0


def test_a_report_without_a_frame_sent_a_round_trip_ago_resends_it_at_once():
    t = fast_transport()  # SRTT 1 ms, RTTVAR 0.5 ms: a frame is lost once out 4 ms
    t.queue(piece(0), opens_slot=True)
    t.queue(piece(1), opens_slot=True)
    assert seqs(t.transmit(1.0)) == [(2, False), (3, False)]
    t.receive(Credits(seq=1, credits=4), 1.002)  # too early: the frames may be on their way
    assert t.transmit(1.002) == [] and t.stats.report_retransmits == 0
    t.rto.backoff()
    t.receive(Credits(seq=1, credits=4), 1.005)  # 5 ms later still without frame 2
    assert seqs(t.transmit(1.005)) == [(2, True), (3, True)]  # go back N, long before the RTO
    assert t.stats.report_retransmits == 1 and t.rto.backoffs == 0
    t.receive(Status(tick=9, state=State.RUN, fault=0, queue_used=1, credits=3, seq=2),
              1.006)  # frame 3 was resent 1 ms ago: not yet
    assert t.transmit(1.006) == [] and t.stats.report_retransmits == 1


def test_the_cap_bounds_the_backoff_but_never_goes_below_the_floor():
    r = RtoEstimator()
    for _ in range(50):
        r.sample(0.0005)
    r.cap = 0.06
    for _ in range(5):
        r.backoff()
    assert r.rto == 0.06 and r.backoffs == 2  # 25, 50, then the cap
    r.cap = 0.01
    assert r.rto == RTO_MIN_S  # a queue about to run dry still waits the floor
    r.cap = None
    assert r.rto == 0.1  # the backoffs taken, uncapped again


def test_queue_full_nak_retries_the_refused_piece_after_the_probe_period():
    t = Transport()
    t.reset(credits=2)
    t.queue(piece(0), opens_slot=True)
    t.queue(piece(1), opens_slot=True)
    t.transmit(0.0)
    assert acked_ns(t.receive(Nak(2, NakReason.QUEUE_FULL, 0), 0.003)) == [1]
    assert t.free_slots() == 0 and t.stats.naks == {"QUEUE_FULL": 1}
    assert t.transmit(0.010) == []  # no credit: wait
    assert seqs(t.transmit(CREDIT_PROBE_S + 0.001)) == [(2, True)]  # probe the board


def test_a_lossy_line_sends_copies_and_a_clean_one_does_not():
    """The board's receive counters in STATUS give the share of bad frames; above 5 % each
    sequenced frame goes out in copies back to back, as many as make losing them all
    less likely than 10 %, at most max_copies; a clean line brings it back to one."""
    t = Transport()
    t.reset(credits=4)

    def status(ok, bad_crc, seq=0):
        return Status(tick=1, state=State.HOLD, fault=0, queue_used=0, credits=4,
                      rx_ok=ok, rx_bad_crc=bad_crc, seq=seq)

    t.receive(status(65530, 10), 0.0)  # the first counts: a reference only
    assert t.line_loss == 0.0 and t.copies() == 1
    t.receive(status(4, 30), 0.1)  # 10 good (wrapping), 20 bad frames since
    assert t.line_loss == pytest.approx(20 / 30 * 30 / 50)  # EWMA weight 30 of 50 frames
    assert t.copies() == 3  # 0.4 ** 2 > 0.1 >= 0.4 ** 3
    t.queue(piece(0), opens_slot=True)
    assert seqs(t.transmit(0.2)) == [(1, False)] * 3
    assert t.stats.copies_sent == 2 and t.stats.sequenced_sent == 1
    t.max_copies = 2  # the streamer's bound: half the line for the move
    t.queue(piece(1), opens_slot=True)
    assert seqs(t.transmit(0.3)) == [(2, False)] * 2
    t.receive(status(104, 30), 0.4)  # 100 frames, none bad
    assert t.line_loss < LOSS_FOR_COPIES and t.copies() == 1


def test_a_frame_under_the_boards_check_is_not_resent():
    """ACK(CHECKING) for frame 1: frames before it accepted, no timeout while it is checked
    (CHECK_RTO_S, not the RTO), and the final ACK after the check takes no RTT sample."""
    from armloop.host.link.messages import Ack, AckStatus, State, TelemetryRate
    from armloop.host.link.transport import CHECK_RTO_S, Transport

    t = Transport(credits=4)
    n = t.queue(TelemetryRate(1, 1))
    assert t.transmit(0.0)
    assert t.receive(Ack(n, 4, AckStatus.CHECKING, State.HOLD), 0.002) == []
    assert t.window[0].checking and t.rto.samples == 1
    t.check_timeouts(0.9 * CHECK_RTO_S)
    assert t.stats.timeouts == 0 and t.transmit(0.9 * CHECK_RTO_S) == []
    events = t.receive(Ack(n, 4, AckStatus.OK, State.HOLD), 0.3)
    assert len(events) == 1 and t.in_flight == 0 and t.rto.samples == 1
