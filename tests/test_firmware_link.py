"""The board's link layer (firmware/src/link/linklayer.c) against the Python messages.

``board_native`` (hil/targets/native_board.py) runs the firmware's link layer, queue,
safety, piece evaluation and control step on a pty; pyserial talks to it with
host/link/framing.py and messages.py only. The same link layer is built into the AVR
firmware, checked against the Uno's budget, and its boot banner decoded on simavr.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import serial
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.codegen import intref
from armloop.codegen.firmware_build import load_board, queue_depth
from armloop.codegen.pieces_fixed import FixedPiece, evaluate_ticks, quantize_trajectory
from armloop.codegen.protocol import CONSTANTS_BY_NAME, protocol_hash_bytes
from armloop.codegen.quantize import quantize
from armloop.host.link.framing import FrameDecoder, Header, encode_frame, frame_body
from armloop.host.link.messages import (
    PROTOCOL_VERSION,
    Ack,
    AckStatus,
    Banner,
    BoardHeartbeat,
    BoardKind,
    ClearFault,
    Credits,
    EStop,
    Fault,
    FaultCode,
    Hello,
    HostHeartbeat,
    Joints,
    Limp,
    Message,
    Nak,
    NakReason,
    PieceMessage,
    PilResult,
    PilStep,
    Start,
    State,
    Status,
    Stop,
    TelemetryRate,
    check_banner,
    decode_message,
    model_hash_prefix,
    move_messages,
    rate_mhz,
)
from armloop.host.model.arm import load_model
from tests.support import SEED_ARM

SEED = load_model(SEED_ARM)
CPR = SEED.joints[0].encoder.counts / (2 * math.pi)
RATE = SEED.control.rate_hz
CREDITS_REPEAT_MS = CONSTANTS_BY_NAME["CREDITS_REPEAT_MS"]

def seed_move(delta_deg: float = 90.0) -> list[FixedPiece]:
    """The seed's shoulder move from rest at 0 (trapezoid: quadratic and linear pieces)."""
    from armloop.host.model.trajectory.planner import plan_move

    mv = plan_move(SEED, np.zeros(2), np.array([math.radians(delta_deg), 0.0]),
                   profile="trapezoid")
    return quantize_trajectory(mv.trajectory, CPR, RATE)


def quintic_move() -> list[FixedPiece]:
    """Both joints, degree-5 pieces: two PIECE frames per piece (one joint each). 1.2 s:
    within the seed's v_max and a_max (a quintic's peaks are 1.875 and 5.77 times the
    mean), which the board's envelope enforces."""
    from armloop.hil.runtime_sim import poly_move

    return poly_move(SEED, [0.3, -0.2], 1.2, degree=5)


class Link:
    """The host's side, by hand: frames out, decoded messages in."""

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, timeout=0.01)
        self.dec = FrameDecoder()
        self.seq = 0
        self.inbox: list[Message] = []
        self.written = 0  # bytes written to the port

    def write(self, data: bytes) -> None:
        self.ser.write(data)
        self.written += len(data)

    def send(self, msg: Message, seq: int | None = None) -> int:
        """Send ``msg``; sequenced messages get the next sequence number unless given."""
        if seq is None and msg.SEQUENCED:
            self.seq += 1
            seq = self.seq
        self.write(msg.encode(seq=seq or 0))
        return seq or 0

    def pump(self, seconds: float = 0.0) -> None:
        end = time.monotonic() + seconds
        while True:
            for f in self.dec.feed(self.ser.read(4096)):
                self.inbox.append(decode_message(f))
            if time.monotonic() >= end:
                return

    def expect(self, kind: type, timeout: float = 2.0, where=lambda m: True,
               keep: bool = False) -> Message:
        """The first received message of ``kind`` matching ``where``; the ones before it
        are dropped unless ``keep``."""
        end = time.monotonic() + timeout
        while True:
            for i, m in enumerate(self.inbox):
                if isinstance(m, kind) and where(m):
                    del self.inbox[i if keep else 0:i + 1]
                    return m
            if time.monotonic() > end:
                raise AssertionError(f"no {kind.__name__} within {timeout} s; got "
                                     f"{[type(m).__name__ for m in self.inbox][-12:]}")
            self.pump(0.01)

    def replies(self, kinds: tuple[type, ...]) -> list[Message]:
        """Every received message of these kinds so far, in order (consumed)."""
        self.pump()
        out = [m for m in self.inbox if isinstance(m, kinds)]
        self.inbox = [m for m in self.inbox if not isinstance(m, kinds)]
        return out

    def hello(self, session: int = 0x1234, quiet: bool = True) -> Banner:
        self.write(b"\x00")
        self.send(Hello(PROTOCOL_VERSION, session))
        banner = self.expect(Banner, where=lambda b: b.session == session)
        self.seq = 0
        if quiet:  # no telemetry: only answers arrive
            self.send(TelemetryRate(0, 0))
            self.expect(Ack, where=lambda a: a.seq == self.seq)
        return banner

    def status(self) -> Status:
        """A fresh STATUS (asks for one every tick, then switches reports off again)."""
        self.send(TelemetryRate(0, 1))
        seq = self.seq
        self.expect(Ack, where=lambda a: a.seq == seq)
        st_ = self.expect(Status)
        self.send(TelemetryRate(0, 0))
        self.expect(Ack, where=lambda a: a.seq == self.seq)
        return st_

    def wait_state(self, state: State, timeout: float = 3.0) -> None:
        self.send(TelemetryRate(0, 1))
        self.expect(Status, timeout, where=lambda s: s.state == state)
        self.send(TelemetryRate(0, 0))
        self.expect(Ack, where=lambda a: a.seq == self.seq)

    def close(self) -> None:
        self.ser.close()


