"""Planar-chain dynamics: gravity, M, C, inverse/forward dynamics, energy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.host.model.arm import model_from_dict
from armloop.host.model.dynamics import (
    computed_torque,
    coriolis_matrix,
    forward_dynamics,
    gravity_torque,
    inverse_dynamics,
    kinetic_energy,
    mass_matrix,
    mass_matrix_derivative,
    potential_energy,
)
from armloop.host.model.errors import ArmloopError
from tests.support import build_model

G = 9.81
M1, M2, M_TIP, L1, L2 = 0.15, 0.10, 0.40, 0.20, 0.15


def _joint(i: int, length: float, mass: float, com: float, inertia: float, drive: float,
           viscous: float) -> dict:
    return {
        "name": f"j{i}",
        "link": {"length": length, "mass": mass, "com": com * length, "inertia": inertia},
        "limits": {"position_min_deg": -180.0, "position_max_deg": 180.0, "v_max": 1.0,
                   "a_max": 2.0, "j_max": 10.0},
        "drive": {"inertia": drive, "viscous": viscous, "torque_limit": 8.0},
        "encoder": {"kind": "quadrature", "bits": 12},
        "gains": {"kp": 20.0, "ki": 0.0, "kd": 1.0},
    }


@st.composite
def chains(draw, min_joints: int = 1, max_joints: int = 6, viscous: bool = True):
    n = draw(st.integers(min_joints, max_joints))
    joints = [
        _joint(
            i,
            length=draw(st.floats(0.05, 0.5)),
            mass=draw(st.floats(0.01, 1.0)),
            com=draw(st.floats(0.0, 1.0)),
            inertia=draw(st.floats(0.0, 0.01)),
            drive=draw(st.floats(0.001, 0.05)),
            viscous=draw(st.floats(0.0, 0.2)) if viscous else 0.0,
        )
        for i in range(n)
    ]
    data = {"name": "chain", "gravity": draw(st.sampled_from([9.81, 1.62])), "joint": joints,
            "tip": {"gripper_mass": draw(st.floats(0.0, 0.5)), "payload_mass": 0.0},
            "control": {"rate_hz": 200.0}}
    model = model_from_dict(data)
    q = np.array(draw(st.lists(st.floats(-math.pi, math.pi), min_size=n, max_size=n)))
    qd = np.array(draw(st.lists(st.floats(-3.0, 3.0), min_size=n, max_size=n)))
    return model, q, qd


# ----------------------------------------------------------------------------- gravity


def _shoulder_hand(t1, t2):
    """The seed's shoulder formula."""
    return G * (M1 * (L1 / 2) * math.cos(t1)
                + M2 * (L1 * math.cos(t1) + (L2 / 2) * math.cos(t1 + t2))
                + M_TIP * (L1 * math.cos(t1) + L2 * math.cos(t1 + t2)))


def _elbow_hand(t1, t2):
    """The elbow carries the forearm and the tip: g·(m2·L2/2 + m_tip·L2)·cos(θ1+θ2)."""
    return G * (M2 * L2 / 2 + M_TIP * L2) * math.cos(t1 + t2)


SEED_GRAVITY = {(0, 0): 1.7903, (30, 0): 1.5505, (60, 0): 0.8952, (90, 0): 0.0000,
                (0, 45): 1.5964, (0, 90): 1.1282}


@pytest.mark.parametrize(("pose", "seed"), list(SEED_GRAVITY.items()))
def test_gravity_table(seed_model, pose, seed):
    tau = gravity_torque(seed_model, np.radians(pose))
    assert tau[0] == pytest.approx(seed, abs=5e-5)  # the seed prints 4 decimals
    assert tau[0] == pytest.approx(_shoulder_hand(*np.radians(pose)), abs=1e-12)
    assert tau[1] == pytest.approx(_elbow_hand(*np.radians(pose)), abs=1e-12)


