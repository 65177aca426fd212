"""How short a piece the board can take: queue depth, the link's refill time, the minimum.

The board runs the piece at the front of its queue of ``D`` slots; the slot frees when
the next piece begins. From then the host has until the queued pieces run out to refill
it: the ``D - 1`` pieces queued behind the freed slot (the one just begun among them).
The refill of a piece of ``M`` ticks takes ``T_refill(M)`` at worst (:func:`refill_time`):

* **credit notice** -- the host learns of the free slot from the ACK of a credit probe it
  sends every :data:`CREDIT_PROBE_S` while its pieces wait for credits: up to one probe
  period, then the probe's round trip (:data:`USB_LATENCY_S` each way, the frames' time
  on the wire);
* **host** -- one poll period of the streamer (:data:`HOST_POLL_S`);
* **down** -- the piece's PIECE frames (one joint per frame at degree 5, 66 bytes each)
  at the baud rate, plus :data:`USB_LATENCY_S`;
* **board** -- the main loop may be behind one control tick, then checks the piece's
  motion envelope over every state of every joint (``(M + 1)·n`` states, at most
  :data:`ENVELOPE_CYCLES_PER_JOINT_STATE` cycles each, measured on the emulated Uno) with
  what the control tick leaves of the CPU (at least ``1 -`` :data:`TICK_CPU_SHARE`); a
  piece of degree 0 or 1 is checked at its first and last states only.

The check grows with the length of the piece being refilled, so a long piece behind
short ones can run the queue dry as surely as a sliver: a curved piece may be at most as
long as the pieces queued ahead of it can cover, ``T_refill(M) <= (their ticks) / f``
(:func:`longest_next_piece`); :func:`refill_shortfalls` checks a whole sequence. Every
piece lasts at least ``L`` ticks, with

    (D - 1) · L / f  >=  T_refill(2·L)

so that behind pieces of ``L`` ticks a piece of ``2·L`` can be checked: any longer curved
piece then splits, exactly, into parts of at least ``L`` that grow from one to the next
(:func:`split_for_refill`). :func:`min_piece_ticks` is the smallest such ``L``; none
exists when ``D = 1`` or when the board checks a piece slower than half its running
time. Degree 5 is assumed for the frames (the most bytes), so one minimum holds for
every move of a model on a board.

:func:`queue_depth` (the slots that fit the queue's share of RAM) lives with the build,
``armloop.codegen.firmware_build``; :func:`streaming_figures` puts the two together for
``armloop build`` and the docs, and :func:`board_pieces` is what every streamed move goes
through: the trajectory merged so that no piece is shorter than the minimum
(``armloop.host.model.trajectory.merge``), long curved pieces split, quantized, checked.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from armloop.codegen import protocol as P
from armloop.codegen.envelope import check_pieces
from armloop.codegen.firmware_build import (
    PIECE_BYTES,
    QUEUE_RAM_SHARE,
    SLOT_OVERHEAD,
    Board,
    board_names,
    load_board,
    queue_depth,
)
from armloop.codegen.pieces_fixed import (
    MAX_DEGREE,
    FixedPiece,
    fd_widths,
    quantize_trajectory,
)
from armloop.codegen.quantize import F_CPU
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError, PlanningError
from armloop.host.model.trajectory.merge import MergeResult, merge_short_pieces
from armloop.host.model.trajectory.pieces import (
    FloatPiece,
    PiecewisePolynomial,
    shift_polynomial,
)
from armloop.host.model.trajectory.ticks import on_whole_ticks

#: A USB-serial adapter holds received bytes up to its latency timer (FTDI and CH340
#: default: 16 ms) before it sends them on; counted in each direction.
USB_LATENCY_S = 0.016
#: The streamer's poll period (``armloop.host.link.session.POLL_S``).
HOST_POLL_S = 0.002
#: The host's credit probe period while its pieces wait for a free slot
#: (``armloop.host.link.transport.CREDIT_PROBE_S``).
CREDIT_PROBE_S = 0.02
BITS_PER_BYTE = 10  # 8N1
#: Bytes a frame adds on the wire besides its payload: header, CRC, COBS code, delimiter.
FRAME_OVERHEAD = P.HEADER_SIZE + P.CRC_SIZE + 2
#: Cycles of the board's envelope check per joint and state of a piece, an upper bound:
#: ``armloop.hil.envelope_check.avr_check_cycles`` measures 822 on the first three joints
#: of six_joint_arm and 636 on the seed arm (the probe's own copying included).
ENVELOPE_CYCLES_PER_JOINT_STATE = 1000
#: The share of the CPU the control tick (nested interrupts included) may take: the
#: budget every build is held to (docs/firmware.md); the main loop has the rest.
TICK_CPU_SHARE = 0.40
#: How far (encoder counts of each joint) a merged piece may deviate from the plan: one
#: count, the resolution at which the board sees the joint at all (a hold dithers within
#: it); half a count refused or slowed most S-curve waypoint moves of generated arms.
MERGE_TOLERANCE_COUNTS = 1.0


class StreamingError(ArmloopError):
    """The board's queue cannot be kept filled (one slot, or pieces checked too slowly)."""


