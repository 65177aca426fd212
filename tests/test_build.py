"""Boards, pin checks, the runtime header, whole-firmware builds and `armloop build`."""

from __future__ import annotations

import dataclasses
import json

import pytest

from armloop.codegen.arm_generator import generated_arm_dict
from armloop.codegen.firmware_build import (
    NESTED_UART_CYCLES,
    QUEUE_MAX_DEPTH,
    BoardError,
    BudgetError,
    PinConflict,
    board_names,
    build_firmware,
    cpu_budget,
    load_board,
    queue_depth,
    queue_ram,
    render_runtime_header,
    resolve_pins,
    slot_ram,
    tick_cycles_estimate,
)
from armloop.host.app.cli import main
from armloop.host.model.arm import Pins, load_model, model_from_dict
from armloop.host.model.errors import ModelError
from armloop.host.model.generator import toml_text
from tests.support import SEED_ARM


@pytest.fixture(scope="module")
def seed():
    return load_model(SEED_ARM)


def _wired(model, *pins: Pins):
    joints = tuple(dataclasses.replace(j, pins=p) for j, p in zip(model.joints, pins,
                                                                   strict=True))
    return dataclasses.replace(model, joints=joints)


def _raw(pins: dict) -> dict:
    """A one-joint description with the given [joint.pins] table."""
    return {"name": "t", "control": {"rate_hz": 200.0}, "joint": [{
        "name": "a", "link": {"length": 0.2, "mass": 0.1},
        "limits": {"position_min_deg": -90.0, "position_max_deg": 90.0, "v_max": 1.0,
                   "a_max": 2.0, "j_max": 10.0},
        "drive": {"inertia": 0.02, "torque_limit": 8.0},
        "encoder": {"kind": "quadrature", "bits": 12},
        "gains": {"kp": 20.0}, "pins": pins}]}


def test_boards():
    assert board_names() == ["mega", "nano", "uno"]
    uno, nano, mega = (load_board(b) for b in ("uno", "nano", "mega"))
    assert (uno.mcu, uno.flash, uno.ram) == ("atmega328p", 32256, 2048)
    assert nano.pin("A7", "x").adc == 7 and nano.pin("A7", "x").port is None
    assert mega.mcu == "atmega2560" and mega.pin("A15", "x").adc == 15
    # every PWM pin of a usable timer, per board
    assert sorted(p.number for p in uno.pins.values()
                  if p.pwm and int(p.pwm[2]) in uno.pwm_timers) == [3, 5, 6, 11]
    assert len([p for p in mega.pins.values() if p.pwm and p.pwm[2] != "1"]) == 13
    with pytest.raises(BoardError, match="unknown board 'due': choose one of mega, nano, uno"):
        load_board("due")


def test_model_pin_table_is_validated():
    m = model_from_dict(_raw({"encoder_a": 2, "encoder_b": "d4", "pwm": 5, "dir": "A0"}))
    assert m.joints[0].pins == Pins(encoder_a=2, encoder_b="D4", pwm=5, dir="A0")
    cases = [
        ({"encoder_a": 2}, "pins.encoder_b: a quadrature encoder needs both"),
        ({"pwm": 5}, "pins.dir: the H-bridge needs both"),
        ({"analog": "A0"}, "pins.analog: a quadrature encoder has no analog pin"),
        ({"encoder_a": 2, "encoder_b": 2}, "pins.encoder_b: pin 2 is already"),
        ({"pwm": 5, "dir": "D5"}, "pins.dir: pin D5 is already"),
        ({"pwm": 5.0, "dir": 7}, "pins.pwm: must be a pin number"),
        ({"pwm": "X1", "dir": 7}, "pins.pwm: must be a pin name"),
        ({"pwm": 5, "dir": 7, "brake": 8}, "pins.brake: unknown key"),
    ]
    for pins, message in cases:
        with pytest.raises(ModelError, match=message):
            model_from_dict(_raw(pins))