@pytest.fixture
def board(tmp_path):
    """A real-time native board of the seed arm, its record file and a host link."""
    from armloop.hil.targets.native_board import NativeBoard

    rec = tmp_path / "ticks.bin"
    with NativeBoard(SEED, record=rec, boot_id=0xB007) as b:
        link = Link(b.port)
        yield b, link, rec
        link.close()


@pytest.fixture
def fast_board(tmp_path):
    from armloop.hil.targets.native_board import NativeBoard

    rec = tmp_path / "ticks.bin"
    with NativeBoard(SEED, fast=True, record=rec) as b:
        link = Link(b.port)
        yield b, link, rec
        link.close()


def send_move(link: Link, pieces: list[FixedPiece]) -> list[Ack]:
    acks = []
    for m in move_messages(pieces):
        seq = link.send(m)
        acks.append(link.expect(Ack, where=lambda a, s=seq: a.seq == s))
    return acks


def run_setpoints(rec: Path) -> np.ndarray:
    """The recorded setpoints of the RUN ticks (state RUN, or the run's final tick)."""
    from armloop.hil.targets.native_board import read_record

    r = read_record(rec, SEED.n)
    mode = r["mode"]
    run = np.nonzero(mode == 2)[0]
    assert run.size, "the move never ran"
    # the last output of a LAST piece is produced in the tick that returns to HOLD
    return r["q_des"][run[0]:run[-1] + 2]


# ----------------------------------------------------------------------------- handshake


@pytest.mark.native
def test_banner_matches_the_model(board):
    b, link, _ = board
    banner = link.hello(session=0x5A5A)
    check_banner(banner, SEED, "seed_arm.toml")  # version, hash, joints, rate
    assert banner.version == PROTOCOL_VERSION == 4
    assert banner.protocol_hash == protocol_hash_bytes()  # the table the host speaks
    assert banner.session == 0x5A5A
    assert banner.boot_id == 0xB007 == b.info["boot_id"]
    assert banner.model_hash == model_hash_prefix(SEED)
    assert banner.rate_mhz == rate_mhz(RATE) == 200000
    assert banner.queue_depth == queue_depth(SEED, load_board("uno")) == b.info["queue_depth"]
    assert (banner.n_joints, banner.max_payload) == (2, 58)
    assert banner.board == BoardKind.NATIVE
    assert banner.reset_cause == 1  # power-on
    assert banner.state in (State.LIMP, State.HOLD)


@pytest.mark.native
def test_sequenced_frames_without_a_session_are_refused(board):
    _, link, _ = board
    link.send(Start(), seq=1)
    nak = link.expect(Nak)
    assert nak.reason == NakReason.NO_SESSION


# ----------------------------------------------------------------------------- pieces


