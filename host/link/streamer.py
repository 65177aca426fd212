"""The move streamer: a move's fixed-point pieces onto the board, until it holds the end.

:func:`stream_move` first checks that the move can be streamed without an underrun on a
clean line (:mod:`armloop.host.link.streamability`), keeps the board's queue filled by its
credits (``PIECE`` frames through the session's window; the board reports a freed slot
itself), sends ``START`` once the queue is full or holds the whole move, caps the
retransmission backoff at what the queued run time allows, and waits until the board
holds the end, reporting progress through a callback.
Interrupted (``interrupts``, counted by the caller's Ctrl-C handler) it stops the
move with ``STOP`` and waits for the board to come to rest; a second interrupt sends
``ESTOP`` (:func:`stop_on_interrupt`). :func:`fixed_pieces` turns a planned trajectory
into the pieces it streams.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NoReturn

from armloop.codegen.envelope import require_within
from armloop.codegen.firmware_build import hold_frames, load_board, wired_board
from armloop.codegen.pieces_fixed import setpoint_q8
from armloop.codegen.streaming import (
    WORST_ROUND_TRIP_S,
    StreamingError,
    board_pieces,
    min_piece_ticks,
    refill_time,
    streamability,
)
from armloop.host.link.errors import (
    BoardFaultError,
    BoardResetError,
    LinkError,
    LinkLostError,
    MoveInterruptedError,
    MoveRefusedError,
    code_name,
)
from armloop.host.link.messages import (
    BAUD,
    BITS_PER_BYTE,
    ESTOP_REPEAT,
    AckStatus,
    BoardKind,
    FaultCode,
    PieceMessage,
    Start,
    State,
    Stop,
    piece_messages,
)
from armloop.host.link.session import POLL_S, BoardLink
from armloop.host.link.streamability import check_streamable
from armloop.host.link.transport import MAX_COPIES, Outstanding
from armloop.host.model.errors import ArmloopError

if TYPE_CHECKING:
    from armloop.codegen.pieces_fixed import FixedPiece
    from armloop.host.model.arm import ArmModel

#: How close the board's held setpoint must be to a move's first D0: one count, in Q8.
START_TOLERANCE_Q8 = 256

#: ``on_progress(pieces_queued, pieces, ticks_done, ticks, board_state)``: pieces the
#: board has ACKed of the move's total, board ticks run of the move's, state by name.
ProgressCallback = Callable[[int, int, int, int, str], None]

#: After an interrupted move's STOP: how long the board may take to report rest (s) before
#: the host sends ESTOP itself. The deceleration from v_max at a_max takes well under it.
REST_TIMEOUT_S = 5.0
#: After an ESTOP: how long to wait for the board's report of it (s).
ESTOP_CONFIRM_S = 1.0
#: States in which the board does not move.
AT_REST = (State.HOLD, State.FAULT, State.LIMP)
#: While the move runs, the retransmission timeout is capped at the queued run time
#: divided by this: a lost frame gets this many tries before the queue runs dry.
TRIES_IN_QUEUE = 4
#: On a lossy line frames go out in copies (Transport.copies), at most as many as keep
#: the move's PIECE frames within this share of the host→board bytes.
COPIES_LINE_SHARE = 0.5


@dataclass
class StreamResult:
    """What :func:`stream_move` did: pieces, frames, board time and the link's counters."""

    pieces: int
    frames: int
    ticks: int
    board_ticks: int | None
    stats: dict[str, Any]
    final_state: str

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def check_start(link: BoardLink, pieces: Sequence[FixedPiece], wait: float = 0.5) -> None:
    """Refuse a move whose first setpoint is more than one count from the pose the board
    holds (from JOINTS telemetry sent in the state the board is in now, not from a row of
    the move before, which ended between two rows; skipped when none arrives within
    ``wait`` s: the board checks the start itself)."""
    n = len(pieces[0].diffs)
    if not link.wait_for(lambda: link.joints_since_state(n), wait):
        return

    bad = [j for j in range(n)
           if abs(setpoint_q8(pieces[0].diffs[j][0]) - link.last_joints[j][1])
           > START_TOLERANCE_Q8]
    if bad:
        start = []
        for j in range(n):
            q8 = setpoint_q8(pieces[0].diffs[j][0])
            if link.model is not None:
                cpr = link.model.joints[j].encoder.counts / (2 * math.pi)
                start.append(f"{link.model.joint_names[j]} {math.degrees(q8 / 256 / cpr):.3f}°")
            else:
                start.append(f"joint {j} {q8 / 256:.2f} counts")
        raise MoveRefusedError(
            f"the move starts at {', '.join(start)}, but the board holds "
            f"{link.held_pose_text()}: plan the move from the pose the board holds",
            AckStatus.NOT_AT_START)


