"""The discrete PID, the seed's plain PID form, the seed's 1-DOF table and windup."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.host.app.seedcheck import all_figures
from armloop.host.model.control import (
    PID,
    SEED_TARGET,
    PlainPID,
    derivative_alpha,
    seed_joint_run,
    seed_joint_simulation,
    summarize_step,
)
from armloop.host.model.errors import ArmloopError

# ----------------------------------------------------------------------------- the seed's table


def _seed_simulate(kp, ki, kd, feedforward=0.0):
    """The seed article's simulate(), verbatim apart from names."""
    j_inertia, b_viscous, tau_gravity = 0.02, 0.05, 1.79
    dt, t_end, ref = 0.001, 2.0, np.radians(90)
    q, dq, integral = 0.0, 0.0, 0.0
    log = []
    for _ in range(int(t_end / dt)):
        e = ref - q
        integral += e * dt
        tau = kp * e + ki * integral + kd * (0.0 - dq) + feedforward
        ddq = (tau - b_viscous * dq - tau_gravity) / j_inertia
        dq += ddq * dt
        q += dq * dt
        log.append(q)
    return np.array(log)


SEED_ROWS = {
    # (kp, ki, kd, ff): (final, steady-state error, overshoot) printed by the seed, degrees
    (20, 0, 0.0, 0.0): (78.4275, 11.5725, 69.8285),
    (20, 0, 1.0, 0.0): (84.8720, 5.1280, 0.0000),
    (20, 40, 1.0, 0.0): (90.0718, -0.0718, 4.7486),
    (20, 0, 1.0, 1.79): (90.0000, -0.0000, 0.6777),
}


@pytest.mark.parametrize("gains", list(SEED_ROWS))
def test_seed_joint_simulation_is_bit_identical_to_the_seed_code(gains):
    ours = seed_joint_simulation(*gains)
    theirs = _seed_simulate(*gains)
    assert ours.shape == theirs.shape == (2000,)
    assert np.array_equal(ours, theirs)


@pytest.mark.parametrize(("gains", "row"), list(SEED_ROWS.items()))
def test_seed_table_rows(gains, row):
    s = summarize_step(seed_joint_simulation(*gains))
    # the seed prints 4 decimals: agree within half a unit of the last digit
    assert s.final_deg == pytest.approx(row[0], abs=5e-5)
    assert s.error_deg == pytest.approx(row[1], abs=5e-5)
    assert s.overshoot_deg == pytest.approx(row[2], abs=5e-5)


@pytest.mark.parametrize(("gains", "row"), list(SEED_ROWS.items()))
def test_error_differentiating_plain_pid_gives_the_same_table(gains, row):
    # With a constant target, (e_k − e_{k−1})/dt = −(q_k − q_{k−1})/dt = −q̇_k under the seed's
    # semi-implicit Euler, so differentiating the error reproduces the table up to rounding.
    kp, ki, kd, ff = gains
    pid = PlainPID(kp, ki, kd, 0.001)
    q, dq, log = 0.0, 0.0, []
    for _ in range(2000):
        tau = float(pid.step(SEED_TARGET, q, feedforward=ff)[0])
        dq += (tau - 0.05 * dq - 1.79) / 0.02 * 0.001
        q += dq * 0.001
        log.append(q)
    s = summarize_step(np.array(log))
    assert s.final_deg == pytest.approx(row[0], abs=5e-5)
    assert s.overshoot_deg == pytest.approx(row[2], abs=5e-5)


def test_plain_pid_known_steps():
    pid = PlainPID(kp=2.0, ki=4.0, kd=0.5, dt=0.25)
    assert pid.step(1.0, 0.0).tolist() == [2.0 + 4.0 * 0.25]  # first step: no derivative
    # e = 0.5: integral 0.25 + 0.125 = 0.375 rad·s, de = (0.5 − 1)/0.25 = −2
    assert pid.step(1.0, 0.5).tolist() == [2.0 * 0.5 + 4.0 * 0.375 + 0.5 * -2.0]
    # with a measured velocity the derivative term is kd·(0 − v), the seed's form
    assert pid.step(1.0, 0.5, measured_velocity=3.0).tolist() == [1.0 + 4.0 * 0.5 - 1.5]


