"""Fixed-point formats: known choices for the example arms, gain stages, refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.codegen.quantize import (
    CHEAP_STAGE_ERROR_LSB,
    CHEAP_STAGE_REL_ERROR,
    INT32_MAX,
    UnrepresentableModel,
    gravity_coefficients,
    make_gain,
    quantize,
    timer1_setting,
)
from armloop.host.model.arm import load_model
from armloop.host.model.dynamics import gravity_torque
from tests.support import SIX_ARM as SIX
from tests.support import build_model
from tests.support import set_key as _set


def test_seed_arm_formats(seed_model):
    f = quantize(seed_model)
    assert (f.torque_bits, f.integral_bits, f.velocity_bits, f.accel_bits) == (19, 27, 8, 16)
    # the desired-motion inputs take the finest multiple of 8 whose clamp fits 16 bits, as
    # one LSB moves the feedforward by at most 2^-10 of the torque limit (else 24 bits)
    for j, mj in zip(f.joints, seed_model.joints, strict=True):
        assert j.qd_max < 2**15 <= j.qd_max * 256
        assert j.qdd_max < 2**15 <= j.qdd_max * 256
        c = j.counts_per_rad
        v_lsb = (mj.drive.viscous + mj.gains.kd) * f.rate_hz / (c * 2**f.velocity_bits)
        a_lsb = mj.drive.inertia * f.rate_hz**2 / (c * 2**f.accel_bits)
        assert max(v_lsb, a_lsb) <= 2**-10 * mj.drive.torque_limit
        assert j.velocity.shape.nx == j.inertia.shape.nx == 2
    assert (f.timer1_top, f.timer1_prescaler, f.timer1_cs_bits) == (9999, 8, 0b010)
    j = f.joints[0]
    assert j.torque_limit == 8 * 2**19
    assert j.i_limit == 3 * 2**27
    assert j.alpha == 0  # no derivative cut-off in the seed arm
    assert j.angle_shift == 4  # 12-bit encoder: Q8 counts >> 4 = binary angle
    # 270° range, 4096 counts per turn, Q8, margin 2
    assert j.e_max == math.ceil(math.radians(270) * 4096 / (2 * math.pi) * 2 * 256)
    assert f.model_hash == seed_model.model_hash()


def test_six_joint_arm_formats():
    f = quantize(load_model(SIX))
    assert f.n == 6 and f.rate_hz == 1000
    assert (f.timer1_top, f.timer1_prescaler, f.timer1_cs_bits) == (15999, 1, 0b001)
    assert [j.bits for j in f.joints] == [14, 14, 12, 12, 12, 10]
    assert [j.angle_shift for j in f.joints] == [6, 6, 4, 4, 4, 2]
    assert all(j.alpha > 0 for j in f.joints[1::2])  # 80 Hz cut-off on odd joints
    assert all(j.alpha == 0 for j in f.joints[0::2])


@pytest.mark.parametrize("rate,top,pre", [(200, 9999, 8), (250, 63999, 1), (1000, 15999, 1),
                                          (50, 39999, 8), (10, 24999, 64)])
def test_timer1_known_rates(rate, top, pre):
    t, p, _ = timer1_setting(rate)
    assert (t, p) == (top, pre)
    assert 16e6 / (p * (t + 1)) == rate


def _close(g) -> bool:
    """The stage's accuracy contract: 2^-10 relative, or 1/4 LSB over its whole input range."""
    err = abs(g.value - g.ratio)
    return err <= g.ratio * CHEAP_STAGE_REL_ERROR or err * g.x_max <= CHEAP_STAGE_ERROR_LSB


def _shortest(g) -> bool:
    """No constant of fewer bytes (at a byte shift) meets the contract."""
    for sh in range(g.shift - 8, -1, -8):
        k = round(g.ratio * 2.0**sh)
        cand = type(g)(k, sh, g.ratio, g.x_max)
        if k and cand.k_bytes < g.k_bytes and _close(cand):
            return False
    return True


def test_every_range_fits_int32_with_margin(seed_model):
    for model in (seed_model, load_model(SIX)):
        f = quantize(model)
        for j in f.joints:
            for g in (j.kp, j.ki, j.kd_dy or j.kd, j.inertia, j.velocity, j.gravity, j.duty):
                assert g.shift % 8 == 0 and 0 <= g.shift <= 40  # byte moves only
                assert g.k == 0 or (g.k < 2**24 and _close(g) and _shortest(g))
                assert g.value * g.x_max + 1 <= INT32_MAX
                assert g.x_max < 2 ** (8 * g.shape.nx - 1)  # the bytes read hold the range
            assert j.i_limit + j.ki.y_max <= INT32_MAX / 2
            worst = (j.kp.y_max + j.i_limit / 256 + j.kd.y_max + j.inertia.y_max
                     + j.velocity.y_max + sum(k.gravity.y_max for k in f.joints))
            assert worst <= INT32_MAX


