"""The plant simulator: rigid dynamics against armloop.host.model.dynamics, and each non-ideality's
signature. Single-joint arms have a massless link (M = drive inertia exactly) and no
gravity unless a test says otherwise."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.host.model import dynamics
from armloop.host.model.arm import load_model, model_from_dict
from armloop.host.model.closed_loop import simulate
from armloop.host.model.errors import ArmloopError
from armloop.host.model.plant import NONIDEALITIES, ArmPlant, default_nonideal, parse_nonideal
from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial
from tests.support import SEED_ARM

J_DRIVE = 0.02  # kg·m², the single joint's drive inertia
B_DRIVE = 0.05  # N·m·s/rad


def one_joint(gravity: float = 0.0, mass: float = 0.0, **plant):
    return model_from_dict({
        "name": "one", "gravity": gravity, "control": {"rate_hz": 200.0},
        "joint": [{
            "name": "j", "link": {"length": 0.2, "mass": mass},
            "limits": {"position_min_deg": -180, "position_max_deg": 180, "v_max": 1.0,
                       "a_max": 2.0, "j_max": 10.0},
            "drive": {"inertia": J_DRIVE, "viscous": B_DRIVE, "torque_limit": 8.0},
            "encoder": {"bits": 12},
            "gains": {"kp": 20.0, "ki": 40.0, "kd": 1.0, "i_limit": 3.0},
            "plant": plant,
        }],
    })


@pytest.fixture(scope="module")
def seed():
    return load_model(SEED_ARM)


# ----------------------------------------------------------------------------- rigid part


@settings(derandomize=True, max_examples=40, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6),
       st.sampled_from(["full", "simplified"]))
def test_plant_acceleration_is_host_dynamics(v, form):
    model = load_model(SEED_ARM)
    q, qd, tau = np.array(v[:2]), np.array(v[2:4]), np.array(v[4:])
    plant = ArmPlant(model, ("viscous",), form=form, q0=q, qd0=qd)
    expected = dynamics.forward_dynamics(model, q, qd, tau, form=form)
    assert np.allclose(plant.acceleration(tau), expected, rtol=1e-9, atol=1e-9)


def test_free_swing_conserves_energy(seed):
    """No friction, no control: released horizontal, the arm swings through ~1.8 J of
    kinetic energy; total energy must stay within 1e-5 of that (the scheme's measured
    drift is 3.2e-6 J over 1 s at the 0.1 ms step)."""
    plant = ArmPlant(seed, (), step=1e-4, q0=[0.0, 0.0])
    log: list = []
    plant.advance([0.0, 0.0], 10000, log=log)
    q = np.array([e[0] for e in log])
    qd = np.array([e[1] for e in log])
    kin = dynamics.kinetic_energy(seed, q, qd)
    energy = kin + dynamics.potential_energy(seed, q)
    assert kin.max() > 1.0  # it really swung
    assert np.ptp(energy) < 1e-5 * kin.max()


def test_simplified_form_constant_torque_matches_analytic(seed):
    """The seed's J·q̈ = τ − b·q̇ (no gravity): q(t) = (τ/b)(t − (J/b)(1 − e^{−bt/J}))."""
    model = replace(seed, gravity=0.0)
    tau = np.array([0.4, -0.2])
    plant = ArmPlant(model, ("viscous",), form="simplified", step=1e-4)
    log: list = []
    plant.advance(tau, 10000, log=log)
    t = np.arange(1, 10001) * 1e-4
    q = np.array([e[0] for e in log])
    for i, jt in enumerate(model.joints):
        jj, b = jt.drive.inertia, jt.drive.viscous
        exact = tau[i] / b * (t - jj / b * (1.0 - np.exp(-b * t / jj)))
        assert np.max(np.abs(q[:, i] - exact)) < 1e-9


# ----------------------------------------------------------------------------- switches


def test_parse_nonideal(seed):
    assert parse_nonideal("all", seed) == frozenset(NONIDEALITIES)
    assert parse_nonideal("none", seed) == frozenset()
    assert parse_nonideal("coulomb, quantization", seed) == {"coulomb", "quantization"}
    # the seed arm: viscous friction, 12-bit encoders and torque limits are on by default
    assert default_nonideal(seed) == {"viscous", "quantization", "saturation"}
    with pytest.raises(ArmloopError, match="unknown non-ideality 'backlsh'"):
        parse_nonideal("backlsh", seed)


