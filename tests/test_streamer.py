"""Unit tests of the board session and the streamer (host/link/session.py, streamer.py)
against a test double of the board.

The double (:class:`BoardDouble`) plays the protocol of docs/protocol.md over a pty
pair (the streamer opens the slave with pyserial) with knobs to lose frames and ACKs,
delay ACKs, report faults, lie about credits and reset. It is NOT the firmware: the
end-to-end tests run the real native board program. Pieces are "executed" by counting
ticks; nothing is evaluated.
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import pytest

from armloop.host.link.framing import FrameDecoder, Header, encode_frame
from armloop.host.link.messages import (
    PROTOCOL_VERSION,
    Ack,
    AckStatus,
    Banner,
    BoardHeartbeat,
    ClearFault,
    Credits,
    Fault,
    FaultCode,
    Hello,
    Joints,
    Nak,
    NakReason,
    PieceMessage,
    Start,
    State,
    Status,
    Stop,
    decode_message,
    model_hash_prefix,
    rate_mhz,
    seq_relation,
)
from armloop.host.model.arm import ArmModel
from tests.support import raw_pty

#: The round trip the streamability check assumes for the double (s): a pty and its thread.
PTY_ROUND_TRIP_S = 0.002


@dataclass
class Knobs:
    lose_rx: set[int] = field(default_factory=set)  # seqs lost once on the way in
    lose_ack: set[int] = field(default_factory=set)  # seqs whose first ACK is lost
    ack_delay: float = 0.0  # s before each ACK goes out
    reset_after: int | None = None  # reboot after processing this seq
    no_session_after: int | None = None  # forget the session (NAK NO_SESSION) after this seq
    fault_after: int | None = None  # latch this fault code after the START
    fault_code: int = FaultCode.TRACKING
    credit_lie: int = 0  # credits in STATUS above the truth (a stale report)
    silent_after: int | None = None  # stop sending anything after this seq
    boot_fault: int = 0  # fault latched at boot (state FAULT)
    # the queue runs dry while the first PIECE after START is checked: that piece and the
    # later ones refused DISCONTINUOUS (the firmware's orphan), the FAULT report after them
    orphan_after_start: bool = False


class BoardDouble(threading.Thread):
    """The board side of a pty pair; ``port`` is the path the host opens."""

    def __init__(self, model: ArmModel, queue_depth: int = 4, boot_id: int = 1000,
                 speed: float = 20.0, knobs: Knobs | None = None,
                 banner_overrides: dict | None = None, pose_q8: list[int] | None = None):
        super().__init__(daemon=True)
        self.model = model
        self.n = model.n
        self.rate = model.control.rate_hz
        self.depth = queue_depth
        self.boot_id = boot_id
        self.speed = speed
        self.k = knobs or Knobs()
        self.banner_overrides = banner_overrides or {}
        self.master, slave, self.port = raw_pty()
        self._slave = slave
        self.decoder = FrameDecoder()
        self.session: int | None = None
        self.expected = 1
        self.gap_naked_for: int | None = None
        self.state = State.FAULT if self.k.boot_fault else State.HOLD
        self.fault = self.k.boot_fault
        self.queue: list[list[PieceMessage]] = []
        self.slot: list[PieceMessage] = []
        self.running: list[PieceMessage] | None = None
        self.run_left = 0
        self.tx = 0
        self.tick = 0
        self.hold_q8 = list(pose_q8 or [0] * self.n)
        self.accepted: list[tuple[int, int]] = []  # (seq, type) processed
        self.pieces_received: list[tuple[int, int]] = []  # (start_tick, joint_first)
        self.executed: list[int] = []  # start ticks of pieces run to the end
        self.dups = 0
        self.rx_seen: list[tuple[int, int, int]] = []  # (seq, type, flags) of sequenced frames
        self._delayed: list[tuple[float, bytes]] = []
        self._halt = threading.Event()
        self._silent = False
        self._started_seq: int | None = None

    # -- plumbing -----------------------------------------------------------------------

    def __enter__(self) -> BoardDouble:
        self.start()
        self._send(self._banner(0))
        return self

    def __exit__(self, *exc: object) -> None:
        self._halt.set()
        self.join(2.0)
        os.close(self.master)
        os.close(self._slave)

    def _send(self, msg, delay: float = 0.0) -> None:
        if self._silent:
            return
        self.tx = (self.tx + 1) % 65536
        data = msg.encode(seq=self.tx)
        if delay:
            self._delayed.append((time.monotonic() + delay, data))
        else:
            os.write(self.master, data)

    def _banner(self, session: int) -> Banner:
        fields = dict(version=PROTOCOL_VERSION, session=session, boot_id=self.boot_id,
                      model_hash=model_hash_prefix(self.model), board=2,
                      rate_mhz=rate_mhz(self.rate), n_joints=self.n,
                      queue_depth=self.depth, max_payload=58, state=int(self.state),
                      reset_cause=1)
        fields.update(self.banner_overrides)
        return Banner(**fields)

    def credits(self) -> int:
        return max(self.depth - len(self.queue) - (1 if self.slot else 0), 0)

    def run(self) -> None:
        t0 = time.monotonic()
        last_joints = last_status = last_tx = t0
        while not self._halt.is_set():
            r, _, _ = select.select([self.master], [], [], 0.002)
            if r:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    data = b""
                for frame in self.decoder.feed(data):
                    self._on_frame(frame)
            now = time.monotonic()
            for item in [d for d in self._delayed if d[0] <= now]:
                self._delayed.remove(item)
                if not self._silent:
                    os.write(self.master, item[1])
            target = int((now - t0) * self.rate * self.speed)
            while self.tick < target:
                self._tick()
            if now - last_joints >= 0.02:
                self._send(Joints(self.tick, 0, tuple((q, q, 0) for q in self.hold_q8)))
                last_joints = now
            if now - last_status >= 0.1:
                self._send(Status(self.tick, int(self.state), int(self.fault),
                                  len(self.queue), self.credits() + self.k.credit_lie,
                                  seq=(self.expected - 1) % 65536))
                last_status = last_tx = now
            if now - last_tx >= 0.1:
                self._send(BoardHeartbeat(self.boot_id, self.tick, int(self.state)))
                last_tx = now

    # -- the board's behaviour ----------------------------------------------------------

    def _tick(self) -> None:
        self.tick += 1
        if self.state != State.RUN:
            return
        if self.running is None:
            if not self.queue:
                self._latch(FaultCode.UNDERRUN)
                return
            self.running = self.queue.pop(0)
            self.run_left = self.running[0].ticks
        self.run_left -= 1
        if self.run_left == 0:
            p = self.running
            self.executed.append(p[0].start_tick)
            self.running = None
            if p[0].last:
                self.state = State.HOLD
            elif not self.queue:
                self._latch(FaultCode.UNDERRUN)
            else:  # the slot is free: say so, as the firmware does
                self._send(Credits((self.expected - 1) % 65536, self.credits(),
                                   int(self.state)))
        if (self.k.fault_after is not None and self._started_seq is not None
                and self.state == State.RUN):
            self._latch(self.k.fault_code)
            self.k.fault_after = None

    def _latch(self, code: int) -> None:
        self.state, self.fault = State.FAULT, code
        self.queue.clear()
        self.running = None
        self._send(Fault(code, 0xFF, int(self.state), self.tick, 0))

    def _on_frame(self, frame) -> None:
        msg = decode_message(frame)
        if isinstance(msg, Hello):
            self.session, self.expected, self.slot = msg.session, 1, []
            self.gap_naked_for = None
            self._send(self._banner(msg.session))
            return
        if not msg.SEQUENCED:
            return
        seq = frame.header.seq
        self.rx_seen.append((seq, frame.header.type, frame.header.flags))
        if seq in self.k.lose_rx:
            self.k.lose_rx.discard(seq)
            return
        if self.session is None:
            self._send(Nak(self.expected, NakReason.NO_SESSION, self.credits()))
            return
        rel = seq_relation(seq, self.expected)
        if rel == "gap":
            if self.gap_naked_for != self.expected:
                self.gap_naked_for = self.expected
                self._send(Nak(self.expected, NakReason.GAP, self.credits()))
            return
        if rel == "duplicate":
            self.dups += 1
            self._send(Ack((self.expected - 1) % 65536, self.credits(), 0, int(self.state)))
            return
        status = self._process(msg)
        if status is None:  # QUEUE_FULL: not consumed
            self._send(Nak(self.expected, NakReason.QUEUE_FULL, self.credits()))
            return
        self.accepted.append((seq, frame.header.type))
        self.expected = (self.expected + 1) % 65536
        if seq in self.k.lose_ack:
            self.k.lose_ack.discard(seq)
        else:
            self._send(Ack(seq, self.credits(), status, int(self.state)),
                       delay=self.k.ack_delay)
        if self.k.reset_after == seq:
            self.boot_id += 1
            self.session, self.expected, self.queue, self.state = None, 1, [], State.HOLD
            self._send(self._banner(0))
        if self.k.no_session_after == seq:
            self.session = None
        if self.k.silent_after == seq:
            self._silent = True

    def _process(self, msg) -> int | None:
        if isinstance(msg, PieceMessage):
            if self.k.orphan_after_start and self._started_seq is not None:
                if self.state != State.FAULT:
                    self.state, self.fault = State.FAULT, FaultCode.UNDERRUN
                    self.queue.clear()
                    self.running = None
                    self._send(Fault(FaultCode.UNDERRUN, 0xFF, int(self.state), self.tick, 0),
                               delay=0.03)
                return AckStatus.DISCONTINUOUS
            if msg.joint_first == 0:
                if self.credits() < 1:
                    return None
                self.slot = []
            self.slot.append(msg)
            self.pieces_received.append((msg.start_tick, msg.joint_first))
            if sum(len(m.diffs) for m in self.slot) == self.n:
                self.queue.append(self.slot)
                self.slot = []
            return AckStatus.OK
        if isinstance(msg, Start):
            if self.state != State.HOLD or not self.queue:
                return AckStatus.BAD_STATE
            first = self.queue[0][0]
            if any(abs((d[0] >> 32) - h) > 256 for d, h in zip(first.diffs, self.hold_q8,
                                                               strict=False)):
                return AckStatus.NOT_AT_START
            self.state = State.RUN
            self._started_seq = self.expected
            return AckStatus.OK
        if isinstance(msg, Stop):
            self.queue.clear()
            self.state = State.HOLD
            return AckStatus.OK
        if isinstance(msg, ClearFault):
            if msg.code != self.fault:
                return AckStatus.BAD_STATE
            self.fault, self.state = 0, State.HOLD
            return AckStatus.OK
        return AckStatus.OK


# ----------------------------------------------------------------------------- tests

from armloop.codegen.pieces_fixed import quantize_trajectory  # noqa: E402
from armloop.codegen.streaming import min_piece_ticks  # noqa: E402
from armloop.host.link.errors import (  # noqa: E402
    BoardFaultError,
    BoardResetError,
    LinkError,
    LinkLostError,
    MoveInterruptedError,
    MoveRefusedError,
)
from armloop.host.link.messages import RTO_MIN_S, HandshakeError, MsgType  # noqa: E402
from armloop.host.link.session import BoardLink  # noqa: E402
from armloop.host.link.streamer import fixed_pieces, stream_move  # noqa: E402
from armloop.host.link.telemetry import TelemetryLog  # noqa: E402
from armloop.host.link.transport import RtoEstimator  # noqa: E402
from armloop.host.model.errors import ArmloopError  # noqa: E402
from armloop.host.model.trajectory.planner import plan_move  # noqa: E402
from armloop.host.model.trajectory.waypoints import plan_waypoints_for_model  # noqa: E402
from tests.support import SEED_ARM as SEED  # noqa: E402


def seed_pieces(model):
    mv = plan_move(model, np.zeros(2), np.radians([90.0, 0.0]), profile="trapezoid")
    return quantize_trajectory(mv.trajectory, model.joints[0].encoder.counts / (2 * np.pi),
                               model.control.rate_hz)


def many_pieces(model):
    """Eight waypoints: more pieces than the double's queue of 2 holds, each long enough
    for a queue of 2 slots (the streamer refuses shorter ones before START)."""
    poses = np.radians([[0, 0], [20, 10], [0, 30], [30, 0], [10, 10], [40, 20], [0, 0],
                        [15, -15]])
    wp = plan_waypoints_for_model(model, poses)
    return fixed_pieces(model, wp.trajectory,
                        min_piece_ticks(2, model.control.rate_hz, model.n), depth=2)


def piece_frames(pieces):
    from armloop.host.link.messages import move_messages

    return [(m.start_tick, m.joint_first) for m in move_messages(pieces)]


def connect(board, model, **kw):
    return BoardLink.open(board.port, model, "seed_arm.toml", **kw)


# -- the adaptive timeout ------------------------------------------------------------


def test_rto_known_values():
    r = RtoEstimator()
    assert r.rto == pytest.approx(0.1)  # before the first sample
    r.sample(0.040)
    assert (r.srtt, r.rttvar) == (pytest.approx(0.040), pytest.approx(0.020))
    assert r.rto == pytest.approx(0.040 + 4 * 0.020)
    r.sample(0.080)
    # RTTVAR = 3/4·0.020 + 1/4·|0.040 − 0.080| = 0.025; SRTT = 7/8·0.040 + 1/8·0.080 = 0.045
    assert (r.srtt, r.rttvar) == (pytest.approx(0.045), pytest.approx(0.025))
    assert r.rto == pytest.approx(0.145)
    r.backoff()
    assert r.rto == pytest.approx(0.25)  # 0.29 capped at 250 ms, half the link timeout
    r.backoff()
    assert r.rto == pytest.approx(0.25)
    wide = RtoEstimator(ceiling=1.0)
    wide.sample(0.040)
    wide.sample(0.080)
    wide.backoff()
    wide.backoff()
    assert wide.rto == pytest.approx(0.58)
    r.sample(0.045)
    assert r.backoffs == 0


def test_rto_floor_is_25_ms_for_a_fast_link():
    r = RtoEstimator()
    for _ in range(50):
        r.sample(0.0005)
    assert r.rto == pytest.approx(RTO_MIN_S) and RTO_MIN_S == 0.025


# -- handshake -----------------------------------------------------------------------


def test_handshake_and_banner(seed_model):
    with BoardDouble(seed_model, boot_id=4242) as board:
        link = connect(board, seed_model)
        try:
            assert link.banner.boot_id == 4242
            assert link.banner.session == link.session != 0
            assert link.credits == board.depth
        finally:
            link.close()


@pytest.mark.parametrize("override, words", [
    ({"version": 1}, ["protocol v1", "this host v4", "rebuild and flash the firmware",
                      "`armloop flash ARM.toml`"]),
    ({"protocol_hash": bytes(8)}, ["built for link protocol 0000000000000000",
                                   "rebuild and flash the firmware", "`armloop flash ARM.toml`"]),
    ({"model_hash": bytes(16)}, ["generated from model 0000", "seed_arm.toml hashes to",
                                 "regenerate the firmware from seed_arm.toml", "flash"]),
    ({"n_joints": 3}, ["drives 3 joints", "has 2", "regenerate"]),
    ({"rate_mhz": 100000}, ["100 Hz", "at 200 Hz", "regenerate"]),
])
def test_handshake_refuses_a_mismatched_board(seed_model, override, words):
    with BoardDouble(seed_model, banner_overrides=override) as board:
        with pytest.raises(HandshakeError) as exc:
            connect(board, seed_model)
    for w in words:
        assert w in str(exc.value)


class _OldBanner:
    """A protocol v1 board's BANNER: 35 bytes, no protocol hash."""

    def __init__(self, banner: Banner) -> None:
        self.payload = (1).to_bytes(2, "little") + banner.pack()[2:35]

    def encode(self, seq: int = 0, flags: int = 0) -> bytes:
        return encode_frame(Header(int(MsgType.BANNER), flags, seq), self.payload)