@pytest.mark.native
def test_pieces_are_acknowledged_with_credits(board):
    _, link, _ = board
    banner = link.hello()
    depth = banner.queue_depth
    pieces = quintic_move()  # two frames per piece: the open slot is not a credit
    frames = move_messages(pieces)
    assert len(frames) == 2 * len(pieces)
    want, got = [], []
    for k, m in enumerate(frames):
        seq = link.send(m)
        ack = link.expect(Ack, where=lambda a, s=seq: a.seq == s)
        got.append((ack.status, ack.credits))
        committed = (k + 1) // 2
        want.append((AckStatus.OK, depth - committed - (k % 2 == 0)))
    assert got == want
    s = link.status()
    assert (s.queue_used, s.credits) == (len(pieces), depth - len(pieces))


@pytest.mark.native
def test_a_gap_is_naked_once_with_the_expected_seq(board):
    _, link, _ = board
    link.hello()
    first, second, third = move_messages(seed_move())
    s1 = link.send(first)
    assert link.expect(Ack).seq == s1
    link.send(third, seq=s1 + 2)           # s1 + 1 was lost
    link.send(third, seq=s1 + 3)           # later frames are dropped silently
    nak = link.expect(Nak)
    assert (nak.expected, nak.reason) == (s1 + 1, NakReason.GAP)
    link.send(second, seq=s1 + 1)          # go-back-N
    link.send(third, seq=s1 + 2)
    assert [a.seq for a in (link.expect(Ack), link.expect(Ack))] == [s1 + 1, s1 + 2]
    link.seq = s1 + 2
    s = link.status()
    assert (s.rx_gaps, s.queue_used) == (1, 3)
    assert not [m for m in link.inbox if isinstance(m, Nak)]


@pytest.mark.native
def test_a_duplicate_is_reacknowledged_and_not_applied_twice(board):
    _, link, _ = board
    depth = link.hello().queue_depth
    first = move_messages(seed_move())[0]
    seq = link.send(first)
    assert link.expect(Ack).credits == depth - 1
    link.send(first, seq=seq)              # its ACK was lost: the host resends it
    again = link.expect(Ack)
    assert (again.seq, again.status, again.credits) == (seq, AckStatus.OK, depth - 1)
    s = link.status()
    assert (s.rx_dups, s.queue_used) == (1, 1)


@pytest.mark.native
def test_a_bad_crc_frame_is_counted_and_ignored(board):
    _, link, _ = board
    link.hello()
    body = bytearray(frame_body(Header(0x11, 0, link.seq + 1), b""))
    body[2] ^= 0x40                         # one bit of the seq flipped after the CRC
    link.write(cobs.encode(bytes(body)) + b"\x00")
    link.pump(0.05)
    assert not link.replies((Ack, Nak))
    s = link.status()
    assert s.rx_bad_crc == 1
    assert s.rx_ok >= 3 and s.rx_bad_message == 0


@pytest.mark.native
def test_refusals_carry_their_status(board):
    _, link, _ = board
    depth = link.hello().queue_depth
    first, second, _ = move_messages(seed_move())
    link.send(first)
    assert link.expect(Ack).status == AckStatus.OK
    late = type(second)(second.start_tick + 1, second.ticks, second.degree, 0, second.diffs,
                        second.last)
    link.send(late)
    ack = link.expect(Ack)
    assert (ack.status, ack.credits) == (AckStatus.DISCONTINUOUS, depth - 1)
    link.send(Limp(0x1234))
    assert link.expect(Ack).status == AckStatus.BAD_CONFIRM
    link.send(ClearFault(FaultCode.ESTOP))
    assert link.expect(Ack).status == AckStatus.BAD_STATE
    link.write(encode_frame(Header(0x11, 0, link.seq + 1), b"\x01"))  # START with a payload
    link.seq += 1
    assert link.expect(Ack).status == AckStatus.BAD_MESSAGE
    link.write(encode_frame(Header(0x7E, 0, 0), b""))  # unknown type: counted only
    assert link.status().rx_bad_message == 2


