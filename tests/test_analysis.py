"""Loop analysis: margins, the two delay treatments, the seed's delay figures, the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.host.app.cli import main
from armloop.host.app.seedcheck import run_all
from armloop.host.model import analysis as A
from armloop.host.model.arm import load_model
from armloop.host.model.control import PID
from armloop.host.model.dynamics import gravity_torque, mass_matrix
from armloop.host.model.errors import ArmloopError
from tests.support import SEED_ARM


@pytest.fixture(scope="module")
def seed_model():
    return load_model(SEED_ARM)


# ----------------------------------------------------------------------------- seed figures


def test_delay_seed_figures_reproduced():
    results = [r for r in run_all() if r.figure.startswith("delay.")]
    ids = {r.figure for r in results}
    for rate in (50, 100, 200, 1000):
        assert f"delay.phase_lag@{rate}Hz" in ids
        assert f"delay.zoh_phase_lag@{rate}Hz" in ids
    assert {"delay.phase_lag_rad@50Hz", "delay.phase_lag_rad@1000Hz",
            "delay.phase_lag_difference"} <= ids
    bad = [(r.figure, r.value, r.seed) for r in results if not r.ok]
    assert not bad


def test_seed_damping_ratio_from_the_simplified_joint(seed_model):
    ja = A.analyze_joint(seed_model, 0, rates=(), form="simplified")
    assert ja.zeta == pytest.approx(1.05 / (2 * math.sqrt(0.4)), rel=1e-12)
    assert round(ja.zeta, 3) == 0.830
    assert round(100 * ja.overshoot, 1) == 0.9  # "about 0.9 percent"
    assert round(90 * ja.overshoot, 2) == 0.84  # "0.84 degrees on a 90-degree move"


# ----------------------------------------------------------------------------- formulas


def test_predicted_overshoot_known_values():
    assert A.predicted_overshoot(0.0) == 1.0
    assert A.predicted_overshoot(1.0) == 0.0
    assert A.predicted_overshoot(2.0) == 0.0
    assert A.predicted_overshoot(0.5) == pytest.approx(math.exp(-math.pi / math.sqrt(3)))
    assert A.predicted_overshoot(1 / math.sqrt(2)) == pytest.approx(math.exp(-math.pi))


def test_expm_matches_closed_form_of_the_joint():
    J, b, T = 0.02, 0.05, 0.005
    a = b / J
    phi, gamma = A._phi_gamma(A.LinearPlant(J, b).a, A.LinearPlant(J, b).b_vec, T)
    e = math.exp(-a * T)
    assert np.allclose(phi, [[1, (1 - e) / a], [0, e]], rtol=1e-13, atol=1e-15)
    assert gamma[1] == pytest.approx((1 - e) / b, rel=1e-12)
    assert gamma[0] == pytest.approx((T - (1 - e) / a) / b, rel=1e-10)
    big = np.array([[-30.0, 5.0], [2.0, -40.0]])  # needs scaling and squaring
    w, v = np.linalg.eig(big)
    assert np.allclose(A.expm(big), (v * np.exp(w)) @ np.linalg.inv(v), atol=1e-14)


@pytest.mark.parametrize("J,b,T", [(0.02, 0.05, 0.005), (0.02, 0.0, 0.02), (0.078, 0.05, 0.001),
                                   (1.0, 1e-6, 0.001), (0.5, 3.0, 0.02)])
def test_zoh_closed_form_equals_state_space(J, b, T):
    num, den = A.zoh_transfer(J, b, T)
    w = np.geomspace(0.1, 0.99 * math.pi / T, 50)
    z = np.exp(1j * w * T)
    pole = den[2]  # den = (z − 1)(z − pole), evaluated factored to avoid cancellation at z ≈ 1
    assert den[1] == pytest.approx(-(1 + pole), rel=1e-15)
    closed = np.polyval(num, z) / ((z - 1) * (z - pole))
    plant = A.LinearPlant(J, b)
    assert np.allclose(A.discretise(plant, T, 0.0).response(z), closed, rtol=1e-9)
    assert np.allclose(A.discretise(plant, T, 1.0).response(z), closed / z, rtol=1e-9)


def _pulse_response(J: float, b: float, t0: float, t1: float, t: np.ndarray) -> np.ndarray:
    """q(t) of J q̈ + b q̇ = 1 on [t0, t1), 0 elsewhere, from rest (closed form)."""
    def step(tt):
        s = np.clip(tt, 0.0, None)
        if b == 0:
            return s * s / (2 * J)
        a = b / J
        return (s + np.expm1(-a * s) / a) / b  # expm1: no cancellation in 1 − e^{−as}
    return step(t - t0) - step(t - t1)


@settings(derandomize=True, max_examples=40, deadline=None)
@given(d=st.floats(0.0, 1.0), J=st.floats(0.005, 1.0),
       # the closed-form reference divides by b: exactly 0 or not vanishingly small
       b=st.one_of(st.just(0.0), st.floats(1e-3, 2.0)),
       rate=st.sampled_from([50.0, 200.0, 1000.0]))
def test_fractional_delay_matches_continuous_pulse(d, J, b, rate):
    """u[0] = 1 applied d·T after sample 0 and held one period: y[k] equals the plant's
    continuous response sampled at kT."""
    T = 1.0 / rate
    dp = A.discretise(A.LinearPlant(J, b), T, d)
    x = np.zeros(2)
    u_prev = 0.0
    ys = []
    for k in range(8):
        ys.append(x[0])
        u = 1.0 if k == 0 else 0.0
        x = dp.phi @ x + dp.gamma0 * u + dp.gamma1 * u_prev
        u_prev = u
    expected = _pulse_response(J, b, d * T, d * T + T, np.arange(8) * T)
    assert np.allclose(ys, expected, rtol=1e-9, atol=1e-12 * T * T / J)


@settings(derandomize=True, max_examples=40, deadline=None)
@given(d=st.floats(0.0, 1.0), rate=st.floats(20.0, 2000.0), frac=st.floats(0.01, 0.9))
def test_sampling_lag_of_a_pure_inertia_is_half_a_period_plus_the_delay(d, rate, frac):
    """ZOH + delay d·T on J s² costs (½ + d)·ωT: exactly for d ∈ {0, ½, 1} (the 1.5-period
    rule is exact for a pure inertia), within (ωT)³/60 in between up to half of Nyquist."""
    T = 1.0 / rate
    omega = frac * math.pi / T
    plant = A.LinearPlant(0.02, 0.0)
    for exact_d in (0.0, 0.5, 1.0):
        lag = A.sampling_phase_lag(plant, omega, T, exact_d)
        assert lag == pytest.approx((0.5 + exact_d) * omega * T, abs=1e-9)
    if frac <= 0.5:
        lag = A.sampling_phase_lag(plant, omega, T, d)
        assert abs(lag - (0.5 + d) * omega * T) <= (omega * T) ** 3 / 60 + 1e-12


# ----------------------------------------------------------------------------- margins


def test_margins_known_case_golden_ratio():
    # L = (1 + s)/s²: |L| = 1 at ω² = φ, PM = atan(√φ)
    m = A.continuous_margins(A.LinearPlant(1.0, 0.0), A.LoopGains(kp=1.0, kd=1.0))
    phi = (1 + math.sqrt(5)) / 2
    assert m.crossover == pytest.approx(math.sqrt(phi), rel=1e-9)
    assert m.phase_margin == pytest.approx(math.degrees(math.atan(math.sqrt(phi))), abs=1e-7)
    assert math.isinf(m.gain_margin)


def test_rule_subtracts_exactly_the_delay_lag_at_crossover():
    plant, gains = A.LinearPlant(0.02, 0.05), A.LoopGains(20.0, 40.0, 1.0)
    free = A.continuous_margins(plant, gains)
    for rate in (100.0, 200.0, 1000.0):
        ruled = A.continuous_margins(plant, gains, A.effective_delay(rate))
        assert ruled.crossover == pytest.approx(free.crossover, rel=1e-9)
        lag = math.degrees(A.delay_phase_lag(free.crossover, 1.5 / rate))
        assert ruled.phase_margin == pytest.approx(free.phase_margin - lag, abs=1e-6)


def test_known_discrete_critical_gain_without_delay():
    # (z−1)(z−e)·J a² + K (n1 z + n0): roots on the unit circle when e + K n0/(J a²) = 1
    J, b, T = 0.02, 0.05, 0.02
    a = b / J
    e = math.exp(-a * T)
    n0 = 1 - e - a * T * e
    kcrit = (1 - e) * J * a * a / n0
    got, w = A.critical_gain(A.LinearPlant(J, b), T, 0.0)
    assert got == pytest.approx(kcrit, rel=1e-7)
    assert A.discrete_stable(A.LinearPlant(J, b), A.LoopGains(0.99 * kcrit), T, 0.0)
    assert not A.discrete_stable(A.LinearPlant(J, b), A.LoopGains(1.01 * kcrit), T, 0.0)


def _eigen_gain_factor(plant, gains, T, d, integral="backward"):
    """Factor on all gains at which the sampled loop's largest pole crosses |z| = 1."""
    def stable(f):
        g = A.LoopGains(gains.kp * f, gains.ki * f, gains.kd * f, gains.derivative_cutoff_hz)
        m = A.discrete_closed_loop(plant, g, T, d, integral)
        return np.max(np.abs(np.linalg.eigvals(m))) < 1.0
    lo, hi = (1.0, 1e4) if stable(1.0) else (1e-4, 1.0)
    if stable(hi) == stable(lo):
        return None
    for _ in range(50):
        mid = math.sqrt(lo * hi)
        if stable(mid) == stable(lo):
            lo = mid
        else:
            hi = mid
    return math.sqrt(lo * hi)


