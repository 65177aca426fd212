"""The closed loop: timing, controllers, metrics, windup, and the seed's headline move."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from armloop.host.app.cli import main
from armloop.host.model import dynamics
from armloop.host.model.arm import load_model
from armloop.host.model.closed_loop import (
    CONTROLLERS,
    SimResult,
    headline_model,
    headline_table,
    make_controller,
    simulate,
    trapezoid_reference,
)
from armloop.host.model.control import PID, PlainPID
from armloop.host.model.errors import ArmloopError
from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial
from tests.support import SEED_ARM

COUNT = 2 * math.pi / 4096  # one 12-bit encoder count, rad
IDEAL = ("viscous",)


@pytest.fixture(scope="module")
def seed():
    return load_model(SEED_ARM)


def seed_trapezoid(q0, q1, v_max=1.0, a_max=2.0) -> PiecewisePolynomial:
    """The seed's trapezoid for one moving joint (others follow proportionally), built
    here so the test does not depend on the planners."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    d = np.abs(q1 - q0).max()
    ta = v_max / a_max
    tc = d / v_max - ta
    vel = (q1 - q0) / (ta + tc)
    acc = vel / ta
    qa = q0 + 0.5 * acc * ta**2
    qc = qa + vel * tc
    zero = np.zeros_like(q0)
    return PiecewisePolynomial([
        FloatPiece(ta, np.column_stack([q0, zero, 0.5 * acc])),
        FloatPiece(tc, np.column_stack([qa, vel, zero])),
        FloatPiece(ta, np.column_stack([qc, vel, -0.5 * acc])),
    ])


# ----------------------------------------------------------------------------- timing


def test_torque_is_held_and_delayed(seed):
    """τ_k computed at t_k acts from t_k + delay to t_{k+1} + delay; nothing before."""
    def ctrl(t, target, measured, qd, qdd):
        return np.array([round(t / seed.control.dt) + 1.0, 0.0])

    r = simulate(seed, [0.0, 0.0], 0.05, ctrl, IDEAL, q0=[0, 0], delay=0.002, step=1e-4)
    per_tick, d = 50, 20
    assert r.t[1] == pytest.approx(1e-4)
    assert np.all(r.tau[1:d + 1, 0] == 0.0)  # before the first output arrives
    for k in range(9):
        seg = r.tau[k * per_tick + d + 1:(k + 1) * per_tick + d + 1, 0]
        assert np.all(seg == k + 1.0)
    assert np.allclose(r.tick_tau[:, 0], np.arange(1, 11))


def test_rate_override_changes_ticks_and_keeps_delay_fraction(seed):
    r = simulate(seed, [0.0, 0.0], 0.1, "pd+gravity", IDEAL, q0=[0, 0], rate_hz=1000.0,
                 step=1e-4)
    assert r.tick_t.size == 100
    assert r.model.control.computation_delay == pytest.approx(0.5e-3)
    with pytest.raises(ArmloopError, match="delay must be between 0 and one control period"):
        simulate(seed, [0.0, 0.0], 0.1, "pd", IDEAL, delay=0.01)


def test_bad_inputs_are_user_errors(seed):
    with pytest.raises(ArmloopError, match="unknown controller 'pidd'"):
        simulate(seed, [0.0, 0.0], 0.1, "pidd")
    with pytest.raises(ArmloopError, match="reference: expected a trajectory or 2"):
        simulate(seed, [0.0], 0.1)
    with pytest.raises(ArmloopError, match="duration must be a positive"):
        simulate(seed, [0.0, 0.0], -1.0)
    with pytest.raises(ArmloopError, match="block: joint index out of range"):
        simulate(seed, [0.0, 0.0], 0.1, block=(5, 0.0, 1.0))


# ----------------------------------------------------------------------------- controllers


