"""How short a piece the board can take, and whether a move's pieces keep its queue fed.

The board runs the piece at the front of its queue of ``D`` slots; the slot frees when
the next piece begins. From then the host has until the queued pieces run out to refill
it: the ``D - 1`` pieces queued behind the freed slot (the one just begun among them).
The refill of a piece of ``M`` ticks takes ``T_refill(M)`` at worst (:func:`refill_time`):

* **credit notice** -- the tick that frees the slot makes the main loop send ``CREDITS``
  (firmware/src/link/linklayer.c), which may wait behind one telemetry report (``JOINTS``
  frames and a ``STATUS``) in the board's transmit ring: those bytes at the baud rate,
  then up to :data:`ADAPTER_LATENCY_S` in the USB serial adapter;
* **host** -- the streamer reads its port every :data:`HOST_POLL_S`;
* **down** -- the next USB frame (:data:`USB_FRAME_S`), then the piece's ``PIECE`` frames
  at the baud rate;
* **board** -- the main loop may be behind one control tick, then checks the piece's
  motion envelope over every state of every joint (``(M + 1)·n`` states, at most
  :data:`ENVELOPE_CYCLES_PER_JOINT_STATE` main-loop cycles each, measured in the product
  firmware on the emulated Mega) with what the control tick of the model's joints at its
  rate leaves of the CPU (:func:`check_seconds_per_joint_state`); a
  piece of degree 0 or 1 is checked at its first and last states only.

The latencies sum to :data:`WORST_ROUND_TRIP_S`, the one round trip of a clean line.

:func:`streamability` is the whole check of a move: it steps through the pieces with
those times, the host's wire and the board's check each busy with one piece at a time,
and gives every piece's slack before the tick that needs it. The planner accepts a
merged move only if it passes (:func:`merge_for_board`), and the streamer refuses a move
that does not before START (``armloop.host.link.streamability.check_streamable``): one
simulation, so every move armloop makes is one the streamer takes.

What the planner aims for is the rule that makes moves pass it. Every piece lasts at
least ``L`` ticks, with

    (D - 1) · L / f  >=  T_refill(2·L)     and     L / f  >=  T_busy(L)

(``T_busy(M)``: the longer of a piece's time on the wire and the board's check of it; a
piece that keeps neither busy longer than it runs lets neither fall behind), so that
behind pieces of ``L`` ticks a piece of ``2·L`` is refilled in time: any longer curved
piece then splits, exactly, into parts of at least ``L`` that grow from one to the next
(:func:`split_for_refill`), a curved piece at most as long as the pieces queued ahead of
it cover (:func:`longest_next_piece`). :func:`min_piece_ticks` is the smallest such
``L``; none exists when ``D = 1`` or when the board checks a piece slower than half its
running time (or than its own). Degree 5 is assumed for the frames (the most bytes), so
one minimum holds for every move of a model on a board.

:func:`queue_depth` (the most slots the firmware's measured RAM leaves room for) lives
with the build, ``armloop.codegen.firmware_build``; :func:`streaming_figures` puts the
two together for ``armloop build`` and the docs, and :func:`board_pieces` is what every
streamed move goes through: the trajectory merged so that no piece is shorter than the
minimum (``armloop.host.model.trajectory.merge``), long curved pieces split, quantized,
checked.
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
    SLOT_INDEX_BYTES,
    SLOT_OVERHEAD,
    TICK_SHARE_REFUSED,
    Board,
    PinConflict,
    board_names,
    hold_frames,
    load_board,
    queue_ram,
    tick_cycles_estimate,
    wired_board,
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

#: A USB serial adapter holds a short board->host frame up to its latency timer (FTDI
#: and CH340 default: 16 ms) before it sends it on.
ADAPTER_LATENCY_S = 0.016
#: A host->board frame waits for the next USB full-speed frame (s).
USB_FRAME_S = 0.001
#: The streamer's read period (s): ``armloop.host.link.session.POLL_S`` is this.
HOST_POLL_S = 0.002
#: The round trip a clean line may take besides the frames' time on the wire (s).
WORST_ROUND_TRIP_S = ADAPTER_LATENCY_S + USB_FRAME_S + HOST_POLL_S
BAUD = P.CONSTANTS_BY_NAME["BAUD"]
BITS_PER_BYTE = 10  # 8N1
#: Bytes a frame adds on the wire besides its payload: header, CRC, COBS code, delimiter.
FRAME_OVERHEAD = P.HEADER_SIZE + P.CRC_SIZE + 2
#: Main-loop cycles the board's piece check takes per joint and state, worst case, on a
#: board where no frame arrives during a check (the host sends nothing behind a PIECE frame
#: until its ACK): the probe run one state a call as the product does (``RT_ENV_STATES_PER_RUN``
#: = 1), a piece held in every joint's brake zone so the 64-bit stop-distance product runs
#: at every state: 1,873 cycles on six_joint_arm, 1,854 on the seed arm (1,748 and 1,113
#: away from the limits); ``avr_check_cycles`` (16 states a call) gives 831 on the
#: planned moves.
ENVELOPE_CYCLES_PER_JOINT_STATE = 1900
#: The share of the CPU the link takes serving the bytes of frames that arrive during a
#: check, on a board that keeps them (``armloop.codegen.firmware_build.hold_frames``, the
#: Mega): the ACK(CHECKING) -> ACK times of the six-joint S-curve streamed at 1 kHz to the
#: emulated Mega give 0.64 ms (10,240 cycles) a joint-state in RUN; of them the check takes
#: 1,900 (18.6 %) and the tick ``tick_cycles_estimate(6)`` = 9,682 a period (60.5 %):
#: 1 - 0.605 - 0.186 = 0.209, about 134 cycles a byte at the full 25,000 bytes/s.
RECEIVE_CPU_SHARE_HELD = 0.21
#: The most of the CPU the control tick is counted at when it leaves the rest to the
#: check (``armloop.codegen.firmware_build.cpu_budget`` refuses builds beyond it).
TICK_CPU_SHARE = TICK_SHARE_REFUSED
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
    wire: float  # of ``down``: the PIECE frames' time on the wire

    def total(self, ticks: int) -> float:
        return (self.credit_notice + self.host + self.down + self.board_fixed
                + self.board_per_tick * (ticks + 1))

    def busy(self, ticks: int) -> float:
        """The longest a piece of ``ticks`` keeps one of the wire or the check busy."""
        return max(self.wire, self.board_fixed + self.board_per_tick * (ticks + 1))


def check_seconds_per_joint_state(n_joints: int, rate_hz: float, held: bool = False) -> float:
    """Seconds of the board's piece check per joint and state: the main loop's
    :data:`ENVELOPE_CYCLES_PER_JOINT_STATE` at what the control tick of ``n_joints`` at
    ``rate_hz`` (``tick_cycles_estimate``, counted at most :data:`TICK_CPU_SHARE`) and, if
    ``held`` (the board keeps frames arriving during a check), the link's reception
    (:data:`RECEIVE_CPU_SHARE_HELD`) leave of the CPU; infinite if they leave none."""
    tick_share = min(tick_cycles_estimate(n_joints) * rate_hz / F_CPU, TICK_CPU_SHARE)
    left = 1.0 - tick_share - (RECEIVE_CPU_SHARE_HELD if held else 0.0)
    return ENVELOPE_CYCLES_PER_JOINT_STATE / (F_CPU * left) if left > 0 else math.inf


def holds_frames(board: Board | str) -> bool:
    """Whether ``board``'s firmware keeps the frames that arrive during a piece check."""
    return hold_frames(load_board(board) if isinstance(board, str) else board) > 0


