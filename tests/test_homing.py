"""Homing: the TOML's [joint.homing] and [estop], the constants (codegen/homing.py), the
integer reference's HOMING state (codegen/runtime_ref.py), and the board's refusal to move
an unhomed arm with `armloop home` on the native board (the product's C, ASan)."""

from __future__ import annotations

import json
import math
import time

import pytest

from armloop.codegen import runtime_ref as R
from armloop.codegen.homing import (
    ACTION_AT_REST,
    ACTION_SEARCH,
    boot_homed,
    gravity_bound,
    homing,
    search_speed,
    search_torque,
)
from armloop.codegen.quantize import quantize
from armloop.hil.targets import native_board
from armloop.host.app.cli import main
from armloop.host.link.homing import pose_lost_text, unhomed_text
from armloop.host.link.resets import BoardMemory, Restart
from armloop.host.model.errors import ModelError
from tests.support import SEED_ARM, build_model, generated_arm, set_key


def _homing(joint: int, **table):
    def mutate(d):
        d["joint"][joint]["homing"] = table
    return mutate


def switch_arm(**extra):
    """The seed arm with a shoulder limit switch on pin 12 (active low) at −110°."""
    return build_model(_homing(0, method="switch", pin=12, direction="negative",
                               position_deg=-110.0, **extra))


# ----------------------------------------------------------------------------- the format


def test_the_examples_state_their_joints_power_up_at_rest(seed_model):
    assert [j.homing.method for j in seed_model.joints] == ["rest", "rest"]
    assert boot_homed(seed_model) == 0b11


def test_a_quadrature_joint_without_homing_is_unhomed_at_boot():
    m = build_model(lambda d: d["joint"][1].pop("homing"))
    assert m.joints[1].homing.method == "none" and boot_homed(m) == 0b01


@pytest.mark.parametrize("table, key, text", [
    ({"method": "switch", "direction": "negative", "position_deg": 0.0}, "pin",
     "reads an input pin"),
    ({"method": "switch", "pin": 8, "position_deg": 0.0}, "direction", "searches toward"),
    ({"method": "hard_stop", "direction": "negative"}, "position_deg", "the joint angle"),
    ({"method": "hard_stop", "direction": "up", "position_deg": 0.0}, "direction",
     "must be one of negative, positive"),
    ({"method": "rest", "position_deg": 170.0}, "position_deg", "outside the joint's limits"),
    ({"method": "hard_stop", "direction": "negative", "position_deg": -120.0, "torque": 9.0},
     "torque", "exceeds the drive's torque_limit"),
    ({"method": "switch", "pin": 8, "direction": "negative", "position_deg": 0.0,
      "active": "on"}, "active", "must be one of low, high"),
    ({"method": "magnet"}, "method", "must be one of none, rest, switch, index, hard_stop"),
    ({"method": "rest", "speed_deg_s": 600.0}, "speed_deg_s", "exceeds the joint's v_max"),
])
def test_bad_homing_tables_are_named(table, key, text):
    with pytest.raises(ModelError) as e:
        build_model(_homing(0, **table))
    assert e.value.key == f"joint[0].homing.{key}" and text in str(e.value)


def test_a_potentiometer_needs_no_homing():
    def mutate(d):
        d["joint"][0]["encoder"] = {"kind": "potentiometer", "bits": 10}
        d["joint"][0]["pins"] = {"analog": "A0", "pwm": 5, "dir": 7}
    with pytest.raises(ModelError, match="absolute and needs no homing"):
        build_model(mutate)


def test_input_pins_are_checked_against_the_board():
    from armloop.codegen.firmware_build import PinConflict, load_board, resolve_inputs
    uno = load_board("uno")
    m = switch_arm()
    assert resolve_inputs(m, uno).homing[0].label == "pin 12 (PB4)"
    clash = build_model(_homing(0, method="switch", pin=2, direction="negative",
                                position_deg=0.0))  # pin 2 is the shoulder's encoder A
    with pytest.raises(PinConflict, match="already joint 'shoulder' pins.encoder_a"):
        resolve_inputs(clash, uno)
    m = build_model(set_key(("estop",), {"pin": "A3", "active": "high", "reaction": "limp"}))
    assert m.estop.reaction == "limp" and m.estop.active == 1
    assert resolve_inputs(m, uno).estop.port == "C"