def test_encoder_floors_to_counts():
    model = one_joint()
    res = 2 * math.pi / 4096
    for q, counts in ((0.0, 0), (0.5 * res, 0), (res, 1), (-0.1 * res, -1), (1024.5 * res, 1024)):
        plant = ArmPlant(model, ("quantization",), q0=[q])
        assert plant.measure()[0] == pytest.approx(counts * res, abs=1e-15)
        assert ArmPlant(model, (), q0=[q]).measure()[0] == q


def test_too_stiff_spring_is_refused():
    model = one_joint(stiffness=1e9)
    with pytest.raises(ArmloopError, match="too fast for plant.step"):
        ArmPlant(model, ("flexibility",))


# ----------------------------------------------------------------------------- signatures


def test_backlash_gives_a_limit_cycle_near_the_target():
    """PID on a 0.5° dead zone: the link keeps rocking across the gap long after the
    step, as much in the fifth second as in the fourth; without backlash the same loop's
    tail is under 1 % of the gap and still decaying (×0.1 per second, measured)."""
    def tail_ptp(model, enabled):
        r = simulate(model, [0.2], 5.0, "pid", enabled, q0=[0.0], step=2.5e-4)
        return [np.ptp(r.q[(r.t > a) & (r.t <= a + 1.0), 0]) for a in (3.0, 4.0)]

    gap = math.radians(0.5)
    with_bl = tail_ptp(one_joint(backlash_deg=0.5), ("viscous", "backlash"))
    without = tail_ptp(one_joint(), ("viscous",))
    assert all(0.3 * gap < p < 3.0 * gap for p in with_bl)  # of the gap's size
    assert with_bl[1] > 0.5 * with_bl[0]  # sustained
    assert max(without) < 0.01 * gap
    assert without[1] < 0.3 * without[0]  # decaying


def test_flexibility_resonates_at_the_two_mass_frequency():
    """An impulse on the motor rings the spring at √(k(1/Jm + 1/Jl)); with k = 50 N·m/rad
    and Jm = Jl = 0.01 kg·m² that is 15.92 Hz. Spectral peak of the link angle, 2 s at
    0.1 ms, Hann window, 8× zero padding (0.06 Hz bins)."""
    k = 50.0
    model = one_joint(stiffness=k)
    plant = ArmPlant(model, ("flexibility",), step=1e-4)
    jm = jl = 0.5 * J_DRIVE
    predicted = math.sqrt(k * (1 / jm + 1 / jl)) / (2 * math.pi)
    assert plant.resonance_hz()[0] == pytest.approx(predicted, rel=1e-12)
    log: list = []
    plant.advance([1.0], 10)
    plant.advance([0.0], 20000, log=log)
    q = np.array([e[0][0] for e in log])
    t = np.arange(q.size) * 1e-4
    q = q - np.polyval(np.polyfit(t, q, 1), t)  # remove the rigid drift
    nfft = 8 * q.size
    spectrum = np.abs(np.fft.rfft(q * np.hanning(q.size), nfft))
    freqs = np.fft.rfftfreq(nfft, 1e-4)
    peak = freqs[1 + np.argmax(spectrum[1:])]
    assert peak == pytest.approx(predicted, rel=0.02)
    # and a rigid joint has no such line: the same impulse leaves a pure drift
    rigid = ArmPlant(model, (), step=1e-4)
    rigid.advance([1.0], 10)
    rigid.advance([0.0], 2000)
    assert rigid.qd[0] == pytest.approx(1.0 * 10 * 1e-4 / J_DRIVE, rel=1e-9)