@pytest.mark.native
def test_a_piece_beyond_the_difference_widths_is_refused(board):
    """The link layer loads D1..Dd only if each fits the bytes the piece pass keeps of it
    (RT_FD_BYTES_k: its bytes from W_k up are the sign); otherwise BAD_PIECE, nothing
    stored, the slot still free. The edges of each width are accepted."""
    from armloop.codegen.pieces_fixed import fd_widths
    from armloop.host.link.messages import PieceMessage

    _, link, _ = board
    depth = link.hello().queue_depth
    w = fd_widths(SEED)
    assert w[0] < 8 and w[1] < w[0]

    def send(diffs, degree, first=0, ticks=10):
        link.send(PieceMessage(0, ticks, degree, first, diffs))
        return link.expect(Ack)

    top1, top2 = 1 << (8 * w[0] - 1), 1 << (8 * w[1] - 1)
    for d1 in (top1, -top1 - 1, 1 << 62, -(1 << 63)):
        ack = send(((0, d1), (0, 0)), 1)
        assert (ack.status, ack.credits) == (AckStatus.BAD_PIECE, depth), d1
    ack = send(((0, 0, 0, top2),), 3)  # D3 past W_3
    assert (ack.status, ack.credits) == (AckStatus.BAD_PIECE, depth)
    ack = send(((0, 0, -top2 - 1),), 2)  # D2 past W_2 (but within W_1)
    assert (ack.status, ack.credits) == (AckStatus.BAD_PIECE, depth)
    assert link.status().queue_used == 0
    # each Dk up to the edges of its width passes the width test, and the envelope then
    # refuses what no arm could do (docs/safety.md): nothing stored either way
    ack = send(((-(1 << 63), top1 - 1, -top2, top2 - 1, -top2, top2 - 1),), 5, ticks=1)
    assert (ack.status, ack.credits) == (AckStatus.LIMIT, depth)  # D0 far past a limit
    ack = send(((0, top1 - 1, 0),), 2, ticks=1)
    assert (ack.status, ack.credits) == (AckStatus.SPEED, depth)
    ack = send(((0, 0, top2 - 1),), 2, ticks=1)
    assert (ack.status, ack.credits) == (AckStatus.ACCEL, depth)
    assert link.status().queue_used == 0


@pytest.mark.native
def test_a_full_queue_naks_and_does_not_consume(board):
    _, link, _ = board
    depth = link.hello().queue_depth
    piece = move_messages(seed_move())[0]   # only its type: holds at 0 continue each other
    for k in range(depth):
        p = type(piece)(10 * k, 10, 0, 0, ((0,), (0,)), False)
        link.send(p)
        assert link.expect(Ack).credits == depth - 1 - k
    extra = type(piece)(10 * depth, 10, 0, 0, ((0,), (0,)), False)
    seq = link.send(extra)
    nak = link.expect(Nak)
    assert (nak.expected, nak.reason, nak.credits) == (seq, NakReason.QUEUE_FULL, 0)


def _credit_rule(state, queue_used, depth, last_from, told):
    """The board's CREDITS rule, tick by tick (docs/protocol.md, "Credits"): after tick k
    (state, committed slots) the poll reports when a slot freed since the host was last
    told, or again every LINK_CREDITS_REPEAT_TICKS while slots stay free in RUN and the
    queued move has not reached its LAST piece (committed from tick ``last_from`` on).
    ``told``: tick -> credits of the other frames that carried them (ACKs). The ticks
    with a report and their credits."""
    repeat = math.ceil(RATE * CREDITS_REPEAT_MS / 1000)
    c_told, at, out = told[min(told)], min(told), []
    for k in range(min(told), len(state)):
        if k in told:
            c_told, at = told[k], k
        c = depth - int(queue_used[k])
        c_told = min(c_told, c)
        if c and (c > c_told or (state[k] == State.RUN and k < last_from
                                 and k - at >= repeat)):
            out.append((k, c))
            c_told, at = c, k
    return out


