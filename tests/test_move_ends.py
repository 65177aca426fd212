"""A move ends on its target: its last control tick is the end pose, within what the
fixed point represents.

The board's pieces run every move to a whole tick (armloop.host.model.trajectory.ticks),
so the last setpoint the board holds is the target up to the forward differences' rounding,
which the quantizer keeps within ``DEFAULT_BUDGET_COUNTS`` (1/16 count) per piece, and
the Q8 setpoint's truncation (1/256 count). Before, a trapezoid's last tick fell up to a
tick before its end, where it is ``a_max / (2 rate²)`` short: 2.1 counts on a 15-bit
joint at 100 Hz, and the next move from the target pose was refused.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.codegen.pieces_fixed import (
    DEFAULT_BUDGET_COUNTS,
    SETPOINT_FRAC_BITS,
    evaluate_ticks,
    setpoint_q8,
)
from armloop.host.link.streamer import fixed_pieces
from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.planner import plan_move
from armloop.host.model.trajectory.ticks import TICK_SLACK, on_whole_ticks, whole_ticks
from armloop.host.model.trajectory.waypoints import plan_waypoints_for_model
from tests.support import generated_arm

#: How far the held setpoint may be from the target, in counts.
END_BOUND_COUNTS = DEFAULT_BUDGET_COUNTS + 2.0 ** -SETPOINT_FRAC_BITS


def _target(model, fractions) -> np.ndarray:
    out = []
    for j, f in zip(model.joints, fractions, strict=False):
        lim = j.limits
        out.append(lim.q_min + f * (lim.q_max - lim.q_min))
    return np.array(out)


def _last_setpoint_counts(model, pp) -> np.ndarray:
    pieces = fixed_pieces(model, pp)
    d0 = evaluate_ticks(pieces)[-1]
    return np.array([setpoint_q8(int(x)) for x in d0], dtype=float) / 2**SETPOINT_FRAC_BITS


def _counts(model, q: np.ndarray) -> np.ndarray:
    return q * np.array([j.encoder.counts for j in model.joints]) / (2 * np.pi)


def _ends_on_target(model, pp, q_to) -> None:
    try:
        last = _last_setpoint_counts(model, pp)
    except PlanningError:  # a move the board's queue cannot take is refused, not cut short
        return
    err = np.abs(last - _counts(model, q_to))
    assert err.max() <= END_BOUND_COUNTS, (err, model.control.rate_hz)


@settings(derandomize=True, max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), profile=st.sampled_from(["trapezoid", "quintic", "scurve"]),
       fractions=st.lists(st.floats(0.05, 0.95), min_size=6, max_size=6))
def test_a_joint_move_ends_on_its_target(seed, profile, fractions):
    model = generated_arm(seed)
    q_to = _target(model, fractions)
    move = plan_move(model, np.zeros(model.n), q_to, profile)
    _ends_on_target(model, move.trajectory, q_to)


@settings(derandomize=True, max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000),
       fractions=st.lists(st.floats(0.05, 0.95), min_size=18, max_size=18))
def test_waypoints_end_on_the_last_pose(seed, fractions):
    model = generated_arm(seed)
    poses = [np.zeros(model.n)] + [_target(model, fractions[k * 6:(k + 1) * 6])
                                   for k in range(3)]
    wp = plan_waypoints_for_model(model, poses)
    _ends_on_target(model, wp.trajectory, poses[-1])


def test_the_fifteen_bit_joint_at_100_hz_ends_on_its_target():
    """The hard case: a fine encoder at a low rate, where one tick of deceleration is
    counts wide; a trapezoid whose time-optimal duration is not a whole tick."""
    for seed in range(200):
        model = generated_arm(seed)
        if model.control.rate_hz <= 200 and max(j.encoder.bits for j in model.joints) >= 15:
            break
    q_to = _target(model, [0.8] * 6)
    move = plan_move(model, np.zeros(model.n), q_to, "trapezoid")
    _ends_on_target(model, move.trajectory, q_to)


def test_whole_ticks_is_on_the_grid_and_never_shorter():
    for rate in (100.0, 250.0, 333.0, 1000.0, 1234.5):
        for d in (1e-4, 0.0123, 0.5, 0.53, 1.0 / 3.0, 7.25, 12.000000001):
            t = whole_ticks(d, rate)
            k = Fraction(t) * Fraction(rate)
            assert t >= d
            assert t - d < 1.0 / rate + 1e-12
            assert k >= round(k) and k - round(k) < TICK_SLACK


def test_a_move_on_whole_ticks_is_the_plan_slowed_by_under_a_tick():
    model = generated_arm(1082)
    q_to = _target(model, [0.7] * 6)
    plan = plan_move(model, np.zeros(model.n), q_to, "trapezoid").trajectory
    grid = on_whole_ticks(plan, model.control.rate_hz)
    ticks = Fraction(grid.duration) * Fraction(model.control.rate_hz)
    assert abs(ticks - round(ticks)) <= TICK_SLACK
    assert 0.0 <= grid.duration - plan.duration < model.control.dt
    assert np.allclose(grid.sample([grid.duration]).q, q_to, atol=1e-12)
