"""The byte-aligned multiply routines: reference, plain C on the host, inline asm on simavr."""

from __future__ import annotations

import ctypes

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from armloop.codegen import toolchain as tc
from armloop.codegen.fixed import mulhi_s32_u16
from armloop.codegen.mulstage import (
    Shape,
    _asm_lines,
    c_functions,
    edge_vectors,
    random_vectors,
    reference,
    sext,
    x_bytes_for,
)
from armloop.hil.mul_check import simavr_check

ALL_SHAPES = [Shape(nx, nk, sb) for nx in (1, 2, 3, 4) for nk in (1, 2, 3)
              for sb in range(0, min(6, nx + nk))]


@pytest.mark.parametrize("x, k, shape, expected", [
    (-1, 1, Shape(3, 2, 2), -1),  # floor of a negative fraction
    (1, 65535, Shape(3, 2, 2), 0),
    (-(1 << 23), 65535, Shape(3, 2, 2), -(1 << 23) + 128),  # -2^23 * 65535 / 2^16
    ((1 << 23) - 1, 0xFFFFFF, Shape(3, 3, 3), (1 << 23) - 2),
    (0x1FF, 3, Shape(1, 1, 0), -3),  # only the low byte: -1 * 3
    (0x80, 255, Shape(1, 1, 0), -128 * 255),
    (0x7FFF_FFFF, 0xFFFF, Shape(4, 2, 0), 0x7FFF_0001),  # 0x7FFF_7FFF_0001 wrapped
    (-5, 1 << 15, Shape(2, 2, 2), -3),
])
def test_known_cases(x, k, shape, expected):
    assert shape.apply(x, k) == expected
    assert int(shape.apply_np(np.array([x]), k)[0]) == expected


@given(st.integers(-(1 << 31), (1 << 31) - 1), st.integers(0, (1 << 24) - 1),
       st.sampled_from(ALL_SHAPES))
def test_reference_is_floor_of_sign_extended_product(x, k, shape):
    k &= (1 << (8 * shape.nk)) - 1
    sx = sext(x, shape.nx)
    want = (sx * k) >> (8 * shape.sb)
    got = shape.apply(x, k)
    assert (got - want) % (1 << 32) == 0 and -(1 << 31) <= got < (1 << 31)
    assert int(shape.apply_np(np.array([x]), k)[0]) == got


def test_x_bytes_for():
    assert [x_bytes_for(v) for v in (0, 127, 128, 32767, 32768, (1 << 23) - 1, 1 << 23)] == \
        [1, 1, 2, 2, 3, 3, 4]
    with pytest.raises(ValueError):
        x_bytes_for(1 << 31)


def test_shapes_outside_the_routine_are_refused():
    for bad in ((0, 2, 0), (5, 2, 0), (2, 4, 0), (1, 1, 2), (4, 3, 6)):
        with pytest.raises(ValueError):
            Shape(*bad)


def test_asm_uses_one_mul_per_needed_byte_product():
    for s in ALL_SHAPES:
        lines, _ = _asm_lines(s)
        top = min(s.nx + s.nk, s.sb + 4)
        need = sum(1 for i in range(s.nx) for j in range(s.nk) if i + j < top)
        assert sum(ln.startswith("mul ") for ln in lines) == need
        assert lines[-1] == "clr __zero_reg__"  # MUL clobbers r1


def test_fx_mulhi_reference_agrees():
    rng = np.random.default_rng(3)
    for _ in range(2000):
        x = int(rng.integers(-(1 << 31), 1 << 31))
        k = int(rng.integers(0, 1 << 16))
        assert reference(None, x, k) == mulhi_s32_u16(x, k)


def test_random_vectors_are_reproducible_and_cover_magnitudes():
    a, st1 = random_vectors(0x2545F491, 500, 0xFFFF)
    b, st2 = random_vectors(0x2545F491, 500, 0xFFFF)
    assert a == b and st1 == st2
    mags = {abs(x).bit_length() for x, _ in a}
    assert len(mags) > 25  # every magnitude from a few bits to 31
    assert all(0 <= k <= 0xFFFF for _, k in a)


@pytest.fixture(scope="module")
def native_shapes():
    src = "#include <stdint.h>\n" + c_functions(ALL_SHAPES)
    for s in ALL_SHAPES:
        src += (f"int32_t call_{s.name}(int32_t x, uint32_t k) "
                f"{{ return {s.name}(({s.x_type})x, ({s.k_type})k); }}\n")
    gcc = tc.require("gcc")
    flags = list(tc.NATIVE_LIB_FLAGS)
    key = tc.cache_key(["mulstage-native", tc.tool_identity(gcc), *flags], [], [src])

    def build(tmp):
        (tmp / "m.c").write_text(src)
        tc.run([gcc, *flags, str(tmp / "m.c"), "-o", str(tmp / "libm.so")])

    out, _ = tc.cached_build("mulstage-native", key, build)
    lib = ctypes.CDLL(str(out / "libm.so"))
    fns = {}
    for s in ALL_SHAPES:
        fn = getattr(lib, f"call_{s.name}")
        fn.argtypes = [ctypes.c_int32, ctypes.c_uint32]
        fn.restype = ctypes.c_int32
        fns[s] = fn
    return fns


@pytest.mark.native
def test_plain_c_matches_reference(native_shapes):
    bad = 0
    for r, s in enumerate(ALL_SHAPES):
        mask = (1 << (8 * s.nk)) - 1
        ex, ek = edge_vectors(s)
        vec, _ = random_vectors(1234 + r, 3000, mask)
        for x, k in [(x, k) for x in ex for k in ek] + vec:
            bad += native_shapes[s](x, k) != s.apply(x, k)
    assert bad == 0


@pytest.fixture(scope="module")
def avr_result():
    return simavr_check(ALL_SHAPES, randoms=1000)


@pytest.mark.simavr
def test_avr_asm_matches_reference_bit_for_bit(avr_result):
    # every shape plus fx_mulhi_s32_u16: 88 edge pairs and 1,000 random pairs each
    assert avr_result["vectors"] == (len(ALL_SHAPES) + 1) * (88 + 1000)
    assert avr_result["mismatches"] == 0


@pytest.mark.simavr
def test_avr_asm_cycles(avr_result):
    cyc = avr_result["cycles_max"]
    # the hardware-MUL routine against ~100 cycles of the 16x16 -> 32 helper calls
    assert cyc["fx_mulhi_s32_u16"] <= 60
    # cost grows with the byte products: a 24x16 stage well under a 32x16 one
    assert cyc[Shape(3, 2, 2).name] < cyc[Shape(4, 2, 2).name] <= cyc[Shape(4, 3, 2).name]
    assert all(v < 100 for v in cyc.values())