def test_controller_names_zero_the_right_gains(seed):
    for name in CONTROLLERS:
        c = make_controller(seed, name)
        fb = name.split("+")[0]
        assert np.all((c.pid.ki > 0) == ("i" in fb))
        assert np.all((c.pid.kd > 0) == ("d" in fb))
        assert np.all(c.pid.kp == 20.0)
        assert c.feedforward == (name.split("+")[1] if "+" in name else "none")


def test_pd_settles_where_kp_error_balances_gravity(seed):
    """PD alone at rest: kp·(target − q) = g(q) for every joint (the seed's 5.13° sag,
    here with the elbow sagging too); PD + gravity feedforward removes it."""
    target = np.array([0.0, 0.0])
    r = simulate(seed, target, 4.0, "pd", IDEAL, q0=target, step=2.5e-4)
    q_end = r.q[-1]
    g = dynamics.gravity_torque(seed, q_end)
    assert np.allclose(20.0 * (target - q_end), g, atol=1e-5)
    assert math.degrees(target[0] - q_end[0]) > 5.0  # it really sags
    r = simulate(seed, target, 4.0, "pd+gravity", IDEAL, q0=target, step=2.5e-4)
    assert np.abs(r.q[-1] - target).max() < 1e-5


def test_pid_instance_and_callable_give_the_same_run(seed):
    target = np.array([0.4, -0.3])
    by_name = simulate(seed, target, 0.5, "pid", IDEAL, q0=[0, 0], step=5e-4)
    pid = PID.from_model(seed)
    by_obj = simulate(seed, target, 0.5, pid, IDEAL, q0=[0, 0], step=5e-4)
    fresh = PID.from_model(seed)
    by_fn = simulate(seed, target, 0.5, lambda t, tg, m, qd, qdd: fresh.step(tg, m),
                     IDEAL, q0=[0, 0], step=5e-4)
    assert np.array_equal(by_name.q, by_obj.q)
    assert np.array_equal(by_name.q, by_fn.q)


def test_computed_torque_tracks_on_the_ideal_plant(seed):
    """Perfect model, no quantisation: with computed torque the feedback has only the
    delay and the initial ZOH to correct; tracking stays within 0.15°."""
    q1 = np.array([math.pi / 2, 0.0])
    traj = seed_trapezoid([0, 0], q1)
    ct = simulate(seed, traj, 2.5, "pid+computed-torque", IDEAL, q0=[0, 0], step=5e-4)
    pid = simulate(seed, traj, 2.5, "pid", IDEAL, q0=[0, 0], step=5e-4)
    e_ct, e_pid = ct.metrics()[0].peak_error, pid.metrics()[0].peak_error
    assert e_ct < math.radians(0.15)
    assert e_pid > 10 * e_ct


# ----------------------------------------------------------------------------- metrics


def _synthetic(q: np.ndarray, t: np.ndarray, target: float, ref_end: float) -> SimResult:
    model = replace(load_model(SEED_ARM), joints=load_model(SEED_ARM).joints[:1])
    col = q[:, None]
    return SimResult(model=model, t=t, q=col, qd=np.gradient(q, t)[:, None], q_meas=col,
                     q_des=np.full_like(col, target), tau=np.sin(t)[:, None],
                     tick_t=t, tick_meas=col, tick_tau=col, q0=np.array([0.0]),
                     target=np.array([target]), reference_end=ref_end,
                     enabled=frozenset(), controller="x", band=np.array([0.01]))


def test_metrics_known_case():
    """q rises to 1.2, falls back and rings ±0.005 about 1.0 after t = 3."""
    t = np.linspace(0.0, 4.0, 4001)
    q = np.where(t < 1.0, 1.2 * t, 1.2 - 0.2 * np.clip(t - 1.0, 0.0, 1.0))
    q = np.where(t >= 3.0, 1.0 + 0.005 * np.sin(40 * t), q)
    m = _synthetic(q, t, 1.0, 0.5).metrics()[0]
    assert m.overshoot == pytest.approx(0.2)
    assert m.peak_error == pytest.approx(1.0)  # at t = 0
    assert m.settling_time == pytest.approx(1.951, abs=1e-3)  # 1.2 − 0.2(t − 1) = 1.01
    assert m.residual_vibration == pytest.approx(0.01, rel=1e-3)  # over t ∈ [2.25, 4]
    assert m.steady_state_error == pytest.approx(-0.005 * math.sin(160.0))
    assert m.peak_torque == pytest.approx(1.0, abs=1e-6)
    never = _synthetic(np.where(t < 3.9, 1.0, 1.5), t, 1.0, 0.0).metrics()[0]
    assert math.isinf(never.settling_time)