def test_pin_conflicts_name_the_pins(seed):
    uno = load_board("uno")
    j0 = seed.joints[0].pins
    cases = [
        (Pins(encoder_a=0, encoder_b=4, pwm=5, dir=7), "pin 0 \\(PD0\\) is the uno's UART RX"),
        (Pins(encoder_a=2, encoder_b=4, pwm=9, dir=7),
         "pin 9 \\(PB1\\) is OC1A of Timer1, the control timer"),
        (Pins(encoder_a=2, encoder_b=4, pwm=4, dir=7),
         "pin 4 \\(PD4\\) is already joint 'shoulder' pins.encoder_b"),
        (Pins(encoder_a=2, encoder_b=4, pwm=12, dir=7),
         "pin 12 \\(PB4\\) has no PWM output; on the uno use one of 3, 5, 6, 11"),
        (Pins(encoder_a=2, encoder_b=12, pwm=5, dir=7),
         "encoder pin 2 \\(PD2\\) and pin 12 \\(PB4\\) are on different ports"),
        (Pins(encoder_a=2, encoder_b=4, pwm=5, dir=40), "the uno has no pin 40"),
    ]
    for pins, message in cases:
        with pytest.raises(PinConflict, match=message):
            resolve_pins(_wired(seed, pins, seed.joints[1].pins), uno)
    # "A0" and 14 are the same pin on an Uno
    with pytest.raises(PinConflict, match="pin A0 \\(PC0\\) is already joint 'shoulder'"):
        resolve_pins(_wired(seed, dataclasses.replace(j0, dir=14), seed.joints[1].pins), uno)
    # the Uno wiring does not fit a Mega: pin 2 there has no pin-change interrupt
    with pytest.raises(PinConflict, match="pin 2 \\(PE4\\) has no pin-change interrupt"):
        resolve_pins(seed, load_board("mega"))
    nano = load_board("nano")
    pot = _wired(seed, j0, Pins(analog="A7", pwm=6, dir=8))
    pot = dataclasses.replace(pot, joints=(pot.joints[0], dataclasses.replace(
        pot.joints[1], encoder=dataclasses.replace(pot.joints[1].encoder, kind="potentiometer"))))
    assert resolve_pins(pot, nano)[1].analog.adc == 7
    with pytest.raises(PinConflict, match="the uno has no pin A7"):
        resolve_pins(pot, uno)


def test_runtime_header(seed):
    h = render_runtime_header(seed, load_board("uno"))
    assert seed.model_hash() in h
    # shoulder on PD2/PD4 (PCINT2), elbow on PC0/PC1 (PCINT1)
    assert "#define RT_PCINT2_DECODE(X) X(0, PIND, 2, 4)" in h
    assert "#define RT_PCINT1_DECODE(X) X(1, PINC, 0, 1)" in h
    assert "#define RT_PCICR_BITS 0x06" in h
    assert "HAL_DRIVE((d)[0], OCR0B, PORTD, 7);" in h and "HAL_DRIVE((d)[1], OCR0A, PORTB, 0);" in h
    # Timer0 in phase-correct 8-bit PWM without prescaler, both channels
    assert "TCCR0A = _BV(WGM00) | _BV(COM0A1) | _BV(COM0B1); TCCR0B = _BV(CS00);" in h
    # limits: -120 deg of 4096/turn in Q8 is ceil(-1365.33 * 256)
    assert "(q)[0] < -349525L" in h
    # a_max 2 rad/s^2 at 200 Hz in counts/tick^2 Q40
    assert f"{round(2.0 * 4096 / (2 * 3.141592653589793) * 2**40 / 200**2)}LL" in h
    # widths of D1..D5: twice v_max is 6.5 counts/tick (5 bytes of Q40 hold < 2**-1, 6 bytes
    # < 2**7), twice a_max 0.065 counts/tick^2 (4 bytes hold < 2**-9)
    assert [f"#define RT_FD_BYTES_{k} {w}" in h for k, w in enumerate((6, 5, 5, 5, 5), 1)] == [
        True] * 5


@pytest.mark.avr
def test_queue_depth_is_the_most_slots_the_measured_ram_leaves():
    """The depth comes from the firmware's static RAM (avr-size of a one-slot build) and
    the board's stack reserve: the build with that depth fits, one slot more would not
    (below the cap), and the prediction is the built firmware's RAM to the byte."""
    from armloop.hil.runtime_sim import bench_model

    uno, mega = load_board("uno"), load_board("mega")
    assert [queue_depth(bench_model(n), uno) for n in (1, 2, 3, 4)] == [12, 5, 2, 1]
    assert queue_depth(bench_model(6), mega) == QUEUE_MAX_DEPTH
    for n, board in ((3, uno), (4, uno), (2, mega)):
        model = bench_model(n)
        q = queue_ram(model, board)
        fw = build_firmware(model, board)
        assert fw.queue_depth == q.depth and fw.ram == q.ram <= board.ram_budget
        assert q.per_slot == slot_ram(n) == n * 49 + 8
        assert q.depth == QUEUE_MAX_DEPTH or q.ram + q.per_slot > board.ram_budget
    # six joints leave no room on the Uno even for one slot: the build refuses (below)
    assert queue_ram(bench_model(6), uno).one_slot_ram > uno.ram_budget