def test_stick_slip_at_low_speed():
    """A 0.005 rad/s ramp (inside the Stribeck region, vs = 0.01 rad/s) through static
    friction 0.15 N·m falling to Coulomb 0.05 N·m: the joint sticks most of the time and
    slips in bursts many times the commanded speed. With viscous friction only it glides."""
    speed = 0.005
    ramp = PiecewisePolynomial([FloatPiece(4.0, np.array([[0.0, speed]]))])
    model = one_joint(coulomb=0.05, static=0.15, stribeck_velocity=0.01)

    def velocity(enabled):
        r = simulate(model, ramp, 4.0, "pid", enabled, q0=[0.0], step=2.5e-4)
        return r.qd[r.t > 1.0, 0]

    qd = velocity(("viscous", "coulomb", "static"))
    stuck = qd == 0.0
    assert stuck.mean() > 0.5
    assert qd.max() > 5 * speed
    assert np.sum(stuck[1:] & ~stuck[:-1]) >= 3  # it re-sticks again and again
    glide = velocity(("viscous",))
    assert not np.any(glide == 0.0)
    assert np.max(np.abs(glide - speed)) < 0.1 * speed


def test_quantisation_puts_count_spikes_in_the_derivative(seed):
    """Holding a pose with PID + gravity: the 12-bit reading toggles by one count, so the
    D term sees exactly ±kd·count/dt (0.307 N·m here, the seed's 17.6°/s) while the true
    velocity stays far below; unquantised, the D term stays below 1 % of that."""
    q0 = np.array([0.3, 0.2])
    kd, dt = seed.joints[0].gains.kd, seed.control.dt
    unit = kd * seed.joints[0].encoder.resolution / dt
    assert math.degrees(unit / kd) == pytest.approx(17.6, abs=0.05)

    def d_term(enabled):
        r = simulate(seed, q0, 2.0, "pid+gravity", enabled, q0=q0, step=2.5e-4)
        late = r.tick_t[1:] > 1.0
        return kd * np.diff(r.tick_meas[:, 0])[late] / dt, np.abs(r.qd[r.t > 1.0, 0]).max()

    d, true_v = d_term(("viscous", "quantization"))
    spikes = np.abs(d) > 0.5 * unit
    assert spikes.sum() >= 5
    assert np.allclose(np.abs(d[spikes]), unit, rtol=1e-9)  # one count per period
    assert np.allclose(d[~spikes], 0.0)
    assert unit > 5 * kd * true_v
    d_clean, _ = d_term(("viscous",))
    assert np.abs(d_clean).max() < 0.01 * unit


def test_saturation_caps_torque():
    model = one_joint()
    push = lambda t, target, measured, qd, qdd: np.array([20.0])  # noqa: E731
    r = simulate(model, [0.0], 0.1, push, ("saturation",), q0=[0.0], delay=0.0, step=1e-4)
    assert r.tau.max() == 8.0
    assert r.qd[-1, 0] == pytest.approx(8.0 / J_DRIVE * 0.1, rel=1e-9)
    r = simulate(model, [0.0], 0.1, push, (), q0=[0.0], delay=0.0, step=1e-4)
    assert r.tau.max() == 20.0
    assert r.qd[-1, 0] == pytest.approx(20.0 / J_DRIVE * 0.1, rel=1e-9)


def test_supply_sag_when_joints_draw_together(seed):
    """L = 6 N·m, sag 0.1 per N·m: one joint at 5 N·m is under the limit; two at 5 N·m
    demand 10, 4 over, so both get 5·(1 − 0.4) = 3 N·m."""
    model = replace(seed, plant=replace(seed.plant, supply_limit=6.0, supply_sag=0.1))
    plant = ArmPlant(model, ("supply", "saturation"))
    assert np.allclose(plant.applied_torque([5.0, 0.0]), [5.0, 0.0])
    assert np.allclose(plant.applied_torque([5.0, -5.0]), [3.0, -3.0])
    assert np.allclose(plant.applied_torque([20.0, 20.0]), [0.0, 0.0])  # 16 N·m over: collapsed
    assert np.allclose(ArmPlant(model, ()).applied_torque([5.0, 5.0]), [5.0, 5.0])

    both = lambda t, target, measured, qd, qdd: np.array([5.0, 5.0])  # noqa: E731
    r = simulate(model, [0.0, 0.0], 0.05, both, ("supply",), q0=[0.0, 0.0], delay=0.0)
    assert np.allclose(r.tau[1:], 3.0)
    assert np.allclose(r.tick_tau, 5.0)  # the controller believes it commanded 5


# ----------------------------------------------------------------------------- mechanics


