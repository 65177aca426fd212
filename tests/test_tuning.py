"""Tuning on the simulated plant, the TOML rewrite, and the period-halving diagnosis."""

from __future__ import annotations

import json
import math
import tomllib

import numpy as np
import pytest

from armloop.host.app.cli import main
from armloop.host.model import analysis as A
from armloop.host.model import tuning as T
from armloop.host.model.arm import load_model, model_from_dict
from armloop.host.model.errors import ArmloopError
from tests.support import SEED_ARM


@pytest.fixture(scope="module")
def seed_model():
    return load_model(SEED_ARM)


@pytest.fixture(scope="module")
def tuned_elbow(seed_model):
    return T.tune_joint(seed_model, "elbow")


# ----------------------------------------------------------------------------- tuning


def test_oscillation_onset_matches_the_sampled_loop_gain_margin(seed_model, tuned_elbow):
    """The Kp at which the simulated (nonlinear, quantised, saturating) joint first oscillates
    without decaying brackets the critical gain of the linear sampled-data analysis."""
    r = tuned_elbow
    plant = A.linear_plant(seed_model, 1, np.zeros(2), "full")
    kc, wc = A.critical_gain(plant, seed_model.control.dt, 0.5)
    assert r.predicted_critical_kp == pytest.approx(kc, rel=1e-9)
    # one geometric step of 1.25 brackets it; 3 % slack for the decay threshold (0.99)
    assert r.kp_last_stable <= kc * 1.03
    assert r.kp_oscillation >= kc * 0.97
    assert r.kp_oscillation == pytest.approx(r.kp_last_stable * T.KP_FACTOR, rel=1e-3)
    # the oscillation runs at the phase crossover the analysis predicts (zero crossings: ±15 %)
    assert r.oscillation_frequency == pytest.approx(wc, rel=0.15)


def test_procedure_order_and_result(tuned_elbow):
    r = tuned_elbow
    stages = [s.stage for s in r.steps]
    # Kp trials first, then Kd, then the Ki check, never interleaved
    assert stages == sorted(stages, key=["kp", "kd", "ki"].index)
    kp_steps = [s for s in r.steps if s.stage == "kp"]
    assert all(s.ki == 0 and s.kd == 0 for s in kp_steps)
    assert [s.oscillating for s in kp_steps] == [False] * (len(kp_steps) - 1) + [True]
    assert r.kp == pytest.approx(r.kp_oscillation / 2, rel=1e-3)
    kd_steps = [s for s in r.steps if s.stage == "kd"]
    assert kd_steps[-1].overshoot < T.OVERSHOOT_TARGET
    assert all(s.overshoot >= T.OVERSHOOT_TARGET for s in kd_steps[:-1])
    assert r.kd == kd_steps[-1].kd


def test_perfect_model_keeps_ki_zero(tuned_elbow):
    assert tuned_elbow.ki == 0.0
    ki_steps = [s for s in tuned_elbow.steps if s.stage == "ki"]
    assert len(ki_steps) == 1 and "Ki stays 0" in ki_steps[0].note


def test_unknown_payload_adds_ki(seed_model):
    r = T.tune_joint(seed_model, "shoulder", plant_model=T.with_payload(seed_model, 0.05))
    assert r.ki > 0
    ki_steps = [s for s in r.steps if s.stage == "ki"]
    counts = seed_model.joints[0].encoder.resolution
    assert abs(ki_steps[0].steady_state_error) > T.SSE_COUNTS * counts  # the sag, without Ki
    assert abs(ki_steps[-1].steady_state_error) <= T.SSE_COUNTS * counts  # removed by Ki


def test_tune_rejects_bad_requests(seed_model):
    with pytest.raises(ArmloopError, match="no joint named"):
        T.tune_joint(seed_model, "wrist")
    with pytest.raises(ArmloopError):
        T.tune_joint(seed_model, "shoulder", step_deg=0.0)
    with pytest.raises(ArmloopError):
        T.tune_joint(seed_model, "shoulder", pose=np.radians([149.0, 0.0]))  # step past limit


def test_measure_oscillation_known_signals():
    t = np.linspace(0.0, 3.0, 3001)
    steady = 0.01 * np.sin(2 * math.pi * 4 * t)
    o = T.measure_oscillation(t, steady, 1.0, 1e-3)
    assert o.sustained and o.ratio == pytest.approx(1.0, abs=1e-3)
    assert o.frequency == pytest.approx(2 * math.pi * 4, rel=0.05)
    decaying = steady * np.exp(-0.5 * t)
    o = T.measure_oscillation(t, decaying, 1.0, 1e-3)
    assert not o.sustained and o.ratio == pytest.approx(math.exp(-0.5), rel=0.02)
    assert not T.measure_oscillation(t, 1e-4 * np.sin(20 * t), 1.0, 1e-3).sustained  # noise


def test_simulation_step_divides_period_and_delay(seed_model):
    for rate in (50.0, 200.0, 333.0, 1000.0):
        m = T.with_rate(seed_model, rate)
        h = T.simulation_step(m)
        assert h <= 1e-3 + 1e-15
        for span in (m.control.dt, m.control.computation_delay):
            assert abs(span / h - round(span / h)) < 1e-6


# ----------------------------------------------------------------------------- TOML rewrite


def test_replace_gains_text_keeps_everything_else():
    text = SEED_ARM.read_text(encoding="utf-8")
    out = T.replace_gains_text(text, 1, {"kp": 5.5, "ki": 0.0, "kd": 0.25})
    new, old = tomllib.loads(out), tomllib.loads(text)
    assert new["joint"][1]["gains"] == {**old["joint"][1]["gains"], "kp": 5.5, "ki": 0.0,
                                        "kd": 0.25}
    new["joint"][1]["gains"] = old["joint"][1]["gains"]
    assert new == old
    changed = [(a, b) for a, b in zip(text.splitlines(), out.splitlines(), strict=True) if a != b]
    assert len(changed) == 3  # only the three gain lines