def estop_and_confirm(link: BoardLink, why: str, timeout: float = ESTOP_CONFIRM_S) -> str:
    """Send ``ESTOP`` three times and wait up to ``timeout`` s for the board to report the
    fault; what happened, as a sentence (never raises a link error: the ESTOP is sent
    before anything can fail, and a failure to confirm is said)."""
    link.estop()
    sent = f"ESTOP sent {ESTOP_REPEAT} times ({why})"
    seen = link.status_count
    try:
        link.wait_for(lambda: link.fault == FaultCode.ESTOP or link.status_count > seen + 2,
                      timeout)
    except LinkError as exc:
        return f"{sent}, but the board did not confirm it: {exc}"
    if link.fault == FaultCode.ESTOP:
        return (f"{sent}: the board reports fault ESTOP in state {link.state_name()} and holds "
                f"the pose with gravity feed-forward; `--clear-fault` on the next stream "
                f"releases it")
    if link.fault:
        return (f"{sent}: the board is in state {link.state_name()} with fault "
                f"{code_name(FaultCode, link.fault)} latched before the ESTOP")
    return (f"{sent}, but no report of it came within {timeout:g} s (last state "
            f"{link.state_name()}): check the board")


def stop_on_interrupt(link: BoardLink, interrupts: Callable[[], int],
                      on_notice: Callable[[str], None] | None = None,
                      rest_timeout: float = REST_TIMEOUT_S) -> NoReturn:
    """The user interrupted the move: ``STOP`` (a controlled stop at each joint's
    ``a_max``), then wait until the board reports rest. A second interrupt meanwhile
    (``interrupts() >= 2``), or no rest within ``rest_timeout`` s, sends ``ESTOP``.
    Always raises :class:`MoveInterruptedError` saying how the board ended up."""
    if on_notice is not None:
        on_notice("interrupted: stopping the move (STOP) and waiting for the board to come to "
                  "rest; Ctrl-C again sends ESTOP")
    stop_n: int | None = None
    acked_status: int | None = None
    deadline = link.clock() + rest_timeout
    link.on_acked = None
    while True:
        if interrupts() >= 2:
            raise MoveInterruptedError(estop_and_confirm(link, "a second Ctrl-C"), estop=True)
        if stop_n is None and link.can_send(False):
            stop_n = link.send_sequenced(Stop(), "STOP")
        link.poll(POLL_S)
        if stop_n is not None and link.acked(stop_n):
            # The tick after the ACK takes the STOP: judge from a STATUS sent after the ACK.
            if acked_status is None:
                acked_status = link.status_count
            elif link.status_count > acked_status and link.state in AT_REST:
                break
        if link.clock() > deadline:
            raise MoveInterruptedError(estop_and_confirm(
                link, f"the board did not report rest within {rest_timeout:g} s of the STOP"),
                estop=True)
    fault = (f" with fault {code_name(FaultCode, link.fault)} latched" if link.fault else "")
    raise MoveInterruptedError(
        f"the move was stopped (STOP): the board is at rest in state {link.state_name()}"
        f"{fault} and holds {link.held_pose_text()}")


def underrun_cause(pieces: Sequence[FixedPiece], depth: int, rate_hz: float,
                   baud: int = BAUD) -> str:
    """Why a queue runs dry, and what to do: said with an UNDERRUN fault."""
    n = len(pieces[0].diffs)
    shortest = min(p.ticks for p in pieces)
    try:
        need = min_piece_ticks(depth, rate_hz, n)
        refill = f"{refill_time(n, rate_hz).total(need) * 1e3:.0f} ms"
    except StreamingError:
        need, refill = None, "longer than any piece"
    cause = (f"The board's queue ran dry: it has {depth} slot{'s' if depth != 1 else ''} "
             f"and the shortest piece lasts {shortest} ticks ({shortest / rate_hz * 1e3:.0f} "
             f"ms at {rate_hz:g} Hz), while refilling a slot can take up to {refill}")
    if streamability(pieces, depth, rate_hz, baud).ok:
        return (f"{cause}; the pieces are long enough for a clean line, so the line or the "
                "host was slower than that (a lossy cable, a USB adapter with a long "
                "latency timer, a busy host): check the cable and rerun")
    return (f"{cause}. Fix: stream pieces made by armloop (they are merged to at least "
            f"{need} ticks), or get a deeper queue: fewer joints, a lower control rate, or a "
            "board with more RAM (the Mega)")


