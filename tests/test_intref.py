"""The integer reference of the control step: PID contract features, scalar = batch,
and agreement with the float PID on known cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from armloop.codegen import intref as ir
from armloop.codegen.quantize import quantize
from armloop.hil.targets.native_control import control_vectors, reference_control
from armloop.host.model.arm import load_model
from armloop.host.model.control import PID
from tests.support import EXAMPLES, build_model


@pytest.fixture(scope="module")
def seed_f(seed_model):
    return quantize(seed_model)


def _zero_inputs(n):
    return [0] * n, [0] * n


def test_scalar_and_batch_references_agree():
    for name in ("seed_arm.toml", "six_joint_arm.toml"):
        model = load_model(EXAMPLES / name)
        f = quantize(model)
        vec = control_vectors(model, 300, seed=5)
        batch = reference_control(f, vec)
        n, steps = f.n, vec.steps
        for a in range(vec.state0.shape[0]):
            st = vec.state0[a]
            s = ir.ControlState(list(map(int, st[:n])), list(map(int, st[n:2 * n])),
                                list(map(int, st[2 * n:])))
            for k in range(steps):
                r = a * steps + k
                out = ir.control_step(f, s, vec.q_meas[r], vec.q_des[r], vec.qd_des[r],
                                      vec.qdd_des[r], int(vec.mode[r]), int(vec.ff[r]))
                assert out.torque == list(batch.torque[r])
                assert out.duty == list(batch.duty[r])
                assert out.ff == list(batch.ff[r])
            assert s.integral + s.deriv + s.prev == list(batch.state[a])


def test_derivative_on_measurement_ignores_target_steps(seed_f):
    f = seed_f
    s1 = ir.control_reset(f, [100, 0])
    s2 = ir.control_reset(f, [100, 0])
    z = [0, 0]
    a = ir.control_step(f, s1, [100, 0], [100 * 256, 0], z, z, ir.MODE_HOLD, 0)
    b = ir.control_step(f, s2, [100, 0], [150 * 256, 0], z, z, ir.MODE_HOLD, 0)
    assert s1.deriv == s2.deriv == [0, 0]  # first step after reset: d = 0
    assert a.torque[0] == 0
    assert b.torque[0] == f.joints[0].kp.apply(50 * 256) + (s2.integral[0] >> 8)
    # a change of the measurement does reach the derivative: -(dy) counts/tick in Q8
    c = ir.control_step(f, s1, [103, 0], [100 * 256, 0], z, z, ir.MODE_HOLD, 0)
    assert s1.deriv[0] == -3 * 256
    assert c.torque[0] < 0


def test_conditional_integration_and_clamps(seed_f):
    f = seed_f
    j = f.joints[0]
    z = [0, 0]
    s = ir.control_reset(f, [0, 0])
    big = 200 * 256  # 200 counts ≈ 0.31 rad: kp·e ≈ 6.1 N·m, below the 8 N·m limit
    for _ in range(2000):
        out = ir.control_step(f, s, [0, 0], [big, 0], z, z, ir.MODE_HOLD, 0)
    # the integral grows until the output saturates, then stops: never at i_limit here
    assert out.torque[0] == j.torque_limit
    frozen = s.integral[0]
    assert 0 < frozen < j.i_limit
    ir.control_step(f, s, [0, 0], [big, 0], z, z, ir.MODE_HOLD, 0)
    assert s.integral[0] == frozen  # pushing: no integration
    # a small error never saturates: the integral runs into its own clamp
    s = ir.control_reset(f, [0, 0])
    for _ in range(4000):
        out = ir.control_step(f, s, [0, 0], [0, 20 * 256], z, z, ir.MODE_HOLD, 0)
    assert s.integral[1] == f.joints[1].i_limit
    assert out.torque[1] == f.joints[1].kp.apply(20 * 256) + (f.joints[1].i_limit >> 8)


def test_output_clamp_both_ways_and_duty(seed_f):
    f = seed_f
    z = [0, 0]
    for sign in (1, -1):
        s = ir.control_reset(f, [0, 0])
        out = ir.control_step(f, s, [0, 0], [sign * 2000 * 256] * 2, z, z, ir.MODE_HOLD, 0)
        assert out.torque == [sign * f.joints[0].torque_limit] * 2
        # 8 N·m through a 12 N·m stall-torque motor: 2/3 of full duty
        assert out.duty == [sign * 170] * 2
        assert ir.torque_to_duty(f, 0, sign * f.joints[0].torque_limit) == sign * 170


def test_bumpless_enable_returns_the_holding_torque(seed_f):
    f = seed_f
    q = [512, -300]
    ff = ir.gravity(f, [v * 256 for v in q])
    hold = [ff[0] + 12345, ff[1] - 999]
    s = ir.control_enable(f, q, hold, ff)
    out = ir.control_step(f, s, q, [v * 256 for v in q], [0, 0], [0, 0], ir.MODE_HOLD,
                          ir.FF_GRAVITY)
    assert out.ff == ff
    assert out.torque == hold


def test_limp_outputs_zero_and_resets(seed_f):
    f = seed_f
    s = ir.ControlState([5000, -5000], [77, -77], [1, 2])
    out = ir.control_step(f, s, [10, 20], [0, 0], [0, 0], [0, 0], ir.MODE_LIMP, 3)
    assert out.torque == out.duty == out.ff == [0, 0]
    assert (s.integral, s.deriv, s.prev) == ([0, 0], [0, 0], [10, 20])


def test_hold_ignores_desired_motion(seed_f):
    f = seed_f
    s = ir.control_reset(f, [0, 0])
    a = ir.control_step(f, s.copy(), [0, 0], [0, 0], [10**6, 10**6], [10**7, 10**7],
                        ir.MODE_HOLD, 3)
    b = ir.control_step(f, s.copy(), [0, 0], [0, 0], [0, 0], [0, 0], ir.MODE_HOLD, 3)
    c = ir.control_step(f, s.copy(), [0, 0], [0, 0], [10**6, 10**6], [10**7, 10**7],
                        ir.MODE_TRACK, 3)
    assert a.torque == b.torque != c.torque


def test_derivative_low_pass_converges_to_the_raw_derivative():
    m = build_model(lambda d: d["joint"][0]["gains"].update(derivative_cutoff_hz=20.0))
    f = quantize(m)
    j = f.joints[0]
    assert j.alpha == round(65536 * 0.005 / (0.005 + 1 / (2 * math.pi * 20)))
    s = ir.control_reset(f, [0, 0])
    y = 0
    for _ in range(200):
        y += 2
        ir.control_step(f, s, [y, 0], [y * 256, 0], [0, 0], [0, 0], ir.MODE_HOLD, 0)
    # constant -2 counts/tick: the floor can leave it at most 65536/alpha LSB short
    assert -2 * 256 <= s.deriv[0] <= -2 * 256 + 65536 // j.alpha + 1


def test_matches_the_float_pid_on_a_known_sequence(seed_model, seed_f):
    """A 300-tick sequence (no feedforward): torques within the budget of the formats."""
    f = seed_f
    pid = PID.from_model(seed_model)
    cpr = f.joints[0].counts_per_rad
    rng = np.random.default_rng(2)
    y = np.array([0, 0])
    s = ir.control_reset(f, y)
    pid.reset(y / cpr)
    worst = 0.0
    for k in range(300):
        y = y + rng.integers(-3, 4, 2)
        r = np.array([math.floor(40 * 256 * math.sin(k / 30)), -5000])
        out = ir.control_step(f, s, y, r, [0, 0], [0, 0], ir.MODE_HOLD, 0)
        tau = pid.step(r / 256 / cpr, y / cpr)
        worst = max(worst, float(np.max(np.abs(np.array(out.torque) * f.torque_lsb - tau))))
    # kp/kd/ki stages: their constants' relative error of terms up to 8 N·m, plus a few
    # LSB of floor each; the integral is floored to 2^-27 N·m per step (300 steps)
    rel = sum(abs(g.value - g.ratio) / g.ratio for g in (f.joints[0].kp, f.joints[0].kd,
                                                        f.joints[0].ki))
    assert worst < 8 * rel + 300 * 2**-27 + 10 * f.torque_lsb


def test_batches_that_take_one_side_of_a_branch_match_single_calls(seed_f):
    """All vectors LIMP, none with gravity, none with dynamics: the batch skips the side
    no vector takes, as a single call does; the words stay those of single calls."""
    f = seed_f
    model_vec = control_vectors(load_model(EXAMPLES / "seed_arm.toml"), 40, seed=9)
    r = np.arange(model_vec.state0.shape[0]) * model_vec.steps
    n = f.n
    for mode, ff in ((ir.MODE_LIMP, 3), (ir.MODE_TRACK, 0), (ir.MODE_HOLD, 3),
                     (ir.MODE_TRACK, ir.FF_DYNAMICS)):
        st = model_vec.state0
        bs = ir.BatchState(st[:, :n].copy(), st[:, n:2 * n].copy(), st[:, 2 * n:].copy())
        args = (model_vec.q_meas[r], model_vec.q_des[r], model_vec.qd_des[r],
                model_vec.qdd_des[r])
        duty, torque, ffo = ir.control_step_batch(f, bs, *args, np.full(len(r), mode),
                                                  np.full(len(r), ff))
        for a in range(len(r)):
            s = ir.ControlState(list(map(int, st[a, :n])), list(map(int, st[a, n:2 * n])),
                                list(map(int, st[a, 2 * n:])))
            out = ir.control_step(f, s, *(x[a] for x in args), mode, ff)
            assert (out.duty, out.torque, out.ff) == (list(duty[a]), list(torque[a]),
                                                      list(ffo[a]))
            assert s.integral + s.deriv + s.prev == list(bs.integral[a]) + list(
                bs.deriv[a]) + list(bs.prev[a])


def test_enable_batch_matches_single_calls(seed_f):
    f = seed_f
    rng = np.random.default_rng(4)
    tl = np.array([j.torque_limit for j in f.joints])
    q = rng.integers(-2**31, 2**31, (200, f.n))
    tq = rng.integers(-tl, tl + 1, (200, f.n))
    ff = rng.integers(-tl, tl + 1, (200, f.n))
    b = ir.control_enable_batch(f, q, tq, ff)
    for a in range(200):
        s = ir.control_enable(f, q[a], tq[a], ff[a])
        assert s.integral == list(b.integral[a]) and s.prev == list(b.prev[a])
        assert s.deriv == list(b.deriv[a]) == [0] * f.n