# ----------------------------------------------------------------------------- the constants


@pytest.mark.parametrize("seed", range(12))
def test_search_defaults_are_slow_bounded_and_strong_enough(seed):
    m = generated_arm(seed)
    f = quantize(m)
    for i, (j, h) in enumerate(zip(m.joints, homing(m, f), strict=True)):
        cpr = j.encoder.counts / (2 * math.pi)
        per_tick = search_speed(m, i) / m.control.rate_hz * cpr
        # half a count per tick at most (the latch is late by no more than that), unless
        # the stall floor needs more: 3 counts per stall time, so a free search never stalls
        floor = 3 / (j.safety.stuck_time * m.control.rate_hz)
        assert per_tick <= max(0.5, floor) + 1e-12 and per_tick >= floor - 1e-12
        assert search_speed(m, i) <= max(j.limits.v_max / 4, floor * m.control.rate_hz / cpr)
        tq = search_torque(m, i)
        assert tq <= j.drive.torque_limit
        assert tq >= min(j.drive.torque_limit, 1.2 * gravity_bound(m, i)) - 1e-12
        assert abs(h.step_q8) >= 1 and h.travel_ticks * abs(h.step_q8) >= (
            (j.limits.q_max - j.limits.q_min) * cpr * 256)
        assert h.duty <= f.pwm_top


def test_gravity_bound_is_every_outboard_mass_at_full_lever(seed_model):
    # shoulder: link 0.15 kg at 0.1 m, elbow link 0.10 kg at 0.275 m, tip 0.4 kg at 0.35 m
    assert gravity_bound(seed_model, 0) == pytest.approx(9.81 * (0.015 + 0.0275 + 0.14))
    assert gravity_bound(seed_model, 1) == pytest.approx(9.81 * (0.10 * 0.075 + 0.4 * 0.15))


# ----------------------------------------------------------------------------- the reference


def _run(rt, ticks, counts, inputs=None):
    for _ in range(ticks):
        if inputs is not None:
            rt.inputs = inputs(rt)
        rt.tick(counts)


def test_an_unhomed_board_holds_and_refuses_start():
    m = switch_arm()
    rt = R.Runtime(m)
    rt.tick([0, 0])
    assert rt.state == R.HOLD and rt.homed == 0b10
    rt.queue.append(R.Slot([[0], [0]], 10, True))
    assert rt.cmd_start() == R.UNHOMED
    assert rt.cmd_home(0b10, ACTION_SEARCH) == R.NO_HOMING  # the elbow has no search
    assert rt.cmd_home(0b01, ACTION_AT_REST) == R.NO_HOMING  # the shoulder is not a rest joint
    assert rt.cmd_home(0b100, ACTION_SEARCH) == R.NO_HOMING  # no such joint


def test_a_switch_search_latches_the_count_where_the_input_turns_on():
    m = switch_arm()
    f = quantize(m)
    h = homing(m, f)[0]
    rt = R.Runtime(m)
    rt.tick([0, 0])
    assert rt.cmd_home(0b01, ACTION_SEARCH) == R.OK
    # the arm follows the search setpoint (counts of the setpoint), the switch at -50 counts
    # of the power-up frame
    raw = [0, 0]
    for _ in range(2000):
        rt.inputs = [raw[0] <= -50, False]
        rt.tick(raw)
        if rt.state != R.HOMING:
            break
        raw = [round(rt.hold_q8[0] / 256) - rt.offset[0], 0]
    assert rt.state == R.HOLD and rt.fault == R.FAULT_NONE and rt.homed == 0b11
    # the count where the switch read on is the switch's angle
    assert raw[0] + rt.offset[0] == h.position
    assert rt.hold_q8[0] == h.position << 8  # held where it was found
    # the search moved at its step: 50 counts at |step| counts Q8 per tick, + the lag
    assert rt.cmd_start() in (R.OK, R.NOT_AT_START)