@settings(derandomize=True, max_examples=60, deadline=None)
@given(st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_small_inverse_matches_numpy(n, seed_value):
    from armloop.host.model.plant import _inverse

    rng = np.random.default_rng(seed_value)
    a = rng.normal(size=(n, n))
    a = a @ a.T + n * np.eye(n)  # a mass matrix: symmetric positive definite
    assert np.allclose(_inverse(a.tolist()), np.linalg.inv(a), rtol=1e-10, atol=1e-12)


def test_three_joint_chain_matches_host_dynamics():
    """The fitted rigid terms beyond two joints (three relative-angle cosines)."""
    from tests.support import build_model

    def add_wrist(d):
        wrist = dict(d["joint"][1], name="wrist", link={"length": 0.08, "mass": 0.05})
        wrist.pop("pins", None)  # a third joint has no wiring on the seed arm's Uno
        d["joint"].append(wrist)

    model = build_model(add_wrist)
    rng = np.random.default_rng(7)
    for _ in range(5):
        q, qd, tau = rng.uniform(-2, 2, (3, 3))
        plant = ArmPlant(model, ("viscous",), q0=q, qd0=qd)
        assert np.allclose(plant.acceleration(tau), dynamics.forward_dynamics(model, q, qd, tau),
                           rtol=1e-9, atol=1e-9)


def test_static_friction_holds_a_light_load_and_releases_a_heavy_one(seed):
    """No control, breakaway 0.5 N·m on both joints. Near vertical (80°, 0°) gravity asks
    0.31 N·m of the shoulder: the arm stays exactly where it is. Horizontal it asks
    1.79 N·m: the arm falls."""
    def sticky(s):
        return replace(s, joints=tuple(replace(j, plant=replace(j.plant, coulomb=0.3, static=0.5))
                                       for j in s.joints))

    model = sticky(seed)
    near_vertical = np.array([math.radians(80.0), 0.0])
    assert np.all(np.abs(dynamics.gravity_torque(model, near_vertical)) < 0.5)
    plant = ArmPlant(model, ("coulomb", "static"), q0=near_vertical, step=2.5e-4)
    plant.advance([0.0, 0.0], 2000)
    assert np.array_equal(plant.q, near_vertical) and np.all(plant.qd == 0.0)
    plant = ArmPlant(model, ("coulomb", "static"), q0=[0.0, 0.0], step=2.5e-4)
    plant.advance([0.0, 0.0], 400)
    assert plant.q[0] < -0.05


def test_a_block_holds_a_link_with_dry_friction(seed):
    """A blocked link stays put even when gravity asks more than its breakaway (the
    horizontal shoulder, 1.79 N·m against 0.5 N·m): the block, not the friction, holds it."""
    model = replace(seed, joints=tuple(
        replace(j, plant=replace(j.plant, coulomb=0.3, static=0.5)) for j in seed.joints))
    plant = ArmPlant(model, ("coulomb", "static"), q0=[0.0, 0.0], step=2.5e-4)
    plant.advance([0.0, 0.0], 400, blocked=[True, False])
    assert plant.q[0] == 0.0 and plant.qd[0] == 0.0


def test_disturbance_is_an_external_link_torque(seed):
    """PD + gravity holding a pose against a constant +0.5 N·m on the shoulder settles
    where kp·(q_des − q) + g(q_des) + d = g(q) — about d/kp = 0.025 rad past the target,
    the rest from gravity's own stiffness; PID + gravity removes the offset."""
    q0 = np.array([0.3, 0.2])
    push = np.array([0.5, 0.0])
    r = simulate(seed, q0, 3.0, "pd+gravity", ("viscous",), q0=q0, disturbance=push,
                 step=5e-4)
    q_end = r.q[-1]
    balance = (20.0 * (q0 - q_end) + dynamics.gravity_torque(seed, q0) + push
               - dynamics.gravity_torque(seed, q_end))
    assert np.abs(balance).max() < 1e-4
    assert q_end[0] - q0[0] == pytest.approx(0.5 / 20.0, rel=0.05)
    r = simulate(seed, q0, 3.0, "pid+gravity", ("viscous",), q0=q0,
                 disturbance=lambda t: push, step=5e-4)
    assert abs(r.q[-1, 0] - q0[0]) < 1e-4