class OldFirmwareDouble(BoardDouble):
    def _banner(self, session: int):  # type: ignore[override]
        return _OldBanner(super()._banner(session))


def test_handshake_refuses_a_board_of_the_old_protocol_with_the_fix(seed_model):
    with OldFirmwareDouble(seed_model) as board:
        with pytest.raises(HandshakeError, match="protocol v1, this host v4: rebuild and flash "
                                                 "the firmware with this armloop: `armloop "
                                                 "flash ARM.toml`"):
            connect(board, seed_model, handshake_timeout=2.0)


def test_handshake_times_out_clearly(seed_model):
    import os as _os
    import tty as _tty

    m, s = _os.openpty()
    _tty.setraw(s)
    try:
        with pytest.raises(LinkError, match="no BANNER arrived.*firmware flashed"):
            BoardLink.open(_os.ttyname(s), seed_model, handshake_timeout=0.6)
    finally:
        _os.close(m)
        _os.close(s)


# -- streaming -------------------------------------------------------------------------


def run_stream(model, pieces, knobs=None, **board_kw):
    board = BoardDouble(model, knobs=knobs, **board_kw)
    with board:
        link = connect(board, model, telemetry=TelemetryLog.for_model(model))
        try:
            # the double answers over a pty at once, not through a USB adapter's latency
            result = stream_move(link, pieces, timeout=20.0, round_trip=PTY_ROUND_TRIP_S)
        finally:
            link.close()
    return board, link, result