def test_elbow_gravity_known_values(seed_model):
    # g·(0.10·0.075 + 0.40·0.15) = 9.81·0.0675 = 0.662175 N·m with the forearm horizontal
    assert gravity_torque(seed_model, [0.0, 0.0])[1] == pytest.approx(0.662175, abs=1e-12)
    assert gravity_torque(seed_model, np.radians([0.0, 90.0]))[1] == pytest.approx(0.0, abs=1e-12)
    assert gravity_torque(seed_model, np.radians([30.0, 30.0]))[1] == pytest.approx(
        0.662175 / 2, abs=1e-12)


@settings(derandomize=True, max_examples=60, deadline=None)
@given(st.lists(st.floats(-math.pi, math.pi), min_size=2, max_size=2))
def test_gravity_matches_the_hand_formulas(seed_model, q):
    tau = gravity_torque(seed_model, q)
    assert tau[0] == pytest.approx(_shoulder_hand(*q), abs=1e-12)
    assert tau[1] == pytest.approx(_elbow_hand(*q), abs=1e-12)


def test_gravity_is_vectorised(seed_model):
    qs = np.radians([list(p) for p in SEED_GRAVITY])
    batch = gravity_torque(seed_model, qs)
    assert batch.shape == (6, 2)
    for q, row in zip(qs, batch, strict=True):
        assert np.array_equal(row, gravity_torque(seed_model, q))


@settings(derandomize=True, max_examples=60, deadline=None)
@given(chains())
def test_gravity_is_the_gradient_of_potential_energy(case):
    model, q, _ = case
    h = 1e-6
    grad = np.array([
        (potential_energy(model, q + h * e) - potential_energy(model, q - h * e)) / (2 * h)
        for e in np.eye(model.n)
    ])
    # central differences: truncation ~h²·V''' and rounding ~eps·V/h, both < 1e-8 here
    assert np.allclose(gravity_torque(model, q), grad, atol=1e-7)


# ----------------------------------------------------------------------------- M and C


def test_two_link_mass_and_coriolis_closed_form(seed_model):
    q, qd = np.array([0.4, -1.1]), np.array([0.7, -1.9])
    c2 = math.cos(q[1])
    lc1, lc2, j = L1 / 2, L2 / 2, 0.02
    m22 = M2 * lc2**2 + M_TIP * L2**2
    m12 = M2 * (lc2**2 + L1 * lc2 * c2) + M_TIP * (L2**2 + L1 * L2 * c2)
    m11 = M1 * lc1**2 + M2 * (L1**2 + lc2**2 + 2 * L1 * lc2 * c2) + M_TIP * (
        L1**2 + L2**2 + 2 * L1 * L2 * c2)
    expected = np.array([[m11 + j, m12], [m12, m22 + j]])
    assert np.allclose(mass_matrix(seed_model, q), expected, rtol=1e-13, atol=0)
    assert np.allclose(mass_matrix(seed_model, q, include_drive=False),
                       expected - j * np.eye(2), rtol=1e-13, atol=0)
    h = -(M2 * lc2 + M_TIP * L2) * L1 * math.sin(q[1])
    c = np.array([[h * qd[1], h * (qd[0] + qd[1])], [-h * qd[0], 0.0]])
    assert np.allclose(coriolis_matrix(seed_model, q, qd), c, rtol=1e-12, atol=1e-15)


def test_single_link_pendulum():
    data = {"name": "p", "gravity": 9.81, "control": {"rate_hz": 100.0},
            "joint": [_joint(0, 0.3, 0.5, 0.5, 0.002, 0.01, 0.1)]}
    model = model_from_dict(data)
    inertia = 0.5 * 0.15**2 + 0.002 + 0.01
    q, qd, qdd = [0.6], [1.5], [-2.0]
    assert mass_matrix(model, q)[0, 0] == pytest.approx(inertia, rel=1e-14)
    assert coriolis_matrix(model, q, qd)[0, 0] == 0.0
    tau = inertia * -2.0 + 0.1 * 1.5 + 9.81 * 0.5 * 0.15 * math.cos(0.6)
    assert inverse_dynamics(model, q, qd, qdd)[0] == pytest.approx(tau, rel=1e-13)


