"""Trajectory pieces in tick time, in fixed point: the quantizer and its integer reference.

Formats (docs/fixed-point.md):

* Position: encoder counts with :data:`FD_FRAC_BITS` = 40 fractional bits in an int64
  (range ±2**23 counts). The setpoint handed on is ``D0 >> 32``: counts in Q8 as an
  int32 — a 4-byte move on the AVR.
* Time: the tick index ``k`` inside a piece; tick ``j`` of the trajectory is at
  ``t = j / rate_hz``.

Forward differences (the firmware's algorithm, ``firmware/src/pieces.c``): a piece of
effective degree ``d`` carries the integers ``D0..Dd`` — the exact forward differences
of the scaled polynomial at its first tick, each rounded to nearest. Each tick the
firmware outputs ``D0`` then does ``D[i] += D[i+1]`` for i = 0..d-1 (int64, wrapping,
additions only). After ``k`` ticks ``D0 = Σ C(k, i)·Di``, so the rounding errors
(≤ 1/2 LSB each) grow to at most ``Σ_i C(k, i) / 2`` LSB: :func:`fd_error_bound`. The
quantizer splits long pieces so that bound stays under a budget (default 1/16 count);
every piece starts from absolute values, so nothing drifts across pieces.

Widths (:func:`fd_widths`): the firmware keeps D0 in all 8 bytes but each ``Dk`` (k >= 1)
in its low ``W_k`` bytes only, a signed number whose upper bytes would be its sign; the
widths come from the model (``v_max`` and ``a_max`` with a margin of 2) and a piece whose
differences leave them at any tick is refused (:func:`check_fd_widths`).

Horner (measured for comparison, ``pieces_horner_step``): ``u = k / 2**s`` in Q0.16,
int32 coefficients in Q8 counts, one :func:`armloop.codegen.fixed.mulhi_s32_u16` per degree.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from math import comb

import numpy as np

from armloop.codegen.fixed import mulhi_s32_u16, mulhi_s32_u16_np, wrap, wrap_np
from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.pieces import PiecewisePolynomial, polyval_derivs
from armloop.host.model.trajectory.ticks import TICK_SLACK

FD_FRAC_BITS = 40
SETPOINT_FRAC_BITS = 8  # the int32 setpoint is D0 >> (FD_FRAC_BITS - SETPOINT_FRAC_BITS)
HORNER_FRAC_BITS = 8
MAX_DEGREE = 5
MAX_PIECE_TICKS = 65535  # the firmware counts the ticks of a piece in a uint16
DEFAULT_BUDGET_COUNTS = 1.0 / 16.0
POSITION_LIMIT_COUNTS = 1 << (63 - FD_FRAC_BITS)  # |D0| < 2**63 and the Q8 int32 setpoint
_HORNER_ACC_LIMIT = 1 << 31
#: D1 and D2 of a piece stay within this factor of the model's v_max and a_max.
FD_WIDTH_MARGIN = 2
#: Bytes of D1..D5 with no narrowing (the 8-byte slots themselves).
FD_FULL_WIDTHS = (8,) * MAX_DEGREE

__all__ = [
    "DEFAULT_BUDGET_COUNTS",
    "FD_FRAC_BITS",
    "FixedPiece",
    "HornerPiece",
    "MAX_DEGREE",
    "SETPOINT_FRAC_BITS",
    "check_fd_widths",
    "evaluate_horner",
    "evaluate_ticks",
    "fd_error_bound",
    "fd_max_ticks",
    "fd_run_batch",
    "fd_step",
    "fd_widths",
    "motion_bounds",
    "ENVELOPE_TOLERANCE",
    "horner_error_bound",
    "horner_eval",
    "position_counts",
    "quantize_horner",
    "quantize_trajectory",
    "setpoint_q8",
    "tick_ranges",
]


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True)
class FixedPiece:
    """One forward-difference piece: ``ticks`` outputs starting at trajectory tick ``start_tick``.

    ``diffs[j]`` holds joint j's initial differences ``(D0, ..., Dd)`` (int64, Q40 counts);
    ``degree`` is the effective degree d (the highest non-zero difference of any joint).
    """

    start_tick: int
    ticks: int
    degree: int
    diffs: tuple[tuple[int, ...], ...]

    @property
    def error_bound_counts(self) -> float:
        """Worst-case |integer - exact| over the piece, in encoder counts."""
        return fd_error_bound(self.ticks, self.degree) / 2.0**FD_FRAC_BITS


@dataclass(frozen=True)
class HornerPiece:
    """One Horner piece: ``u = k << (16 - shift)``, coefficients int32 Q8 counts (ascending)."""

    start_tick: int
    ticks: int
    shift: int
    coeffs: tuple[tuple[int, ...], ...]

    @property
    def degree(self) -> int:
        return len(self.coeffs[0]) - 1


# ----------------------------------------------------------------------------- bounds


def fd_error_bound(ticks: int, degree: int) -> Fraction:
    """Worst-case accumulated error (LSB of Q40) over ``ticks`` outputs of a degree-d piece.

    Output k (0 <= k < ticks) carries ``Σ_i C(k, i)·e_i`` with ``|e_i| <= 1/2``; the sum is
    largest at the last output, k = ticks - 1.
    """
    k = max(ticks - 1, 0)
    return Fraction(sum(comb(k, i) for i in range(degree + 1)), 2)


def fd_max_ticks(degree: int, budget_counts: float = DEFAULT_BUDGET_COUNTS) -> int:
    """The longest piece (ticks) of ``degree`` whose :func:`fd_error_bound` stays within budget."""
    budget = Fraction(budget_counts) * 2**FD_FRAC_BITS
    if fd_error_bound(2, degree) > budget:
        raise PlanningError(f"error budget {budget_counts} counts is below one LSB step")
    lo, hi = 2, MAX_PIECE_TICKS
    if fd_error_bound(hi, degree) <= budget:
        return hi
    while hi - lo > 1:  # the bound grows with ticks: bisect
        mid = (lo + hi) // 2
        if fd_error_bound(mid, degree) <= budget:
            lo = mid
        else:
            hi = mid
    return lo


def horner_error_bound(degree: int) -> int:
    """Worst-case |integer - exact| of :func:`horner_eval` in LSB of Q8, for u < 1.

    Each coefficient is rounded (≤ 1/2, scaled by u**i ≤ 1) and each of the d
    multiply-highs floors (< 1, scaled down by later products): (d + 1)/2 + d.
    """
    return (3 * degree + 2) // 2


# ----------------------------------------------------------------------------- widths


def fd_bytes(bound: int) -> int:
    """Bytes of the smallest signed integer that holds every value in ``[-bound, bound]``
    (at least 1, at most 8)."""
    return min(8, max(1, (int(bound).bit_length() + 8) // 8))


#: Relative tolerance on v_max and a_max of the board's envelope check
#: (armloop.codegen.envelope); the planner's own rounding stays far below it.
ENVELOPE_TOLERANCE = 1.0 / 16.0


def motion_bounds(joint, rate_hz: float) -> tuple[float, float]:
    """The largest |D1| and |D2| (counts per tick and per tick², Q40) the board accepts for
    ``joint`` (a model Joint) at ``rate_hz``.

    A forward difference looks ahead: ``D1(k) = p(k+1) - p(k)`` is the velocity half a
    tick on, and the last state of a piece extrapolates its polynomial one tick past its
    end (up to 1.5 ticks of ``a_max`` more at an acceleration step); ``D2`` spans two ticks,
    so up to 2 ticks of ``j_max`` more. Hence ``v_max·(1 + tol) + 1.5·a_max/rate`` and
    ``a_max·(1 + tol) + 2·j_max/rate``.
    """
    cpr = joint.encoder.counts / (2 * math.pi) * 2**FD_FRAC_BITS
    lim = joint.limits
    v = (lim.v_max * (1 + ENVELOPE_TOLERANCE) + 1.5 * lim.a_max / rate_hz) * cpr / rate_hz
    a = (lim.a_max * (1 + ENVELOPE_TOLERANCE) + 2 * lim.j_max / rate_hz) * cpr / rate_hz**2
    return v, a


def fd_widths(model) -> tuple[int, ...]:
    """Bytes ``(W_1, ..., W_5)`` the firmware keeps of D1..D5 for ``model`` (an ArmModel).

    D1 is the velocity in counts per tick, Q40: ``W_1`` holds ``FD_WIDTH_MARGIN`` times
    the largest ``v_max`` of any joint, and the envelope's velocity bound
    (:func:`motion_bounds`); ``W_2`` holds as much of ``a_max`` (counts per tick², so also
    the STOP deceleration) and of the acceleration bound. No model limit bounds the higher
    differences: ``W_3 = W_4 = W_5 = W_2``, which holds ``|Dk| < 2**(8 W_2 - 41)`` counts
    per tick^k, far beyond any real piece. The widths never grow with the order
    (``W_1 >= W_2``), the firmware's pass relies on it. Generated into
    ``armloop_runtime.h`` as ``RT_FD_BYTES_1..5`` (codegen/firmware_build.py).
    """
    rate = model.control.rate_hz
    cpr = [j.encoder.counts / (2 * math.pi) for j in model.joints]
    v = max(j.limits.v_max * c / rate for j, c in zip(model.joints, cpr, strict=True))
    a = max(j.limits.a_max * c / rate**2 for j, c in zip(model.joints, cpr, strict=True))
    scale = FD_WIDTH_MARGIN * 2**FD_FRAC_BITS
    bounds = [motion_bounds(j, rate) for j in model.joints]
    w2 = fd_bytes(math.ceil(max(a * scale, max(b[1] for b in bounds))))
    w1 = max(fd_bytes(math.ceil(max(v * scale, max(b[0] for b in bounds)))), w2)
    return (w1,) + (w2,) * (MAX_DEGREE - 1)


def fd_diffs_over_ticks(diffs: Sequence[int], ticks: int) -> np.ndarray:
    """D0..Dd of one joint's piece at ticks 0..ticks (the state after the last output
    too: an underrun's stop starts from it), shape (d + 1, ticks + 1) int64.

    Exactly the firmware's wrapping int64 additions: ``Dk(n) = Dk(0) + Σ_{m<n} Dk+1(m)``,
    numpy's int64 cumulative sums wrapping as the board's adds do.
    """
    d = len(diffs) - 1
    out = np.empty((d + 1, ticks + 1), dtype=np.int64)
    out[d] = wrap(int(diffs[d]), 64)
    for k in range(d - 1, -1, -1):
        out[k, 0] = wrap(int(diffs[k]), 64)
        np.cumsum(out[k + 1, :-1], out=out[k, 1:])
        out[k, 1:] += out[k, 0]
    return out


def check_fd_widths(pieces: Sequence[FixedPiece], widths: Sequence[int]) -> None:
    """Refuse pieces whose D1..Dd leave their widths (bytes, ``widths[k - 1]`` for Dk) at any
    tick of the piece; :class:`PlanningError` naming the piece, the joint and the order.

    The firmware adds only the low ``W_k`` bytes of each difference: a value beyond them
    would give wrong setpoints, so such a piece must not be sent (the board also refuses
    one whose initial differences do not fit, ``ACK BAD_PIECE``).
    """
    for idx, p in enumerate(pieces):
        if p.degree == 0:
            continue
        for j, dj in enumerate(p.diffs):
            if all(widths[k - 1] >= 8 for k in range(1, len(dj))):
                continue
            vals = fd_diffs_over_ticks(dj, p.ticks)
            first = []  # (tick, order) of the first value of each order beyond its width
            for k in range(1, len(dj)):
                w = widths[k - 1]
                if w < 8:
                    lim = 1 << (8 * w - 1)
                    bad = np.nonzero((vals[k] < -lim) | (vals[k] >= lim))[0]
                    if bad.size:
                        first.append((int(bad[0]), k))
            if first:
                n, k = min(first)
                w = widths[k - 1]
                raise PlanningError(
                    f"piece {idx} (trajectory ticks {p.start_tick}.."
                    f"{p.start_tick + p.ticks - 1}), joint {j}: the order-{k} difference "
                    f"D{k} = {int(vals[k, n])} at tick {n} of the piece does not fit the "
                    f"{w} bytes the firmware keeps of it (|D{k}| < 2**{8 * w - 1}, Q40 "
                    f"counts per tick^{k}); the move is faster than the model's limits allow")


# ----------------------------------------------------------------------------- reference


def setpoint_q8(d0: int) -> int:
    """The int32 setpoint of the firmware: ``(int32_t)(D0 >> 32)`` (counts, Q8, floor)."""
    return wrap(wrap(d0, 64) >> (FD_FRAC_BITS - SETPOINT_FRAC_BITS), 32)


def position_counts(d0: int | np.ndarray) -> int | np.ndarray:
    """Position rounded to whole counts: ``(D0 + 2**39) >> 40`` (exact on int64 arrays)."""
    if isinstance(d0, np.ndarray):
        half = np.int64(1 << (FD_FRAC_BITS - 1))
        return (d0 >> FD_FRAC_BITS) + ((d0 & np.int64((1 << FD_FRAC_BITS) - 1)) >= half)
    return (int(d0) + (1 << (FD_FRAC_BITS - 1))) >> FD_FRAC_BITS


def fd_step(state: list[int]) -> int:
    """One tick of ``pieces_fd_step``: return the Q8 setpoint, then advance ``state`` in place.

    ``state`` is ``[D0, ..., Dd]`` as int64 values; the additions wrap modulo 2**64.
    """
    out = setpoint_q8(state[0])
    for i in range(len(state) - 1):
        state[i] = wrap(state[i] + state[i + 1], 64)
    return out


def fd_run_batch(diffs: np.ndarray, degree: np.ndarray, steps: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised reference of ``steps`` calls of ``pieces_fd_step`` on many states.

    ``diffs`` (n, MAX_DEGREE + 1) int64, ``degree`` (n,) → (setpoints (n, steps) int32 values
    as int64, D0 before each step (n, steps) int64, final state (n, MAX_DEGREE + 1) int64).
    Differences above a vector's degree are zeroed, as ``pieces_fd_load`` does.
    """
    d = np.array(diffs, dtype=np.int64).view(np.uint64).copy()
    deg = np.asarray(degree)
    d[np.arange(d.shape[1])[None, :] > deg[:, None]] = 0
    n = d.shape[0]
    sp = np.empty((n, steps), dtype=np.int64)
    d0 = np.empty((n, steps), dtype=np.int64)
    shift = FD_FRAC_BITS - SETPOINT_FRAC_BITS
    for s in range(steps):
        d0[:, s] = d[:, 0].view(np.int64)
        sp[:, s] = wrap_np(d0[:, s] >> shift, 32)
        for i in range(MAX_DEGREE):
            active = deg > i
            d[active, i] += d[active, i + 1]  # uint64: wraps modulo 2**64, like the C
    return sp, d0, d.view(np.int64)