def test_stream_delivers_every_piece_once_in_order(seed_model):
    pieces = seed_pieces(seed_model)
    board, link, result = run_stream(seed_model, pieces)
    assert board.pieces_received == piece_frames(pieces)
    assert board.executed == [p.start_tick for p in pieces]
    assert result.final_state == "HOLD"
    assert link.stats.retransmissions == 0 and board.dups == 0
    assert [t for _, t in board.accepted] == [MsgType.PIECE] * 3 + [MsgType.START]
    assert link.telemetry.rows and "shoulder.q_des" in link.telemetry.rows[0]


def test_credits_bound_the_pieces_in_flight(seed_model):
    pieces = many_pieces(seed_model)
    assert len(pieces) > 8
    board, link, _ = run_stream(seed_model, pieces, queue_depth=2, speed=4.0)
    assert board.pieces_received == piece_frames(pieces)
    assert board.executed == [p.start_tick for p in pieces]
    assert "QUEUE_FULL" not in link.stats.naks


def test_lost_acks_hold_nothing_up(seed_model):
    """Every piece's first ACK is lost: the board's CREDITS and STATUS, counted after the
    frame they name, keep the pieces going (no credit probe exists any more); only the
    retransmissions' duplicate ACKs end the frames' timeouts."""
    pieces = many_pieces(seed_model)
    n = len(piece_frames(pieces))
    board, link, result = run_stream(seed_model, pieces, Knobs(lose_ack=set(range(1, n + 1))),
                                     queue_depth=2, speed=4.0)
    assert board.pieces_received == piece_frames(pieces)
    assert board.executed == [p.start_tick for p in pieces]
    kinds = [t for _, t in board.accepted]  # no probe: pieces and the START only
    assert kinds.count(MsgType.PIECE) == n and kinds.count(MsgType.START) == 1 == len(
        kinds) - n
    assert link.stats.credit_reports > 0 and result.final_state == "HOLD"


