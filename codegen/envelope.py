"""The motion envelope the board enforces on every piece it loads: the integer reference.

The board checks each joint's piece of a slot before it commits the slot
(``firmware/src/runtime/envelope.c``), by stepping the piece's forward differences
exactly as its tick will, over every state ``k = 0..n`` of an ``n``-tick piece (state
``n`` is the one the next piece continues or an underrun's stop starts from):

1. **widths** -- every D3..Dd fits the bytes the AVR's piece pass keeps of it
   (:func:`armloop.codegen.pieces_fixed.fd_widths`), so the AVR and every other build step
   the same numbers (else ``BAD_PIECE``); D1 and D2 fit theirs whenever they are within
   their bounds (3 and 4), the widths hold the bounds;
2. **position** -- the setpoint ``D0 >> 32`` within the position limits, give or take the
   quantizer's error budget and one tick of the acceleration bound (a piece's last state
   extrapolates its polynomial past the next acceleration step); the setpoint clamp keeps
   the setpoint itself inside (``LIMIT``);
3. **velocity** -- ``|D1|`` within the bound of
   :func:`armloop.codegen.pieces_fixed.motion_bounds`, ``v_max·(1 + TOLERANCE) +
   1.5·a_max/rate`` (a forward difference looks half a tick ahead, and a piece's last
   state one tick past its end) (``SPEED``);
4. **acceleration** -- ``|D2|`` within ``a_max·(1 + TOLERANCE) + 2·j_max/rate``
   (``ACCEL``);
5. **braking** -- a STOP begun at that state (deceleration ``a_max``, the runtime's stop
   pieces) ends within the limits: moving up at ``v`` (counts/tick, Q40) the stop's last
   position is at most ``(v + a/2)**2 / (2a)`` ahead (the largest of ``m·v - a·m(m-1)/2``
   over the stop's ``m`` ticks), which must fit the room to the limit plus a slack of
   ``v_max/2 + a/8`` (the discrete stop's excess over a continuous one, so that a plan
   decelerating at exactly ``a_max`` into a limit is accepted; the setpoint clamp takes
   the rest) (``LIMIT``);
6. **continuity** -- the first state within one count of the previous piece's end (plus one
   tick of the acceleration bound: the previous piece's polynomial, extrapolated past an
   acceleration step, ends up to that far off) and its
   velocity within three ticks of the acceleration bound of the previous end's (an
   acceleration step of up to 2·a_max a fraction of a tick before the piece's first
   tick moves D1 by up to 1.5 times the step) (a piece
   after none, or after a LAST one, starts at rest to that resolution) (``DISCONTINUOUS``).

A LAST piece's state ``n`` is not checked: the board holds its last output. A piece of
degree 0 or 1 (constant velocity) is checked at its first and last states only: every
rule is monotone in ``k`` there, so the states between say nothing new.

Every comparison is made on the differences shifted right by a per-joint shift and read
as int32 (``RT_FD_BITS_W``) against constants rounded so that the test is conservative:
it never accepts a state the exact test would refuse. Units: positions counts Q8 (``q8``),
velocities and accelerations per tick in Q40 counts before the shift.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from armloop.codegen import protocol as P
from armloop.codegen.pieces_fixed import (
    DEFAULT_BUDGET_COUNTS,
    ENVELOPE_TOLERANCE,
    FD_FRAC_BITS,
    FixedPiece,
    fd_diffs_over_ticks,
    fd_widths,
    motion_bounds,
)
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import PlanningError

TOLERANCE = ENVELOPE_TOLERANCE
#: Position slack past a limit, counts Q8: the quantizer's error budget (1/16 count) + 1.
POSITION_SLACK_Q8 = math.ceil(DEFAULT_BUDGET_COUNTS * 256) + 1
#: Continuity in position: one encoder count, in counts Q8 (as the START check's).
CONTINUITY_Q8 = 256
#: u (the braking test's velocity, in units of 2**shift) stays below 2**15: u*u < 2**30.
_U_BITS = 14

_ACK = P.codes("AckStatus")
OK, BAD_PIECE, DISCONTINUOUS = _ACK["OK"], _ACK["BAD_PIECE"], _ACK["DISCONTINUOUS"]
LIMIT, SPEED, ACCEL = _ACK["LIMIT"], _ACK["SPEED"], _ACK["ACCEL"]

WHAT = {
    BAD_PIECE: "a difference leaves the bytes the board keeps of it",
    LIMIT: "outside the position limits, or a stop from there would end beyond them",
    SPEED: "faster than v_max",
    ACCEL: "accelerates harder than a_max",
    DISCONTINUOUS: "does not continue the previous piece (position or velocity)",
}


def _shift_for(bound: int) -> int:
    return max(0, int(bound).bit_length() - _U_BITS)


@dataclass(frozen=True)
class JointEnvelope:
    """One joint's constants (``RT_ENV_*`` in ``armloop_runtime.h``)."""

    lo8: int  # position limits, counts Q8, rounded outwards, plus POSITION_SLACK_Q8
    hi8: int
    decel: int  # the stop's deceleration, counts/tick^2 Q40 (RT_DECEL_STOP_Q40)
    v_shift: int  # v' = (int32)(D1 >> v_shift): the braking and continuity tests
    v_lim: int  # speed: -v_lim <= (int32)(D1 >> Envelope.speed_shift) < v_lim
    a_lim: int  # acceleration: -a_lim <= (int32)(D2 >> Envelope.accel_shift) < a_lim
    half_decel: int  # ceil(decel / 2 / 2**v_shift)
    brake_mul: int  # floor(2·decel·2**(32 - 2·v_shift + brake_shift))
    brake_shift: int  # stopping: (u*u) << brake_shift <= room8 * brake_mul (uint64)
    brake_zone: int  # room8 >= brake_zone: u*u < 2**30 and no stop reaches the limit
    slack8: int  # braking slack, counts Q8
    cont_q8: int  # continuity of the position, counts Q8
    cont_v: int  # continuity of v' (units 2**v_shift)


