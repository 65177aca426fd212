"""How short a piece the board can take: queue depth, the link's refill time, the minimum.

The board runs the piece at the front of its queue of ``D`` slots; the slot frees when
the next piece begins. From then the host has until the queued pieces run out to refill
it: the ``D - 1`` pieces queued behind the freed slot (the one just begun among them).
So, with every piece at least ``L`` ticks long at ``f`` Hz, the queue never runs dry
on a clean line if

    (D - 1) · L / f  >=  T_refill(L)

where ``T_refill`` is the worst time from a slot freeing to the board having checked and
committed the next piece in it (:func:`refill_time`):

* **credit notice** -- the host learns of the free slot from the ACK of a credit probe it
  sends every :data:`CREDIT_PROBE_S` while its pieces wait for credits: up to one probe
  period, then the probe's round trip (:data:`USB_LATENCY_S` each way, the frames' time
  on the wire);
* **host** -- one poll period of the streamer (:data:`HOST_POLL_S`);
* **down** -- the piece's PIECE frames (one joint per frame at degree 5, 66 bytes each)
  at the baud rate, plus :data:`USB_LATENCY_S`;
* **board** -- the main loop may be behind one control tick, then checks the piece's
  motion envelope over every state of every joint (``(L + 1)·n`` states, at most
  :data:`ENVELOPE_CYCLES_PER_JOINT_STATE` cycles each, measured on the emulated Uno) with
  what the control tick leaves of the CPU (at least ``1 -`` :data:`TICK_CPU_SHARE`).

The board term grows with ``L``, so :func:`min_piece_ticks` solves the inequality for the
smallest ``L``; none exists when ``D = 1`` or when the board checks a tick's worth of
piece slower than a tick. Degree 5 is assumed (the most frames, the slowest check), so
one figure holds for every move of a model on a board.

:func:`queue_depth` (the slots that fit the queue's share of RAM) lives with the build,
``armloop.codegen.firmware_build``; :func:`streaming_figures` puts the two together for
``armloop build`` and the docs, and :func:`board_pieces` is what every streamed move goes
through: the trajectory merged so that no piece is shorter than the minimum
(``armloop.host.model.trajectory.merge``), quantized, and checked.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from armloop.codegen import protocol as P
from armloop.codegen.envelope import check_pieces
from armloop.codegen.firmware_build import (
    PIECE_BYTES,
    QUEUE_RAM_SHARE,
    SLOT_OVERHEAD,
    Board,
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
from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial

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
#: How far (encoder counts of each joint) a merged piece may deviate from the plan: half
#: a count, below what the encoder resolves and what the board's position check allows
#: beyond the quantizer's budget.
MERGE_TOLERANCE_COUNTS = 0.5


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

    The smallest L with ``(depth - 1)·L / rate >= T_refill(L)``;
    :class:`StreamingError` when there is none.
    """
    rt = refill_time(n_joints, rate_hz)
    per_tick = (depth - 1) / rate_hz - rt.board_per_tick  # s gained per tick of piece
    if depth < 2:
        raise StreamingError(
            f"a queue of {depth} slot cannot be refilled while its piece runs: every move "
            "would have to fit one piece")
    if per_tick <= 0:
        raise StreamingError(
            f"the board checks a piece of {n_joints} joints slower than it runs it at "
            f"{rate_hz:g} Hz with {depth} slots")
    fixed = rt.total(0)
    return max(1, math.ceil(fixed / per_tick))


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


def merge_for_board(model: ArmModel, pp: PiecewisePolynomial, min_ticks: int
                    ) -> MergeResult:
    """``pp`` merged (or re-timed) so that every piece lasts at least ``min_ticks`` ticks
    at the model's rate; merged pieces stay within :func:`merge_tolerance` and the limits,
    and the board's envelope (``armloop.codegen.envelope``) accepts them."""
    rate = model.control.rate_hz

    def accept(traj: PiecewisePolynomial) -> str | None:
        refusal = check_pieces(model, _quantized(model, traj))
        return None if refusal is None else f"the board would refuse it: {refusal.describe()}"

    # 0.01 tick more: a span of L ticks' duration holds L or L + 1 tick instants, and
    # float breaks may fall a hair short of the duration they sum to
    return merge_short_pieces(pp, (min_ticks + 0.01) / rate, merge_tolerance(model),
                              model.v_max, model.a_max, model.j_max, accept=accept)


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


def board_pieces(model: ArmModel, pp: PiecewisePolynomial, min_ticks: int | None = None,
                 board: Board | str = "uno") -> tuple[list[FixedPiece], MergeResult]:
    """A trajectory (rad, s) as the pieces to stream: merged so none is shorter than
    ``min_ticks`` (default: :func:`streaming_figures` of ``board``; the Uno's queue is the
    shallowest, so its minimum suits every board), quantized in each joint's counts, the
    widths checked. Raises :class:`PlanningError` if a piece still comes out short."""
    if min_ticks is None:
        fig = streaming_figures(model, board)
        if fig.problem:
            raise StreamingError(f"{fig.problem}: {fig.warning()}")
        min_ticks = fig.min_piece_ticks
    merged = merge_for_board(model, pp, min_ticks)
    pieces = _quantized(model, merged.trajectory)
    bad = short_pieces(pieces, min_ticks)
    if bad:
        p = pieces[bad[0]]
        raise PlanningError(
            f"piece {bad[0]} (ticks {p.start_tick}..{p.start_tick + p.ticks - 1}) lasts "
            f"{p.ticks} ticks, shorter than the {min_ticks} the board's queue needs")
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
    "merge_for_board",
    "merge_tolerance",
    "min_piece_ticks",
    "piece_frame_bytes",
    "refill_time",
    "short_pieces",
    "streaming_figures",
]