def stream_move(link: BoardLink, pieces: Sequence[FixedPiece],
                on_progress: ProgressCallback | None = None,
                timeout: float | None = None, check_pose: bool = True,
                interrupts: Callable[[], int] | None = None,
                on_notice: Callable[[str], None] | None = None,
                round_trip: float = WORST_ROUND_TRIP_S) -> StreamResult:
    """Stream a move's fixed-point pieces and wait until the board holds its end.

    A move that cannot be streamed without an underrun on a clean line (a worst-case
    round trip of ``round_trip`` s, the port's baud rate, the board's queue depth) is
    refused first (:class:`~armloop.host.link.streamability.UnstreamableMoveError`).
    Piece frames are sent while the window and the board's credits allow; ``START`` goes
    out when the queue is full or holds the whole move: the queue's run time is all the
    time a burst of losses can take. Returns when the
    board is back in HOLD after the move's ticks; raises on a fault, a refusal, a reset
    or a lost link (after a best-effort STOP where the link still works).
    ``on_progress`` (:data:`ProgressCallback`) is called after every poll of the link.
    ``timeout`` (s): give up (with STOP) if the move has not ended by then; default the
    move's duration plus 10 s. ``interrupts()``: how many times the user asked to stop
    (a Ctrl-C counter); once it is non-zero the move ends by :func:`stop_on_interrupt`,
    which tells ``on_notice`` what it does.
    """
    if not pieces:
        raise ArmloopError("the move has no pieces to stream")
    if link.banner is None:
        raise LinkError("no handshake yet: open the link with BoardLink.open")
    rate = link.banner.rate_mhz / 1000.0
    total_ticks = sum(p.ticks for p in pieces)
    frames: list[tuple[int, PieceMessage]] = []  # (piece index, frame)
    for i, p in enumerate(pieces):
        frames += [(i, m) for m in piece_messages(p, last=i == len(pieces) - 1)]
    last_frame = {i: k for k, (i, _) in enumerate(frames)}
    timeout = (total_ticks / rate + 10.0) if timeout is None else timeout
    acked = {"frames": 0, "pieces": 0, "ticks": 0}
    frame_of_n: dict[int, int] = {}

    def on_acked(e: Outstanding) -> None:
        k = frame_of_n.get(e.n)
        if k is None:
            return
        acked["frames"] += 1
        i = frames[k][0]
        if last_frame[i] == k:
            acked["pieces"] += 1
            acked["ticks"] += pieces[i].ticks

    if link.model is not None:  # what the board would refuse, named before anything moves
        require_within(link.model, pieces)
    held = bool(board_hold_frames(link))
    check_streamable(pieces, link.banner.queue_depth, rate, _baud(link), round_trip, held)
    link.check_fault()
    if check_pose:
        check_start(link, pieces)
    link.on_acked = on_acked
    link.transport.hold_behind_piece = board_hold_frames(link)
    move_bytes_s = sum(len(m.encode()) for _, m in frames) / (total_ticks / rate)
    link.transport.max_copies = max(1, min(MAX_COPIES, int(
        COPIES_LINE_SHARE * _baud(link) / BITS_PER_BYTE / move_bytes_s)))
    next_frame = 0
    start_n: int | None = None
    start_tick: int | None = None
    start_reports: int | None = None
    seen_run = False
    done_ticks = 0
    deadline = link.clock() + timeout
    several = len(frames) > len(pieces)
    try:
        while True:
            if interrupts is not None and interrupts():
                stop_on_interrupt(link, interrupts, on_notice)
            while next_frame < len(frames):
                i, m = frames[next_frame]
                opens = m.joint_first == 0
                if not link.can_send(opens):
                    break
                label = f"PIECE {i + 1}/{len(pieces)}" + (
                    f" (joints from {m.joint_first})" if several else "")
                frame_of_n[link.send_sequenced(m, label, opens_slot=opens)] = next_frame
                next_frame += 1
            # Before START the board consumes nothing: the ACKs' credits are exact, and
            # the queue is full once every frame sent is ACKed and none is left.
            queue_full = (next_frame < len(frames) and link.in_flight == 0
                          and not link.can_send(True) and acked["pieces"] > 0)
            if start_n is None and (acked["pieces"] == len(pieces) or queue_full):
                if link.can_send(False):
                    start_n = link.send_sequenced(Start(), "START")
            link.poll(POLL_S)
            link.check_fault()
            if start_n is not None and link.acked(start_n):
                if start_tick is None:
                    # The first tick reported after the START was ACKed: never before it.
                    if start_reports is None:
                        start_reports = link.reports
                        link.tick = None
                    elif link.tick is not None and link.reports > start_reports:
                        start_tick = link.tick
                if link.state in (State.RUN, State.STOPPING):
                    seen_run = True
            if start_tick is not None and link.tick is not None:
                done_ticks = (link.tick - start_tick) % (1 << 32)
                # The pieces the host knows queued, less the ticks run (the report's tick
                # is a little old, the ACKs may lag: the estimate errs short).
                queued_s = max(acked["ticks"] - done_ticks, 0) / rate
                link.rto.cap = queued_s / TRIES_IN_QUEUE
            if on_progress is not None:
                on_progress(acked["pieces"], len(pieces), done_ticks, total_ticks,
                            link.state_name())
            if (start_n is not None and link.acked(start_n) and acked["frames"] == len(frames)
                    and link.state == State.HOLD and start_tick is not None
                    and (seen_run or done_ticks >= total_ticks)):
                break
            if link.clock() > deadline:
                raise LinkError(f"the move did not end within {timeout:.1f} s (board state "
                                f"{link.state_name()}, {acked['pieces']}/{len(pieces)} "
                                f"pieces queued)")
    except MoveRefusedError as exc:
        if exc.status == AckStatus.DISCONTINUOUS and start_n is not None:
            # a stop flushed the queue while the piece was on its way or under the board's
            # check (an underrun most often): the fault is the news, with its cause
            try:
                _fault_behind_refusal(link)
            except BoardFaultError as fault:
                if fault.code == FaultCode.UNDERRUN:
                    raise BoardFaultError(
                        f"{fault}. {underrun_cause(pieces, link.banner.queue_depth, rate)}",
                        fault.code) from None
                raise
        link.stop()
        raise
    except LinkError as exc:
        if not isinstance(exc, (LinkLostError, BoardResetError, BoardFaultError,
                                MoveInterruptedError)):
            link.stop()
        if isinstance(exc, BoardFaultError) and exc.code == FaultCode.UNDERRUN:
            cause = underrun_cause(pieces, link.banner.queue_depth, rate, _baud(link))
            raise BoardFaultError(f"{exc}. {cause}", exc.code) from None
        raise
    except KeyboardInterrupt:
        link.stop()
        raise
    finally:
        link.on_acked = None
        link.transport.hold_behind_piece = None
        link.rto.cap = None
        link.transport.max_copies = MAX_COPIES
    return StreamResult(len(pieces), len(frames), total_ticks, done_ticks,
                        link.stats.as_dict(link.decoder), link.state_name())