def test_registered_control_figures_pass():
    mine = [f for f in all_figures()
            if f.compute.__module__ == "armloop.host.app.seedcheck.control"]
    assert len(mine) >= 30
    for f in mine:
        value = float(f.compute())
        assert abs(value - f.seed) <= f.tolerance, (f.id, value, f.seed)


# ----------------------------------------------------------------------------- PID: known cases


def test_pid_known_steps():
    pid = PID(kp=2.0, ki=4.0, kd=0.5, i_limit=10.0, out_limit=100.0, dt=0.25)
    pid.reset(0.0)
    # e = 1, d = 0, I = 4·1·0.25 = 1: tau = 2 + 1
    assert pid.step(1.0, 0.0).tolist() == [3.0]
    assert pid.integral.tolist() == [1.0]
    # e = 0.5, d = −0.5/0.25 = −2, I = 1 + 0.5: tau = 1 + 1.5 − 1
    assert pid.step(1.0, 0.5).tolist() == [1.5]
    assert pid.derivative.tolist() == [-2.0]


def test_pid_freezes_the_integral_while_pushing_into_the_limit():
    pid = PID(kp=2.0, ki=4.0, kd=0.5, i_limit=10.0, out_limit=1.5, dt=0.25)
    pid.reset(0.0)
    assert pid.step(1.0, 0.0).tolist() == [1.5]  # unsaturated 2 > 1.5 with e > 0
    assert pid.integral.tolist() == [0.0]
    assert pid.last_unsaturated.tolist() == [2.0]
    # saturated but against the error (e < 0, u > L): the integral still integrates
    pid.reset(0.0)
    assert pid.step(-0.25, 0.0, feedforward=5.0).tolist() == [1.5]
    assert pid.integral.tolist() == [-0.25]


def test_pid_integral_clamp_and_vector_params():
    pid = PID(kp=[0.0, 0.0], ki=[100.0, 100.0], kd=0.0, i_limit=[1.0, 2.0], out_limit=8.0,
              dt=0.01)
    pid.reset([0.0, 0.0])
    for _ in range(10):
        out = pid.step([1.0, -1.0], [0.0, 0.0])
    assert pid.integral.tolist() == [1.0, -2.0]
    assert out.tolist() == [1.0, -2.0]


def test_pid_from_model(seed_model):
    pid = PID.from_model(seed_model)
    assert pid.n == 2 and pid.dt == pytest.approx(0.005)
    assert pid.kp.tolist() == [20.0, 20.0] and pid.ki.tolist() == [40.0, 40.0]
    assert pid.i_limit.tolist() == [3.0, 3.0] and pid.out_limit.tolist() == [8.0, 8.0]
    assert pid.alpha.tolist() == [1.0, 1.0]  # no derivative filter in the seed arm


def test_pid_first_step_without_reset_has_no_derivative():
    pid = PID(kp=1.0, ki=0.0, kd=10.0, i_limit=1.0, out_limit=100.0, dt=0.01)
    assert pid.step(0.0, 3.0).tolist() == [-3.0]


