"""Tick-time fixed-point pieces: quantizer, integer reference and error bounds (host only)."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.codegen import pieces_fixed as pf
from armloop.host.model.errors import PlanningError
from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial, polyval_derivs
from tests.support import SEED_ARM

CPR_12BIT = 4096 / (2 * math.pi)
Q40 = 2.0**pf.FD_FRAC_BITS
# Float evaluation of the reference polynomial (|q·cpr| < 2**12 counts) errs by ~1e-12
# counts; this slack only covers that, it is 1/60000 of the 1/16-count budget.
FLOAT_SLACK_COUNTS = 1e-9


def random_trajectory(rng: np.random.Generator, n_joints: int, degree: int,
                      total: float) -> PiecewisePolynomial:
    """Continuous random pieces of ``degree`` lasting ``total`` s, |q| of the order of 1 rad."""
    pieces, t, q0 = [], 0.0, rng.uniform(-1.0, 1.0, n_joints)
    while t < total - 1e-9:
        dur = min(float(rng.uniform(0.05, 4.0)), total - t)
        k = np.arange(degree + 1)
        coeffs = rng.uniform(-1.0, 1.0, (n_joints, degree + 1)) / np.maximum(dur, 1e-3) ** k
        coeffs[:, 0] = q0
        pieces.append(FloatPiece(dur, coeffs))
        q0 = polyval_derivs(coeffs, np.array([dur]), 0)[:, 0]
        t += dur
    return PiecewisePolynomial(pieces)


def float_counts(pp: PiecewisePolynomial, rate: float, ticks: int, cpr: float) -> np.ndarray:
    return pp.sample(np.arange(ticks) / rate).q * cpr


def exact_counts(pp: PiecewisePolynomial, rate: float, j: int, cpr: float) -> list[Fraction]:
    """Exact position (counts) at tick j, coefficients and cpr taken as exact floats."""
    t = Fraction(j) / Fraction(rate)
    breaks = [Fraction(float(b)) for b in pp.breaks]
    i = max(k for k in range(len(pp.pieces)) if breaks[k] <= t)
    tau = t - breaks[i]
    out = []
    for row in pp.pieces[i].coeffs:
        acc = Fraction(0)
        for c in reversed(row):
            acc = acc * tau + Fraction(float(c))
        out.append(acc * Fraction(cpr))
    return out


@settings(derandomize=True, max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), degree=st.sampled_from([2, 3, 5]),
       total=st.floats(0.5, 10.0), n_joints=st.integers(1, 3))
def test_integer_position_tracks_float(seed, degree, total, n_joints):
    rng = np.random.default_rng(seed)
    pp = random_trajectory(rng, n_joints, degree, total)
    rate = 1000.0
    fixed = pf.quantize_trajectory(pp, CPR_12BIT, rate)
    pos = pf.evaluate_ticks(fixed)
    ticks = pos.shape[0]
    assert ticks == math.floor(pp.duration * rate + 1e-9) + 1
    ref = float_counts(pp, rate, ticks, CPR_12BIT)
    # 1. whole counts: within one count of round(float · counts_per_rad) at every tick
    counts = pf.position_counts(pos)
    assert np.max(np.abs(counts - np.round(ref))) <= 1
    # 2. the derived bound holds at every tick, and it is within the 1/16-count budget
    bound = np.concatenate([np.full(p.ticks, p.error_bound_counts) for p in fixed])
    err = np.abs(pos / Q40 - ref)
    assert np.all(err <= bound[:, None] + FLOAT_SLACK_COUNTS)
    assert bound.max() <= pf.DEFAULT_BUDGET_COUNTS
    # 3. exactly, with no slack, at the first, last and a few random ticks of every piece
    for p in fixed:
        for j in {p.start_tick, p.start_tick + p.ticks - 1,
                  int(rng.integers(p.start_tick, p.start_tick + p.ticks))}:
            exact = exact_counts(pp, rate, j, CPR_12BIT)
            for col in range(n_joints):
                e = abs(Fraction(int(pos[j, col]), 2**pf.FD_FRAC_BITS) - exact[col])
                assert e <= pf.fd_error_bound(p.ticks, p.degree) / 2**pf.FD_FRAC_BITS


@settings(derandomize=True, max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), degree=st.sampled_from([2, 3, 5]),
       total=st.floats(0.5, 10.0))
def test_horner_position_tracks_float(seed, degree, total):
    rng = np.random.default_rng(seed)
    pp = random_trajectory(rng, 2, degree, total)
    hp = pf.quantize_horner(pp, CPR_12BIT, 1000.0)
    q8 = pf.evaluate_horner(hp)
    ref = float_counts(pp, 1000.0, q8.shape[0], CPR_12BIT)
    bound = np.concatenate([np.full(p.ticks, pf.horner_error_bound(p.degree)) for p in hp])
    err = np.abs(q8 / 256.0 - ref)
    assert np.all(err <= bound[:, None] / 256.0 + FLOAT_SLACK_COUNTS)
    assert np.max(np.abs(np.round(q8 / 256.0) - np.round(ref))) <= 1


# --------------------------------------------------------------------------- known cases


def test_ramp_is_exact():
    # q = t rad, 1000 counts/rad, 1 kHz: one count per tick, exactly 2**40 per tick in Q40.
    pp = PiecewisePolynomial([FloatPiece(0.01, np.array([[0.0, 1.0]]))])
    (fp,) = pf.quantize_trajectory(pp, 1000.0, 1000.0)
    assert (fp.start_tick, fp.ticks, fp.degree, fp.diffs) == (0, 11, 1, ((0, 2**40),))
    pos, vel = pf.evaluate_ticks([fp], velocity=True)
    assert pos[:, 0].tolist() == [k * 2**40 for k in range(11)]
    assert vel[:, 0].tolist() == [2**40] * 11


def test_parabola_is_exact():
    # q = t² rad, 1e6 counts/rad, 1 kHz: P(k) = k² counts → D = (0, 1, 2) counts.
    pp = PiecewisePolynomial([FloatPiece(0.005, np.array([[0.0, 0.0, 1.0]]))])
    (fp,) = pf.quantize_trajectory(pp, 1e6, 1000.0)
    assert fp.diffs == ((0, 2**40, 2**41),)
    assert pf.evaluate_ticks([fp])[:, 0].tolist() == [k * k * 2**40 for k in range(6)]


def test_constant_and_degree_detection():
    # A padded quintic whose high coefficients are zero is evaluated as degree 0.
    pp = PiecewisePolynomial([FloatPiece(2.0, np.array([[0.5, 0, 0, 0, 0, 0]]))])
    fixed = pf.quantize_trajectory(pp, CPR_12BIT, 1000.0)
    assert len(fixed) == 1 and fixed[0].degree == 0 and fixed[0].ticks == 2001
    assert fixed[0].diffs == ((round(Fraction(0.5) * Fraction(CPR_12BIT) * 2**40),),)


def test_tick_ranges_known():
    # Breaks 0, 0.5, 0.75 s at 8 Hz: ticks 0-3 in piece 0, 4-6 in piece 1 (end tick included).
    pp = PiecewisePolynomial([FloatPiece(0.5, np.zeros((1, 2))),
                              FloatPiece(0.25, np.zeros((1, 2)))])
    assert pf.tick_ranges(pp, 8.0) == [(0, 0, 4), (1, 4, 3)]
    # A piece shorter than a tick may own none.
    pp = PiecewisePolynomial([FloatPiece(0.1, np.zeros((1, 2))), FloatPiece(0.01, np.zeros((1, 2))),
                              FloatPiece(0.2, np.zeros((1, 2)))])
    assert [r[0] for r in pf.tick_ranges(pp, 8.0)] == [0, 2]


@pytest.mark.parametrize(("ticks", "degree", "expected"), [
    (1, 5, Fraction(1, 2)), (2, 1, Fraction(2, 2)), (11, 2, Fraction(1 + 10 + 45, 2)),
    (442, 5, Fraction(sum(math.comb(441, i) for i in range(6)), 2)),
])
def test_fd_error_bound_known(ticks, degree, expected):
    assert pf.fd_error_bound(ticks, degree) == expected


@pytest.mark.parametrize("degree", range(6))
def test_fd_max_ticks_is_the_largest_within_budget(degree):
    n = pf.fd_max_ticks(degree)
    budget = Fraction(pf.DEFAULT_BUDGET_COUNTS) * 2**pf.FD_FRAC_BITS
    assert pf.fd_error_bound(n, degree) <= budget
    assert n == pf.MAX_PIECE_TICKS or pf.fd_error_bound(n + 1, degree) > budget


def test_fd_max_ticks_known():
    assert [pf.fd_max_ticks(d) for d in range(6)] == [65535, 65535, 65535, 9378, 1349, 441]


def test_long_quintic_is_split_and_continuous():
    rng = np.random.default_rng(7)
    pp = random_trajectory(rng, 2, 5, 10.0)
    fixed = pf.quantize_trajectory(pp, CPR_12BIT, 1000.0)
    assert all(p.ticks <= pf.fd_max_ticks(p.degree) for p in fixed)
    starts = [p.start_tick for p in fixed]
    assert starts[0] == 0
    assert all(b == a + p.ticks for a, b, p in zip(starts, starts[1:], fixed, strict=False))
    assert sum(p.ticks for p in fixed) == 10001


def test_velocity_is_the_forward_difference():
    rng = np.random.default_rng(3)
    fixed = pf.quantize_trajectory(random_trajectory(rng, 2, 3, 2.0), CPR_12BIT, 1000.0)
    pos, vel = pf.evaluate_ticks(fixed, velocity=True)
    p = fixed[0]
    assert np.array_equal(vel[: p.ticks - 1], pos[1: p.ticks] - pos[: p.ticks - 1])


def test_position_out_of_format_is_a_planning_error():
    pp = PiecewisePolynomial([FloatPiece(1.0, np.array([[1e5, 0.0]]))])
    with pytest.raises(PlanningError, match="counts"):
        pf.quantize_trajectory(pp, CPR_12BIT, 1000.0)
    with pytest.raises(PlanningError, match="rate"):
        pf.quantize_trajectory(PiecewisePolynomial([FloatPiece(1.0, np.zeros((1, 2)))]),
                               CPR_12BIT, 0.0)


def test_setpoint_and_counts_rounding_known():
    assert pf.setpoint_q8(3 * 2**40 + 2**31) == 3 * 256
    assert pf.setpoint_q8(-1) == -1  # floor, as the C's (int32_t)(D0 >> 32)
    assert pf.position_counts(2**39) == 1 and pf.position_counts(2**39 - 1) == 0
    assert pf.position_counts(-(2**39)) == 0 and pf.position_counts(-(2**39) - 1) == -1
    arr = np.array([2**39, 2**39 - 1, -(2**39), -(2**39) - 1], dtype=np.int64)
    assert pf.position_counts(arr).tolist() == [1, 0, 0, -1]


def test_fd_run_batch_matches_scalar_steps():
    rng = np.random.default_rng(11)
    diffs = rng.integers(-(2**63), 2**63 - 1, (200, 6), dtype=np.int64, endpoint=True)
    degree = rng.integers(0, 6, 200)
    sp, d0, fin = pf.fd_run_batch(diffs, degree, 5)
    for v in range(200):
        state = [int(x) for x in diffs[v, : degree[v] + 1]]
        assert [pf.fd_step(state) for _ in range(5)] == sp[v].tolist()
        assert state == fin[v, : degree[v] + 1].tolist()


def test_horner_known():
    # 1 + 2u + 3u² at u = 1/2 (32768): 1 + 1 + 0.75 = 2.75 → Q8 integers 256, 512, 768.
    assert pf.horner_eval([256, 512, 768], 32768) == 256 + 256 + 192
    assert pf.horner_eval([5], 12345) == 5
    assert pf.horner_eval([0, -1], 1) == -1  # floor of -1/65536


def test_range_check_sees_a_peak_inside_a_piece():
    # Zero at both ends, 5e6 counts in the middle: beyond the format's safe range.
    a = 5e6 / CPR_12BIT
    pp = PiecewisePolynomial([FloatPiece(1.0, np.array([[0.0, 4 * a, -4 * a]]))])
    with pytest.raises(PlanningError, match="counts"):
        pf.quantize_trajectory(pp, CPR_12BIT, 1000.0)
    small = PiecewisePolynomial([FloatPiece(1.0, np.array([[0.0, 4.0, -4.0]]))])
    assert pf.quantize_trajectory(small, CPR_12BIT, 1000.0)[0].ticks == 1001


# ----------------------------------------------------------------------------- widths


def _narrow_run(diffs: list[int], ticks: int, widths: tuple[int, ...]) -> list[list[int]]:
    """The AVR's pass in integers: each Dk (k >= 1) kept as the signed number in its low
    W_k bytes, the sign of Dk+1 added above its own width. States at ticks 0..ticks."""
    w = (8, *widths)

    def keep(v: int, k: int) -> int:
        return pf.wrap(v, 8 * w[k])

    state = [keep(v, k) for k, v in enumerate(diffs)]
    out = [list(state)]
    for _ in range(ticks):
        for i in range(len(state) - 1):
            state[i] = keep(state[i] + state[i + 1], i)
        out.append(list(state))
    return out


def test_fd_bytes_and_widths_known():
    assert [pf.fd_bytes(b) for b in (0, 127, 128, 2**15 - 1, 2**15, 2**47 - 1, 2**47)] == [
        1, 1, 2, 2, 3, 6, 7]
    assert pf.fd_bytes(2**70) == 8
    from armloop.hil.runtime_sim import bench_model
    from armloop.host.model.arm import load_model

    seed = load_model(SEED_ARM)
    # seed: v_max 1 rad/s, 4096 counts, 200 Hz: 3.3 counts/tick, twice that < 2**43 in Q40
    assert pf.fd_widths(seed) == (6, 5, 5, 5, 5)
    assert pf.fd_widths(bench_model(6, 1000.0)) == (6, 5, 5, 5, 5)
    w = pf.fd_widths(seed)
    v = max(j.limits.v_max for j in seed.joints) * 4096 / (2 * math.pi) / 200.0
    assert 2 * v * Q40 < 2 ** (8 * w[0] - 1)
    assert all(a >= b for a, b in zip(w, w[1:], strict=False))


def test_a_piece_that_fits_its_widths_passes_and_one_that_leaves_them_is_refused():
    widths = (3, 2, 2, 2, 2)  # D1 < 2**23, D2..D5 < 2**15
    ok = pf.FixedPiece(0, 100, 2, ((0, 2**23 - 1, -(2**15)), (5, -(2**23), 2**15 - 1)))
    pf.check_fd_widths([ok], widths)  # D1 from the edges of its width, back inside
    # D1 grows by 2**15 - 1 a tick from 0: past 2**23 - 1 at tick 257
    fast = pf.FixedPiece(7, 300, 2, ((0, 0, 0), (0, 0, 2**15 - 1)))
    with pytest.raises(PlanningError, match=r"piece 1 \(trajectory ticks 7\.\.306\), joint 1: "
                       r"the order-1 difference D1 = 8421119 at tick 257"):
        pf.check_fd_widths([ok, fast], widths)
    # 256 ticks: D1 ends at 256 * (2**15 - 1) < 2**23, fits; 257: the state after the last
    # output leaves the width, and it counts (an underrun's stop starts from it)
    pf.check_fd_widths([pf.FixedPiece(7, 256, 2, ((0, 0, 2**15 - 1),))], widths)
    with pytest.raises(PlanningError, match="at tick 257"):
        pf.check_fd_widths([pf.FixedPiece(7, 257, 2, ((0, 0, 2**15 - 1),))], widths)
    high = pf.FixedPiece(0, 1, 3, ((0, 0, 0, -(2**15) - 1),))
    with pytest.raises(PlanningError, match="joint 0: the order-3 difference D3 = -32769 at "
                       "tick 0"):
        pf.check_fd_widths([high], widths)
    pf.check_fd_widths([high, fast], pf.FD_FULL_WIDTHS)  # no narrowing: any int64


def test_quantize_refuses_a_move_beyond_the_widths():
    pp = PiecewisePolynomial([FloatPiece(1.0, np.array([[0.0, 0.5], [0.0, -30.0]]))])
    fixed = pf.quantize_trajectory(pp, CPR_12BIT, 1000.0, widths=(6, 5, 5, 5, 5))
    assert fixed == pf.quantize_trajectory(pp, CPR_12BIT, 1000.0)
    # 30 rad/s at 1 kHz: 19.6 counts a tick, 2**44 in Q40, beyond W_1 = 5 bytes (2**39);
    # 0.5 rad/s is 0.33 counts a tick, within
    with pytest.raises(PlanningError, match="joint 1: the order-1 difference D1"):
        pf.quantize_trajectory(pp, CPR_12BIT, 1000.0, widths=(5, 5, 5, 5, 5))


@settings(derandomize=True, max_examples=300, deadline=None)
@given(degree=st.integers(0, 5), ticks=st.integers(1, 40),
       widths=st.lists(st.integers(1, 8), min_size=5, max_size=5).map(
           lambda w: tuple(sorted(w, reverse=True))),
       data=st.data())
def test_width_check_is_exact_and_what_passes_runs_the_same_narrow(degree, ticks, widths,
                                                                   data):
    """check_fd_widths refuses a piece exactly when some Dk (k >= 1) at some tick 0..ticks
    leaves its width; a piece it passes gives the same states through the AVR's narrow
    pass as through int64 additions."""
    w = (8, *widths)
    diffs = [data.draw(st.integers(-(2**63), 2**63 - 1))]
    for k in range(1, degree + 1):
        top = 1 << (8 * w[k] - 1)
        bits = data.draw(st.integers(0, 8 * w[k] - 1))
        diffs.append(data.draw(st.integers(-(1 << bits), (1 << bits) - 1)) if k < degree
                     else data.draw(st.integers(-top, top - 1)))
    full = [list(diffs)]
    state = list(diffs)
    for _ in range(ticks):
        pf.fd_step(state)
        full.append(list(state))
    fits = all(-(1 << (8 * w[k] - 1)) <= s[k] < 1 << (8 * w[k] - 1)
               for s in full for k in range(1, degree + 1))
    piece = pf.FixedPiece(0, ticks, degree, (tuple(diffs),))
    if fits:
        pf.check_fd_widths([piece], widths)
        assert _narrow_run(diffs, ticks, widths) == full
    else:
        with pytest.raises(PlanningError):
            pf.check_fd_widths([piece], widths)
