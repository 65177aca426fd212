"""The closed loop at the pins: the real firmware on the emulated Uno against the Python
plant, and the same loop predicted in Python, tick for tick."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.codegen.intref import torque_to_duty
from armloop.codegen.quantize import quantize
from armloop.codegen.runtime_ref import HOLD, RUN, STOPPING, UNDERRUN, Runtime
from armloop.hil.cosim import (
    QUAD_RIG_OFFSET,
    cosimulate,
    duty_torque,
    firmware_counts,
    joint_specs,
    rig_values,
    sensor_values,
)
from armloop.hil.prediction import ProbeDriver, predict
from tests.support import SEED_ARM, build_model

SEED = build_model()
F = quantize(SEED)

# ----------------------------------------------------------------------------- the pins


def test_joint_specs_of_the_seed_arm():
    # the PWM channel with its pin from the board file (the rig checks it is the chip's OCnX)
    assert joint_specs(SEED) == ["pwm=OC0B:D5,dir=D7,enc=D2:D4", "pwm=OC0A:D6,dir=B0,enc=C0:C1"]


def test_the_rig_runs_the_real_wiring():
    """Direction D7 beside the encoder on D2/D4: the rig's external drive keeps the inputs."""
    assert QUAD_RIG_OFFSET == 0
    assert joint_specs(SEED)[0] == "pwm=OC0B:D5,dir=D7,enc=D2:D4"


def test_duty_torque_known_cases():
    # stall torque 12 N·m at full duty: 0.02 N·m/A · 100 · 12 V / 2 Ω
    assert duty_torque(F, [255, -255]) == pytest.approx([12.0, -12.0], abs=1e-12)
    assert duty_torque(F, [0, 51]) == pytest.approx([0.0, 2.4], abs=1e-12)


@settings(derandomize=True, max_examples=300)
@given(st.floats(-8.0, 8.0))
def test_duty_torque_inverts_the_codegen_torque_to_duty(tau):
    """The torque a duty delivers is within one duty step (12/255 N·m) of the torque that
    asked for it, and never above it in magnitude by more than the floor's step."""
    for j in range(F.n):
        duty = torque_to_duty(F, j, F.torque_to_int(tau))
        back = duty_torque(F, [duty] * F.n)[j]
        assert abs(back - tau) <= 12.0 / 255 + 1e-9


def test_sensor_convention_power_up_pose_mid_count():
    res = 2 * math.pi / 4096
    boot = [0.0, 0.0]
    assert sensor_values(SEED, F, [0.49 * res, -0.49 * res], boot) == [0, 0]
    assert sensor_values(SEED, F, [0.51 * res, -0.51 * res], boot) == [1, -1]
    assert sensor_values(SEED, F, [10.5 * res + 1e-9, -10.5 * res - 1e-9], boot) == [11, -11]
    # relative to the power-up pose
    assert sensor_values(SEED, F, [1.0 + 3 * res, 0.0], [1.0, 0.0]) == [3, 0]
    assert firmware_counts(SEED, [5, -7]) == [5, -7]
    assert rig_values(SEED, [5, -7]) == [5 + QUAD_RIG_OFFSET, -7 + QUAD_RIG_OFFSET]


def test_potentiometer_reading_through_the_adc():
    def pot(d):
        d["joint"][1]["encoder"] = {"kind": "potentiometer", "bits": 12}
        d["joint"][1].pop("homing")  # absolute: no homing
        d["joint"][1]["pins"] = {"analog": "A2", "pwm": 6, "dir": 8}

    m = build_model(pot)
    f = quantize(m)
    q = 90 * 2 * math.pi / 1024  # 90 ADC steps of a one-turn pot
    vals = sensor_values(m, f, [0.0, q], [0.0, 0.0])
    assert vals[1] == 512 + 90
    assert firmware_counts(m, vals)[1] == 90 * 4  # 12 bits: 4 counts per ADC step
    assert rig_values(m, vals)[1] == 512 + 90  # no offset on the ADC
    # the rig shows the power-up angle on the potentiometer from reset on
    assert joint_specs(m, q_boot=[0.0, q])[1] == "pwm=OC0A:D6,dir=B0,pot=2,raw=602"
    assert joint_specs(m)[1].endswith("pot=2,raw=512")


# ----------------------------------------------------------------------------- the runtime


def test_runtime_boot_holds_the_measured_pose():
    rt = Runtime(SEED)
    duty = rt.tick([3, -2])
    assert rt.state == HOLD and rt.hold_q8 == [3 << 8, -2 << 8]
    # HOLD: gravity of the held pose plus PID on a zero error, to duty
    assert duty[0] > 0 and duty[1] > 0


def test_runtime_start_needs_the_front_piece_at_the_held_pose():
    from armloop.hil.runtime_sim import poly_move

    move = poly_move(SEED, [0.2, -0.1], 0.5)
    rt = Runtime(SEED)
    rt.tick([0, 0])
    drv = ProbeDriver(move, 8)
    drv.after_tick(rt)
    assert drv.start_result == 0
    rt.tick([0, 0])
    assert rt.state == RUN
    rt2 = Runtime(SEED)
    rt2.tick([2, 0])  # held two counts away from the move's start
    drv2 = ProbeDriver(move, 8)
    drv2.after_tick(rt2)
    assert drv2.start_result == 5 and rt2.state == HOLD  # NOT_AT_START