@dataclass(frozen=True)
class RefillTime:
    """The parts of :func:`refill_time` (s) for pieces of ``ticks`` ticks."""

    credit_notice: float
    host: float
    down: float
    board_fixed: float
    board_per_tick: float  # s of envelope check per tick of piece

    def total(self, ticks: int) -> float:
        return (self.credit_notice + self.host + self.down + self.board_fixed
                + self.board_per_tick * (ticks + 1))


def piece_frame_bytes(n_joints: int, degree: int = MAX_DEGREE) -> int:
    """Bytes on the wire of one piece's PIECE frames (joints packed as the host does)."""
    per = (P.MAX_PAYLOAD - P.message("PIECE").size) // (8 * (degree + 1))
    frames = math.ceil(n_joints / per)
    return sum(FRAME_OVERHEAD + P.message("PIECE").size
               + 8 * (degree + 1) * min(per, n_joints - k * per) for k in range(frames))


def refill_time(n_joints: int, rate_hz: float, baud: int = P.CONSTANTS_BY_NAME["BAUD"]
                ) -> RefillTime:
    """Worst time from a slot freeing to the next piece committed in it (module docstring)."""
    byte_s = BITS_PER_BYTE / baud
    probe = FRAME_OVERHEAD + P.message("TELEMETRY_RATE").size
    ack = FRAME_OVERHEAD + P.message("ACK").size
    notice = CREDIT_PROBE_S + 2 * USB_LATENCY_S + (probe + ack) * byte_s
    down = USB_LATENCY_S + piece_frame_bytes(n_joints) * byte_s
    check = (n_joints * ENVELOPE_CYCLES_PER_JOINT_STATE
             / (F_CPU * (1.0 - TICK_CPU_SHARE)))
    return RefillTime(notice, HOST_POLL_S, down, 1.0 / rate_hz, check)


def min_piece_ticks(depth: int, rate_hz: float, n_joints: int) -> int:
    """The shortest piece (ticks) that keeps a ``depth``-slot queue from running dry.

    The smallest L with ``(depth - 1)·L / rate >= T_refill(2·L)``: behind pieces of L
    ticks the board can check a piece of 2·L, so any longer piece splits into parts the
    queue covers (:func:`split_for_refill`). :class:`StreamingError` when there is none.
    """
    rt = refill_time(n_joints, rate_hz)
    if depth < 2:
        raise StreamingError(
            f"a queue of {depth} slot cannot be refilled while its piece runs: every move "
            "would have to fit one piece")
    per_tick = (depth - 1) / rate_hz - 2 * rt.board_per_tick  # s gained per tick of L
    if per_tick <= 0:
        raise StreamingError(
            f"the board checks a piece of {n_joints} joints slower than half its running "
            f"time at {rate_hz:g} Hz with {depth} slots")
    return max(1, math.ceil(rt.total(0) / per_tick))


