"""Accuracy tier: the integer reference against the float reference, within budgets derived
from the formats (``armloop.codegen.intref.error_budgets``, written to codegen_report.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from armloop.codegen import intref as ir
from armloop.codegen.pieces_fixed import evaluate_ticks, quantize_trajectory
from armloop.codegen.quantize import quantize
from armloop.host.model import dynamics
from armloop.host.model.arm import load_model
from armloop.host.model.closed_loop import FeedbackController, simulate, trapezoid_reference
from armloop.host.model.control import PID
from tests.support import SEED_ARM, SIX_ARM

ARMS = {"seed": SEED_ARM, "six": SIX_ARM}


@pytest.fixture(scope="module", params=sorted(ARMS))
def arm(request):
    return load_model(ARMS[request.param])


def _random_inputs(model, f, count, seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(model.q_min, model.q_max, (count, model.n))
    qd = rng.uniform(-model.v_max, model.v_max, (count, model.n))
    qdd = rng.uniform(-model.a_max, model.a_max, (count, model.n))
    js = f.joints
    qi = np.array([[ir.q8_from_rad(j, v) for j, v in zip(js, row, strict=True)] for row in q])
    vi = np.array([[ir.velocity_from_si(f, j, v) for j, v in zip(js, row, strict=True)]
                   for row in qd])
    ai = np.array([[ir.accel_from_si(f, j, v) for j, v in zip(js, row, strict=True)]
                   for row in qdd])
    return qi, vi, ai


def test_budgets_are_within_half_a_percent_of_the_torque_limit(arm):
    f = quantize(arm)
    b = ir.error_budgets(arm, f)
    for k, j in enumerate(arm.joints):
        assert b["gravity"][k] <= b["computed_torque"][k] <= 0.005 * j.drive.torque_limit


def test_gravity_feedforward_within_budget(arm):
    f = quantize(arm)
    qi, _, _ = _random_inputs(arm, f, 3000, seed=21)
    # known poses too: zero, and the joint limits
    qi = np.vstack([qi, np.zeros((1, f.n), np.int64),
                    [[ir.q8_from_rad(j, v) for j, v in zip(f.joints, arm.q_min, strict=True)]],
                    [[ir.q8_from_rad(j, v) for j, v in zip(f.joints, arm.q_max, strict=True)]]])
    got = ir.gravity_batch(f, qi) * f.torque_lsb
    q, _, _ = ir.si_of_inputs(f, qi, 0, 0)
    want = dynamics.gravity_torque(arm, q)
    err = np.abs(got - want).max(axis=0)
    budget = np.array(ir.error_budgets(arm, f)["gravity"])
    assert np.all(err <= budget), (err, budget)
    assert np.all(err > 0.02 * budget)  # the budget is not vacuous by orders of magnitude


def test_seed_gravity_table(seed_model):
    f = quantize(seed_model)
    budget = ir.error_budgets(seed_model, f)["gravity"]
    for (s, e), want in [((0, 0), (1.7903, 0.6622)), ((30, 0), (1.5505, 0.5735)),
                         ((60, 0), (0.8952, 0.3311)), ((0, 45), (1.5964, 0.4682)),
                         ((0, 90), (1.1282, 0.0))]:
        q8 = [ir.q8_from_rad(j, math.radians(v)) for j, v in zip(f.joints, (s, e), strict=True)]
        got = np.array(ir.gravity(f, q8)) * f.torque_lsb
        np.testing.assert_allclose(got, want, atol=5e-5 + max(budget))


def test_computed_torque_feedforward_within_budget(arm):
    f = quantize(arm)
    qi, vi, ai = _random_inputs(arm, f, 3000, seed=22)
    count = qi.shape[0]
    s = ir.BatchState(*(np.zeros((count, f.n), np.int64) for _ in range(3)))
    s.prev[:] = qi >> 8
    _, _, ff = ir.control_step_batch(f, s, qi >> 8, qi, vi, ai, np.full(count, ir.MODE_TRACK),
                                     np.full(count, ir.FF_GRAVITY | ir.FF_DYNAMICS))
    q, qd, qdd = ir.si_of_inputs(f, qi, vi, ai)
    kd = np.array([j.gains.kd for j in arm.joints])
    want = dynamics.computed_torque(arm, q, qd, qdd, form="simplified") + kd * qd
    err = np.abs(ff * f.torque_lsb - want).max(axis=0)
    budget = np.array(ir.error_budgets(arm, f)["computed_torque"])
    assert np.all(err <= budget), (err, budget)


def test_pieces_within_one_count_over_a_whole_move(arm):
    f = quantize(arm)
    q0 = 0.3 * arm.q_min
    q1 = 0.3 * arm.q_max
    pp = trapezoid_reference(arm, q0, q1)
    cpr = np.array([j.counts_per_rad for j in f.joints])
    for k, jf in enumerate(f.joints):
        pieces = quantize_trajectory(_joint(pp, k),
                                     jf.counts_per_rad, f.rate_hz)
        d0 = evaluate_ticks(pieces)[:, 0]
        t = np.arange(d0.size) / f.rate_hz
        q_float = pp.sample(t).q[:, k] * cpr[k]
        q8 = d0 >> 32  # the setpoint the control step receives
        err = np.max(np.abs(q8 / 256.0 - q_float))
        assert err <= ir.error_budgets(arm, f)["pieces_counts"] + 1e-9 <= 1.0


def _joint(pp, k):
    from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial

    return PiecewisePolynomial([FloatPiece(p.duration, p.coeffs[k:k + 1]) for p in pp.pieces])


def test_closed_loop_seed_move_integer_tracks_like_float(seed_model):
    """The seed's 90° shoulder move on the plant with friction and quantised encoders:
    the integer controller's arm stays within one encoder count of the float one's."""
    m = seed_model
    f = quantize(m)
    q0 = np.zeros(2)
    ref = trapezoid_reference(m, q0, np.array([math.radians(90.0), 0.0]))
    en = ("viscous", "coulomb", "quantization")
    dur = ref.duration + 1.0
    flt = FeedbackController(m, PID.from_model(m), "computed-torque", form="simplified")
    rf = simulate(m, ref, dur, flt, en, q0=q0)
    ri = simulate(m, ref, dur, ir.IntegerController(m, f), en, q0=q0)
    res = np.array([j.encoder.resolution for j in m.joints])
    assert np.all(np.abs(ri.q - rf.q).max(axis=0) <= res)
    track_i = np.abs(ri.q - ri.q_des).max(axis=0)
    track_f = np.abs(rf.q - rf.q_des).max(axis=0)
    assert np.all(np.abs(track_i - track_f) <= res)
    assert abs(ri.q[-1, 0] - math.radians(90.0)) <= 6 * res[0]  # it does arrive