def test_csv_and_metrics_dict(seed, tmp_path):
    r = simulate(seed, [0.1, 0.0], 0.2, "pid", IDEAL, q0=[0, 0], step=5e-4)
    path = tmp_path / "run.csv"
    r.to_csv(str(path))
    lines = path.read_text().splitlines()
    assert lines[0].split(",")[:5] == ["t_s", "shoulder_q_rad", "shoulder_q_meas_rad",
                                       "shoulder_q_des_rad", "shoulder_tau_Nm"]
    assert len(lines) == 1 + r.t.size
    d = r.metrics_dict()
    assert set(d) == {"shoulder", "elbow"}
    assert d["shoulder"]["settling_time"] is None  # 0.2 s is not enough to settle
    json.dumps(d)


# ----------------------------------------------------------------------------- windup


def test_windup_blocked_joint_plain_flings_anti_windup_does_not(seed):
    """The shoulder is blocked at 0° for 2 s while the target is 30°, then released.

    Plain: the seed's PlainPID (integrates every step, no clamp) with gravity
    feedforward, the drive's ±8 N·m saturation as its only limit: its integral grows to
    ki·0.52 rad·2 s ≈ 42 N·m and flings the arm far past the target. Anti-windup: the
    model's PID (integral clamped to ±3 N·m, conditional integration). Bound: an
    unblocked step's overshoot plus i_limit/kp — the deflection the largest integral the
    clamp allows would hold against the P term. And at most a tenth of the plain one.
    """
    target = np.array([math.radians(30.0), 0.0])
    g = dynamics.gravity_torque(seed, target)
    j = seed.joints[0].gains
    block = (0, 0.0, 2.0)
    nonideal = ("viscous", "saturation")
    plain_pid = PlainPID([j.kp] * 2, [j.ki] * 2, [j.kd] * 2, seed.control.dt)

    def plain(t, tg, meas, qd, qdd):
        return plain_pid.step(tg, meas, feedforward=g)

    flung = simulate(seed, target, 4.0, plain, nonideal, q0=[0, 0], block=block, step=2.5e-4)
    held = simulate(seed, target, 4.0, "pid+gravity", nonideal, q0=[0, 0], block=block,
                    step=2.5e-4)
    free = simulate(seed, target, 2.0, "pid+gravity", nonideal, q0=[0, 0], step=2.5e-4)
    assert np.all(held.q[held.t < 2.0, 0] == 0.0)  # really blocked
    o_plain = flung.metrics()[0].overshoot
    o_anti = held.metrics()[0].overshoot
    assert o_plain > math.radians(90.0)
    assert o_anti <= free.metrics()[0].overshoot + j.i_limit / j.kp
    assert o_anti <= 0.1 * o_plain
    assert abs(held.metrics()[0].steady_state_error) < math.radians(0.1)


# ----------------------------------------------------------------------------- headline