@pytest.mark.native
def test_the_board_reports_each_freed_slot_unsolicited(tmp_path):
    """Step by step: the board sends CREDITS in the poll after the tick that frees a slot,
    naming the last frame it accepted, repeats it every 20 ms while the slot stays free and
    the move goes on, stops repeating once the LAST piece is queued, and STATUS counts the
    credits after the same sequence number; every report as the rule above says."""
    from armloop.hil.targets.native_board import NativeBoard, read_record

    rec = tmp_path / "ticks.bin"
    with NativeBoard(SEED, step=True, record=rec) as b:
        link = Link(b.port)
        try:
            b.run_ticks(2)
            depth = link.hello().queue_depth
            b.run_ticks(1)
            told = {}

            def hold_piece(k, last=False):  # holds at 0: each continues the one before
                seq = link.send(PieceMessage(10 * k, 10, 0, 0, ((0,), (0,)), last))
                ack = link.expect(Ack, where=lambda a: a.seq == seq)
                told[b.run_ticks(0)] = ack.credits
                return ack

            for k in range(depth):
                assert hold_piece(k).credits == depth - 1 - k
            start = link.send(Start())
            assert link.expect(Ack, where=lambda a: a.seq == start).status == AckStatus.OK
            reports = []

            def run(n):
                for _ in range(n):
                    tick = b.run_ticks(1, link.written)
                    link.pump(0.004)
                    reports.extend((tick, m) for m in link.replies((Credits,)))
                    link.send(HostHeartbeat(tick))  # the board's clock is its ticks here

            run(25)  # two pieces end: two slots free, repeated meanwhile
            assert [m.seq for _, m in reports] == [start] * len(reports)
            k = depth
            assert hold_piece(k).credits == 1
            last_from = b.run_ticks(0) + 1
            assert hold_piece(k + 1, last=True).credits == 0
            run(30)
            seq = link.send(TelemetryRate(0, 1))
            told[b.run_ticks(0)] = link.expect(Ack, where=lambda a: a.seq == seq).credits
            run(1)
            s = link.expect(Status)
            assert (s.seq, s.credits) == (seq, depth - s.queue_used)
        finally:
            link.close()
    r = read_record(rec, SEED.n)
    by_tick = {int(t): i for i, t in enumerate(r["tick"])}
    got = [(t, m.credits) for t, m in reports]
    assert all(m.state == r["state"][by_tick[t]] for t, m in reports)
    want = _credit_rule(r["state"][:max(by_tick) + 1], r["queue_used"], depth,
                        last_from, told)
    # the record's index is its tick - 1 (the first tick is tick 1)
    want = [(k + 1, c) for k, c in want if k + 1 <= got[-1][0]]
    assert got == want
    assert len(got) >= 6  # freed slots and repeats both exercised


_SEQ_STEPS = st.lists(st.sampled_from([0, 0, 0, 1, 2, 3, -1, -2, -40000]), min_size=1,
                      max_size=12)


@pytest.mark.native
@settings(derandomize=True, max_examples=15, deadline=None)
@given(steps=_SEQ_STEPS)
def test_sequence_rule_matches_the_protocol(steps):
    """Random next/gap/duplicate runs: the board answers exactly as docs/protocol.md.

    Each step sends a harmless sequenced frame (TELEMETRY_RATE 0, 0) at ``expected +
    step``; the Python model of section 3 predicts every ACK and NAK.
    """
    from armloop.hil.targets.native_board import NativeBoard

    global _SHARED
    if _SHARED is None:
        _SHARED = NativeBoard(SEED, fast=True)
        _SHARED_LINK[0] = Link(_SHARED.port)
    link = _SHARED_LINK[0]
    link.hello(session=len(steps) + 1)
    expected, naked, want = link.seq + 1, False, []
    for step in steps:
        seq = (expected + step) % 65536
        link.send(TelemetryRate(0, 0), seq=seq)
        d = (seq - expected) % 65536
        if d == 0:
            want.append(("ack", seq))
            expected, naked = expected + 1, False
        elif d < 32768:
            if not naked:
                want.append(("nak", expected))
            naked = True
        else:
            want.append(("ack", (expected - 1) % 65536))
    link.send(Hello(PROTOCOL_VERSION, 0xE0D))  # end marker
    link.expect(Banner, where=lambda b: b.session == 0xE0D, keep=True)
    got = [("ack", m.seq) if isinstance(m, Ack) else ("nak", m.expected)
           for m in link.replies((Ack, Nak))]
    assert got == want


_SHARED = None
_SHARED_LINK: list[Link] = [None]  # type: ignore[list-item]


@pytest.fixture(scope="module", autouse=True)
def _stop_shared():
    yield
    global _SHARED
    if _SHARED is not None:
        _SHARED_LINK[0].close()
        _SHARED.close()
        _SHARED = None


# ----------------------------------------------------------------------------- reports


@pytest.mark.native
def test_telemetry_arrives_at_the_configured_rate(board):
    _, link, _ = board
    link.hello()
    link.send(TelemetryRate(3, 7))
    link.expect(Ack, where=lambda a: a.seq == link.seq)
    link.pump(0.4)
    joints = [m for m in link.inbox if isinstance(m, Joints)]
    status = [m for m in link.inbox if isinstance(m, Status)]
    assert len(joints) >= 20 and len(status) >= 8
    assert set(np.diff([m.tick for m in joints])) == {3}
    assert set(np.diff([m.tick for m in status])) == {7}
    assert all(m.joint_first == 0 and len(m.joints) == 2 for m in joints)
    # the ideal plant: measured = setpoint; effort = the gravity hold's torque share
    q, q_des, effort = joints[-1].joints[0]
    assert q == q_des
    assert effort > 0