def test_an_unstreamable_move_is_refused_before_anything_is_sent(seed_model):
    """Eight waypoints of the seed arm on a 2-slot queue, quantized as planned (slivers of
    a few ticks, not merged for the queue): a sliver is all the time the next piece's slot
    is free, and a USB adapter's round trip, the frames and the board's check take
    longer: refused before the first PIECE, nothing on the board. (The same move made by
    fixed_pieces for 2 slots passes the same check: many_pieces streams below.)"""
    from armloop.codegen.pieces_fixed import quantize_trajectory
    from armloop.host.link.streamability import UnstreamableMoveError

    poses = np.radians([[0, 0], [20, 10], [0, 30], [30, 0], [10, 10], [40, 20], [0, 0],
                        [15, -15]])
    wp = plan_waypoints_for_model(seed_model, poses).trajectory
    raw = quantize_trajectory(wp, seed_model.joints[0].encoder.counts / (2 * math.pi),
                              seed_model.control.rate_hz)
    assert min(p.ticks for p in raw) < min_piece_ticks(2, seed_model.control.rate_hz, 2)
    with BoardDouble(seed_model, queue_depth=2) as board:
        link = connect(board, seed_model)
        try:
            with pytest.raises(UnstreamableMoveError, match="with a 2-slot queue the slot "
                               r"for piece .* frees only \d+ ticks .*Fix: stream pieces of "
                               "at least"):
                stream_move(link, raw, timeout=20.0)
            link.poll(0.05)
        finally:
            link.close()
    assert board.accepted == [] and board.rx_seen == []