def test_runtime_underrun_decelerates_then_faults():
    from armloop.hil.moves import seed_move
    from armloop.hil.runtime_sim import without_arm
    from armloop.hil.scenarios import _pieces

    half = _pieces(SEED, seed_move(SEED), 0.5)
    assert len(half) >= 2  # the acceleration and (part of) the cruise
    rt = Runtime(without_arm(SEED))  # the counts stay 0: no arm behind them
    drv = ProbeDriver(half, 8, last=False)
    states, sp = [], []
    rt.tick([0, 0])
    drv.after_tick(rt)
    for _ in range(480):
        rt.tick([0, 0])
        drv.after_tick(rt)
        states.append(rt.state)
        sp.append(rt.setpoint_q8[0])
    assert STOPPING in states and states[-1] == "FAULT" and rt.fault == UNDERRUN
    stop = [s for s, st_ in zip(sp, states, strict=True) if st_ == STOPPING]
    assert all(b >= a for a, b in zip(stop, stop[1:], strict=False))  # never back
    assert sp[-1] == sp[-2]  # holding


# ----------------------------------------------------------------------------- emulated


@pytest.fixture(scope="module")
def hold_run():
    from armloop.codegen.firmware_build import build_firmware

    fw = build_firmware(SEED, "uno")
    emu = cosimulate(SEED, fw.elf, 200)
    pred = predict(SEED, len(emu.tick_duty), emu.first_tick_cycle, emu.tick_delay)
    return emu, pred


@pytest.mark.simavr
def test_boot_hold_matches_the_prediction_at_every_tick(hold_run):
    emu, pred = hold_run
    assert len(emu.tick_duty) == 200 and emu.report.ok
    assert np.abs(emu.tick_counts - pred.tick_counts).max() <= 1
    assert np.array_equal(emu.tick_duty, pred.tick_duty)  # 0 LSB: the same loop
    assert emu.status["first_read_plant"] == [0, 0]  # the power-up read was the true one


@pytest.mark.simavr
def test_boot_hold_holds_under_gravity(hold_run):
    emu, _ = hold_run
    c = emu.tick_counts
    assert np.abs(c[100:]).max() <= 2  # within two counts once settled (0.5 s)
    assert emu.tick_duty[0].tolist() == [38, 14]  # gravity feedforward alone, both up
    # the shoulder's gravity torque at the zero pose, within one duty step
    g = duty_torque(F, emu.tick_duty[-1])[0]
    assert g > 0 and abs(emu.tick_applied[-1][0] - g) < 1e-12


@pytest.mark.simavr
def test_the_firmware_reads_the_counts_the_rig_was_told():
    """Both directions on both joints through the probe's status report."""
    from armloop.hil.runtime_sim import build_probe, parse_probe
    from armloop.hil.simavr_rig import SimavrRig

    seqs = [[(-1, 1), (-1, 1), (-3, 4)], [(1, -1), (0, 0), (2, -5)]]
    for seq in seqs:
        fw = build_probe(SEED, len(seq) + 1)
        log = Path(fw.out_dir) / f"uart-{id(seq)}.bin"
        with SimavrRig(fw.elf, joints=joint_specs(SEED), lockstep=True,
                       uart_log=log) as rig:
            for s in seq + [(0, 0)]:
                assert rig.wait_event("io", 60) is not None
                rig.send("sensors " + " ".join(map(str, rig_values(SEED, s))))
            rig.wait_exit(60)
        rec = parse_probe(log.read_bytes(), 2)
        log.unlink()
        assert rec.status.q_meas == seq[-1] and rec.status.encoder_errors == 0


# ----------------------------------------------------------------------------- scenarios


@pytest.mark.simavr
def test_seed_move_on_the_emulated_board_matches_the_prediction():
    from armloop.hil.scenarios import run_scenario

    r = run_scenario(SEED, "seed-move", seconds=2.6)
    f = r.figures
    assert r.passed, r.checks
    assert f["max_count_diff"] <= 1 and f["max_duty_diff"] == 0
    assert f["state_mismatches"] == 0 and f["max_setpoint_diff_q8"] == 0
    # the move really ran: RUN from the second tick, the shoulder 90° away at the end
    assert r.move_start_tick == 1
    assert "RUN" in r.emulated.tick_state and r.emulated.status["state"] == "HOLD"
    assert abs(r.emulated.tick_counts[-1][0] - 1024) <= 2  # 90° of 4096 counts per turn
    assert r.emulated.status["q_meas"] == r.emulated.tick_counts[-1].tolist()


@pytest.mark.simavr
def test_hil_simavr_command_writes_a_report(tmp_path, capsys):
    from armloop.host.app.cli import main

    rc = main(["hil", str(SEED_ARM), "--target", "simavr", "--scenario",
               "boot-hold", "--report", str(tmp_path), "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    import json

    data = json.loads(out)
    assert data["failed"] == [] and data["scenarios"][0]["verdict"] == "PASS"
    assert data["scenarios"][0]["figures"]["max_count_diff"] <= 1
    md = (tmp_path / "report.md").read_text()
    assert "boot-hold" in md and "PASS" in md and "Wiring for the rig" not in md
    assert (tmp_path / "boot-hold.png").stat().st_size > 10_000


def test_hil_report_options_need_the_simavr_target():
    from armloop.host.app.cli import main

    assert main(["hil", str(SEED_ARM), "--report", "/tmp/x"]) == 2


@pytest.mark.simavr
def test_a_short_block_mid_move_passes_the_drive_watch_and_the_arm_recovers():
    """The shoulder blocked for 0.2 s at full speed (shorter than the watch's tracking and
    stuck times): no fault, and the streamed move still ends at its pose, as predicted."""
    from armloop.hil.scenarios import run_scenario

    r = run_scenario(SEED, "stream-blocked-release")
    assert r.passed, r.checks
    assert r.emulated.status["fault"] == 0 and r.figures["state_mismatches"] == 0
