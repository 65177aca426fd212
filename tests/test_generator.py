"""The arm generator (armloop.host.model.generator, armloop.codegen.arm_generator) and
`armloop generate-arm`: deterministic, within its stated ranges, valid for the format and
the board, loops stable with margins, drives that brake."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from armloop.codegen.arm_generator import (
    MAX_JOINTS_328P,
    generated_arm,
    generated_arm_dict,
    sustained_rate_hz,
    unwired_arm,
)
from armloop.codegen.firmware_build import load_board, resolve_pins, tick_cycles_estimate
from armloop.codegen.quantize import quantize
from armloop.hil.fuzz import braking_drives
from armloop.host.app.cli import main
from armloop.host.model import analysis
from armloop.host.model.arm import load_model, model_from_dict
from armloop.host.model.generator import (
    GAIN_MARGIN_DB,
    MAX_REACH_M,
    PHASE_MARGIN_DEG,
    RATES_HZ,
    random_arm_dict,
    toml_text,
)

SEEDS = range(60)
ARMS = [generated_arm(s) for s in SEEDS]


def test_a_seed_is_an_arm():
    assert random_arm_dict(7) == random_arm_dict(7)
    assert generated_arm_dict(7) == generated_arm_dict(7)
    assert random_arm_dict(7) != random_arm_dict(8)


def test_the_toml_loads_back_equal(tmp_path):
    for s in range(10):
        data, _ = generated_arm_dict(s)
        path = tmp_path / f"{s}.toml"
        path.write_text(toml_text(data, "a comment"))
        assert tomllib.loads(path.read_text()) == data
        assert load_model(path).model_hash() == model_from_dict(data, "x").model_hash()


def test_the_sample_spans_the_format():
    models = [m for m, _ in ARMS]
    assert {m.n for m in models} == set(range(1, 7))
    assert {b for _, b in ARMS} == {"uno", "nano", "mega"}
    kinds = {j.encoder.kind for m in models for j in m.joints}
    assert kinds == {"quadrature", "potentiometer"}
    assert any(len({j.encoder.bits for j in m.joints}) > 1 for m in models)  # mixed
    rates = {m.control.rate_hz for m in models}
    assert min(rates) == 100.0 and max(rates) >= 1000.0 and len(rates) >= 5
    assert any(any(j.motor is not None for j in m.joints) for m in models)


@pytest.mark.parametrize("seed", SEEDS)
def test_every_arm_is_within_its_ranges_and_wired_to_its_board(seed):
    m, board_name = ARMS[seed]
    board = load_board(board_name)
    assert sum(j.link.length for j in m.joints) <= MAX_REACH_M + 1e-9
    for j in m.joints:
        assert j.limits.q_min < 0 < j.limits.q_max  # 0 inside: the rest pose
        assert 0.3 <= j.limits.v_max <= 6 and 1 <= j.limits.a_max <= 40
        assert (j.encoder.kind == "quadrature") == (j.homing.method == "rest")
        assert 8 <= j.encoder.bits <= 16
    assert m.control.rate_hz in RATES_HZ
    assert m.control.rate_hz <= sustained_rate_hz(board, m.n)
    assert board_name == "mega" or m.n <= MAX_JOINTS_328P
    wiring = resolve_pins(m, board)  # PinConflict if a pin does not fit
    assert all(w.pwm is not None and w.dir is not None for w in wiring)
    quantize(m)  # representable in fixed point


@pytest.mark.parametrize("seed", SEEDS)
def test_every_loop_is_stable_with_margins_and_every_drive_brakes(seed):
    m, _ = ARMS[seed]
    for a in analysis.analyze(m, rates=[m.control.rate_hz]):
        row = a.rows[0]
        assert row.discrete_stable, a.joint
        assert row.discrete.phase_margin >= PHASE_MARGIN_DEG - 1.0, a.joint  # rounded gains
        assert row.discrete.gain_margin_db >= GAIN_MARGIN_DB - 0.5, a.joint
    assert all(braking_drives(m))
    for j in m.joints:  # one count per tick: at most a quarter of the torque limit
        count = 2 * math.pi / j.encoder.counts
        assert j.gains.kd * count * m.control.rate_hz <= 0.25 * j.drive.torque_limit * 1.001


def test_the_rate_cap_follows_the_measured_tick():
    uno = load_board("uno")
    assert sustained_rate_hz(uno, 1) == pytest.approx(0.4 * 16e6 / tick_cycles_estimate(1))
    assert np.all(np.diff([sustained_rate_hz(uno, n) for n in range(1, 7)]) < 0)
    assert unwired_arm(3).joints[0].pins is None


def test_cli_writes_an_arm_that_builds_its_way(tmp_path, capsys):
    out = tmp_path / "arm.toml"
    assert main(["generate-arm", "--seed", "7", "--joints", "3", "--board", "mega",
                 "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "3 joints" in printed and "armloop build" in printed and "--board mega" in printed
    m = load_model(out)
    assert m.n == 3 and all(j.pins is not None for j in m.joints)
    resolve_pins(m, load_board("mega"))
    assert out.read_text().startswith("# armloop generate-arm --seed 7 --joints 3 --board mega")


@pytest.mark.parametrize("argv,message", [
    (["--seed", "1", "--joints", "7"], "--joints: 7: must be between 1 and 6"),
    (["--seed", "-1"], "--seed: -1: must be between 0 and"),
    (["--seed", "1", "--board", "leonardo"], "invalid choice: 'leonardo'"),
])
def test_cli_refuses_bad_requests(tmp_path, capsys, argv, message):
    rc = main(["generate-arm", *argv, "-o", str(tmp_path / "a.toml")])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err
    assert not (tmp_path / "a.toml").exists()