def frame_bytes(name: str, items: int = 0) -> int:
    """Bytes on the wire of one frame of message ``name`` with ``items`` items."""
    m = P.message(name)
    return FRAME_OVERHEAD + m.size + m.item_size * items


def piece_frame_bytes(n_joints: int, degree: int = MAX_DEGREE) -> int:
    """Bytes on the wire of one piece's PIECE frames (joints packed as the host does)."""
    per = P.message("PIECE").max_items // (degree + 1)
    frames = math.ceil(n_joints / per)
    return sum(frame_bytes("PIECE", (degree + 1) * min(per, n_joints - k * per))
               for k in range(frames))


def credits_report_bytes(n_joints: int) -> int:
    """Bytes on the wire up to the end of a ``CREDITS`` frame: the frame and one
    telemetry report ahead of it (``JOINTS`` frames for every joint, a ``STATUS``)."""
    per = P.message("JOINTS").max_items
    joints = sum(frame_bytes("JOINTS", min(per, n_joints - k))
                 for k in range(0, n_joints, per))
    return joints + frame_bytes("STATUS") + frame_bytes("CREDITS")


def refill_time(n_joints: int, rate_hz: float, baud: int = BAUD,
                degree: int = MAX_DEGREE, round_trip_s: float = WORST_ROUND_TRIP_S,
                held: bool = False) -> RefillTime:
    """Worst time from a slot freeing to the next piece committed in it (module docstring);
    ``round_trip_s`` splits as :data:`WORST_ROUND_TRIP_S` does (adapter, USB frame, poll)."""
    byte_s = BITS_PER_BYTE / baud
    scale = round_trip_s / WORST_ROUND_TRIP_S
    notice = ADAPTER_LATENCY_S * scale + credits_report_bytes(n_joints) * byte_s
    wire = piece_frame_bytes(n_joints, degree) * byte_s
    check = n_joints * check_seconds_per_joint_state(n_joints, rate_hz, held)
    return RefillTime(notice, HOST_POLL_S * scale, USB_FRAME_S * scale + wire,
                      1.0 / rate_hz, check, wire)