@settings(derandomize=True, max_examples=60, deadline=None)
@given(chains())
def test_mass_matrix_symmetric_positive_definite(case):
    model, q, _ = case
    m = mass_matrix(model, q)
    assert np.array_equal(m, m.T)
    assert np.all(np.linalg.eigvalsh(m) > 0)
    bare = mass_matrix(model, q, include_drive=False)
    assert np.array_equal(bare, bare.T)
    drives = np.array([j.drive.inertia for j in model.joints])
    assert np.allclose(m - bare, np.diag(drives), rtol=0, atol=1e-15)


@settings(derandomize=True, max_examples=40, deadline=None)
@given(chains())
def test_mass_matrix_derivative_matches_finite_differences(case):
    model, q, _ = case
    h = 1e-6
    numeric = np.array([
        (mass_matrix(model, q + h * e) - mass_matrix(model, q - h * e)) / (2 * h)
        for e in np.eye(model.n)
    ])
    assert np.allclose(mass_matrix_derivative(model, q), numeric, atol=1e-8)


@settings(derandomize=True, max_examples=60, deadline=None)
@given(chains())
def test_mdot_minus_two_c_is_skew(case):
    model, q, qd = case
    mdot = np.einsum("ikj,i->kj", mass_matrix_derivative(model, q), qd)
    s = mdot - 2.0 * coriolis_matrix(model, q, qd)
    assert np.allclose(s, -s.T, atol=1e-12)
    # and C·q̇ is the true velocity-product term: q̇ᵀ(Ṁ/2 − C)q̇ = 0 (power balance)
    assert abs(qd @ (0.5 * mdot - coriolis_matrix(model, q, qd)) @ qd) < 1e-10


def test_mass_matrix_and_coriolis_batch(seed_model):
    q = np.array([[0.1, 0.2], [-0.5, 1.5], [2.0, -0.3]])
    qd = np.array([[1.0, -1.0], [0.2, 0.3], [-2.0, 0.5]])
    mb, cb = mass_matrix(seed_model, q), coriolis_matrix(seed_model, q, qd)
    assert mb.shape == cb.shape == (3, 2, 2)
    for k in range(3):
        assert np.allclose(mb[k], mass_matrix(seed_model, q[k]), rtol=1e-15, atol=0)
        assert np.allclose(cb[k], coriolis_matrix(seed_model, q[k], qd[k]), rtol=1e-15, atol=0)


# ----------------------------------------------------------------------------- inverse / forward


@settings(derandomize=True, max_examples=60, deadline=None)
@given(chains(), st.data())
def test_inverse_of_forward_dynamics(case, data):
    model, q, qd = case
    tau = np.array(data.draw(st.lists(st.floats(-8.0, 8.0), min_size=model.n,
                                      max_size=model.n)))
    for form in ("full", "simplified"):
        qdd = forward_dynamics(model, q, qd, tau, form=form)
        back = inverse_dynamics(model, q, qd, qdd, form=form)
        # condition of M is at most ~1e3 here; the round trip loses a few ulps of |tau| + |g|
        assert np.allclose(back, tau, rtol=0, atol=1e-9), form


def test_simplified_form_is_the_seeds_per_joint_model(seed_model):
    q, qd, qdd = np.array([0.3, 0.9]), np.array([0.5, -0.4]), np.array([2.0, -1.0])
    g = gravity_torque(seed_model, q)
    expected = 0.02 * qdd + 0.05 * qd + g
    assert np.array_equal(inverse_dynamics(seed_model, q, qd, qdd, form="simplified"), expected)
    assert np.array_equal(computed_torque(seed_model, q, qd, qdd, form="simplified"), expected)
    assert np.array_equal(computed_torque(seed_model, q, qd, qdd, form="gravity"), g)
    assert np.array_equal(computed_torque(seed_model, q, qd, qdd),
                          inverse_dynamics(seed_model, q, qd, qdd))
    assert np.allclose(forward_dynamics(seed_model, q, qd, expected, form="simplified"), qdd,
                       rtol=1e-13)