@settings(derandomize=True, max_examples=40, deadline=None)
@given(J=st.floats(0.01, 0.2), b=st.floats(0.0, 0.3), kp=st.floats(1.0, 60.0),
       kd=st.floats(0.0, 2.0), ki=st.sampled_from([0.0, 5.0, 40.0]),
       rate=st.sampled_from([50.0, 100.0, 200.0, 1000.0]), d=st.floats(0.0, 1.0),
       cutoff=st.sampled_from([0.0, 30.0]), integral=st.sampled_from(["backward", "forward"]))
def test_gain_margin_equals_closed_loop_pole_crossing(J, b, kp, kd, ki, rate, d, cutoff,
                                                      integral):
    """The gain margin read from L(e^{jωT}) is the factor at which the closed-loop
    eigenvalues leave the unit circle; stability agrees with the sign of the phase margin."""
    plant, gains = A.LinearPlant(J, b), A.LoopGains(kp, ki, kd, cutoff)
    T = 1.0 / rate
    m = A.discrete_margins(plant, gains, T, d, integral)
    stable = A.discrete_stable(plant, gains, T, d, integral)
    factor = _eigen_gain_factor(plant, gains, T, d, integral)
    if math.isfinite(m.gain_margin) and factor is not None and (factor > 1) == stable:
        # the pole radius can cross 1 with a slope near 0 (slow integrator poles): 1e-6
        assert m.gain_margin == pytest.approx(factor, rel=1e-6)
    if abs(m.phase_margin) > 0.5 and m.gain_margin != pytest.approx(1.0, abs=0.02):
        assert stable == (m.phase_margin > 0)