def refill_seconds(rt: RefillTime, ticks: int, curved: bool) -> float:
    """:meth:`RefillTime.total` of a piece; one of degree 0 or 1 is checked at its first
    and last states only (firmware/src/runtime/envelope.c)."""
    return rt.total(ticks) if curved else rt.total(1)


def longest_next_piece(rt: RefillTime, ahead_ticks: int, rate_hz: float) -> int:
    """The longest curved piece (ticks) the board can check while ``ahead_ticks`` ticks of
    queued pieces run: ``T_refill(M) <= ahead / rate``."""
    return math.floor((ahead_ticks / rate_hz - rt.total(0)) / rt.board_per_tick)


def refill_shortfalls(pieces: Sequence[FixedPiece], depth: int, rate_hz: float) -> list[int]:
    """Indices of the pieces whose refill may outlast the pieces queued ahead of them
    (the ``depth - 1`` before each, the first ``depth`` loaded before the START)."""
    if len(pieces) <= depth:
        return []
    rt = refill_time(len(pieces[0].diffs), rate_hz)
    bad = []
    for i in range(depth, len(pieces)):
        ahead = sum(p.ticks for p in pieces[i - depth + 1:i])
        if refill_seconds(rt, pieces[i].ticks, pieces[i].degree >= 2) > ahead / rate_hz:
            bad.append(i)
    return bad


def split_for_refill(pp: PiecewisePolynomial, depth: int, rate_hz: float, n_joints: int,
                     min_ticks: int) -> PiecewisePolynomial:
    """``pp`` (every piece at least ``min_ticks`` long) with each curved piece longer than
    the pieces ahead of it cover (:func:`longest_next_piece`) split, exactly, into parts
    of at least ``min_ticks`` that grow from one to the next."""
    rt = refill_time(n_joints, rate_hz)
    out: list[FloatPiece] = []
    least = min_ticks + 0.01  # a part this long (in ticks) holds at least min_ticks ticks
    for p in pp.pieces:
        rest = p
        curved = bool(np.any(p.coeffs[:, 2:] != 0.0))
        while curved and out:
            # a span of x ticks' duration holds at least floor(x) tick instants, at most x + 1
            ahead = sum(math.floor(q.duration * rate_hz + 1e-9) for q in out[-(depth - 1):])
            allowed = longest_next_piece(rt, ahead, rate_hz)
            m = rest.duration * rate_hz
            if m + 1 <= allowed:
                break
            first = allowed - 1
            if m - first < least:
                first = m - least
            if first < least:
                break
            d = first / rate_hz
            out.append(FloatPiece(d, rest.coeffs))
            rest = FloatPiece(rest.duration - d, shift_polynomial(rest.coeffs, d))
        out.append(rest)
    return PiecewisePolynomial(out)


@dataclass(frozen=True)
class StreamingFigures:
    """Queue and minimum piece of one model on one board (``armloop build`` prints it)."""

    board: str
    n_joints: int
    rate_hz: float
    slot_bytes: int
    queue_depth: int
    queue_ram: int  # bytes of the slots (the spare included)
    min_piece_ticks: int | None  # None: no piece is long enough (see ``problem``)
    refill_ms: float | None
    problem: str | None

    @property
    def min_piece_ms(self) -> float | None:
        return None if self.min_piece_ticks is None else self.min_piece_ticks / self.rate_hz * 1e3

    @property
    def shallow(self) -> bool:
        """Few enough slots that every piece must outlast a whole refill on its own."""
        return self.queue_depth <= 2

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["min_piece_ms"] = self.min_piece_ms
        return d

    def warning(self) -> str | None:
        """What ``armloop build`` warns about a shallow queue: cause and fix; None if deep."""
        if not (self.shallow or self.problem):
            return None
        cause = (f"the piece queue has {self.queue_depth} slot"
                 f"{'s' if self.queue_depth != 1 else ''}: a slot takes {self.slot_bytes} "
                 f"bytes of RAM ({self.n_joints} joints x {PIECE_BYTES} + {SLOT_OVERHEAD}) and "
                 f"the queue {QUEUE_RAM_SHARE:.0%} of the {self.board}'s RAM")
        if self.problem:
            effect = self.problem
        else:
            effect = (f"every streamed piece must last at least {self.min_piece_ticks} ticks "
                      f"({self.min_piece_ms:.0f} ms at {self.rate_hz:g} Hz), so short moves "
                      "are merged or slowed down")
        return (f"{cause}; {effect}. Fixes: fewer joints (more slots fit), a lower "
                "control rate (fewer ticks to outlast a refill), or a board with more RAM "
                "(the Mega)")