def test_replace_gains_text_adds_missing_keys_and_keeps_comments():
    text = ('name = "a"\n[control]\nrate_hz = 100.0\n[[joint]]\nname = "j"\n'
            '[joint.gains]\nkp = 3.0   # hand-tuned\n\n[joint.encoder]\nbits = 12\n')
    out = T.replace_gains_text(text, 0, {"kp": 4.0, "ki": 1.5, "kd": 0.5})
    assert "kp = 4.0   # hand-tuned" in out
    g = tomllib.loads(out)["joint"][0]["gains"]
    assert g == {"kp": 4.0, "ki": 1.5, "kd": 0.5}
    assert tomllib.loads(out)["joint"][0]["encoder"] == {"bits": 12}
    with pytest.raises(ArmloopError, match="no \\[joint.gains\\]"):
        T.replace_gains_text(text, 1, {"kp": 1.0})


def test_write_tuned_is_atomic_and_validated(tmp_path, seed_model):
    res = T.TuneResult("elbow", 5.435, 0.0, 0.5261, 10.87, 8.695, 19.0, 10.0, 18.4)
    out = tmp_path / "tuned.toml"
    model = T.write_tuned(SEED_ARM, 1, res, out)
    assert load_model(out).canonical() == model.canonical()
    assert model.canonical() == seed_model.with_gains(1, kp=5.435, ki=0.0, kd=0.5261).canonical()
    assert [p.name for p in tmp_path.iterdir()] == ["tuned.toml"]  # no temp file left
    bad = T.TuneResult("elbow", -1.0, 0.0, 0.1, 1, 1, 1, 1, 1)
    with pytest.raises(ArmloopError):
        T.write_tuned(SEED_ARM, 1, bad, tmp_path / "bad.toml")  # kp < 0: refused by the loader
    assert not (tmp_path / "bad.toml").exists()


def test_cli_tune_writes_only_with_write(tmp_path, capsys):
    text = SEED_ARM.read_text(encoding="utf-8")
    src = tmp_path / "one.toml"  # the elbow alone, as a 1-joint arm
    src.write_text(_dump_one_joint(text), encoding="utf-8")
    assert model_from_dict(tomllib.loads(src.read_text()), str(src)).n == 1
    out = tmp_path / "out.toml"
    assert main(["tune", str(src), "--joint", "elbow", "--write", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "[kp]" in printed and "[kd]" in printed and "[ki]" in printed
    assert "predicts Kp" in printed and f"written to {out}" in printed
    tuned = load_model(out)
    assert tuned.joints[0].gains.kp != 20.0 and tuned.joints[0].gains.ki == 0.0
    assert src.read_text(encoding="utf-8") == _dump_one_joint(text)  # source untouched


def _dump_one_joint(text: str) -> str:
    """The seed arm's text without its first [[joint]] block (keeps the elbow)."""
    head, rest = text.split("[[joint]]", 1)
    second = rest.split("[[joint]]", 1)[1]
    return head + "[[joint]]" + second


def test_cli_tune_user_errors(capsys):
    assert main(["tune", str(SEED_ARM), "--joint", "wrist"]) == 2
    assert "armloop: error:" in capsys.readouterr().err


# ----------------------------------------------------------------------------- diagnosis


def test_diagnose_delay_case(seed_model):
    """The seed's gains at 50 Hz: the elbow's sampled loop has no phase margin left; at
    100 Hz it has 33°. Halving the period removes the oscillation: delay."""
    slow = T.with_rate(seed_model, 50.0)
    d = T.diagnose(slow)
    assert d.verdict == "delay"
    jd = {j.joint: j for j in d.joints}[d.worst_joint]
    assert jd.symptom == "residual_vibration"
    assert jd.ratio < 0.1
    assert jd.configured.residual_vibration > math.radians(5.0)
    assert "DELAY" in d.explain()


def test_diagnose_model_case_unknown_payload(seed_model):
    """PD + gravity feedforward with 0.1 kg the model does not know: the arm sags by the
    same angle at either period: model."""
    pd = seed_model.with_gains(0, ki=0.0).with_gains(1, ki=0.0)
    d = T.diagnose(pd, plant_model=T.with_payload(pd, 0.1))
    assert d.verdict == "model"
    sh = {j.joint: j for j in d.joints}["shoulder"]
    assert sh.verdict == "model" and sh.ratio > 0.8
    # the sag is what Kp·e = Δτ_g predicts (0.1 kg at 0.35 m on kp = 20), within 10 %
    sag = 0.1 * seed_model.gravity * 0.35 / 20.0
    assert sh.configured.steady_state_error == pytest.approx(sag, rel=0.1)
    assert sh.halved.steady_state_error == pytest.approx(sag, rel=0.1)
    assert "MODEL" in d.explain()


def test_diagnose_healthy_arm_has_no_symptom(seed_model):
    d = T.diagnose(seed_model)
    assert d.verdict == "none" and d.worst_joint is None
    assert "nothing to diagnose" in d.explain()


def test_cli_diagnose_json(capsys, tmp_path):
    text = SEED_ARM.read_text(encoding="utf-8").replace("rate_hz = 200.0", "rate_hz = 50.0")
    src = tmp_path / "slow.toml"
    src.write_text(text, encoding="utf-8")
    assert main(["diagnose", str(src), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["verdict"] == "delay" and data["rate_hz"] == 50.0
    assert data["halved_rate_hz"] == 100.0
    assert main(["diagnose", str(src), "--joint", "nope"]) == 2
