"""codegen/fixed.py reproduces the C integer semantics of firmware/src/fixed.h exactly."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.codegen import fixed

I32 = st.integers(-(2**31), 2**31 - 1)
I64 = st.integers(-(2**63), 2**63 - 1)
U16 = st.integers(0, 2**16 - 1)
I16 = st.integers(-(2**15), 2**15 - 1)


@pytest.fixture(scope="module")
def lib():
    from armloop.hil.targets.native_kernels import NativeLib

    return NativeLib()


# The integer reference of each fx_batch32 op, element by element.
def _ref32(op: str, a: int, b: int) -> int:
    if op == "add_wrap32":
        return fixed.add_wrap(a, b, 32)
    if op == "sub_wrap32":
        return fixed.sub_wrap(a, b, 32)
    if op == "shl_wrap32":
        return fixed.shl_wrap(a, b & 31, 32)
    if op == "add_sat32":
        return fixed.saturate(a + b, 32)
    if op == "rshr32":
        return fixed.rshift_round(a, 1 + (b & 31) % 31, 32)
    if op == "asr32":
        return fixed.asr(a, b & 31, 32)
    if op == "mulhi_s32_u16":
        return fixed.mulhi_s32_u16(a, b & 0xFFFF)
    if op in ("div32", "mod32"):
        if b == 0 or (a == -(2**31) and b == -1):
            return 0
        return fixed.c_div(a, b) if op == "div32" else fixed.c_mod(a, b)
    if op == "mul16x16":
        return fixed.mul_wide(fixed.wrap(a, 16), fixed.wrap(b, 16), 32)
    if op == "sat16":
        return fixed.saturate(a, 16)
    if op == "add_wrap16":
        return fixed.add_wrap(fixed.wrap(a, 16), fixed.wrap(b, 16), 16)
    raise AssertionError(op)


OPS32 = ("add_wrap32", "sub_wrap32", "shl_wrap32", "add_sat32", "rshr32", "asr32",
         "mulhi_s32_u16", "div32", "mod32", "mul16x16", "sat16", "add_wrap16")


@pytest.mark.native
@pytest.mark.parametrize("op", OPS32)
@settings(derandomize=True, max_examples=60, deadline=None)
@given(pairs=st.lists(st.tuples(I32, I32), min_size=1, max_size=200))
def test_fx32_matches_c(lib, op, pairs):
    a = np.array([p[0] for p in pairs], dtype=np.int32)
    b = np.array([p[1] for p in pairs], dtype=np.int32)
    got = lib.fx32(op, a, b)
    ref = [_ref32(op, int(x), int(y)) for x, y in zip(a, b, strict=True)]
    assert got.tolist() == ref


@pytest.mark.native
@settings(derandomize=True, max_examples=60, deadline=None)
@given(pairs=st.lists(st.tuples(I64, I64), min_size=1, max_size=200))
def test_fx64_matches_c(lib, pairs):
    a = np.array([p[0] for p in pairs], dtype=np.int64)
    b = np.array([p[1] for p in pairs], dtype=np.int64)
    assert lib.fx64("add_wrap64", a, b).tolist() == [
        fixed.add_wrap(int(x), int(y), 64) for x, y in zip(a, b, strict=True)]
    assert lib.fx64("sat32_of64", a, b).tolist() == [fixed.saturate(int(x), 32) for x in a]
    assert lib.fx64("asr64", a, b).tolist() == [
        fixed.asr(int(x), int(y) & 63, 64) for x, y in zip(a, b, strict=True)]


@pytest.mark.native
def test_fx32_edge_vectors_match_c(lib):
    edges = [0, 1, -1, 2, -2, 255, 256, 32767, 32768, -32768, -32769, 65535, 65536,
             2**31 - 1, -(2**31), 2**30, -(2**30)]
    a = np.array([x for x in edges for _ in edges], dtype=np.int64)
    b = np.array([y for _ in edges for y in edges], dtype=np.int64)
    a32, b32 = fixed.wrap_np(a, 32).astype(np.int32), fixed.wrap_np(b, 32).astype(np.int32)
    for op in OPS32:
        ref = [_ref32(op, int(x), int(y)) for x, y in zip(a32, b32, strict=True)]
        assert lib.fx32(op, a32, b32).tolist() == ref, op


# --------------------------------------------------------------------------- known cases


@pytest.mark.parametrize(("a", "b", "q", "r"), [
    (7, 2, 3, 1), (-7, 2, -3, -1), (7, -2, -3, 1), (-7, -2, 3, -1), (0, 5, 0, 0),
    (-1, 2, 0, -1), (2**31 - 1, -1, -(2**31) + 1, 0),
])
def test_c_division_truncates(a, b, q, r):
    assert fixed.c_div(a, b) == q
    assert fixed.c_mod(a, b) == r


@pytest.mark.parametrize(("x", "bits", "signed", "expected"), [
    (2**31, 32, True, -(2**31)), (-(2**31) - 1, 32, True, 2**31 - 1), (-1, 16, False, 65535),
    (65536, 16, False, 0), (128, 8, True, -128), (2**64 - 1, 64, True, -1),
])
def test_wrap_known(x, bits, signed, expected):
    assert fixed.wrap(x, bits, signed) == expected


@pytest.mark.parametrize(("x", "n", "expected"), [
    (5, 1, 3), (-5, 1, -2), (-6, 2, -1), (6, 2, 2), (-2, 2, 0), (2**31 - 1, 1, -(2**30)),
])
def test_rshift_round_known(x, n, expected):
    # Round half up; the add wraps at 32 bits, as in the C (last case).
    assert fixed.rshift_round(x, n, 32) == expected


@pytest.mark.parametrize(("a", "u", "expected"), [
    (1 << 16, 3, 3), (-1, 1, -1), (-(2**31), 65535, -(2**31) + 32768), (65535, 65535, 65534),
    (2**31 - 1, 65535, 2147450879),
])
def test_mulhi_known(a, u, expected):
    assert fixed.mulhi_s32_u16(a, u) == expected


@settings(derandomize=True, max_examples=300)
@given(a=I32, u=U16)
def test_mulhi_is_exact_floor(a, u):
    assert fixed.mulhi_s32_u16(a, u) == (a * u) // 65536
    assert int(fixed.mulhi_s32_u16_np(np.array([a]), np.array([u]))[0]) == (a * u) // 65536


@settings(derandomize=True, max_examples=300)
@given(a=I16, b=I16)
def test_mul_wide_16x16_fits(a, b):
    assert fixed.mul_wide(a, b, 32) == a * b


def test_mul_wide_rejects_overflow():
    with pytest.raises(OverflowError):
        fixed.mul_wide(2**31 - 1, 2, 32)


def test_wrap_np_matches_scalar():
    x = np.array([0, 1, -1, 2**31, -(2**31) - 1, 2**40 + 5, -(2**40) - 5], dtype=np.int64)
    for bits in (8, 16, 32):
        for signed in (True, False):
            assert fixed.wrap_np(x, bits, signed).tolist() == [
                fixed.wrap(int(v), bits, signed) for v in x]