def test_headline_step_vs_full_stack(seed):
    """The seed's 90° shoulder move on the plant with Coulomb friction (0.05 N·m),
    viscous friction and 12-bit encoders, PID + computed torque, at the model's 0.1 ms
    step: written straight in as a step it overshoots by ~21° and rings; as a trapezoid
    it overshoots by at most one count and settles within one count."""
    model = headline_model(seed)
    assert model.joints[0].plant.coulomb == 0.05
    q0, q1 = np.zeros(2), np.array([math.pi / 2, 0.0])
    traj = seed_trapezoid(q0, q1)
    assert traj.duration == pytest.approx(2.0708, abs=1e-4)
    en = ("viscous", "coulomb", "quantization")
    step = simulate(model, q1, traj.duration + 1.0, "pid+computed-torque", en, q0=q0)
    full = simulate(model, traj, traj.duration + 1.0, "pid+computed-torque", en, q0=q0)
    s, f = step.metrics()[0], full.metrics()[0]
    assert f.overshoot <= COUNT
    assert abs(f.steady_state_error) <= COUNT
    assert math.isfinite(f.settling_time)
    assert s.overshoot > math.radians(10.0) and s.overshoot > 100 * f.overshoot
    assert s.peak_error > 100 * f.peak_error
    assert s.residual_vibration > f.residual_vibration
    assert s.peak_torque == 8.0 and f.peak_torque < 3.0  # the step slams into the limit


def test_headline_table_rows(seed):
    """The table's structure and its first two rows' story, at a 0.5 ms step for speed
    (the 0.1 ms comparison is the test above)."""
    rows = headline_table(seed, step=5e-4)
    labels = [r.label for r in rows]
    assert labels[:2] == ["step", "full stack"]
    assert set(labels[2:]) == {f"full stack + {x}" for x in
                               ("static", "backlash", "flexibility", "saturation", "supply")}
    step, full = rows[0].metrics[0], rows[1].metrics[0]
    assert step.overshoot > 100 * full.overshoot
    assert full.overshoot <= COUNT
    by = {r.label: r.metrics[0] for r in rows}
    # backlash leaves the shoulder rocking in its gap: it never settles to one count
    assert by["full stack + backlash"].residual_vibration > full.residual_vibration
    # the trapezoid needs < 3 N·m, so the 8 N·m saturation changes nothing
    assert by["full stack + saturation"] == full


def test_sim_command(tmp_path, capsys):
    png, csv = tmp_path / "sim.png", tmp_path / "sim.csv"
    rc = main(["sim", str(SEED_ARM), "--move", "0,0:20,0", "--deg", "--duration", "1.5",
               "--step", "5e-4", "--nonideal", "coulomb,quantization", "--plot", str(png),
               "--csv", str(csv)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "shoulder" in out and "overshoot°" in out
    assert png.stat().st_size > 10_000 and csv.read_text().startswith("t_s,")
    rc = main(["sim", str(SEED_ARM), "--move", "0,0:20,0", "--deg", "--json", "--step", "5e-4",
               "--profile", "step", "--duration", "0.5"])
    data = json.loads(capsys.readouterr().out)
    assert rc == 0 and data["profile"] == "step" and "shoulder" in data["metrics"]
    assert main(["sim", str(SEED_ARM), "--move", "0,0"]) == 2
    assert "expected START:TARGET" in capsys.readouterr().err
    assert main(["sim", str(SEED_ARM), "--move", "0,0:1,0", "--nonideal", "fo"]) == 2


def test_trapezoid_reference_matches_the_seed(seed):
    traj = trapezoid_reference(seed, [0.0, 0.0], [math.pi / 2, 0.0])
    assert traj.duration == pytest.approx(2.0708, abs=1e-4)
    s = traj.sample([0.25, 0.5, 1.0])
    assert np.degrees(s.q[:, 0]) == pytest.approx([3.5810, 14.3239, 42.9718], abs=1e-4)


def test_sim_command_headline(capsys):
    """The table's shape on the command line (coarse 1 ms step, short run: format only;
    the figures are checked above)."""
    rc = main(["sim", str(SEED_ARM), "--headline", "--step", "1e-3", "--duration", "2.5"])
    out = capsys.readouterr().out.splitlines()
    assert rc == 0
    assert out[1].split()[:3] == ["run", "peak", "err°"]
    assert [line.split()[0] for line in out[2:9]] == ["step"] + ["full"] * 6
    assert out[-1] == "one encoder count = 0.0879°"