def streaming_figures(model: ArmModel, board: Board | str) -> StreamingFigures:
    """Queue depth and minimum piece length of ``model`` on ``board``."""
    b = load_board(board) if isinstance(board, str) else board
    depth = queue_depth(model, b)
    slot = model.n * PIECE_BYTES + SLOT_OVERHEAD
    rate = model.control.rate_hz
    ticks, problem, refill = None, None, None
    try:
        ticks = min_piece_ticks(depth, rate, model.n)
        refill = refill_time(model.n, rate).total(ticks) * 1e3
    except StreamingError as exc:
        problem = str(exc)
    return StreamingFigures(b.name, model.n, rate, slot, depth, slot * (depth + 1), ticks,
                            refill, problem)


def merge_tolerance(model: ArmModel) -> np.ndarray:
    """Per joint, rad: :data:`MERGE_TOLERANCE_COUNTS` of its encoder."""
    return np.array([MERGE_TOLERANCE_COUNTS * 2 * math.pi / j.encoder.counts
                     for j in model.joints])


def merge_for_board(model: ArmModel, pp: PiecewisePolynomial, min_ticks: int,
                    depth: int) -> MergeResult:
    """``pp`` merged (or re-timed) so that every piece lasts at least ``min_ticks`` ticks
    at the model's rate, and long curved pieces split so a ``depth``-slot queue refills in
    time (:func:`split_for_refill`); merged pieces stay within :func:`merge_tolerance` and
    the limits, and the board's envelope (``armloop.codegen.envelope``) accepts them."""
    rate = model.control.rate_hz

    def split(traj: PiecewisePolynomial) -> PiecewisePolynomial:
        return split_for_refill(traj, depth, rate, model.n, min_ticks)

    def accept(traj: PiecewisePolynomial) -> str | None:
        try:
            pieces = _quantized(model, split(traj))
        except PlanningError as exc:  # a merged piece beyond the differences' widths
            return str(exc)
        refusal = check_pieces(model, pieces)
        if refusal is not None:
            return f"the board would refuse it: {refusal.describe()}"
        late = refill_shortfalls(pieces, depth, rate)
        return None if not late else f"piece {late[0]} could not be refilled in time"

    # 0.01 tick more: a span of L ticks' duration holds L or L + 1 tick instants, and
    # float breaks may fall a hair short of the duration they sum to
    merged = merge_short_pieces(pp, (min_ticks + 0.01) / rate, merge_tolerance(model),
                                model.v_max, model.a_max, model.j_max, accept=accept,
                                tick_hz=rate)
    return MergeResult(split(merged.trajectory), merged.stretch, merged.merged,
                       merged.deviation)


def _quantized(model: ArmModel, pp: PiecewisePolynomial) -> list[FixedPiece]:
    scaled, cpr0 = _scaled_to_first_counts(model, pp)
    return quantize_trajectory(scaled, cpr0, model.control.rate_hz, widths=fd_widths(model))


def _scaled_to_first_counts(model: ArmModel, pp: PiecewisePolynomial
                            ) -> tuple[PiecewisePolynomial, float]:
    counts = np.array([j.encoder.counts for j in model.joints], dtype=float)
    if pp.pieces[0].coeffs.shape[0] != model.n:
        raise ArmloopError(f"the trajectory has {pp.pieces[0].coeffs.shape[0]} joints, the "
                           f"model {model.n}")
    cpr0 = counts[0] / (2 * math.pi)
    if np.any(counts != counts[0]):
        ratio = (counts / counts[0])[:, None]
        pp = PiecewisePolynomial([FloatPiece(p.duration, p.coeffs * ratio) for p in pp.pieces])
    return pp, cpr0