@pytest.mark.avr
@pytest.mark.parametrize("board", ["uno", "nano"])
def test_build_seed(seed, board, tmp_path):
    fw = build_firmware(seed, board, tmp_path / "out")
    assert fw.elf.exists() and fw.hex.read_text().startswith(":")
    for name in ("armloop_model.h", "armloop_control.c", "armloop_runtime.h", "trig_table.inc"):
        assert (tmp_path / "out" / name).exists()
    assert 0 < fw.flash <= fw.flash_budget and 0 < fw.ram <= fw.ram_budget


@pytest.mark.avr
def test_build_mega_and_six_joints_refused_on_an_uno():
    from armloop.hil.runtime_sim import bench_model

    m = bench_model(6)
    wires = [(10, 50, 2, 22), (11, 51, 3, 23), (12, 52, 5, 24), (13, 53, 6, 25),
             ("A8", "A9", 7, 26), ("A10", "A11", 44, 27)]
    mega = _wired(m, *(Pins(encoder_a=a, encoder_b=b, pwm=p, dir=d) for a, b, p, d in wires))
    fw = build_firmware(mega, "mega")
    assert fw.ram <= fw.ram_budget and fw.queue_depth == QUEUE_MAX_DEPTH
    # With the link layer, six joints' state and one piece slot no longer fit the Uno's
    # RAM (and it has only four PWM pins): refused with a message that names the fix.
    with pytest.raises(BudgetError, match="does not fit the uno: static RAM .* bigger board"):
        build_firmware(m, "uno")


@pytest.mark.avr
def test_over_budget_is_refused(seed):
    tiny = dataclasses.replace(load_board("uno"), flash=4000, name="tiny")
    with pytest.raises(BudgetError, match="does not fit the tiny: flash \\d+ bytes > 4000"):
        build_firmware(seed, tiny)


@pytest.mark.simavr  # it measures the ISR on the emulated chip
def test_cli_build(tmp_path, capsys):
    out = tmp_path / "fw"
    rc = main(["build", "examples/seed_arm.toml", "--board", "uno", "--out", str(out),
               "--json"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert r["board"] == "uno" and r["flash_bytes"] <= r["flash_budget"]
    assert r["isr_check"]["forbidden"] == [] and r["isr_check"]["allocators"] == []
    assert r["isr"]["overruns"] == 0 and r["isr"]["worst_cycles"] < r["isr"]["tick_cycles"]
    assert (out / "armloop.hex").exists()
    rc = main(["build", "examples/seed_arm.toml", "--board", "mega", "--no-measure"])
    assert rc == 2
    assert "no pin-change interrupt" in capsys.readouterr().err
    assert main(["build", "examples/seed_arm.toml", "--board", "due"]) == 2
    assert "unknown board 'due'" in capsys.readouterr().err


def test_a_rate_the_tick_cannot_keep_is_refused_before_compiling(tmp_path, capsys):
    """Six joints at 2 kHz: the tick (estimated from the measured figures, the link's
    interrupts included) takes more than 80 % of the period; `armloop build` refuses it
    with the highest rate that fits, and writes nothing."""
    data, _ = generated_arm_dict(3, joints=6, board="mega")
    data["control"]["rate_hz"] = 2000.0
    arm = tmp_path / "arm.toml"
    arm.write_text(toml_text(data))
    out = tmp_path / "fw"
    rc = main(["build", str(arm), "--board", "mega", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    cycles = tick_cycles_estimate(6)
    assert (f"the control tick of 6 joints on the mega takes about {cycles} cycles" in err
            and f"lower control.rate_hz to {16e6 * 0.8 / cycles:.0f} Hz or less" in err), err
    assert not out.exists()


def test_the_cpu_budget_counts_the_link_on_a_measured_tick():
    board = load_board("uno")
    m = model_from_dict(dict(generated_arm_dict(5, joints=2, board="uno")[0],
                             control={"rate_hz": 1000.0}), "t")
    b = cpu_budget(m, board, measured_worst=3000)
    assert b["tick_cycles"] == 3000 + NESTED_UART_CYCLES and b["period_cycles"] == 16000
    assert b["source"] == "measured on simavr"
    # one cycle over 80 % of the period: refused
    with pytest.raises(BudgetError, match="more than the 80% the main loop leaves room for"):
        cpu_budget(m, board, measured_worst=int(0.8 * 16000) - NESTED_UART_CYCLES + 1)
    assert cpu_budget(m, board, measured_worst=int(0.8 * 16000) - NESTED_UART_CYCLES)