def min_piece_ticks(depth: int, rate_hz: float, n_joints: int, held: bool = False) -> int:
    """The shortest piece (ticks) that keeps a ``depth``-slot queue from running dry.

    The smallest L with ``(depth - 1)·L / rate >= T_refill(2·L)`` and ``L / rate >=
    T_busy(L)``: behind pieces of L ticks the board can check a piece of 2·L, so any
    longer piece splits into parts the queue covers (:func:`split_for_refill`), and the
    wire and the check keep up with pieces of L and more. :class:`StreamingError` when
    there is none (``held``: see :func:`check_seconds_per_joint_state`).
    """
    rt = refill_time(n_joints, rate_hz, held=held)
    if depth < 2:
        raise StreamingError(
            f"a queue of {depth} slot cannot be refilled while its piece runs: every move "
            "would have to fit one piece")
    per_tick = (depth - 1) / rate_hz - 2 * rt.board_per_tick  # s gained per tick of L
    if per_tick <= 0:
        raise StreamingError(
            f"the board checks a piece of {n_joints} joints slower than half its running "
            f"time at {rate_hz:g} Hz with {depth} slots")
    if 1 / rate_hz <= rt.board_per_tick:
        raise StreamingError(
            f"the board checks a piece of {n_joints} joints slower than it runs at "
            f"{rate_hz:g} Hz")
    refill = math.ceil(rt.total(0) / per_tick)
    wire = math.ceil(rt.wire * rate_hz)
    check = math.ceil((rt.board_fixed + rt.board_per_tick)
                      / (1 / rate_hz - rt.board_per_tick))
    return max(1, refill, wire, check)


def refill_seconds(rt: RefillTime, ticks: int, curved: bool) -> float:
    """:meth:`RefillTime.total` of a piece; one of degree 0 or 1 is checked at its first
    and last states only (firmware/src/runtime/envelope.c)."""
    return rt.total(ticks) if curved else rt.total(1)


def longest_next_piece(rt: RefillTime, ahead_ticks: int, rate_hz: float) -> int:
    """The longest curved piece (ticks) the board can check while ``ahead_ticks`` ticks of
    queued pieces run: ``T_refill(M) <= ahead / rate``."""
    return math.floor((ahead_ticks / rate_hz - rt.total(0)) / rt.board_per_tick)


@dataclass(frozen=True)
class Streamability:
    """:func:`streamability`'s figures: ``slack_s[i]`` is how long before the tick that
    needs it piece *i* is committed on the board (s; None for the pieces queued before
    START), ``worst`` the piece of the least slack (None: the whole move fits the queue)."""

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

    @property
    def late(self) -> list[int]:
        """The pieces committed after the tick that needs them."""
        return [i for i, s in enumerate(self.slack_s) if s is not None and s < 0.0]