def test_firmware_pid_class_matches_the_closed_loop_matrix():
    """armloop.host.model.control.PID stepping the discretised plant gives the same trajectory
    as the
    closed-loop state matrix: the analysed controller is the one the firmware runs."""
    plant = A.LinearPlant(0.03, 0.05)
    gains = A.LoopGains(25.0, 30.0, 0.8, 40.0)
    T, d = 0.005, 0.6
    dp = A.discretise(plant, T, d)
    pid = PID(gains.kp, gains.ki, gains.kd, i_limit=1e9, out_limit=1e9, dt=T,
              derivative_cutoff_hz=gains.derivative_cutoff_hz)
    m = A.discrete_closed_loop(plant, gains, T, d)
    q0 = 0.1
    x = np.array([q0, 0.0])
    s = np.array([q0, 0.0, 0.0, q0, 0.0, 0.0])
    u_prev = 0.0
    for _ in range(300):
        u = float(pid.step(0.0, x[0])[0])
        x = dp.phi @ x + dp.gamma0 * u + dp.gamma1 * u_prev
        u_prev = u
        s = m @ s
        assert s[0] == pytest.approx(x[0], abs=1e-12)
        assert s[2] == pytest.approx(u, abs=1e-9)


def test_continuous_stability_known_cases():
    assert A.continuous_stable(A.LinearPlant(0.02, 0.05), A.LoopGains(20, 40, 1))
    # PI on a pure inertia: J s³ + kp s + ki has no s² term -> unstable
    assert not A.continuous_stable(A.LinearPlant(1.0, 0.0), A.LoopGains(1.0, 1.0, 0.0))