def test_queue_full_is_repaired(seed_model):
    """A STATUS with one credit too many makes the host open a slot the board lacks."""
    pieces = many_pieces(seed_model)
    board, link, _ = run_stream(seed_model, pieces, Knobs(credit_lie=1), queue_depth=2,
                                speed=4.0)
    assert link.stats.naks.get("QUEUE_FULL", 0) >= 1
    assert board.pieces_received == piece_frames(pieces)
    assert board.executed == [p.start_tick for p in pieces]


def test_retransmit_after_a_lost_ack(seed_model):
    """START's ACK is lost (a later ACK would cover it, but none comes)."""
    pieces = seed_pieces(seed_model)
    board, link, _ = run_stream(seed_model, pieces, Knobs(lose_ack={4}))
    assert link.stats.timeouts >= 1 and link.stats.retransmissions >= 1
    assert board.dups >= 1  # the board saw the retransmission and dropped it
    assert any(seq == 4 and flags & 1 for seq, _, flags in board.rx_seen)  # flagged RETX
    assert board.pieces_received == piece_frames(pieces)
    assert board.executed == [p.start_tick for p in pieces]


def test_nak_gap_goes_back(seed_model):
    pieces = seed_pieces(seed_model)
    board, link, _ = run_stream(seed_model, pieces, Knobs(lose_rx={1}))
    assert link.stats.naks.get("GAP") == 1
    assert board.pieces_received == piece_frames(pieces)
    assert board.executed == [p.start_tick for p in pieces]