def streamability(pieces: Sequence[FixedPiece], depth: int, rate_hz: float,
                  baud: int = BAUD, round_trip_s: float = WORST_ROUND_TRIP_S,
                  held: bool = False) -> Streamability:
    """Step the stream of ``pieces`` on a clean line with :func:`refill_time`'s parts;
    time 0 is the tick START runs the move at, with the first ``depth`` pieces queued
    (the streamer starts only with the queue full or holding the whole move). The slot of
    piece *i* frees at the end of piece *i* - ``depth``; its frames go out after the
    credit notice, once the wire is done with piece *i* - 1; its check starts once they
    are in and the check of piece *i* - 1 is done, and must end by the end of piece
    *i* - 1."""
    if depth < 1:
        raise ArmloopError(f"a queue of {depth} slots holds no piece")
    n_joints = len(pieces[0].diffs) if pieces else 0
    ends = []  # run tick of each piece's last output
    total = 0
    for p in pieces:
        total += p.ticks
        ends.append(total - 1)
    slack: list[float | None] = [None] * min(depth, len(pieces))
    wire_free = check_free = 0.0
    worst: int | None = None
    times = {}
    for i in range(depth, len(pieces)):
        p = pieces[i]
        if p.degree not in times:
            times[p.degree] = refill_time(n_joints, rate_hz, baud, p.degree, round_trip_s, held)
        rt = times[p.degree]
        freed = ends[i - depth] / rate_hz
        sent = max(freed + rt.credit_notice + rt.host, wire_free)
        wire_free = sent + rt.wire
        arrived = sent + rt.down
        committed = (max(arrived, check_free) + refill_seconds(rt, p.ticks, p.degree >= 2)
                     - (rt.credit_notice + rt.host + rt.down))
        check_free = committed
        slack.append(ends[i - 1] / rate_hz - committed)
        if worst is None or slack[-1] < slack[worst]:  # type: ignore[operator]
            worst = i
    return Streamability(len(pieces), depth, rate_hz, baud, round_trip_s, tuple(slack), worst)


def refill_shortfalls(pieces: Sequence[FixedPiece], depth: int, rate_hz: float,
                      baud: int = BAUD, held: bool = False) -> list[int]:
    """Indices of the pieces :func:`streamability` finds committed too late."""
    return streamability(pieces, depth, rate_hz, baud, held=held).late


def split_for_refill(pp: PiecewisePolynomial, depth: int, rate_hz: float, n_joints: int,
                     min_ticks: int, held: bool = False) -> PiecewisePolynomial:
    """``pp`` (every piece at least ``min_ticks`` long) with each curved piece longer than
    the pieces ahead of it cover (:func:`longest_next_piece`) split, exactly, into parts
    of at least ``min_ticks`` that grow from one to the next."""
    rt = refill_time(n_joints, rate_hz, held=held)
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
    queue_ram: int  # bytes of the slots (the spare and the ring's index bytes included)
    firmware_ram: int  # static RAM of the whole firmware with this queue (avr-size)
    ram_budget: int  # the board's RAM less its stack reserve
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
                 f"the firmware with them {self.firmware_ram} of the {self.ram_budget} bytes "
                 f"the {self.board} leaves besides its stack")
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
    qr = queue_ram(model, b)
    depth = qr.depth
    slot = model.n * PIECE_BYTES + SLOT_OVERHEAD
    rate = model.control.rate_hz
    ticks, problem, refill = None, None, None
    try:
        ticks = min_piece_ticks(depth, rate, model.n, holds_frames(b))
        refill = refill_time(model.n, rate, held=holds_frames(b)).total(ticks) * 1e3
    except StreamingError as exc:
        problem = str(exc)
    return StreamingFigures(b.name, model.n, rate, slot, depth,
                            slot * (depth + 1) + depth * SLOT_INDEX_BYTES,
                            qr.ram, qr.ram_budget, ticks, refill, problem)


def merge_tolerance(model: ArmModel) -> np.ndarray:
    """Per joint, rad: :data:`MERGE_TOLERANCE_COUNTS` of its encoder."""
    return np.array([MERGE_TOLERANCE_COUNTS * 2 * math.pi / j.encoder.counts
                     for j in model.joints])