@pytest.mark.native
def test_board_heartbeats_when_it_has_nothing_else_to_say(board):
    _, link, _ = board
    link.hello()
    link.inbox.clear()
    link.pump(0.35)
    beats = [m for m in link.inbox if isinstance(m, BoardHeartbeat)]
    assert 2 <= len(beats) <= 4
    assert all(m.boot_id == 0xB007 for m in beats)


# ----------------------------------------------------------------------------- execution


@pytest.mark.native
@pytest.mark.parametrize("make", [seed_move, quintic_move], ids=["trapezoid", "quintic"])
def test_executed_setpoints_equal_the_integer_reference(fast_board, make):
    _, link, rec = fast_board
    link.hello()
    pieces = make()
    assert all(a.status == AckStatus.OK for a in send_move(link, pieces))
    link.send(Start())
    assert link.expect(Ack, where=lambda a: a.seq == link.seq).status == AckStatus.OK
    link.wait_state(State.HOLD)
    link.pump(0.05)
    got = run_setpoints(rec)
    want = (evaluate_ticks(pieces) >> 32).astype(np.int32)
    assert got.shape == want.shape
    assert np.array_equal(got, want)  # 0 LSB
    assert link.status().fault == FaultCode.NONE


@pytest.mark.native
def test_pieces_sent_while_stopping_leave_the_stop_alone(board):
    """A STOP keeps the running slot as the stop pieces (the queue's spare takes its place
    in the ring): pieces queued while it decelerates fill the ring, not the stop, which
    decelerates at a_max to rest; after a flush the next move, through every ring position
    (the exchanged one too), runs with the integer reference's setpoints."""
    from armloop.hil.targets.native_board import read_record

    _, link, rec = board
    depth = link.hello().queue_depth
    first = seed_move()
    assert len(first) < depth  # all queued at once
    assert all(a.status == AckStatus.OK for a in send_move(link, first))
    link.send(Start())
    assert link.expect(Ack, where=lambda a: a.seq == link.seq).status == AckStatus.OK
    link.pump(0.3)  # well into the move (real time: 60 ticks)
    link.send(Stop())
    assert link.expect(Ack, where=lambda a: a.seq == link.seq).status == AckStatus.OK
    assert all(a.status == AckStatus.OK for a in send_move(link, first))  # while STOPPING
    link.wait_state(State.HOLD)
    link.pump(0.05)
    r = read_record(rec, SEED.n)
    stop = np.nonzero(r["state"] == State.STOPPING)[0]
    q = r["q_des"][stop[0]:stop[-1] + 2, 0].astype(np.int64)  # to the first held output
    v = np.diff(q)
    a = 2.0 * CPR * 256 / RATE**2
    assert v[0] > 0 and np.all(np.diff(v) <= 1) and np.all(np.diff(v) >= -2 * a)
    assert 0 <= v[-1] < 2 * a and np.mean(-np.diff(v)) == pytest.approx(a, rel=0.05)
    held = [int(x) for x in r["q_des"][-1]]
    assert held[0] == q[-1]
    link.send(Stop())  # in HOLD: flushes the pieces queued meanwhile
    assert link.expect(Ack, where=lambda a: a.seq == link.seq).status == AckStatus.OK
    assert link.status().queue_used == 0
    # a whole queue of linear pieces from the held pose, each joint at its own speed per
    # piece: every ring position once, the spare that took the kept slot's place too
    second, start, d0 = [], 0, [h << 32 for h in held]
    for i in range(depth):
        d1 = [(i + 1) << 34, -((depth - i) << 33)]
        ticks = 7 + i
        second.append(FixedPiece(start, ticks, 1, tuple(zip(d0, d1, strict=True))))
        d0 = [x + ticks * y for x, y in zip(d0, d1, strict=True)]
        start += ticks
    assert all(a.status == AckStatus.OK for a in send_move(link, second))
    link.send(Start())
    assert link.expect(Ack, where=lambda a: a.seq == link.seq).status == AckStatus.OK
    link.wait_state(State.HOLD)
    link.pump(0.05)
    r = read_record(rec, SEED.n)
    run = np.nonzero(r["state"] == State.RUN)[0]
    k = run[np.nonzero(np.diff(run) > 1)[0][-1] + 1]  # the second run's first tick
    got = r["q_des"][k:k + start]
    want = (evaluate_ticks(second) >> 32).astype(np.int32)
    assert np.array_equal(got, want)  # 0 LSB
    assert link.status().fault == FaultCode.NONE