# ----------------------------------------------------------------------------- the arm


def test_full_form_uses_the_mass_matrix_and_gravity_stiffness(seed_model):
    q = np.radians([30.0, 20.0])
    plant = A.linear_plant(seed_model, 0, q, "full", gravity_stiffness=True)
    assert plant.inertia == pytest.approx(mass_matrix(seed_model, q)[0, 0], rel=1e-12)
    # shoulder: g = Σ m·x(q), ∂g/∂q1 = −g·Σ m·y(q) ... compare with a wider difference
    h = 1e-4
    k = (gravity_torque(seed_model, q + [h, 0])[0] - gravity_torque(seed_model, q - [h, 0])[0])
    assert plant.stiffness == pytest.approx(k / (2 * h), rel=1e-6)
    assert plant.stiffness < 0  # raising the arm past horizontal: gravity destabilises
    simple = A.linear_plant(seed_model, 0, q, "simplified")
    assert simple.inertia == 0.02 and simple.stiffness == 0.0


def test_analyze_seed_arm_table(seed_model):
    out = A.analyze(seed_model, rates=(50.0, 200.0, 1000.0), form="simplified",
                    joints=[0])
    ja = out[0]
    assert [r.rate_hz for r in ja.rows] == [50.0, 200.0, 1000.0]
    assert ja.rows[0].delay_fraction == pytest.approx(0.5)
    r50, r200, r1000 = ja.rows
    # phase margin falls with the rate, and both treatments agree within a few degrees
    assert r1000.discrete.phase_margin > r200.discrete.phase_margin > r50.discrete.phase_margin
    for r in ja.rows:
        assert abs(r.rule.phase_margin - r.discrete.phase_margin) < 3.0
    assert not r50.discrete_stable and "unstable" in r50.warning
    assert r200.warning is None and r1000.warning is None
    assert len(ja.warnings) == 1


def test_analyze_rejects_bad_input(seed_model):
    with pytest.raises(ArmloopError):
        A.analyze(seed_model, q=np.radians([170.0, 0.0]))
    with pytest.raises(ArmloopError):
        A.analyze(seed_model, rates=(0.0,))
    with pytest.raises(ArmloopError):
        A.discretise(A.LinearPlant(0.02, 0.05), 0.005, 1.5)
    with pytest.raises(ArmloopError):
        A.linear_plant(seed_model, 0, form="rigid")


def test_bode_plot_writes_png(seed_model, tmp_path):
    path = tmp_path / "bode.png"
    A.bode_plot(A.analyze(seed_model, rates=(100.0, 500.0)), str(path))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert path.stat().st_size > 10_000


# ----------------------------------------------------------------------------- CLI


def test_cli_analyze_json(capsys):
    code = main(["analyze", str(SEED_ARM), "--pose", "0,45", "--deg", "--rates", "50,200",
                 "--form", "simplified", "--json"])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert [j["joint"] for j in data["joints"]] == ["shoulder", "elbow"]
    sh = data["joints"][0]
    assert sh["pose_rad"] == pytest.approx([0.0, math.radians(45)])
    assert sh["damping_ratio"] == pytest.approx(0.83, abs=5e-4)
    assert [r["rate_hz"] for r in sh["rates"]] == [50.0, 200.0]
    assert sh["rates"][0]["discrete_stable"] is False
    assert data["warnings"]


def test_cli_analyze_text_and_strict(capsys, tmp_path):
    png = tmp_path / "l.png"
    code = main(["analyze", str(SEED_ARM), "--joint", "elbow", "--rates", "50,1000",
                 "--bode", str(png), "--strict"])
    out = capsys.readouterr().out
    assert code == 1 and "warning:" in out and "PM sampled" in out and png.exists()
    assert "shoulder" not in out


@pytest.mark.parametrize("argv", [
    ["--pose", "0"], ["--rates", "fast"], ["--rates", "-5"], ["--joint", "wrist"],
    ["--delay-fraction", "2"],
])
def test_cli_analyze_user_errors(argv, capsys):
    assert main(["analyze", str(SEED_ARM), *argv]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and argv[0] in err and "Traceback" not in err