def merge_for_board(model: ArmModel, pp: PiecewisePolynomial, min_ticks: int,
                    depth: int, held: bool = False) -> MergeResult:
    """``pp`` merged (or re-timed) so that every piece lasts at least ``min_ticks`` ticks
    at the model's rate, and long curved pieces split so a ``depth``-slot queue refills in
    time (:func:`split_for_refill`); merged pieces stay within :func:`merge_tolerance` and
    the limits, and the board's envelope (``armloop.codegen.envelope``) accepts them."""
    rate = model.control.rate_hz

    def split(traj: PiecewisePolynomial) -> PiecewisePolynomial:
        return split_for_refill(traj, depth, rate, model.n, min_ticks, held)

    def accept(traj: PiecewisePolynomial) -> str | None:
        try:
            pieces = _quantized(model, split(traj))
        except PlanningError as exc:  # a merged piece beyond the differences' widths
            return str(exc)
        refusal = check_pieces(model, pieces)
        if refusal is not None:
            return f"the board would refuse it: {refusal.describe()}"
        late = refill_shortfalls(pieces, depth, rate, held=held)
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
    """The figures pieces are made for when the board is not known yet: those of the board
    the arm's pins are wired for (``armloop.codegen.firmware_build.wired_board``); if its
    queue cannot be refilled, the first other board the pins wire to whose queue can; if
    none can, the one of the deepest queue (the longest move it holds whole)."""
    wired = streaming_figures(model, wired_board(model))
    if wired.problem is None:
        return wired
    deepest = wired
    for b in board_names():
        if b == wired.board:
            continue
        try:
            fig = streaming_figures(model, b)
        except PinConflict:
            continue
        if fig.problem is None:
            return fig
        if fig.queue_depth > deepest.queue_depth:
            deepest = fig
    return deepest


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
    held = holds_frames(fig.board)
    plan, pp = pp, on_whole_ticks(pp, model.control.rate_hz)  # its last tick its end
    on_grid = pp.duration / plan.duration if pp is not plan else 1.0
    whole = _quantized(model, pp)
    if len(whole) <= depth:  # the queue takes the whole move before START: no refill
        return whole, MergeResult(pp, on_grid, 0, np.zeros(model.n))
    if min_ticks is None:
        try:
            min_ticks = min_piece_ticks(depth, model.control.rate_hz, model.n, held)
        except StreamingError as exc:
            if held and depth >= 2:
                # the board checks curved pieces slower than they run while it receives
                # frames: no piece length helps; the move goes out whole and the
                # streamer's check (streamability) says before START whether it streams
                return whole, MergeResult(pp, on_grid, 0, np.zeros(model.n))
            raise StreamingError(f"{exc}: {fig.warning()}") from None
    merged = merge_for_board(model, pp, min_ticks, depth, held)
    merged = replace(merged, stretch=merged.stretch * on_grid)
    pieces = _quantized(model, merged.trajectory)
    bad = short_pieces(pieces, min_ticks)
    if bad:
        p = pieces[bad[0]]
        raise PlanningError(
            f"piece {bad[0]} (ticks {p.start_tick}..{p.start_tick + p.ticks - 1}) lasts "
            f"{p.ticks} ticks: the board's queue needs pieces of at least {min_ticks} ticks")
    late = refill_shortfalls(pieces, depth, model.control.rate_hz, held=held)
    if late:
        p = pieces[late[0]]
        raise PlanningError(
            f"piece {late[0]} ({p.ticks} ticks) takes the board longer to check than the "
            f"pieces queued ahead of it run: the queue of {depth} slots would run dry")
    return pieces, merged


__all__ = [
    "ADAPTER_LATENCY_S",
    "ENVELOPE_CYCLES_PER_JOINT_STATE",
    "RECEIVE_CPU_SHARE_HELD",
    "holds_frames",
    "TICK_CPU_SHARE",
    "check_seconds_per_joint_state",
    "HOST_POLL_S",
    "MERGE_TOLERANCE_COUNTS",
    "RefillTime",
    "StreamingError",
    "Streamability",
    "StreamingFigures",
    "USB_FRAME_S",
    "WORST_ROUND_TRIP_S",
    "board_pieces",
    "default_figures",
    "longest_next_piece",
    "merge_for_board",
    "merge_tolerance",
    "min_piece_ticks",
    "credits_report_bytes",
    "frame_bytes",
    "piece_frame_bytes",
    "refill_shortfalls",
    "refill_time",
    "short_pieces",
    "split_for_refill",
    "streamability",
    "streaming_figures",
]