def test_a_hard_stop_is_found_by_the_stall():
    m = build_model(_homing(0, method="hard_stop", direction="negative",
                            position_deg=-120.0))
    h = homing(m, quantize(m))[0]
    rt = R.Runtime(m)
    rt.tick([0, 0])
    assert rt.cmd_home(0b01, ACTION_SEARCH) == R.OK
    k = 0
    while k < 1000:
        rt.tick([0, 0])  # against the stop from the start: no motion at all
        k += 1
        if rt.state != R.HOMING:
            break
    assert rt.homed == 0b11 and rt.fault == R.FAULT_NONE
    assert k == h.stall_ticks  # the stall watch counts from the first search tick
    assert rt.offset[0] == h.position
    # the search torque was clamped every tick
    assert abs(rt.last_torque[0]) <= h.torque


def test_a_search_that_finds_nothing_faults_homing_and_stays_unhomed():
    m = switch_arm()
    h = homing(m, quantize(m))[0]
    rt = R.Runtime(m)
    rt.tick([0, 0])
    rt.cmd_home(0b01, ACTION_SEARCH)
    raw = [0, 0]
    for _ in range(h.travel_ticks + 5):
        rt.tick(raw)
        raw = [round(rt.hold_q8[0] / 256) - rt.offset[0], 0]  # free motion, no switch
    assert (rt.state, rt.fault, rt.fault_joint) == (R.FAULT, R.HOMING_FAULT, 0)
    assert rt.homed == 0b10
    rt.cmd_clear_fault()
    rt.tick(raw)
    assert rt.state == R.HOLD and rt.homed == 0b10


def test_stop_ends_a_search_holding_where_the_joint_is():
    m = switch_arm()
    rt = R.Runtime(m)
    rt.tick([0, 0])
    rt.cmd_home(0b01, ACTION_SEARCH)
    _run(rt, 30, [-7, 0])
    assert rt.state == R.HOMING
    rt.cmd_stop()
    rt.tick([-7, 0])
    assert rt.state == R.HOLD and rt.hold_q8[0] == (-7 + rt.offset[0]) << 8 and rt.homed == 0b10


def test_at_rest_restates_the_rest_pose_without_moving_the_arm():
    m = build_model(_homing(1, method="rest", position_deg=30.0))
    f = quantize(m)
    h = homing(m, f)[1]
    rt = R.Runtime(m)
    rt.tick([0, 0])
    assert rt.offset == [0, h.position] and rt.hold_q8[1] == h.position << 8
    # the arm was moved by hand 40 counts while the board held (it fights back; then LIMP)
    duty_before = rt.tick([0, 0])
    assert rt.cmd_home(0b10, ACTION_AT_REST) == R.OK
    duty_after = rt.tick([0, 0])
    assert rt.offset == [0, h.position] and duty_after == duty_before  # nothing moved


def test_the_estop_input_latches_and_blocks_clear_while_pressed():
    m = build_model(set_key(("estop",), {"pin": 11}))
    rt = R.Runtime(m)
    rt.tick([0, 0])
    rt.estop_input = True
    rt.tick([0, 0])
    assert (rt.state, rt.fault) == (R.FAULT, R.ESTOP_INPUT)
    assert rt.cmd_clear_fault() == R.BAD_STATE
    rt.estop_input = False
    assert rt.cmd_clear_fault() == R.OK
    rt.tick([0, 0])
    assert (rt.state, rt.fault) == (R.HOLD, R.FAULT_NONE)
    limp = R.Runtime(build_model(set_key(("estop",), {"pin": 11, "reaction": "limp"})))
    limp.tick([0, 0])
    limp.estop_input = True
    assert limp.tick([0, 0]) == [0, 0] and limp.cut == 0b11