def test_duplicates_never_run_twice(seed_model):
    """Every ACK of the pieces and of START lost once: all are resent, none taken twice."""
    pieces = seed_pieces(seed_model)
    board, link, _ = run_stream(seed_model, pieces, Knobs(lose_ack={1, 2, 3, 4}))
    assert board.dups >= 2
    assert board.pieces_received == piece_frames(pieces)
    assert [t for _, t in board.accepted] == [MsgType.PIECE] * 3 + [MsgType.START]
    assert board.executed == [p.start_tick for p in pieces]


def test_timeout_adapts_to_a_slow_link(seed_model):
    pieces = seed_pieces(seed_model)
    board, link, _ = run_stream(seed_model, pieces, Knobs(ack_delay=0.06))
    assert link.rto.samples >= 1
    assert link.rto.srtt >= 0.06  # every ACK came at least 60 ms after its frame
    assert link.rto.rto >= link.rto.srtt
    assert board.pieces_received == piece_frames(pieces)


def test_fast_link_timeout_stays_at_the_floor(seed_model):
    board, link, _ = run_stream(seed_model, seed_pieces(seed_model))
    assert link.rto.rto >= RTO_MIN_S


def test_board_reset_mid_stream_is_reported(seed_model):
    with pytest.raises(BoardResetError, match="boot id 1000, then a new BANNER with boot "
                                              "id 1001"):
        run_stream(seed_model, seed_pieces(seed_model), Knobs(reset_after=2))


