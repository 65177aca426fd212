"""The motion envelope the board enforces on loaded pieces: the planner's moves pass it, on
the examples and on generated arms; each rule refuses what it names; a stop from any
accepted state ends within the limits and its slack; and the C check (native with
ASan/UBSan, the AVR on simavr) answers exactly as the integer reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.codegen.envelope import (
    ACCEL,
    DISCONTINUOUS,
    LIMIT,
    OK,
    SPEED,
    Envelope,
    check_joint,
    check_pieces,
)
from armloop.codegen.pieces_fixed import FD_FRAC_BITS, FixedPiece, motion_bounds
from armloop.hil.envelope_check import envelope_cases, reference_answers, run_avr, run_native
from armloop.hil.moves import task_line
from armloop.host.link.streamer import fixed_pieces
from armloop.host.model.arm import load_model
from armloop.host.model.trajectory.sync import plan_for_model
from tests.support import SEED_ARM, SIX_ARM, generated_arm

GENERATED = [generated_arm(s) for s in range(40)]


@pytest.fixture(scope="module")
def seed():
    return load_model(SEED_ARM)


def _limits(m):
    return (np.array([j.limits.q_min for j in m.joints]),
            np.array([j.limits.q_max for j in m.joints]))


def _moves(m, rng):
    lo, hi = _limits(m)
    for profile in ("trapezoid", "scurve", "quintic"):
        for q0, q1 in ((lo, hi), (hi, lo), (rng.uniform(lo, hi), rng.uniform(lo, hi))):
            yield profile, fixed_pieces(m, plan_for_model(m, q0, q1, profile).to_pieces())


@pytest.mark.parametrize("path", [SEED_ARM, SIX_ARM])
def test_planned_moves_of_the_examples_pass(path):
    m = load_model(path)
    rng = np.random.default_rng(1)
    for profile, pieces in _moves(m, rng):
        assert check_pieces(m, pieces) is None, profile
    assert check_pieces(m, fixed_pieces(m, task_line(m))) is None


def test_planned_moves_of_generated_arms_pass():
    """Limit to limit and between random poses, every profile, 40 arms unlike the examples
    (1-4 joints, 100 Hz - 1 kHz, potentiometers, a_max up to 40 rad/s² at 100 Hz)."""
    rng = np.random.default_rng(2)
    refused = [(m.name, profile, r.describe()) for m in GENERATED
               for profile, pieces in _moves(m, rng) if (r := check_pieces(m, pieces))]
    assert refused == []


def _piece(m, d_by_joint, ticks, start=0):
    deg = max(len(d) for d in d_by_joint) - 1
    diffs = tuple(tuple(list(d) + [0] * (deg + 1 - len(d))) for d in d_by_joint)
    return FixedPiece(start_tick=start, ticks=ticks, degree=deg, diffs=diffs)


def _cpr(m, j):
    return m.joints[j].encoder.counts / (2 * math.pi) * 2**FD_FRAC_BITS


def test_each_rule_refuses_what_it_names(seed):
    rate = seed.control.rate_hz
    c0 = _cpr(seed, 0)
    rest = [0]
    v_max = seed.joints[0].limits.v_max * c0 / rate
    a_max = seed.joints[0].limits.a_max * c0 / rate**2
    # a 140° step: the second piece does not continue the first
    hold = _piece(seed, [rest, rest], 10)
    step = _piece(seed, [[round(math.radians(140) * c0)], rest], 10, 10)
    r = check_pieces(seed, [hold, step])
    assert (r.status, r.piece, r.joint, r.tick) == (DISCONTINUOUS, 1, 0, 0)
    # a first piece that does not start at rest
    r = check_pieces(seed, [_piece(seed, [[0, round(0.5 * v_max)], rest], 5)])
    assert r.status == DISCONTINUOUS
    # twice v_max (refused at its first state, before any continuity)
    r = check_pieces(seed, [_piece(seed, [[0, round(2 * v_max)], rest], 5)])
    assert (r.status, r.tick) == (SPEED, 0)
    # twice a_max from rest
    r = check_pieces(seed, [_piece(seed, [[0, 0, round(2 * a_max)], rest], 5)])
    assert (r.status, r.tick) == (ACCEL, 0)
    # a hold past the upper limit
    r = check_pieces(seed, [_piece(seed, [[round(math.radians(160) * c0)], rest], 5)])
    assert r.status == LIMIT
    # cruising at v_max toward the limit with less room than a stop needs
    room = 0.5 * v_max**2 / (2 * a_max)  # half the stop distance
    q = seed.joints[0].limits.q_max * c0 - room
    env = Envelope.of(seed)
    status, tick, _ = check_joint(env, 0, [round(q), round(v_max)], 1, (0, 0))
    assert (status, tick) == (LIMIT, 0)
    # ... and accepted with the room of a stop plus its slack
    q = seed.joints[0].limits.q_max * c0 - 1.01 * (v_max + a_max / 2) ** 2 / (2 * a_max)
    status, _, _ = check_joint(env, 0, [round(q), round(v_max)], 1, None)
    assert status in (OK, DISCONTINUOUS)  # not at rest: continuity, not the brake


@settings(max_examples=400, deadline=None, derandomize=True)
@given(arm=st.integers(0, len(GENERATED) - 1), j=st.integers(0, 3),
       frac=st.floats(0.0, 1.0), vfrac=st.floats(-1.0, 1.0))
def test_a_stop_from_any_accepted_state_ends_within_the_slack(arm, j, frac, vfrac):
    """The braking rule is conservative: from every state it accepts, the runtime's own
    discrete stop at a_max (stepped exactly) ends within the limit plus the stated slack."""
    m = GENERATED[arm]
    j %= m.n
    env = Envelope.of(m)
    e = env.joints[j]
    lo, hi = (e.lo8 << 32), (e.hi8 << 32)
    d0 = round(lo + frac * (hi - lo))
    v_b, _ = motion_bounds(m.joints[j], m.control.rate_hz)
    d1 = round(vfrac * v_b)
    status, _, _ = check_joint(env, j, [d0, d1], 1, (d0 >> 32, d1 >> e.v_shift), last=False)
    if status != OK:
        return
    # the stop's outputs: D0, D0 + D1, ... until D1 crosses zero (safety_stop_step)
    q, v, neg = d0, d1, d1 < 0
    d2 = e.decel if neg else -e.decel
    held = q
    while v != 0:
        held = q
        q, v = q + v, v + d2
        if v == 0 or (v < 0) != neg:
            held = q
            break
    assert (e.lo8 - e.slack8) << 32 <= held <= (e.hi8 + e.slack8) << 32


def _compare(model, cases, run):
    want = reference_answers(model, cases)
    got = run(model, cases)
    bad = [(i, w, g) for i, (w, g) in enumerate(zip(want, got, strict=True)) if w != g]
    return want, bad


ARMS = [("seed", lambda: load_model(SEED_ARM)), ("six", lambda: load_model(SIX_ARM)),
        ("generated-0", lambda: generated_arm(0)), ("generated-5", lambda: generated_arm(5))]


@pytest.mark.native
@pytest.mark.parametrize("name,make", ARMS)
def test_native_check_equals_the_reference(name, make):
    m = make()
    cases = envelope_cases(m, randoms=300)
    want, bad = _compare(m, cases, run_native)
    assert bad == []
    statuses = {w[0] for w in want}
    assert OK in statuses and len(statuses) >= 4  # accepted ones and several refusals


@pytest.mark.simavr
@pytest.mark.parametrize("name,make", ARMS[:3])
def test_avr_check_equals_the_reference(name, make):
    """The same cases on the ATmega328P: the AVR and every other build accept and refuse the
    same pieces, at the same joint and state."""
    m = make()
    cases = envelope_cases(m, randoms=150)
    _, bad = _compare(m, cases, run_avr)
    assert bad == []