@dataclass(frozen=True)
class Envelope:
    """The board's envelope for ``model``: per joint constants, the widths, the tolerance."""

    joints: tuple[JointEnvelope, ...]
    widths: tuple[int, ...]

    @property
    def speed_shift(self) -> int:
        """D1's top four bytes of its width (a byte move on the AVR): >= 22 bits of v_max."""
        return max(0, 8 * self.widths[0] - 32)

    @property
    def accel_shift(self) -> int:
        return max(0, 8 * self.widths[1] - 32)

    @classmethod
    def of(cls, model: ArmModel) -> Envelope:
        rate = model.control.rate_hz
        widths = fd_widths(model)
        ss, sa = max(0, 8 * widths[0] - 32), max(0, 8 * widths[1] - 32)
        out = []
        for j in model.joints:
            cpr = j.encoder.counts / (2 * math.pi)
            decel = round(j.limits.a_max * cpr * 2**FD_FRAC_BITS / rate**2)
            v_tol, a_tol = motion_bounds(j, rate)
            # allowed past a limit (the setpoint clamp takes it): the pieces' own rounding
            # (the quantizer's error budget) and a piece's last state extrapolated past an
            # acceleration step (up to one tick of the acceleration bound)
            slack = POSITION_SLACK_Q8 + math.ceil(a_tol / 2**32)
            lo8 = math.floor(j.limits.q_min * cpr * 256) - slack
            hi8 = math.ceil(j.limits.q_max * cpr * 256) + slack
            vs = _shift_for(math.ceil(v_tol) + decel)
            # u*u <= room8 * 2*decel * 2**(32 - 2 vs), the factor kept to >= 16 bits as
            # brake_mul / 2**brake_shift
            exact = Fraction(2 * decel << 32, 1 << (2 * vs))
            bshift = max(0, 16 - math.floor(exact).bit_length())
            mul = math.floor(exact * 2**bshift)
            if mul < 1 or bshift > 30:
                raise PlanningError(
                    f"joint {j.name!r}: a_max = {j.limits.a_max:g} rad/s² is too small for "
                    f"v_max = {j.limits.v_max:g} rad/s at {rate:g} Hz (a stop would take "
                    "longer than the board's braking test can represent); raise a_max")
            out.append(JointEnvelope(
                lo8=lo8, hi8=hi8, decel=decel,
                v_shift=vs, v_lim=math.floor(v_tol / 2**ss), a_lim=math.floor(a_tol / 2**sa),
                half_decel=-(-decel // (2 << vs)),
                brake_mul=mul, brake_shift=bshift, brake_zone=-(-(1 << (30 + bshift)) // mul),
                slack8=math.ceil((2 * v_tol + decel / 8) / 2**32) + 1,
                cont_q8=CONTINUITY_Q8 + math.ceil(a_tol / 2**32),
                cont_v=math.ceil(3 * a_tol / 2**vs) + 1))
        return cls(tuple(out), widths)


def velocity_limits(model: ArmModel, formats) -> list[int]:
    """The clamp of the desired velocity fed to the control step, per joint, in its
    format (``(int32)(D1 >> ARMLOOP_QD_SHIFT)``): the envelope's velocity bound."""
    shift = FD_FRAC_BITS - formats.velocity_bits
    return [min((1 << 31) - 1, math.ceil(motion_bounds(j, model.control.rate_hz)[0] / 2**shift))
            for j in model.joints]


@dataclass(frozen=True)
class Refusal:
    """Why a joint's piece is refused: ``status`` (AckStatus), the state ``tick`` (0..n)."""

    status: int
    joint: int
    tick: int

    def describe(self) -> str:
        return (f"joint {self.joint}, tick {self.tick} of the piece: "
                f"{WHAT.get(self.status, 'refused')} ({P.code_name('AckStatus', self.status)})")


def _wrap32(x: np.ndarray) -> np.ndarray:
    """``(int32_t)`` of int64 values (numpy wraps)."""
    return x.astype(np.int32).astype(np.int64)


def check_joint(env: Envelope, j: int, diffs: Sequence[int], ticks: int,
                prev: tuple[int, int] | None, last: bool = False
                ) -> tuple[int, int, tuple[int, int]]:
    """Check joint ``j``'s piece ``diffs`` (``[D0..Dd]``, int64) of ``ticks`` outputs.

    ``prev``: the previous piece's end ``(q8, v')`` or None for a first piece; ``last``:
    the piece ends the move (the board holds its last output: state ``n`` is not checked).
    Returns
    ``(status, tick, end)``: OK and tick -1, or the first refusal's status and state;
    and the end state ``(q8, v')`` at state ``ticks``. Exactly ``rt_envelope_run``: per
    state the checks in the order of the module's list, the first failing one reported.
    """
    e = env.joints[j]
    d = len(diffs) - 1
    vals = fd_diffs_over_ticks(list(diffs), ticks)
    n1 = ticks + 1
    zero = np.zeros(n1, dtype=np.int64)
    d0, d1 = vals[0], vals[1] if d >= 1 else zero
    d2 = vals[2] if d >= 2 else zero
    wide = np.zeros(n1, dtype=bool)
    for k in range(3, d + 1):  # D1 and D2 past their widths are past their bounds
        w = env.widths[k - 1]
        if w < 8:
            lim = np.int64(1 << (8 * w - 1))
            out = (vals[k] < -lim) | (vals[k] >= lim)
            out[ticks] = False  # state n keeps only D0 and D1 (the next piece, a stop)
            wide |= out
    q8 = _wrap32(d0 >> 32)
    v = _wrap32(d1 >> e.v_shift)
    vs = _wrap32(d1 >> env.speed_shift)
    a = _wrap32(d2 >> env.accel_shift)
    limit = (q8 < e.lo8) | (q8 > e.hi8)
    speed = (vs < -e.v_lim) | (vs >= e.v_lim)
    accel = (a < -e.a_lim) | (a >= e.a_lim)
    accel[ticks] = False  # D2 of state n feeds no output
    up = v >= 0
    u = np.where(up, v + 1 + e.half_decel, -v + e.half_decel)
    room = np.where(d1 > 0, e.hi8 - q8, q8 - e.lo8) + e.slack8
    near = (room < e.brake_zone) & (d1 != 0) & ~speed
    # within int64 where near: u*u < 2**30 before the shift (<= 30), room*mul < 2**61
    un, rn = np.where(near, u, 0), np.where(near, room, 0)
    brake = near & ((un * un << e.brake_shift) > rn * np.int64(e.brake_mul))
    cont = np.zeros(n1, dtype=bool)
    if prev is None:
        cont[0] = not -e.cont_v <= v[0] <= e.cont_v
    else:
        cont[0] = abs(int(q8[0]) - prev[0]) > e.cont_q8 or abs(int(v[0]) - prev[1]) > e.cont_v
    end = (int(q8[ticks]), int(v[ticks]))
    order = np.full(n1, OK, dtype=np.int64)
    for status, mask in ((DISCONTINUOUS, cont), (LIMIT, brake), (ACCEL, accel),
                         (SPEED, speed), (LIMIT, limit), (BAD_PIECE, wide)):
        order[mask] = status  # the earliest check of the list wins: written last
    if last:
        order[ticks] = OK  # never output, never a stop's start
    if d <= 1:  # constant velocity: the board checks the first and the last state only
        order[1:ticks - 1 if last else ticks] = OK
    hits = np.nonzero(order != OK)[0]
    if hits.size:
        k = int(hits[0])
        return int(order[k]), k, end
    return OK, -1, end


def check_pieces(model: ArmModel, pieces: Sequence[FixedPiece],
                 env: Envelope | None = None) -> Refusal | None:
    """The first refusal the board would give a move streamed as ``pieces`` from rest
    (None: every piece accepted). The host's pre-flight check, the board's own rule."""
    env = env or Envelope.of(model)
    prev: list[tuple[int, int] | None] = [None] * len(env.joints)
    for idx, p in enumerate(pieces):
        ends = []
        for j, dj in enumerate(p.diffs):
            dj = [int(x) for x in dj][:p.degree + 1]
            dj += [0] * (p.degree + 1 - len(dj))
            status, tick, end = check_joint(env, j, dj, p.ticks, prev[j],
                                            last=idx == len(pieces) - 1)
            if status != OK:
                return _PieceRefusal(status, j, tick, idx)
            ends.append(end)
        prev = list(ends)
    return None


@dataclass(frozen=True)
class _PieceRefusal(Refusal):
    piece: int = 0

    def describe(self) -> str:
        return f"piece {self.piece}, " + super().describe()


def require_within(model: ArmModel, pieces: Sequence[FixedPiece]) -> None:
    """Raise :class:`PlanningError` naming the piece, joint and rule the board would refuse."""
    r = check_pieces(model, pieces)
    if r is not None:
        raise PlanningError(f"the board would refuse this move: {r.describe()}")


__all__ = [
    "CONTINUITY_Q8",
    "Envelope",
    "JointEnvelope",
    "Refusal",
    "TOLERANCE",
    "check_joint",
    "check_pieces",
    "require_within",
    "velocity_limits",
]