def test_pid_rejects_bad_parameters_and_shapes():
    with pytest.raises(ArmloopError, match="dt"):
        PID(1.0, 0.0, 0.0, 1.0, 1.0, dt=0.0)
    with pytest.raises(ArmloopError, match="kp"):
        PID(-1.0, 0.0, 0.0, 1.0, 1.0, dt=0.01)
    with pytest.raises(ArmloopError, match="lengths"):
        PID([1.0, 2.0], [0.0, 0.0, 0.0], 0.0, 1.0, 1.0, dt=0.01)
    pid = PID([1.0, 2.0], 0.0, 0.0, 1.0, 1.0, dt=0.01)
    with pytest.raises(ArmloopError, match="measured"):
        pid.step([0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(ArmloopError, match="dt"):
        PlainPID(1.0, 0.0, 0.0, dt=-1.0)


def test_pid_equals_plain_pid_away_from_the_limits():
    # Constant target, nothing saturating, no filter: derivative on measurement equals the
    # derivative of the error and ki·Σe·dt equals Σki·e·dt up to rounding.
    rng = np.random.default_rng(7)
    pid = PID(20.0, 40.0, 1.0, i_limit=1e9, out_limit=1e9, dt=0.005)
    plain = PlainPID(20.0, 40.0, 1.0, dt=0.005)
    pid.reset(0.3)
    plain.step(1.0, 0.3)  # align: both start with the derivative at zero
    pid.step(1.0, 0.3)
    for m in 0.3 + np.cumsum(rng.normal(0.0, 0.01, 200)):
        assert pid.step(1.0, m)[0] == pytest.approx(plain.step(1.0, m)[0], rel=1e-9, abs=1e-9)


# ----------------------------------------------------------------------------- PID: properties

finite = st.floats(-10.0, 10.0, allow_nan=False)
gains = st.tuples(st.floats(0.0, 100.0), st.floats(0.0, 200.0), st.floats(0.0, 5.0),
                  st.floats(0.0, 5.0), st.floats(0.1, 10.0), st.sampled_from([0.0, 5.0, 30.0]))
inputs = st.lists(st.tuples(finite, finite, st.floats(-5.0, 5.0)), min_size=1, max_size=40)


def _make(g) -> PID:
    kp, ki, kd, i_limit, out_limit, fc = g
    return PID(kp, ki, kd, i_limit=i_limit, out_limit=out_limit, dt=0.005,
               derivative_cutoff_hz=fc)


@settings(derandomize=True, max_examples=150, deadline=None)
@given(gains, inputs)
def test_output_and_integral_clamps_hold(g, seq):
    pid = _make(g)
    pid.reset(seq[0][1])
    for target, measured, ff in seq:
        tau = pid.step(target, measured, ff)
        assert tau.shape == (1,)
        assert abs(tau[0]) <= pid.out_limit[0]
        assert abs(pid.integral[0]) <= pid.i_limit[0]


@settings(derandomize=True, max_examples=150, deadline=None)
@given(gains, inputs)
def test_conditional_integration(g, seq):
    pid = _make(g)
    pid.reset(seq[0][1])
    for target, measured, ff in seq:
        before = pid.integral[0]
        tau = pid.step(target, measured, ff)[0]
        e = target - measured
        # the value the step compared with the limit (the derivative update precedes it)
        u = pid.kp[0] * e + before + pid.kd[0] * pid.derivative[0] + ff
        limit = pid.out_limit[0]
        if (u > limit and e > 0) or (u < -limit and e < 0):
            assert pid.integral[0] == before
            assert tau == math.copysign(limit, e)
        else:
            grown = before + pid.ki[0] * e * pid.dt
            assert pid.integral[0] == min(max(grown, -pid.i_limit[0]), pid.i_limit[0])


@settings(derandomize=True, max_examples=150, deadline=None)
@given(gains, finite, st.floats(-1.0, 1.0), st.floats(-3.0, 3.0))
def test_bumpless_enable(g, measured, share, ff):
    pid = _make(g)
    pid.step(measured + 1.0, measured - 2.0)  # some history to be wiped
    reach = min(pid.i_limit[0], pid.out_limit[0] - abs(ff))
    output = ff + share * max(reach, 0.0)
    pid.enable(measured, output, feedforward=ff)
    tau = pid.step(measured, measured, ff)[0]
    if reach >= 0:
        assert tau == pytest.approx(output, abs=1e-12)
    # beyond reach the output is the clamped request
    pid.enable(measured, ff + 100.0, feedforward=ff)
    expected = np.clip(ff + pid.i_limit[0], -pid.out_limit[0], pid.out_limit[0])
    assert pid.step(measured, measured, ff)[0] == pytest.approx(expected, abs=1e-12)


@settings(derandomize=True, max_examples=150, deadline=None)
@given(gains, st.lists(finite, min_size=2, max_size=30), finite, finite)
def test_derivative_on_measurement(g, measurements, step_a, step_b):
    a, b = _make(g), _make(g)
    a.reset(measurements[0])
    b.reset(measurements[0])
    a.step(step_a, measurements[0])
    b.step(step_b, measurements[0])
    assert a.derivative[0] == 0.0 and b.derivative[0] == 0.0  # first step after reset
    for k, m in enumerate(measurements[1:]):
        # different targets, with steps, same measurements: identical derivative states
        a.step(step_a * (k % 3), m)
        b.step(step_b * (-1) ** k, m)
        assert a.derivative[0] == b.derivative[0]


def test_derivative_low_pass_one_count_step_and_dc_gain():
    count = 2.0 * math.pi / 4096
    dt = 0.005
    peaks = {}
    for fc in (0.0, 10.0):
        pid = PID(0.0, 0.0, 1.0, i_limit=1.0, out_limit=100.0, dt=dt, derivative_cutoff_hz=fc)
        pid.reset(0.0)
        pid.step(0.0, 0.0)
        ds = []
        for _ in range(20):
            pid.step(0.0, count)
            ds.append(pid.derivative[0])
        peaks[fc] = max(abs(d) for d in ds)
    alpha = dt / (dt + 1.0 / (2.0 * math.pi * 10.0))
    assert peaks[0.0] == pytest.approx(count / dt)  # 17.6 °/s in rad/s
    assert peaks[10.0] == pytest.approx(alpha * count / dt)
    assert peaks[10.0] < 0.3 * peaks[0.0]

    # DC gain 1: a ramp of slope s gives d → −s (derivative on measurement is −velocity)
    slope = 0.7
    pid = PID(0.0, 0.0, 1.0, i_limit=1.0, out_limit=100.0, dt=dt, derivative_cutoff_hz=10.0)
    pid.reset(0.0)
    for k in range(1, 400):
        pid.step(0.0, slope * k * dt)
    assert pid.derivative[0] == pytest.approx(-slope, rel=1e-9)


def test_derivative_alpha_known_values():
    assert derivative_alpha(0.005, 0.0).tolist() == [1.0]
    # fc = 1/(2π·dt): the filter's time constant equals dt, so alpha = 1/2
    assert derivative_alpha(0.005, 1.0 / (2.0 * math.pi * 0.005))[0] == pytest.approx(0.5)
    assert derivative_alpha(0.005, [0.0, 1e9]).tolist() == pytest.approx([1.0, 1.0])


# ----------------------------------------------------------------------------- windup


def _blocked_overshoots(block_deg: float) -> tuple[float, float, PID]:
    """Overshoot (degrees past 90°) after 2 s blocked at block_deg, released, 4 s more."""
    q0 = math.radians(block_deg)
    plain = PlainPID(20.0, 40.0, 1.0, dt=0.005)
    _, q_plain = seed_joint_run(lambda t, q: np.clip(plain.step(t, q), -8.0, 8.0), q0=q0,
                                blocked_until=2.0, t_end=6.0)
    pid = PID(20.0, 40.0, 1.0, i_limit=3.0, out_limit=8.0, dt=0.005)
    _, q_pid = seed_joint_run(pid.step, q0=q0, blocked_until=2.0, t_end=6.0)
    over = [math.degrees(max(0.0, q.max() - SEED_TARGET)) for q in (q_plain, q_pid)]
    return over[0], over[1], pid


def test_windup_blocked_far_from_target():
    # Blocked 45° short: kp·e = 15.7 N·m > 8 N·m with e > 0, so the anti-windup PID never
    # integrates while blocked; after release it is exactly the unblocked PID from 45° at
    # rest, which does not overshoot (the torque limit caps the acceleration).
    plain, anti, _ = _blocked_overshoots(45.0)
    pid = PID(20.0, 40.0, 1.0, i_limit=3.0, out_limit=8.0, dt=0.005)
    _, q_fresh = seed_joint_run(pid.step, q0=math.radians(45.0), t_end=4.0)
    fresh = math.degrees(max(0.0, q_fresh.max() - SEED_TARGET))
    assert plain > 90.0  # flung far past the target: 2 s of 0.785 rad error stored
    assert anti == pytest.approx(fresh, abs=1e-9)
    assert anti < 0.1
    assert anti <= plain / 10.0


def test_windup_blocked_near_target():
    # Blocked 10° short: the output stays below the limit, so the i_limit (3 N·m) bounds what
    # is stored; the excess over the 1.79 N·m gravity load gives a few degrees of overshoot.
    plain, anti, pid = _blocked_overshoots(80.0)
    assert plain > 20.0
    assert 0.0 < anti < 5.0
    assert anti <= plain / 8.0
    assert pid.integral[0] == pytest.approx(1.79, abs=0.01)  # settled: it carries gravity


def test_seed_joint_run_rejects_a_fractional_ratio():
    with pytest.raises(ArmloopError, match="multiple"):
        seed_joint_run(lambda t, q: 0.0, control_dt=0.0015, plant_dt=0.001)