# ----------------------------------------------------------------------------- the host


def test_the_host_names_unhomed_joints_and_the_command(seed_model):
    m = switch_arm()
    text = unhomed_text(m, 0b10, "arm.toml")
    assert "shoulder (homed by its switch)" in text and "`armloop home arm.toml`" in text
    assert unhomed_text(m, 0b11, "arm.toml") is None


def test_a_restart_away_from_rest_loses_the_pose(seed_model):
    r = Restart("/dev/ttyACM0", 6, 0x02, False, 5, 100, None, [30.0, 0.0])
    text = pose_lost_text(seed_model, r, "seed_arm.toml")
    assert "shoulder at 30.00° (rest 0°)" in text and "--at-rest" in text
    at_rest = Restart("/dev/ttyACM0", 6, 0x02, False, 5, 100, None, [0.05, -0.05])
    assert pose_lost_text(seed_model, at_rest, "seed_arm.toml") is None  # within 1.5 counts
    assert pose_lost_text(seed_model, Restart("p", 6, 2, False), "x") is None  # pose unknown


# ----------------------------------------------------------------------------- native board


def _hard_stop_toml(tmp_path):
    text = SEED_ARM.read_text().replace(
        'method = "rest"\nposition_deg = 0.0',
        'method = "hard_stop"\nposition_deg = -120.0\ndirection = "negative"', 1)
    path = tmp_path / "hard_stop_arm.toml"
    path.write_text(text)
    return path


@pytest.mark.native
def test_home_finds_a_hard_stop_then_the_arm_streams(tmp_path, capsys):
    from armloop.host.model.arm import load_model
    path = _hard_stop_toml(tmp_path)
    m = load_model(path)
    native_board.build_board_native(m, sanitize=True)
    with native_board.NativeBoard(m, fast=True, plant="hold", sanitize=True) as board:
        time.sleep(0.3)
        move = ["stream", str(path), "--port", board.port, "--from", "-120,0", "--to",
                "-119,0", "--deg"]
        assert main(move) != 0
        err = capsys.readouterr().err
        assert "does not know the pose of shoulder (homed by its hard stop)" in err
        assert f"`armloop home {path.name}`" in err
        assert main(["home", str(path), "--port", board.port, "--json"]) == 0
        rep = json.loads(capsys.readouterr().out)
        assert rep["joints"] == ["shoulder"] and rep["homed"] == 0b11
        assert rep["pose_deg"][0] == pytest.approx(-120.0, abs=360 / 4096)
        assert main(move) == 0, capsys.readouterr().err


@pytest.mark.native
def test_after_a_restart_away_from_rest_the_host_refuses_until_at_rest(seed_model, capsys):
    native_board.build_board_native(seed_model)
    with native_board.NativeBoard(seed_model, fast=True) as board:
        time.sleep(0.3)
        boot = board.info["boot_id"]
        # the last session on this port saw the arm at (30°, 0°) under another boot
        BoardMemory().remember(board.port, boot ^ 1, 500, 1, pose_deg=[30.0, 0.0])
        move = ["stream", str(SEED_ARM), "--port", board.port, "--from", "0,0", "--to",
                "5,0", "--deg"]
        assert main(move) != 0
        err = capsys.readouterr().err
        assert "shoulder at 30.00° (rest 0°)" in err and "--at-rest" in err
        assert main(move) != 0  # still refused: the mark stays until homed
        assert "has not been homed since" in capsys.readouterr().err
        assert main(["home", str(SEED_ARM), "--port", board.port, "--at-rest"]) == 0
        capsys.readouterr()
        assert main(move) == 0, capsys.readouterr().err
        assert BoardMemory().get(board.port)["pose_deg"][0] == pytest.approx(5.0, abs=0.2)