@pytest.mark.native
def test_a_stop_with_every_joint_at_rest_holds_at_once(board):
    """STOP while the running piece holds still (D1 = 0 for every joint): no joint to
    decelerate, so the tick that takes the stop ends in HOLD, at the same pose."""
    from armloop.hil.targets.native_board import read_record
    from armloop.host.link.messages import PieceMessage

    _, link, rec = board
    link.hello()
    link.pump(0.05)
    held = [int(x) for x in read_record(rec, SEED.n)["q_des"][-1]]
    link.send(PieceMessage(0, 1000, 0, 0, tuple((h << 32,) for h in held), last=True))
    assert link.expect(Ack, where=lambda a: a.seq == link.seq).status == AckStatus.OK
    link.send(Start())
    assert link.expect(Ack, where=lambda a: a.seq == link.seq).status == AckStatus.OK
    link.pump(0.05)
    link.send(Stop())
    assert link.expect(Ack, where=lambda a: a.seq == link.seq).status == AckStatus.OK
    link.pump(0.1)
    link.send(TelemetryRate(0, 0))  # not silent
    link.pump(0.05)
    r = read_record(rec, SEED.n)
    states = r["state"]
    run = np.nonzero(states == State.RUN)[0]
    assert run.size > 0 and State.STOPPING not in set(states)
    assert set(states[run[-1] + 1:]) == {State.HOLD} and run[-1] + 1 < len(states)
    assert {tuple(q) for q in r["q_des"][run[0]:]} == {tuple(held)}
    assert link.status().fault == FaultCode.NONE


@pytest.mark.native
def test_host_silence_stops_the_move_and_holds(board):
    _, link, rec = board
    from armloop.hil.targets.native_board import read_record

    link.hello()
    link.send(TelemetryRate(0, 0))
    pieces = seed_move()
    send_move(link, pieces)
    link.send(Start())
    t_start = time.monotonic()
    assert link.expect(Ack, where=lambda a: a.seq == link.seq).status == AckStatus.OK
    fault = link.expect(Fault, timeout=3.0)   # the host says nothing more
    silent = time.monotonic() - t_start
    assert fault.code == FaultCode.LINK_LOSS
    assert 0.45 < silent < 1.5
    time.sleep(0.1)
    link.pump()
    r = read_record(rec, SEED.n)
    run = np.nonzero(r["mode"] == 2)[0]
    q = r["q_des"][:, 0].astype(np.int64)
    want = evaluate_ticks(pieces) >> 32
    stop = np.nonzero(r["state"] == State.STOPPING)[0]
    assert stop.size > 0, "no deceleration"
    # before the loss the move exactly (the stop's first output still continues it);
    # then the velocity falls at a_max = 2 rad/s^2 (counts Q8 per tick^2) to rest
    k0 = run[0]
    assert np.array_equal(q[k0:stop[0] + 1], want[:stop[0] + 1 - k0, 0])
    a = 2.0 * CPR * 256 / RATE**2
    v = np.diff(q[stop[0]:run[-1] + 2])
    assert v[0] > 0 and np.all(np.diff(v) <= 1) and 0 <= v[-1] < 2 * a
    assert np.mean(-np.diff(v)) == pytest.approx(a, rel=0.05)
    after = r[run[-1] + 2:]
    assert after.size > 5
    assert set(after["state"]) == {State.FAULT}
    assert set(after["fault"]) == {FaultCode.LINK_LOSS}
    assert len(set(after["q_des"][:, 0])) == 1  # held
    assert after["q_des"][0, 0] < want[-1, 0]   # short of the goal


@pytest.mark.native
def test_estop_latches_and_holds(fast_board):
    _, link, rec = fast_board
    link.hello()
    link.send(EStop())
    link.send(EStop())
    fault = link.expect(Fault)
    assert (fault.code, fault.state) == (FaultCode.ESTOP, State.FAULT)
    link.send(ClearFault(FaultCode.ESTOP))
    assert link.expect(Ack, where=lambda a: a.seq == link.seq).status == AckStatus.OK
    link.wait_state(State.HOLD)


# ----------------------------------------------------------------------------- PIL