def evaluate_ticks(pieces: Sequence[FixedPiece], velocity: bool = False
                   ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Integer reference of the firmware's per-tick evaluation of consecutive pieces.

    Returns D0 (Q40 counts, int64) at every tick, shape (total ticks, n_joints); with
    ``velocity`` also D1 — the forward difference, counts per tick in Q40 — at every tick.
    """
    n = len(pieces[0].diffs)
    total = sum(p.ticks for p in pieces)
    pos = np.empty((total, n), dtype=np.int64)
    vel = np.empty((total, n), dtype=np.int64)
    row = 0
    for p in pieces:
        d = np.array([list(dj) + [0] * (MAX_DEGREE + 1 - len(dj)) for dj in p.diffs],
                     dtype=np.int64).view(np.uint64)
        for k in range(p.ticks):
            pos[row + k] = d[:, 0].view(np.int64)
            vel[row + k] = d[:, 1].view(np.int64)
            for i in range(p.degree):
                d[:, i] += d[:, i + 1]
        row += p.ticks
    return (pos, vel) if velocity else pos


def horner_eval(coeffs: Sequence[int], u: int) -> int:
    """Integer reference of the C Horner evaluation at ``u`` (uint16, Q0.16): Q8 counts."""
    acc = wrap(coeffs[-1], 32)
    for b in reversed(coeffs[:-1]):
        acc = wrap(mulhi_s32_u16(acc, u) + b, 32)
    return acc


def horner_eval_np(coeffs: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Vectorised :func:`horner_eval`: ``coeffs`` (n, d+1) int, ``u`` (n,) → (n,) int64."""
    coeffs = np.asarray(coeffs, dtype=np.int64)
    acc = wrap_np(coeffs[:, -1], 32)
    for i in range(coeffs.shape[1] - 2, -1, -1):
        acc = wrap_np(mulhi_s32_u16_np(acc, u) + coeffs[:, i], 32)
    return acc


def evaluate_horner(pieces: Sequence[HornerPiece]) -> np.ndarray:
    """Integer reference of consecutive Horner pieces: Q8 counts per tick, (ticks, n_joints)."""
    rows = []
    for p in pieces:
        k = np.arange(p.ticks, dtype=np.int64)
        u = k << (16 - p.shift)
        c = np.array(p.coeffs, dtype=np.int64)
        rows.append(np.stack([horner_eval_np(np.repeat(c[j:j + 1], p.ticks, 0), u)
                              for j in range(c.shape[0])], axis=1))
    return np.concatenate(rows, axis=0)


# ----------------------------------------------------------------------------- quantizer


def tick_ranges(pp: PiecewisePolynomial, rate_hz: float) -> list[tuple[int, int, int]]:
    """``(piece index, first tick, number of ticks)`` of every piece that owns a tick.

    Tick j (at j / rate_hz, compared exactly) belongs to the piece with
    ``break_i <= t < break_{i+1}``; the last piece also owns the tick at its end if the
    duration is a whole number of ticks (up to :data:`TICK_SLACK` of a tick of float
    rounding in the breaks' sum), and the tick before it otherwise, so the final tick is
    the last one not after the end. The planners end every move on a whole tick
    (:mod:`armloop.host.model.trajectory.ticks`), so that tick is the target.
    """
    rate = Fraction(rate_hz)
    if rate <= 0:
        raise PlanningError(f"control rate must be positive, got {rate_hz} Hz")
    breaks = [Fraction(float(b)) for b in pp.breaks]

    def first_tick_at_or_after(t: Fraction) -> int:
        return -((-t * rate.numerator) // rate.denominator)  # ceil(t * rate)

    out = []
    last = len(pp.pieces) - 1
    end_tick = math.floor(breaks[-1] * rate + TICK_SLACK)
    for i in range(len(pp.pieces)):
        j0 = first_tick_at_or_after(breaks[i])
        j1 = end_tick + 1 if i == last else first_tick_at_or_after(breaks[i + 1])
        if j1 > j0:
            out.append((i, j0, j1 - j0))
    return out


def _effective_degree(coeffs: np.ndarray) -> int:
    nz = np.nonzero(np.any(coeffs != 0.0, axis=0))[0]
    return int(nz[-1]) if nz.size else 0


def _exact_values(coeffs: np.ndarray, scale: Fraction, tau0: Fraction, dt: Fraction,
                  ks: Sequence[int]) -> list[list[Fraction]]:
    """Exact scale·p(tau0 + k·dt) per joint for each k (coefficients taken as exact floats)."""
    cs = [[Fraction(float(c)) for c in row] for row in coeffs]
    out = []
    for row in cs:
        vals = []
        for k in ks:
            t = tau0 + k * dt
            acc = Fraction(0)
            for c in reversed(row):
                acc = acc * t + c
            vals.append(acc * scale)
        out.append(vals)
    return out


def _forward_differences(values: list[Fraction]) -> list[Fraction]:
    diffs, row = [], list(values)
    while row:
        diffs.append(row[0])
        row = [b - a for a, b in zip(row, row[1:], strict=False)]
    return diffs


def _check_range(pp: PiecewisePolynomial, counts_per_rad: float, limit: float, what: str
                 ) -> None:
    """Refuse trajectories that come within a factor 2 of the format's range.

    Each piece is sampled at 8·(d + 1) + 2 equally spaced points; the factor 2 covers
    the overshoot between such samples (under 1 % for Chebyshev and random
    polynomials of degree <= 5, checked numerically).
    """
    peak = 0.0
    for p in pp.pieces:
        tau = np.linspace(0.0, p.duration, 8 * (p.degree + 1) + 2)
        peak = max(peak, float(np.max(np.abs(polyval_derivs(p.coeffs, tau, 0)))))
    peak *= abs(counts_per_rad)
    if not np.isfinite(peak) or peak >= limit / 2:
        raise PlanningError(
            f"trajectory reaches {peak:.0f} counts; the {what} format holds |position| "
            f"< {limit / 2:.0f} counts here — use fewer counts per rad or a smaller motion")


def _rate_and_scale(counts_per_rad: float, rate_hz: float) -> tuple[Fraction, Fraction]:
    if not np.isfinite(rate_hz) or rate_hz <= 0:
        raise PlanningError(f"control rate must be positive, got {rate_hz} Hz")
    if not np.isfinite(counts_per_rad) or counts_per_rad == 0:
        raise PlanningError(f"counts per rad must be finite and non-zero, got {counts_per_rad}")
    return Fraction(1) / Fraction(rate_hz), Fraction(float(counts_per_rad))


def quantize_trajectory(pp: PiecewisePolynomial, counts_per_rad: float, rate_hz: float,
                        budget_counts: float = DEFAULT_BUDGET_COUNTS,
                        widths: Sequence[int] | None = None) -> list[FixedPiece]:
    """Convert a trajectory (rad, s) to forward-difference pieces in tick time.

    ``counts_per_rad`` scales rad to encoder counts (2**bits / 2π); ticks are at
    ``j / rate_hz``. Pieces longer than :func:`fd_max_ticks` for their degree and
    ``budget_counts`` are split; each sub-piece starts from exactly rounded absolute
    values. Raises :class:`PlanningError` if a position does not fit the format, or,
    with ``widths`` (the model's :func:`fd_widths`: pieces for the board), if a difference
    leaves its width at any tick (:func:`check_fd_widths`).
    """
    if pp.degree > MAX_DEGREE:
        raise PlanningError(f"pieces of degree {pp.degree} > {MAX_DEGREE} are not supported")
    dt, cpr = _rate_and_scale(counts_per_rad, rate_hz)
    _check_range(pp, counts_per_rad, POSITION_LIMIT_COUNTS, "Q40 int64")
    scale = cpr * 2**FD_FRAC_BITS
    breaks = [Fraction(float(b)) for b in pp.breaks]
    out: list[FixedPiece] = []
    for i, j0, n in tick_ranges(pp, rate_hz):
        piece = pp.pieces[i]
        d = _effective_degree(piece.coeffs)
        n_max = fd_max_ticks(d, budget_counts)
        parts = -(-n // n_max)
        base, extra = divmod(n, parts)
        start = j0
        for p in range(parts):
            m = base + (1 if p < extra else 0)
            tau0 = start * dt - breaks[i]
            vals = _exact_values(piece.coeffs[:, : d + 1], scale, tau0, dt, range(d + 1))
            diffs = tuple(tuple(round(x) for x in _forward_differences(v)) for v in vals)
            out.append(FixedPiece(start_tick=start, ticks=m, degree=d, diffs=diffs))
            start += m
    if widths is not None:
        check_fd_widths(out, widths)
    return out


def quantize_horner(pp: PiecewisePolynomial, counts_per_rad: float, rate_hz: float
                    ) -> list[HornerPiece]:
    """Convert a trajectory to Horner pieces (Q8 int32 coefficients, ``u = k / 2**shift``).

    Pieces longer than 65536 ticks, or whose coefficients would overflow the int32
    accumulator, are halved until they fit.
    """
    if pp.degree > MAX_DEGREE:
        raise PlanningError(f"pieces of degree {pp.degree} > {MAX_DEGREE} are not supported")
    dt, cpr = _rate_and_scale(counts_per_rad, rate_hz)
    _check_range(pp, counts_per_rad, 1 << (31 - HORNER_FRAC_BITS), "Q8 int32")
    scale = cpr * 2**HORNER_FRAC_BITS
    breaks = [Fraction(float(b)) for b in pp.breaks]
    out: list[HornerPiece] = []
    for i, j0, n in tick_ranges(pp, rate_hz):
        todo = [(j0, n)]
        while todo:
            start, m = todo.pop(0)
            shift = max(m - 1, 1).bit_length()
            coeffs = _horner_coeffs(pp.pieces[i].coeffs, scale, start * dt - breaks[i],
                                    dt * 2**shift)
            if m > 1 and (shift > 16 or max(sum(map(abs, c)) for c in coeffs)
                          >= _HORNER_ACC_LIMIT):
                h = m // 2
                todo[:0] = [(start, h), (start + h, m - h)]
                continue
            out.append(HornerPiece(start_tick=start, ticks=m, shift=shift, coeffs=coeffs))
    return out


def _horner_coeffs(coeffs: np.ndarray, scale: Fraction, tau0: Fraction, span: Fraction
                   ) -> tuple[tuple[int, ...], ...]:
    """Round the coefficients of scale·p(tau0 + u·span) in powers of u."""
    out = []
    for row in coeffs:
        c = [Fraction(float(x)) for x in row]
        d1 = len(c)
        b = [Fraction(0)] * d1
        for k in range(d1):  # expand c_k (tau0 + u·span)^k binomially
            for i in range(k + 1):
                b[i] += c[k] * comb(k, i) * tau0 ** (k - i) * span**i
        out.append(tuple(round(x * scale) for x in b))
    return tuple(out)