def test_unfiltered_derivative_stage_reads_one_byte_and_agrees(seed_model):
    for model in (seed_model, load_model(SIX)):
        for j in quantize(model).joints:
            if j.alpha:
                assert j.kd_dy is None
                continue
            assert j.kd_dy is not None and j.kd_dy.shape.nx == 1
            for dy in range(-j.dy_max, j.dy_max + 1):
                assert j.kd_dy.apply(-dy) == j.kd.apply(-dy * 256)


@settings(derandomize=True, max_examples=300)
@given(ratio=st.floats(1e-8, 1e4), frac=st.floats(-1.0, 1.0))
def test_gain_stage_is_exact_floor_and_close(ratio, frac):
    g = make_gain("test", ratio, 1 << 14)
    assert _close(g) and _shortest(g)
    x = int(frac * g.x_max)
    assert g.apply(x) == math.floor(x * g.k / 2**g.shift)
    assert int(g.apply_np(np.array([x]))[0]) == g.apply(x)


def test_gain_known_cases():
    g = make_gain("t", 1.0, 1000)
    assert (g.k, g.shift) == (1, 0) and g.apply(-3) == -3 and g.apply(999) == 999
    g = make_gain("t", 0.75, 1000)
    assert (g.k, g.shift) == (192, 8) and g.apply(4) == 3 and g.apply(-1) == -1
    g = make_gain("t", 0.6, 1 << 20)  # 154/256 is 0.26 % off: two bytes of constant
    assert (g.k, g.shift, g.shape.nk) == (39322, 16, 2) and g.apply(-3) == -2
    g = make_gain("t", 1 / 3, 1 << 20)  # 85/256 is 0.4 % off, 21845/65536 0.002 %
    assert (g.k, g.shift, g.shape.nk) == (21845, 16, 2) and g.apply(3) == 0
    g = make_gain("t", 76928 / 2**24, 1 << 20)  # 300.5/65536: 300 or 301 is 0.17 % off
    assert (g.k, g.shift, g.shape.nk) == (76928, 24, 3)
    g = make_gain("t", 25.918139392115794, 5592406)  # the six-joint arm's kp stage
    assert (g.k, g.shift, g.shape.nx, g.shape.nk) == (6635, 8, 3, 2)
    assert make_gain("t", 0.0, 5).apply(4) == 0


def test_gain_refusals():
    with pytest.raises(UnrepresentableModel, match="too large"):
        make_gain("big", 2.0**24, 10)
    with pytest.raises(UnrepresentableModel, match="overflow"):
        make_gain("wide", 1000.0, 1 << 22)
    with pytest.raises(UnrepresentableModel, match="too small"):
        make_gain("tiny", 2.0**-45, 1 << 30)  # rounds to k = 0 even at the largest shift
    g = make_gain("small", 3e-10, 1 << 30)  # k < 2^15, but within 1/4 LSB over the range
    assert g.k < 2**15 and _close(g)


def test_gravity_coefficients_give_the_float_gravity(seed_model):
    rng = np.random.default_rng(3)
    for model in (seed_model, load_model(SIX)):
        g = np.array(gravity_coefficients(model))
        for _ in range(20):
            q = rng.uniform(model.q_min, model.q_max)
            phi = np.cumsum(q)
            mine = np.cumsum((g * np.cos(phi))[::-1])[::-1]
            np.testing.assert_allclose(mine, gravity_torque(model, q), rtol=1e-12, atol=1e-12)


def test_seed_gravity_coefficient_is_the_seed_sum(seed_model):
    # shoulder horizontal: g·(m1 L1/2 + m2 L1 + m2 L2/2 + m_tip (L1 + L2)) = 1.7903 N·m
    assert sum(gravity_coefficients(seed_model)) == pytest.approx(1.7903, abs=5e-5)


def test_rate_timer1_cannot_make_is_refused():
    with pytest.raises(UnrepresentableModel, match="rate_hz = 300.*divides 16 MHz"):
        quantize(build_model(_set(["control", "rate_hz"], 300.0)))


def test_rate_beyond_the_cycle_budget_is_refused():
    with pytest.raises(UnrepresentableModel, match=r"rate_hz = 8000.*highest rate"):
        quantize(build_model(_set(["control", "rate_hz"], 8000.0)))


def test_gain_that_overflows_is_refused():
    m = build_model(_set(["joint", 0, "gains", "kp"], 1e9))
    with pytest.raises(UnrepresentableModel, match="shoulder"):
        quantize(m)


def test_tiny_torque_range_errors_name_the_joint():
    # a huge kd makes the derivative term's range too large for 8 fractional torque bits
    m = build_model(_set(["joint", 1, "gains", "kd"], 5e6))
    with pytest.raises(UnrepresentableModel, match="elbow"):
        quantize(m)