@pytest.mark.native
def test_pil_steps_match_the_integer_reference_exactly_once(fast_board):
    _, link, _ = fast_board
    link.hello()
    link.send(Limp())
    assert link.expect(Ack).status == AckStatus.OK
    link.wait_state(State.LIMP)
    f = quantize(SEED)
    rng = np.random.default_rng(7)
    ref = intref.control_reset(f, [0, 0])
    for k in range(12):
        q_meas = [int(v) for v in rng.integers(-300, 300, 2)]
        q_des = [int(v) for v in rng.integers(-300 * 256, 300 * 256, 2)]
        qd = [int(v) for v in rng.integers(-5000, 5000, 2)]
        qdd = [int(v) for v in rng.integers(-500, 500, 2)]
        mode, ff = intref.MODE_TRACK, intref.FF_GRAVITY | intref.FF_DYNAMICS
        word = mode | ff << 8 | (0x10000 if k == 0 else 0)
        if k == 0:
            ref = intref.control_reset(f, q_meas)
        out = intref.control_step(f, ref, q_meas, q_des, qd, qdd, mode, ff)
        msg = PilStep(tuple(q_meas + q_des + qd + qdd + [word]))
        seq = link.send(msg)
        res = link.expect(PilResult)
        assert link.expect(Ack).seq == seq
        assert res.seq == seq
        assert list(res.outputs) == out.duty + out.torque + out.ff
        if k == 5:  # the ACK was lost: a duplicate resends the stored result only
            link.send(msg, seq=seq)
            again = link.expect(PilResult)
            assert again == res
            assert link.expect(Ack).seq == seq
    link.send(PilStep((0,) * 3))
    assert link.expect(Ack).status == AckStatus.BAD_MESSAGE


# ----------------------------------------------------------------------------- sanitizers


@pytest.mark.native
def test_sanitized_board_runs_a_move(tmp_path):
    from armloop.hil.targets.native_board import NativeBoard

    rec = tmp_path / "ticks.bin"
    with NativeBoard(SEED, fast=True, record=rec, sanitize=True) as b:
        link = Link(b.port)
        link.hello()
        link.write(bytes(range(1, 200)) + b"\x00")  # garbage: too long, resynchronised
        pieces = quintic_move()
        send_move(link, pieces)
        link.send(Start())
        link.expect(Ack, where=lambda a: a.seq == link.seq)
        link.wait_state(State.HOLD)
        assert link.status().rx_too_long == 1
        link.send(HostHeartbeat(5))
        link.close()
        code = b.close()
    assert code == 0, b.stderr
    assert "runtime error" not in b.stderr and "AddressSanitizer" not in b.stderr
    want = (evaluate_ticks(pieces) >> 32).astype(np.int32)
    assert np.array_equal(run_setpoints(rec), want)


# ----------------------------------------------------------------------------- AVR


@pytest.mark.avr
def test_avr_firmware_with_the_link_layer_fits_the_uno():
    from armloop.codegen.firmware_build import check_isr_code
    from armloop.hil.targets.native_board import build_link_firmware

    fw = build_link_firmware(SEED, "uno")
    assert fw.flash <= fw.flash_budget and fw.ram <= fw.ram_budget
    found = check_isr_code(fw.elf)
    assert not found["forbidden"] and not found["indirect"] and not found["allocators"]
    # frames are parsed in the main loop, never in the control tick
    assert not any(f.startswith(("rt_link", "link_", "uart_")) for f in found["reachable"])


@pytest.mark.simavr
def test_avr_firmware_prints_its_banner_on_simavr():
    from armloop.hil.runtime_sim import run
    from armloop.hil.targets.native_board import build_link_firmware

    fw = build_link_firmware(SEED, "uno")
    r = run(fw.elf, int(0.35 * 16e6))
    dec = FrameDecoder()
    msgs = [decode_message(f) for f in dec.feed(r.uart)]
    assert dec.rejected == 0
    banner = msgs[0]
    assert isinstance(banner, Banner)
    check_banner(banner, SEED)
    assert (banner.session, banner.board, banner.queue_depth) == (0, BoardKind.UNO,
                                                                  fw.queue_depth)
    kinds = {type(m) for m in msgs[1:]}
    assert Joints in kinds and Status in kinds
    last = [m for m in msgs if isinstance(m, Status)][-1]
    assert last.state == State.HOLD and last.overruns == 0