@pytest.mark.parametrize("cause, words", [
    (0x02, ["reset cause external reset: its RESET pin was pulled low", "DTR"]),
    (0x08, ["reset cause watchdog: its watchdog reset it: the firmware's main loop hung"]),
    (0x04, ["reset cause brown-out", "check the power supply"]),
])
def test_a_reset_names_the_cause_the_new_banner_gives(seed_model, cause, words):
    board = BoardDouble(seed_model, knobs=Knobs(reset_after=2),
                        banner_overrides={"reset_cause": cause})
    with board:
        link = connect(board, seed_model)
        try:
            with pytest.raises(BoardResetError) as exc:
                stream_move(link, seed_pieces(seed_model), timeout=20.0)
        finally:
            link.close()
    text = str(exc.value)
    assert exc.value.cause == cause
    assert "restarted during the session" in text and "quadrature joints lost their pose" in text
    for w in words:
        assert w in text
    if cause != 0x08:
        assert "watchdog" not in text


def test_an_interrupt_stops_the_move_and_waits_for_rest(seed_model):
    board = BoardDouble(seed_model, speed=1.0)
    notices: list[str] = []
    with board:
        link = connect(board, seed_model)
        try:
            with pytest.raises(MoveInterruptedError) as exc:
                # one Ctrl-C, once the board runs the move
                stream_move(link, seed_pieces(seed_model), timeout=20.0,
                            interrupts=lambda: 1 if notices or link.state == State.RUN else 0,
                            on_notice=notices.append)
        finally:
            link.close()
    assert exc.value.exit_code == 130 and not exc.value.estop
    assert "the move was stopped (STOP): the board is at rest in state HOLD" in str(exc.value)
    assert [t for _, t in board.accepted][-1] == MsgType.STOP
    assert len(notices) == 1 and "Ctrl-C again sends ESTOP" in notices[0]


def test_no_session_means_a_reset(seed_model):
    with pytest.raises(BoardResetError, match="NO_SESSION"):
        run_stream(seed_model, seed_pieces(seed_model), Knobs(no_session_after=1))


def test_fault_report_fails_the_move(seed_model):
    with pytest.raises(BoardFaultError, match="TRACKING") as exc:
        run_stream(seed_model, seed_pieces(seed_model), Knobs(fault_after=0))
    assert exc.value.code == FaultCode.TRACKING
    assert exc.value.exit_code != 0


def test_an_underrun_during_a_piece_check_is_reported_as_the_underrun(seed_model):
    """The board's queue ran dry while a piece was checked: it refuses the piece
    DISCONTINUOUS before its FAULT report arrives. The host names the underrun and its
    cause, not the refusal."""
    with pytest.raises(BoardFaultError, match="fault UNDERRUN") as exc:
        run_stream(seed_model, many_pieces(seed_model), Knobs(orphan_after_start=True),
                   queue_depth=2)
    assert exc.value.code == FaultCode.UNDERRUN
    assert "queue ran dry" in str(exc.value) and "DISCONTINUOUS" not in str(exc.value)


def test_silent_board_is_a_lost_link(seed_model):
    with pytest.raises(LinkLostError, match="link is lost"):
        run_stream(seed_model, seed_pieces(seed_model), Knobs(silent_after=2))


def test_move_from_elsewhere_is_refused_before_streaming(seed_model):
    pieces = seed_pieces(seed_model)
    with pytest.raises(MoveRefusedError, match="board holds shoulder 10.0"):
        run_stream(seed_model, pieces, pose_q8=[round(4096 / 36 * 256), 0])


def test_latched_fault_needs_clear_fault(seed_model):
    with BoardDouble(seed_model, knobs=Knobs(boot_fault=FaultCode.TRACKING)) as board:
        link = connect(board, seed_model)
        try:
            with pytest.raises(BoardFaultError, match="--clear-fault"):
                link.prepare()
            link.prepare(clear_fault=True)
            assert board.fault == 0 and link.state == State.HOLD
        finally:
            link.close()


def test_leftover_link_loss_is_cleared(seed_model):
    with BoardDouble(seed_model, knobs=Knobs(boot_fault=FaultCode.LINK_LOSS)) as board:
        link = connect(board, seed_model)
        try:
            link.prepare()
            stream_move(link, seed_pieces(seed_model), timeout=20.0)
        finally:
            link.close()
    assert board.executed


# -- ports and move files ------------------------------------------------------------