def test_holding_torque_gives_no_acceleration(seed_model):
    q = np.radians([30.0, 45.0])
    qdd = forward_dynamics(seed_model, q, np.zeros(2), gravity_torque(seed_model, q))
    assert np.allclose(qdd, 0.0, atol=1e-12)


def test_bad_form_and_shapes_are_user_errors(seed_model):
    with pytest.raises(ArmloopError, match="form"):
        inverse_dynamics(seed_model, [0, 0], [0, 0], [0, 0], form="gravity")
    with pytest.raises(ArmloopError, match="form"):
        computed_torque(seed_model, [0, 0], [0, 0], [0, 0], form="exact")
    with pytest.raises(ArmloopError, match="expected 2 joint values"):
        gravity_torque(seed_model, [0.0, 0.0, 0.0])
    with pytest.raises(ArmloopError, match="expected 2 joint values"):
        mass_matrix(seed_model, 0.0)


# ----------------------------------------------------------------------------- energy


def _rk4_energy_drift(model, q0, t_end: float, h: float) -> float:
    def f(state):
        q, qd = state[: model.n], state[model.n:]
        return np.concatenate([qd, forward_dynamics(model, q, qd, np.zeros(model.n))])

    def energy(state):
        q, qd = state[: model.n], state[model.n:]
        return potential_energy(model, q) + kinetic_energy(model, q, qd)

    state = np.concatenate([q0, np.zeros(model.n)])
    e0 = energy(state)
    scale = abs(e0) + kinetic_energy(model, q0, np.ones(model.n))
    worst = 0.0
    for _ in range(int(round(t_end / h))):
        k1 = f(state)
        k2 = f(state + 0.5 * h * k1)
        k3 = f(state + 0.5 * h * k2)
        k4 = f(state + h * k3)
        state = state + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        worst = max(worst, abs(energy(state) - e0))
    return worst / scale


def test_frictionless_free_swing_conserves_energy():
    frictionless = build_model(lambda d: [j["drive"].update(viscous=0.0) for j in d["joint"]])
    # Dropped from horizontal, the arm swings through ~±90° at a few rad/s. RK4's global
    # error goes as h⁴: ~1e-9 of the energy at 2 ms, so 1e-7 leaves a factor 100 and still
    # catches any model error in M, C or g (those break conservation at first order).
    drift = _rk4_energy_drift(frictionless, np.array([0.0, 0.0]), t_end=1.0, h=2e-3)
    assert drift < 1e-7
    # with friction the energy must fall: the same check fails
    lossy = build_model()
    assert _rk4_energy_drift(lossy, np.array([0.0, 0.0]), t_end=0.3, h=2e-3) > 1e-2


def test_three_link_free_swing_conserves_energy():
    joints = [_joint(i, 0.2, 0.2, 0.5, 0.001, 0.005, 0.0) for i in range(3)]
    model = model_from_dict({"name": "c3", "gravity": 9.81, "joint": joints,
                             "tip": {"gripper_mass": 0.1}, "control": {"rate_hz": 200.0}})
    assert _rk4_energy_drift(model, np.array([0.2, -0.4, 0.9]), t_end=0.5, h=1e-3) < 1e-7


def test_energies_known_values(seed_model):
    # horizontal arm at the shoulder's height: V = 0; straight up: V = g·Σ m·y
    assert potential_energy(seed_model, [0.0, 0.0]) == pytest.approx(0.0, abs=1e-15)
    up = G * (M1 * 0.10 + M2 * (L1 + 0.075) + M_TIP * (L1 + L2))
    assert potential_energy(seed_model, [math.pi / 2, 0.0]) == pytest.approx(up, rel=1e-14)
    # only the elbow turning: T = ½ M22 q̇2²
    m22 = M2 * 0.075**2 + M_TIP * L2**2 + 0.02
    assert kinetic_energy(seed_model, [0.3, 0.2], [0.0, 2.0]) == pytest.approx(
        0.5 * m22 * 4.0, rel=1e-14)