def _fault_behind_refusal(link: BoardLink, wait: float = 1.0) -> None:
    """A piece refused DISCONTINUOUS while the move ran: the board refuses the pieces of a
    move it stopped (an underrun, a fault) as not continuing anything. Raise that fault
    (:class:`BoardFaultError`) if the board reports one within ``wait`` s."""
    deadline = link.clock() + wait
    while True:
        try:
            link.wait_for(lambda: bool(link.faults or link.fault),
                          max(0.0, deadline - link.clock()))
            break
        except MoveRefusedError:
            continue  # the stopped move's later frames, refused alike
        except BoardFaultError:
            raise
        except LinkError:
            return
    link.check_fault()


def board_hold_frames(link: BoardLink) -> int | None:
    """Sequenced frames the board keeps while it checks a PIECE frame (its frame hold,
    ``armloop.codegen.firmware_build.hold_frames`` of the board the model is wired for),
    or None when no frame waits for a check: the native board checks a piece in the poll
    that took it. Without a model, none (the host waits for each piece frame's ACK)."""
    if link.banner is not None and link.banner.board == BoardKind.NATIVE:
        return None
    if link.model is None:
        return 0
    return hold_frames(load_board(wired_board(link.model)))


def _baud(link: BoardLink) -> int:
    """The port's baud rate (pyserial's ``baudrate``; the protocol's default otherwise)."""
    baud = getattr(link.port, "baudrate", None)
    return int(baud) if isinstance(baud, (int, float)) and baud > 0 else BAUD


def fixed_pieces(model: ArmModel, pp: Any, min_ticks: int | None = None,
                 depth: int | None = None) -> list[FixedPiece]:
    """A trajectory (rad, s) as the firmware's fixed-point pieces, in each joint's counts,
    none shorter than the board's queue needs.

    ``armloop.codegen.streaming.board_pieces``: sliver pieces merged into quintic pieces
    within one count of the plan (or the move re-timed), the minimum ``min_ticks`` and
    the queue ``depth`` defaulting to those of the board the arm is wired for
    (``armloop.codegen.streaming.default_figures``); long curved pieces split so each is
    refilled in time; joints with other encoders scaled to the first one's counts
    (exactly: a power of two for binary encoders); a piece whose differences leave the
    widths the firmware keeps of them is refused (``armloop.codegen.pieces_fixed.check_fd_widths``).
    """
    return board_pieces(model, pp, min_ticks, depth=depth)[0]