def test_ports_by_usb_id():
    from types import SimpleNamespace as P

    from armloop.hil.ports import board_port, classify_usb, find_boards

    assert classify_usb(0x2341, 0x0043) == "Arduino"  # Uno R3
    assert classify_usb(0x1A86, 0x7523) == "CH340"
    assert classify_usb(0x0403, 0x6001) == "FTDI FT232R"
    assert classify_usb(0x046D, 0xC52B) is None and classify_usb(None, None) is None
    ports = [P(device="/dev/ttyUSB0", vid=0x1A86, pid=0x7523, description="USB2.0-Serial"),
             P(device="/dev/ttyS0", vid=None, pid=None, description="n/a"),
             P(device="/dev/ttyACM0", vid=0x2341, pid=0x0043, description="Arduino Uno")]
    assert [b.device for b in find_boards(ports)] == ["/dev/ttyACM0", "/dev/ttyUSB0"]
    with board_port(None, ports[:2]) as port:
        assert port == "/dev/ttyUSB0"
    with pytest.raises(ArmloopError, match="several boards.*--port"):
        with board_port(None, ports):
            pass
    with board_port("/dev/ttyX9", ports) as port:
        assert port == "/dev/ttyX9"


def test_waypoint_files(seed_model, tmp_path):
    from armloop.host.app.commands.stream import load_waypoints

    f = tmp_path / "w.csv"
    f.write_text("shoulder,elbow\n0,0\n90,0\n45,-30\n")
    poses, dwell, profile = load_waypoints(f, seed_model, deg=True)
    assert np.allclose(np.degrees(poses), [[0, 0], [90, 0], [45, -30]])
    f.write_text("elbow,shoulder\n0,0\n90,0\n")
    with pytest.raises(ArmloopError, match="must name the joints"):
        load_waypoints(f, seed_model)
    t = tmp_path / "w.toml"
    t.write_text('poses = [[0, 0], [1, 0.5]]\ndwell = 0.2\nprofile = "quintic"\n')
    poses, dwell, profile = load_waypoints(t, seed_model)
    assert poses.tolist() == [[0, 0], [1, 0.5]] and dwell == 0.2 and profile == "quintic"
    t.write_text("poses = [[0, 0, 0], [1, 0, 0]]\n")
    with pytest.raises(ArmloopError, match="pose 0: expected 2 joint values, got 3"):
        load_waypoints(t, seed_model)


def test_planned_csv_refit_reproduces_the_plan(seed_model, tmp_path):
    from armloop.host.app.cli import main
    from armloop.host.app.commands.stream import REFIT_TOLERANCE_RAD, refit_planned

    for profile in ("trapezoid", "scurve", "quintic"):
        f = tmp_path / f"{profile}.csv"
        assert main(["plan", str(SEED), "--from", "0,0", "--to", "90,-30", "--deg",
                     "--profile", profile, "--csv", str(f)]) == 0
        pp = refit_planned(f, seed_model)
        mv = plan_move(seed_model, np.zeros(2), np.radians([90.0, -30.0]), profile=profile)
        t = np.linspace(0, mv.duration, 2001)
        assert pp.duration == pytest.approx(mv.duration, abs=1e-8)  # t has 9 digits
        # Between samples the refit may differ only where a break fell between two
        # samples (a 5 ms Hermite bridge): far below one count (1.5e-3 rad).
        assert np.max(np.abs(pp.sample(t).q - mv.trajectory.sample(t).q)) < 1e-5
        assert len(pp.pieces) <= 2 * len(mv.trajectory.pieces)
    assert REFIT_TOLERANCE_RAD < 2 * np.pi / 4096 / 1000
    bad = tmp_path / "bad.csv"
    bad.write_text("t,shoulder.q\n0,0\n0.1,0.1\n")
    with pytest.raises(ArmloopError, match="missing column"):
        refit_planned(bad, seed_model)
    moving = tmp_path / "moving.csv"
    text = (tmp_path / "trapezoid.csv").read_text().splitlines()
    moving.write_text("\n".join(text[:50]) + "\n")  # cut off while accelerating
    with pytest.raises(ArmloopError, match="start and end at rest"):
        refit_planned(moving, seed_model)