def short_pieces(pieces: Sequence[FixedPiece], min_ticks: int) -> list[int]:
    """Indices of the pieces shorter than ``min_ticks`` (a move of one piece has none:
    nothing needs refilling while it runs)."""
    if len(pieces) < 2:
        return []
    return [i for i, p in enumerate(pieces) if p.ticks < min_ticks]


def default_figures(model: ArmModel) -> StreamingFigures:
    """The figures pieces are made for when the board is not known yet: the board with the
    least RAM (the shallowest queue, so its pieces suit every board) on which the queue
    can be refilled at all; the Uno's if none can."""
    figs = sorted((streaming_figures(model, b) for b in board_names()),
                  key=lambda f: (load_board(f.board).ram, f.board != "uno"))
    return next((f for f in figs if f.problem is None),
                next(f for f in figs if f.board == "uno"))


def board_pieces(model: ArmModel, pp: PiecewisePolynomial, min_ticks: int | None = None,
                 board: Board | str | None = None, depth: int | None = None
                 ) -> tuple[list[FixedPiece], MergeResult]:
    """A trajectory (rad, s) as the pieces to stream to a ``depth``-slot queue: run up to
    a tick slower so it ends on a whole tick (its last setpoint is its end,
    :func:`armloop.host.model.trajectory.ticks.on_whole_ticks`; the returned stretch
    includes it), merged so
    none is shorter than ``min_ticks``, long curved ones split so each is refilled in
    time, quantized in each joint's counts, the widths checked. ``depth`` and ``min_ticks``
    default to :func:`streaming_figures` of ``board``, or without one to
    :func:`default_figures`. Raises :class:`PlanningError` if a piece still comes out
    short or late."""
    fig = default_figures(model) if board is None else streaming_figures(model, board)
    if depth is None:
        depth = fig.queue_depth
    if min_ticks is None:
        try:
            min_ticks = min_piece_ticks(depth, model.control.rate_hz, model.n)
        except StreamingError as exc:
            raise StreamingError(f"{exc}: {fig.warning()}") from None
    plan, pp = pp, on_whole_ticks(pp, model.control.rate_hz)  # its last tick its end
    on_grid = pp.duration / plan.duration if pp is not plan else 1.0
    whole = _quantized(model, pp)
    if len(whole) <= depth:  # the queue takes the whole move before START: no refill
        return whole, MergeResult(pp, on_grid, 0, np.zeros(model.n))
    merged = merge_for_board(model, pp, min_ticks, depth)
    merged = replace(merged, stretch=merged.stretch * on_grid)
    pieces = _quantized(model, merged.trajectory)
    bad = short_pieces(pieces, min_ticks)
    if bad:
        p = pieces[bad[0]]
        raise PlanningError(
            f"piece {bad[0]} (ticks {p.start_tick}..{p.start_tick + p.ticks - 1}) lasts "
            f"{p.ticks} ticks, shorter than the {min_ticks} the board's queue needs")
    late = refill_shortfalls(pieces, depth, model.control.rate_hz)
    if late:
        p = pieces[late[0]]
        raise PlanningError(
            f"piece {late[0]} ({p.ticks} ticks) takes the board longer to check than the "
            f"pieces queued ahead of it run: the queue of {depth} slots would run dry")
    return pieces, merged


__all__ = [
    "CREDIT_PROBE_S",
    "ENVELOPE_CYCLES_PER_JOINT_STATE",
    "HOST_POLL_S",
    "MERGE_TOLERANCE_COUNTS",
    "RefillTime",
    "StreamingError",
    "StreamingFigures",
    "USB_LATENCY_S",
    "board_pieces",
    "default_figures",
    "longest_next_piece",
    "merge_for_board",
    "merge_tolerance",
    "min_piece_ticks",
    "piece_frame_bytes",
    "refill_shortfalls",
    "refill_time",
    "short_pieces",
    "split_for_refill",
    "streaming_figures",
]
