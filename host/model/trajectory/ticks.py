"""Move durations on the control tick grid.

The firmware evaluates a trajectory at ticks ``j / rate_hz`` and holds the last one. A
move whose duration is not a whole number of ticks has its last tick before the end,
where a trapezoid is still up to ``a_max / (2 rate_hz²)`` rad short of its target (two
counts of a 15-bit encoder at 100 Hz): the board would hold a pose that is not the
target. The board's pieces (``armloop.codegen.streaming.board_pieces``) are therefore
made of the move run up to one tick slower, to a whole number of ticks (a stretch
never exceeds a limit), and a move the merge re-times keeps a whole number of ticks, so
the last tick falls on the end pose. The plan itself stays time-optimal.
"""

from __future__ import annotations

import math
from fractions import Fraction

from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.pieces import PiecewisePolynomial, stretch_trajectory

#: A duration this close (in ticks) above a whole number of ticks is taken as on that
#: tick: float rounding of the planners' own arithmetic, not a part of a tick.
TICK_SLACK = Fraction(1, 10**6)


def whole_ticks(duration: float, rate_hz: float) -> float:
    """The shortest duration (s) not below ``duration`` (less :data:`TICK_SLACK` of a
    tick) that is a whole number of ticks at ``rate_hz``: exactly, as the tick grid
    compares it (``Fraction(result) * rate_hz`` is at least that whole number)."""
    if not math.isfinite(rate_hz) or rate_hz <= 0:
        raise PlanningError(f"control rate must be positive, got {rate_hz} Hz")
    if duration <= 0.0:
        return float(duration)
    rate = Fraction(rate_hz)
    ticks = math.ceil(Fraction(duration) * rate - TICK_SLACK)
    out = float(ticks / rate)
    while Fraction(out) * rate < ticks:
        out = math.nextafter(out, math.inf)
    return max(out, float(duration))


def on_whole_ticks(pp: PiecewisePolynomial, rate_hz: float) -> PiecewisePolynomial:
    """``pp`` stretched (:func:`stretch_trajectory`) to end on a whole tick at ``rate_hz``; the
    stretch is checked exact on the tick grid."""
    target = whole_ticks(pp.duration, rate_hz)
    if pp.duration <= 0.0 or target == pp.duration:
        return pp
    out = stretch_trajectory(pp, target / pp.duration)
    for _ in range(8):  # the pieces' cumulative sum may land an ulp short
        if whole_ticks(out.duration, rate_hz) <= out.duration:
            return out
        out = stretch_trajectory(out, math.nextafter(1.0, 2.0))
    return out
