"""firmware/src/pieces.c built for the host equals the Python integer reference: 0 LSB.

Every comparison runs on the plain shared library (ctypes) and on the ASan/UBSan
executable, so undefined behaviour in the C fails the suite as well as a wrong bit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from armloop.codegen import fixed
from armloop.codegen import pieces_fixed as pf
from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial

N_RANDOM = 100_000
STEPS = 8
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
CPR_12BIT = 4096 / (2 * math.pi)

pytestmark = pytest.mark.native


@pytest.fixture(scope="module", params=["plain", "sanitized"])
def target(request):
    from armloop.hil.targets.native_kernels import NativeLib, SanitizedExe

    return NativeLib() if request.param == "plain" else SanitizedExe()


def random_diffs(rng: np.random.Generator, n: int) -> np.ndarray:
    """int64 values of every magnitude and both signs (full-range words >> 0..63)."""
    raw = rng.integers(INT64_MIN, INT64_MAX, (n, pf.MAX_DEGREE + 1), dtype=np.int64,
                       endpoint=True)
    return raw >> rng.integers(0, 64, raw.shape)


def assert_fd_equal(target, diffs: np.ndarray, degree: np.ndarray, steps: int) -> None:
    got = target.fd(diffs, degree, steps)
    ref = pf.fd_run_batch(diffs, degree, steps)
    for name, g, r in zip(("setpoints", "D0", "final state"), got, ref, strict=True):
        bad = np.argwhere(np.asarray(g, dtype=np.int64) != r)
        assert bad.size == 0, f"{name}: {len(bad)} mismatches, first at {bad[0].tolist()}"


def test_fd_random_vectors(target):
    rng = np.random.default_rng(20240601)
    diffs = random_diffs(rng, N_RANDOM)
    degree = rng.integers(0, pf.MAX_DEGREE + 1, N_RANDOM).astype(np.uint8)
    assert_fd_equal(target, diffs, degree, STEPS)


def test_fd_edge_vectors(target):
    edges = [0, 1, -1, 2**32 - 1, 2**32, -(2**32), 2**39, -(2**39), 2**62, INT64_MAX,
             INT64_MIN, INT64_MAX - 3, INT64_MIN + 3]
    rows, degs = [], []
    for d0 in edges:  # every D0 against every D1 (sign changes, wrap at both ends)
        for d1 in edges:
            rows.append([d0, d1, -d1 if d1 != INT64_MIN else 1, 0, 0, 0])
            degs.append(2)
    # Crossing zero: start a few LSB/counts below and climb through it, and back down.
    for d0, d1, d2 in [(-3, 1, 0), (-(2**40), 2**38, 0), (5 * 2**40, -(2**41), 2**36),
                       (-1, 0, 1), (2**31, -(2**30), 0)]:
        rows.append([d0, d1, d2, 0, 0, 0])
        degs.append(2)
    rows.append([INT64_MAX] * 6)
    degs.append(5)
    rows.append([INT64_MIN] * 6)
    degs.append(5)
    assert_fd_equal(target, np.array(rows, dtype=np.int64), np.array(degs, dtype=np.uint8), 16)


def _single_piece(duration: float, degree: int) -> PiecewisePolynomial:
    rng = np.random.default_rng(degree)
    k = np.arange(degree + 1)
    coeffs = rng.uniform(-1, 1, (2, degree + 1)) / duration**k
    return PiecewisePolynomial([FloatPiece(duration, coeffs)])


@pytest.mark.parametrize("degree", [3, 5])
@pytest.mark.parametrize("extra", [0, 1])
def test_long_pieces_at_the_split_boundary(target, degree, extra):
    # A piece of exactly fd_max_ticks ticks stays whole; one tick more is split in two.
    n_max = pf.fd_max_ticks(degree)
    pp = _single_piece((n_max - 1 + extra) / 1000.0, degree)
    fixed_pieces = pf.quantize_trajectory(pp, CPR_12BIT, 1000.0)
    assert len(fixed_pieces) == 1 + extra
    ref = pf.evaluate_ticks(fixed_pieces)
    got = []
    for p in fixed_pieces:
        diffs = np.array([list(d) + [0] * (pf.MAX_DEGREE - p.degree) for d in p.diffs],
                         dtype=np.int64)
        _, d0, _ = target.fd(diffs, np.full(len(p.diffs), p.degree, np.uint8), p.ticks)
        got.append(np.asarray(d0).T)
    assert np.array_equal(np.concatenate(got), ref)


def test_horner_random_vectors(target):
    rng = np.random.default_rng(777)
    n = N_RANDOM
    raw = rng.integers(-(2**31), 2**31 - 1, (n, pf.MAX_DEGREE + 1), endpoint=True)
    coeffs = (raw >> rng.integers(0, 32, raw.shape)).astype(np.int32)
    degree = rng.integers(0, pf.MAX_DEGREE + 1, n).astype(np.uint8)
    shift = rng.integers(1, 17, n).astype(np.uint8)
    u0 = rng.integers(0, 65536, n).astype(np.uint16)
    got = np.asarray(target.horner(coeffs, degree, shift, u0, 4), dtype=np.int64)
    for s in range(4):
        u = (u0.astype(np.int64) + s * (1 << (16 - shift.astype(np.int64)))) & 0xFFFF
        for d in range(pf.MAX_DEGREE + 1):
            sel = degree == d
            ref = pf.horner_eval_np(coeffs[sel, : d + 1], u[sel])
            assert np.array_equal(got[sel, s], ref), f"degree {d}, step {s}"


def test_horner_edge_vectors(target):
    edges = [0, 1, -1, 2**31 - 1, -(2**31), 2**16, -(2**16), 65535]
    coeffs = np.array([[a, b, a, b, a, b] for a in edges for b in edges], dtype=np.int32)
    n = len(coeffs)
    for u0 in (0, 1, 32768, 65535):
        got = target.horner(coeffs, np.full(n, 5, np.uint8), np.full(n, 16, np.uint8),
                            np.full(n, u0, np.uint16), 1)
        ref = pf.horner_eval_np(coeffs, np.full(n, u0))
        assert np.array_equal(np.asarray(got)[:, 0], ref)


def test_fixed_helpers_are_free_of_undefined_behaviour(target):
    # Through the sanitized build UBSan aborts on any signed overflow or bad shift.
    rng = np.random.default_rng(5)
    a = rng.integers(-(2**31), 2**31 - 1, 20_000, endpoint=True).astype(np.int32)
    b = rng.integers(-(2**31), 2**31 - 1, 20_000, endpoint=True).astype(np.int32)
    got = target.fx32("mulhi_s32_u16", a, b)
    ref = fixed.mulhi_s32_u16_np(a.astype(np.int64), b.astype(np.int64) & 0xFFFF)
    assert np.array_equal(np.asarray(got, dtype=np.int64), ref)
    scalar = {
        "add_wrap32": lambda x, y: fixed.add_wrap(x, y, 32),
        "sub_wrap32": lambda x, y: fixed.sub_wrap(x, y, 32),
        "rshr32": lambda x, y: fixed.rshift_round(x, 1 + (y & 31) % 31, 32),
        "add_sat32": lambda x, y: fixed.saturate(x + y, 32),
        "shl_wrap32": lambda x, y: fixed.shl_wrap(x, y & 31, 32),
    }
    for op, ref_op in scalar.items():
        got = target.fx32(op, a[:2000], b[:2000])
        assert np.asarray(got).tolist() == [ref_op(int(x), int(y))
                                            for x, y in zip(a[:2000], b[:2000], strict=True)]


def test_sanitized_harness_reports_failure():
    from armloop.hil.targets.native_kernels import SanitizedExe

    exe = SanitizedExe()
    with pytest.raises(RuntimeError, match="short read"):
        exe._call(np.array([1, 10, 1], dtype="<u4").tobytes())  # arrays missing
