"""Reliable delivery of sequenced frames, without I/O (docs/protocol.md, window and credits).

:class:`Transport` keeps the host's side of the board's sequence check: a window of 8
unacknowledged frames with cumulative ACKs, go-back-N from the gap on a ``NAK``, an
adaptive retransmission timeout (:class:`RtoEstimator`, Jacobson/Karels with Karn's
rule, at least 25 ms, its backoff capped by what the caller says the board's queue can
wait) and the board's piece-slot credits, taken from every frame that carries them
(``ACK``, ``NAK``, ``STATUS``, ``CREDITS``), each counted after the sequence number it
names. A ``STATUS`` or ``CREDITS`` that shows the board still waiting for a frame sent a
round trip ago resends it at once (go-back-N from it). It reads no port and no
clock: it is given the board's messages and the time (s),
and returns the encoded frames to write (:meth:`Transport.transmit`,
:meth:`Transport.service`) and what happened (:data:`Event`). The board session
(:mod:`armloop.host.link.session`) does the I/O and turns events into errors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from armloop.host.link.errors import LinkError, code_name
from armloop.host.link.framing import FLAG_RETX, FrameDecoder, Outcome
from armloop.host.link.messages import (
    RETRY_LIMIT,
    RTO_INITIAL_S,
    RTO_MAX_S,
    RTO_MIN_S,
    SEQ_MOD,
    WINDOW,
    Ack,
    AckStatus,
    Credits,
    Message,
    MsgType,
    Nak,
    NakReason,
    State,
    Status,
)

#: While the board's queue is full, a frame it refused is retried this often (s).
CREDIT_PROBE_S = 0.02
#: A report (STATUS, CREDITS) naming a sequence number older than a frame in flight shows
#: the frame lost once the frame has been out this long: a round trip (SRTT) and a margin
#: for its spread (4·RTTVAR, as the RTO), at least this floor (s) — the board's poll of
#: its receive ring and the host's read of the report, which no RTT sample includes.
REPORT_LOSS_FLOOR_S = 0.004
#: Above this fraction of bad frames at the board, sequenced frames go out in copies.
LOSS_FOR_COPIES = 0.05
#: The copies make a frame lost in all of them at most this likely ...
COPIES_MISS = 0.1
#: ... within this many copies (a 66-byte frame at 1 % + 1 % byte faults is lost with
#: p ~ 0.74: four copies arrive with p ~ 0.7, at four times the bytes; the streamer
#: lowers the bound to what half the line carries for the move, ``max_copies``).
MAX_COPIES = 4
#: The loss estimate follows the board's counters over about this many frames.
LOSS_WINDOW_FRAMES = 50
#: A frame the board reported under its envelope check (ACK status CHECKING) is resent
#: only after this long without its ACK (s): the board's link timeout. Its ACK follows the
#: check, which may take a few hundred ms of a busy board's main loop; a report naming it
#: as accepted resends it at once (its ACK was lost).
CHECK_RTO_S = 0.5


@dataclass
class RtoEstimator:
    """Adaptive retransmission timeout (RFC 6298 / Jacobson-Karels), in seconds.

    :meth:`sample` takes one round-trip time of a frame sent only once (Karn);
    :meth:`backoff` doubles the timeout after a timeout, up to ``ceiling``, until the
    next sample. ``rto`` = clamp(SRTT + 4·RTTVAR, floor, ceiling) · 2**backoffs, at most
    ``cap`` (None: no cap; never below ``floor``): the streamer caps the backoff at a
    quarter of the time the board's queue can still run, so a frame gets several tries
    before the queue runs dry — the line is a dedicated cable, so a loss is noise, not
    congestion, and waiting longer only empties the queue.
    """

    floor: float = RTO_MIN_S
    ceiling: float = RTO_MAX_S
    initial: float = RTO_INITIAL_S
    srtt: float | None = None
    rttvar: float = 0.0
    backoffs: int = 0
    samples: int = 0
    cap: float | None = None

    @property
    def limit(self) -> float:
        """The largest timeout allowed now: ``ceiling``, or ``cap`` if lower (>= floor)."""
        return self.ceiling if self.cap is None else max(self.floor, min(self.cap,
                                                                         self.ceiling))

    @property
    def base(self) -> float:
        if self.srtt is None:
            return min(max(self.initial, self.floor), self.limit)
        return min(max(self.srtt + 4.0 * self.rttvar, self.floor), self.limit)

    @property
    def rto(self) -> float:
        return min(self.base * (2.0 ** self.backoffs), self.limit)

    def sample(self, r: float) -> None:
        r = max(float(r), 0.0)
        if self.srtt is None:
            self.srtt, self.rttvar = r, r / 2.0
        else:
            self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - r)
            self.srtt = 0.875 * self.srtt + 0.125 * r
        self.samples += 1
        self.backoffs = 0

    def backoff(self) -> None:
        if self.base * (2.0 ** self.backoffs) < self.limit:
            self.backoffs += 1

    def loss_age(self) -> float:
        """How long a frame must have been out for a report without it to show it lost (s):
        SRTT + 4·RTTVAR, at least :data:`REPORT_LOSS_FLOOR_S`; the initial RTO before any
        sample."""
        if self.srtt is None:
            return self.initial
        return max(self.srtt + 4.0 * self.rttvar, REPORT_LOSS_FLOOR_S)


@dataclass
class LinkStats:
    """Counters of one session (host side)."""

    frames_sent: int = 0
    bytes_sent: int = 0
    sequenced_sent: int = 0
    retransmissions: int = 0
    timeouts: int = 0
    copies_sent: int = 0  # extra copies of sequenced frames on a lossy line
    report_retransmits: int = 0  # go-back-N started by a STATUS/CREDITS without the frame
    credit_reports: int = 0  # CREDITS frames received
    checking_acks: int = 0  # ACK(CHECKING): a frame under the board's envelope check
    naks: dict[str, int] = field(default_factory=dict)
    acks: int = 0
    duplicate_acks: int = 0
    heartbeats_sent: int = 0
    frames_received: int = 0
    bad_messages: int = 0
    board_frames_lost: int = 0
    rtt_samples: list[float] = field(default_factory=list)

    def as_dict(self, decoder: FrameDecoder | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {k: v for k, v in self.__dict__.items() if k != "rtt_samples"}
        if self.rtt_samples:
            s = sorted(self.rtt_samples)
            d["rtt_median_ms"] = 1e3 * s[len(s) // 2]
            d["rtt_max_ms"] = 1e3 * s[-1]
        if decoder is not None:
            d["rx_rejects"] = {o.name.lower(): c for o, c in decoder.counts.items()
                               if o not in (Outcome.OK, Outcome.EMPTY) and c}
        return d


@dataclass
class Outstanding:
    """A sequenced frame the board has not ACKed yet (``n``: unwrapped sequence number)."""

    n: int
    msg: Message
    label: str
    opens_slot: bool
    sent: int = 0  # transmissions so far
    first_sent: float = 0.0
    last_sent: float = 0.0
    timeouts: int = 0
    pending: bool = True  # (re)transmission due
    in_board: bool = False  # may have reached the board's sequence check
    refused: bool = False  # answered NAK(QUEUE_FULL): retried every CREDIT_PROBE_S
    checking: bool = False  # the board reported it under its envelope check (ACK CHECKING)


@dataclass(frozen=True)
class Acked:
    """The board accepted ``entry`` (one event per frame, oldest first)."""

    entry: Outstanding


@dataclass(frozen=True)
class Refused:
    """The board answered ``entry`` with a non-zero ACK ``status``, in board ``state``."""

    entry: Outstanding
    status: int
    state: int


@dataclass(frozen=True)
class NoSession:
    """``NAK(NO_SESSION)``: the board no longer knows the session (it was reset)."""


@dataclass(frozen=True)
class GaveUp:
    """``entry`` timed out more than ``retries`` times: the link is lost."""

    entry: Outstanding
    retries: int


Event = Acked | Refused | NoSession | GaveUp


class Transport:
    """The host's end of the sequenced link, fed messages and time (s), no I/O.

    ``credits`` are the board's free piece slots as of the last count (``reset`` sets
    them from the BANNER's queue depth). ``retry_limit``: timeouts of one frame before
    :class:`GaveUp`. Sequence numbers are unwrapped (1, 2, ...); frames carry them
    modulo ``SEQ_MOD``.
    """

    def __init__(self, retry_limit: int = RETRY_LIMIT, rto: RtoEstimator | None = None,
                 stats: LinkStats | None = None, credits: int = 0) -> None:
        self.retry_limit = retry_limit
        self.rto = rto if rto is not None else RtoEstimator()
        self.stats = stats if stats is not None else LinkStats()
        self.credits = credits
        self._credits_n = 0  # unwrapped seq the credits refer to
        self._next_n = 1
        self._acked_n = 0
        self._window: list[Outstanding] = []
        self.line_loss = 0.0  # fraction of the host's frames the board received bad
        self.max_copies = MAX_COPIES
        self._rx_counts: tuple[int, tuple[int, ...]] | None = None
        self._progress_at = 0.0  # the last ACK that moved the window or reported a check
        # the newest report's seq and time, judged at the next transmit: after every
        # frame read with it (an ACK right behind it shows its frame arrived)
        self._report: tuple[int, float] | None = None
        #: Frames the board keeps behind a PIECE frame under its check (its frame hold);
        #: None: no limit (a board whose check ends in the poll that took the frame).
        self.hold_behind_piece: int | None = None

    def reset(self, credits: int) -> None:
        """Start a new session: sequence 1 next, nothing in flight, ``credits`` free slots."""
        self._next_n, self._acked_n, self._credits_n = 1, 0, 0
        self.credits = credits
        self._window.clear()
        self._rx_counts = None  # the line's loss estimate stays: the same cable
        self._report = None

    # -- the window -----------------------------------------------------------------------

    @property
    def window(self) -> tuple[Outstanding, ...]:
        """The frames not ACKed yet, oldest first."""
        return tuple(self._window)

    @property
    def in_flight(self) -> int:
        return len(self._window)

    def acked(self, n: int) -> bool:
        """Whether sequence ``n`` (unwrapped) has been ACKed."""
        return n <= self._acked_n

    def free_slots(self) -> int:
        """Piece slots the host may still open: the last credits less the slots opened by
        frames that may have reached the board since those credits were counted."""
        opened = sum(1 for e in self._window
                     if e.opens_slot and e.in_board and e.n > self._credits_n)
        return self.credits - opened

    def can_send(self, opens_slot: bool) -> bool:
        """Whether a new sequenced frame (one that opens a piece slot or not) may go now."""
        if len(self._window) >= WINDOW:
            return False
        if self.hold_behind_piece is not None:
            # a frame that arrives while the board checks a piece, and finds its hold full,
            # is dropped: never more behind an unanswered PIECE than the hold takes
            first = next((k for k, e in enumerate(self._window)
                          if e.msg.TYPE == MsgType.PIECE), None)
            if first is not None and len(self._window) - 1 - first >= self.hold_behind_piece:
                return False
        waiting = sum(1 for e in self._window if e.opens_slot and not e.in_board)
        return not opens_slot or self.free_slots() - waiting >= 1

    def queue(self, msg: Message, label: str = "", opens_slot: bool = False) -> int:
        """Queue ``msg`` for reliable delivery (sent by the next :meth:`transmit`); its
        unwrapped sequence number. :class:`LinkError` if the window is full."""
        if not msg.SEQUENCED:
            raise ValueError(f"{type(msg).__name__} is not a sequenced message")
        if len(self._window) >= WINDOW:
            raise LinkError("window full: wait for ACKs before sending more")
        n = self._next_n
        self._next_n += 1
        self._window.append(Outstanding(n, msg, label or MsgType(msg.TYPE).name, opens_slot))
        return n

    # -- sending --------------------------------------------------------------------------

    def transmit(self, now: float) -> list[bytes]:
        """The frames due at time ``now`` (first sends and retransmissions, in sequence
        order), marked sent. A frame that opens a piece slot waits for a credit, and
        the frames after it wait with it."""
        self._judge_report()
        out: list[bytes] = []
        for e in self._window:
            if not e.pending:
                continue
            if (e.opens_slot and not e.in_board and self.free_slots() < 1
                    and not (e.refused and now - e.last_sent >= CREDIT_PROBE_S)):
                break  # no room on the board for a new slot yet: keep the order
            e.refused = False
            flags = FLAG_RETX if e.sent else 0
            frame = e.msg.encode(seq=e.n % SEQ_MOD, flags=flags)
            copies = self.copies()
            out += [frame] * copies
            self.stats.copies_sent += copies - 1
            if e.sent:
                self.stats.retransmissions += 1
            else:
                e.first_sent = now
                self.stats.sequenced_sent += 1
            e.sent += 1
            e.last_sent = now
            e.pending = False
            e.in_board = True
        return out

    def copies(self) -> int:
        """Copies of each sequenced frame sent back to back: 1 on a clean line; on a lossy
        one (the board's counters show more than :data:`LOSS_FOR_COPIES` of the frames
        it received bad) as many as make a frame lost with every copy less likely than
        :data:`COPIES_MISS`, at most ``max_copies``. The board takes the first copy
        that arrives and answers the others as duplicates."""
        p = self.line_loss
        if p < LOSS_FOR_COPIES:
            return 1
        return min(self.max_copies, max(1, math.ceil(math.log(COPIES_MISS) / math.log(p))))

    def _on_line_counts(self, st: Status) -> None:
        """The board's receive counters in a STATUS: the fraction of frames it received
        bad since the last STATUS, folded into :attr:`line_loss` (EWMA over about
        :data:`LOSS_WINDOW_FRAMES` frames)."""
        ok = st.rx_ok
        bad = (st.rx_bad_cobs, st.rx_bad_crc, st.rx_too_long, st.rx_too_short)
        if self._rx_counts is not None:
            d_ok = (ok - self._rx_counts[0]) % SEQ_MOD
            d_bad = sum((b - b0) % SEQ_MOD for b, b0 in zip(bad, self._rx_counts[1],
                                                              strict=True))
            n = d_ok + d_bad
            if n:
                w = min(1.0, n / LOSS_WINDOW_FRAMES)
                self.line_loss += w * (d_bad / n - self.line_loss)
        self._rx_counts = (ok, bad)

    def check_timeouts(self, now: float) -> list[Event]:
        """Go back N if the oldest frame sent has waited an RTO by ``now``: it and the
        frames after it become due, and the RTO backs off. :class:`GaveUp` (and nothing
        marked) once that frame has timed out more than ``retry_limit`` times."""
        sent = [e for e in self._window if e.sent and not e.pending]
        if not sent:
            return []
        oldest = sent[0]
        # The timer restarts with each ACK that moves the window (RFC 6298, 5.3): a frame
        # the board kept behind one it checked is answered only after that check.
        since = now - max(oldest.last_sent, self._progress_at)
        if since < (CHECK_RTO_S if oldest.checking else self.rto.rto):
            return []
        oldest.timeouts += 1
        self.stats.timeouts += 1
        if oldest.timeouts > self.retry_limit:
            return [GaveUp(oldest, self.retry_limit)]
        self.rto.backoff()
        for e in self._window:
            if e.n >= oldest.n and e.sent:
                e.pending = True
        return []

    def service(self, now: float) -> tuple[list[bytes], list[Event]]:
        """:meth:`check_timeouts`, then :meth:`transmit` unless the link was given up."""
        events = self.check_timeouts(now)
        if events:
            return [], events
        return self.transmit(now), []

    # -- receiving ------------------------------------------------------------------------

    def receive(self, msg: Message, now: float) -> list[Event]:
        """Take a board message received at ``now``: ``ACK`` and ``NAK`` move the window;
        ``STATUS`` and ``CREDITS`` count credits and may show a frame lost; any other
        message is not the transport's."""
        if isinstance(msg, Ack):
            return self._on_ack(msg, now)
        if isinstance(msg, Nak):
            return self._on_nak(msg, now)
        if isinstance(msg, (Status, Credits)):
            if isinstance(msg, Credits):
                self.stats.credit_reports += 1
            else:
                self._on_line_counts(msg)
            self._on_report(msg.seq, msg.credits, now)
        return []

    def _take_credits(self, n: int, credits: int) -> None:
        """Credits counted after sequence ``n`` (unwrapped): newer than the last count, or
        as new (the board's later report after the same frame: slots only free)."""
        if n >= self._credits_n:
            self.credits, self._credits_n = credits, n

    def _on_report(self, seq: int, credits: int, now: float) -> None:
        """A report (not an ACK: only the ACK carries a frame's status): the board had
        accepted every frame up to ``seq`` and had ``credits`` free slots after them."""
        n = self._unwrap(seq)
        if n >= self._next_n:
            return  # names a frame never sent: a report from before this session
        self._take_credits(n, credits)
        self._report = (n, now)

    def _judge_report(self) -> None:
        """The newest report, after the frames read with it: resend a frame it shows lost."""
        if self._report is None:
            return
        n, now = self._report
        self._report = None
        lost_ack = [e for e in self._window if e.n <= n and e.checking and not e.pending]
        if lost_ack:
            # The board accepted a frame it was checking, and its ACK has not come: lost.
            # Sent again, the frame is answered as a duplicate with its status.
            self.stats.report_retransmits += 1
            for e in lost_ack:
                e.pending = True
            return
        sent = [e for e in self._window if e.n > n and e.sent and not e.pending]
        if (sent and sent[0].n == n + 1 and not sent[0].checking
                and now - max(sent[0].last_sent, self._progress_at) >= self.rto.loss_age()):
            # The board reported after this frame should have reached it, without it: it
            # was lost on the way (or is being checked, which a resend leaves alone).
            # Go back N from it now; a loss the board shows is noise, not a slow link.
            self.stats.report_retransmits += 1
            self.rto.backoffs = 0
            for e in self._window:
                if e.n > n and e.sent:
                    e.pending = True

    def _unwrap(self, seq: int) -> int:
        ref = self._acked_n
        d = (seq - ref) % SEQ_MOD
        if d >= SEQ_MOD // 2:
            d -= SEQ_MOD
        return ref + d

    def _on_checking(self, msg: Ack, now: float) -> list[Event]:
        """ACK(seq, CHECKING): every frame before ``seq`` accepted, ``seq`` arrived and is
        under the board's envelope check (its own ACK follows the check); credits count
        after ``seq`` − 1. The round trip of a frame sent once is sampled here, not at
        the ACK that follows the check."""
        n = self._unwrap(msg.seq)
        if n >= self._next_n or n <= self._acked_n:
            return []  # never sent, or answered already
        events: list[Event] = []
        if n - 1 > self._acked_n:
            events = self._on_ack(Ack((n - 1) % SEQ_MOD, msg.credits, AckStatus.OK,
                                      msg.state), now)
            self.stats.acks -= 1
        else:
            self._take_credits(n - 1, msg.credits)
        e = next((e for e in self._window if e.n == n), None)
        if e is not None and not e.checking:
            e.checking = True
            if e.sent == 1:
                r = now - e.first_sent
                self.rto.sample(r)
                self.stats.rtt_samples.append(r)
        self._progress_at = now
        return events

    def _on_ack(self, msg: Ack, now: float) -> list[Event]:
        self.stats.acks += 1
        if msg.status == AckStatus.CHECKING:
            self.stats.checking_acks += 1
            return self._on_checking(msg, now)
        n = self._unwrap(msg.seq)
        if n < self._next_n:
            self._take_credits(n, msg.credits)
        if n <= self._acked_n:
            self.stats.duplicate_acks += 1
            return []
        if n >= self._next_n:  # an ACK for something never sent: not ours
            self.stats.bad_messages += 1
            return []
        acked = [e for e in self._window if e.n <= n]
        self._window = [e for e in self._window if e.n > n]
        self._acked_n = n
        newest = acked[-1]
        self._progress_at = now
        if newest.n == n and newest.sent == 1 and not newest.checking:  # Karn
            r = now - newest.first_sent
            self.rto.sample(r)
            self.stats.rtt_samples.append(r)
        elif self.rto.backoffs:
            self.rto.backoffs = 0
        for e in self._window:
            e.timeouts = 0
        if msg.status != AckStatus.OK:
            e = next((e for e in acked if e.n == n), newest)
            return [Refused(e, msg.status, msg.state)]
        return [Acked(e) for e in acked]

    def _on_nak(self, msg: Nak, now: float) -> list[Event]:
        reason = code_name(NakReason, msg.reason)
        self.stats.naks[reason] = self.stats.naks.get(reason, 0) + 1
        if msg.reason == NakReason.NO_SESSION:
            return [NoSession()]
        e_n = self._unwrap(msg.expected)
        credits = 0 if msg.reason == NakReason.QUEUE_FULL else msg.credits
        if e_n - 1 < self._next_n:
            self._take_credits(e_n - 1, credits)
        events: list[Event] = []
        if e_n - 1 > self._acked_n and e_n - 1 < self._next_n:
            # A NAK implies everything before `expected` was accepted.
            events = self._on_ack(Ack((e_n - 1) % SEQ_MOD, msg.credits, AckStatus.OK,
                                      State.HOLD), now)
            self.stats.acks -= 1
        for e in self._window:
            if e.n >= e_n:
                e.pending, e.in_board = True, False
                e.refused = msg.reason == NakReason.QUEUE_FULL and e.n == e_n
        return events
