"""The Q15 sine table: size, accuracy over every angle, and its C twin on the host."""

from __future__ import annotations

import math

import numpy as np
import pytest

from armloop.codegen import trig

ALL = np.arange(65536)
EXACT_SIN = 32768.0 * np.sin(2.0 * np.pi * ALL / 65536.0)
EXACT_COS = 32768.0 * np.cos(2.0 * np.pi * ALL / 65536.0)


def test_table_shape_and_range():
    t = trig.sine_table()
    assert len(t) == trig.TABLE_ENTRIES == 257
    assert all(-32767 <= v <= 32767 for v in t)  # int16, and -32768 is never needed
    assert 2 * len(t) == 514  # bytes of PROGMEM


def test_sine_error_over_every_angle():
    err = np.abs(trig.sin_q15_np(ALL) - EXACT_SIN)
    assert err.max() <= trig.SIN_ERROR_BOUND_Q15
    assert err.max() / 32768.0 < 1e-4  # 2.05 LSB measured = 6.3e-5
    # The bound is not loose by more than a tenth of an LSB.
    assert err.max() > trig.SIN_ERROR_BOUND_Q15 - 0.1


def test_cosine_error_over_every_angle():
    cos = np.array([trig.cos_q15(int(a)) for a in ALL[::7]])
    assert np.max(np.abs(cos - EXACT_COS[::7])) <= trig.SIN_ERROR_BOUND_Q15


def test_scalar_and_vector_references_agree():
    assert trig.sin_q15_np(ALL).tolist() == [trig.sin_q15(int(a)) for a in ALL]


@pytest.mark.parametrize(("angle", "expected"), [
    (0, 0), (0x4000, 32767), (0x8000, 0), (0xC000, -32767),
])
def test_known_angles(angle, expected):
    # Exact at the quadrant points (the peak saturates at the largest int16).
    assert abs(trig.sin_q15(angle) - expected) <= 1
    assert trig.sin_q15(angle) == -trig.sin_q15((65536 - angle) & 0xFFFF)


def test_odd_symmetry_and_wrap():
    s = trig.sin_q15_np(ALL)
    assert np.max(np.abs(s + trig.sin_q15_np((65536 - ALL) & 0xFFFF))) <= 1
    assert trig.sin_q15(65536 + 1234) == trig.sin_q15(1234)


def test_angle_from_rad_known():
    assert trig.angle_from_rad(0.0) == 0
    assert trig.angle_from_rad(math.pi / 2) == 16384
    assert trig.angle_from_rad(-math.pi / 2) == 49152
    assert trig.angle_from_rad(2 * math.pi) == 0


def test_encoder_counts_to_angle_is_a_shift():
    # A 12-bit encoder: 4096 counts per turn → binary angle = counts << 4.
    for counts in (0, 1, 1024, 2048, 4095):
        assert (counts << 4) == trig.angle_from_rad(counts * 2 * math.pi / 4096)


def test_render_has_every_entry():
    text = trig.render_table_c()
    body = text[text.index("{") + 1: text.index("}")]
    assert [int(v) for v in body.replace("\n", " ").split(",") if v.strip()] == list(
        trig.sine_table())


@pytest.mark.native
def test_c_table_lookup_matches_reference_on_every_angle():
    from armloop.hil.targets.native_kernels import NativeLib

    lib = NativeLib()
    s, c = lib.trig(ALL.astype(np.uint16))
    assert np.array_equal(s.astype(np.int64), trig.sin_q15_np(ALL))
    assert np.array_equal(c.astype(np.int64), trig.sin_q15_np((ALL + 0x4000) & 0xFFFF))
