"""The simavr rig: it builds, runs an ELF with its UART on a pty read through pyserial,
reports crashes and hangs as failures, and measures the tick's cycles and jitter."""

from __future__ import annotations

from pathlib import Path

import pytest
import serial

from armloop.hil.rig_build import (
    OPTIBOOT_DIR,
    BootloaderError,
    build_rig,
    build_test_firmware,
    check_bootloader,
    hex_ranges,
    optiboot_hex,
)
from armloop.hil.simavr_rig import RigFailure, RigOptions, SimavrRig, run_elf

TICK = 16_000  # testfw: Timer1 CTC, OCR1A 1999, prescaler 8
TIMEOUT = 120.0  # generous: a loaded 2-core machine


@pytest.mark.simavr
def test_rig_builds_and_is_cached():
    rig = build_rig()
    assert rig.is_file() and rig.stat().st_mode & 0o111
    assert build_rig() == rig


@pytest.mark.simavr
def test_banner_and_echo_through_pyserial_on_the_pty():
    fw = build_test_firmware(["BANNER=\"rig-banner\""], "banner")
    # held in reset until the port is open, so the banner cannot be flushed away
    with SimavrRig(fw.elf, hold=True) as rig:
        assert rig.pty.startswith("/dev/pts/")
        with serial.Serial(rig.pty, 250000, timeout=TIMEOUT) as port:
            rig.reset()
            assert port.readline() == b"rig-banner mcusr=02\n"  # EXTRF: an external reset
            port.write(b"hello")
            assert port.read(5) == b"HELLO"
        report = rig.quit()
    assert report.ok and report.status == "ok"
    assert report.resets["external"] == 1


@pytest.mark.simavr
def test_reset_on_open_resets_the_chip_like_the_uno():
    fw = build_test_firmware(["BANNER=\"open\""], "open")
    with SimavrRig(fw.elf, reset_on_open=True, hold=False) as rig:
        with serial.Serial(rig.pty, 250000, timeout=TIMEOUT):
            ev = rig.wait_event("reset", TIMEOUT)
        assert ev is not None and ev["cause"] == "port-opened"
        assert ev["mcusr"] & 0x02
        rig.quit()


@pytest.mark.simavr
def test_a_crashing_firmware_is_a_failure():
    fw = build_test_firmware(["CRASH"], "crash")
    report = run_elf(fw.elf, TIMEOUT)
    assert report.status == "crash" and report.rc == 4 and not report.ok
    with SimavrRig(fw.elf) as rig, pytest.raises(RigFailure, match="crashed at pc"):
        rig.wait_event("never", TIMEOUT)


@pytest.mark.simavr
def test_a_hanging_firmware_is_a_failure():
    fw = build_test_firmware(["TICK", "HANG"], "hang")
    report = run_elf(fw.elf, TIMEOUT, hang_periods=20)
    assert report.status == "hang" and report.rc == 5
    assert "no tick for 20 periods" in report.reason
    assert report.tick["count"] == 20  # the firmware stops after 20 ticks
    assert report.tick["period"] == TICK
    # the same hang seen without the tick: one instruction, interrupts off
    stuck = run_elf(fw.elf, TIMEOUT, stall_cycles=100_000)
    assert stuck.status == "hang" and "stuck at one instruction" in stuck.reason


@pytest.mark.simavr
def test_no_first_tick_is_a_hang():
    fw = build_test_firmware([], "notick")
    report = run_elf(fw.elf, TIMEOUT, first_tick_cycles=10 * TICK)
    assert report.status == "hang" and "no first tick" in report.reason
    assert report.cycles >= 10 * TICK


@pytest.mark.simavr
def test_tick_cycles_and_jitter_are_reported():
    fw = build_test_firmware(["TICK", "EXIT_AFTER=200"], "tick200")
    report = run_elf(fw.elf, TIMEOUT, hang_periods=20)
    assert report.status == "done" and report.ok
    t = report.tick
    # the 200th tick ends the run inside the ISR: 200 starts, 199 complete spans
    assert report.spans[1]["count"] == 199 == t["count"]
    assert t["period"] == TICK and t["skipped_periods"] == 0
    assert t["worst_cycles"] == report.spans[1]["max"] > 0
    assert t["budget_share"] == pytest.approx(t["worst_cycles"] / TICK, abs=1e-4)
    # the main loop masks interrupts for 0..31 nops: the ISR starts late by a varying amount
    assert 0 < t["latency_min"] < t["latency_max"] < 400
    assert t["interval_min"] < TICK < t["interval_max"]
    assert t["jitter_pp"] == t["start_dev_max"] - t["start_dev_min"] > 0
    assert t["jitter_pp"] <= t["latency_max"] - t["latency_min"]
    # emulated time: 200 periods from the first compare match
    assert report.cycles == pytest.approx(200 * TICK, rel=0.01)


@pytest.mark.simavr
def test_stats_while_running_and_pacing_switch():
    fw = build_test_firmware(["TICK"], "tick")
    with SimavrRig(fw.elf, hang_periods=20) as rig:
        rig.send("pace realtime")
        assert rig.wait_event("pace", TIMEOUT)["realtime"] is True
        rig.send("pace free")
        assert rig.wait_event("pace", TIMEOUT)["realtime"] is False
        first = rig.stats()
        second = rig.stats()
        assert second["cycles"] >= first["cycles"]
        assert second["tick"]["period"] in (0, TICK)
        rig.send("no-such-command")
        assert rig.wait_event("error", TIMEOUT)["command"] == "no-such-command"
        assert rig.quit().ok


@pytest.mark.simavr
def test_the_rig_refuses_bad_arguments():
    import subprocess

    proc = subprocess.run([str(build_rig()), "--elf"], capture_output=True, text=True,
                          timeout=TIMEOUT)
    assert proc.returncode == 2 and "usage" in proc.stderr


# ----------------------------------------------------------------------------- Optiboot


def test_debians_optiboot_hex_does_not_fit_the_boot_section():
    shipped = OPTIBOOT_DIR / "optiboot_atmega328.hex"
    if not shipped.exists():
        pytest.skip("arduino-core-avr is not installed")
    ranges = hex_ranges(shipped)
    assert ranges[0][0] == 0x7E00 and ranges[-1][1] > 0x8000  # runs past the 32 KiB flash
    with pytest.raises(BootloaderError, match="outside the Uno's 512-byte boot section"):
        check_bootloader(shipped)


@pytest.mark.simavr
def test_optiboot_built_from_source_fits(tmp_path: Path):
    hexf = optiboot_hex()
    check_bootloader(hexf)
    ranges = hex_ranges(hexf)
    assert ranges[0][0] == 0x7E00 and ranges[-1] == (0x7FFE, 0x8000)  # code + version word
    assert sum(b - a for a, b in ranges) <= 512


def test_hex_ranges_known_case(tmp_path: Path):
    f = tmp_path / "x.hex"
    # 2 bytes at 0x0010, 1 byte at 0x0012 (merged), an extended segment, 1 byte at 0x10000
    f.write_text(":020010000102EB\n:0100120003EA\n:020000021000EC\n:0100000004FB\n"
                 ":00000001FF\n")
    assert hex_ranges(f) == [(0x10, 0x13), (0x10000, 0x10001)]


def test_rig_options_argv():
    opts = RigOptions(realtime=True, hang_periods=5, joints=("pwm=OC0B,dir=D7,enc=D2:D4",))
    assert opts.argv() == ["--realtime", "--hang-periods", "5", "--joint",
                           "pwm=OC0B,dir=D7,enc=D2:D4"]
    stim = RigOptions(adc={2: 3129}, quad=[("D", 2, 4, -37, 1500, 60_000)], peek=[0x47])
    assert stim.argv() == ["--adc", "2:3129", "--quad", "D:2:4:-37:1500:60000",
                           "--peek", "71"]


# ----------------------------------------------------------------------------- stimulus
# testfw.c -DSTIM reads the stimulus back: ADC channels 3 and 5 over UART, quadrature on
# PD2/PD4 and PC0/PC1 decoded by pin-change interrupts into stim_count[], span 3 between
# port D edges, OCR0A = 0xA5.


def _stim_firmware(exit_at: int | None = None):
    from armloop.hil.session import elf_symbols

    defines = ["STIM"] + ([f"STIM_EXIT={exit_at}"] if exit_at is not None else [])
    fw = build_test_firmware(defines, "stim" if exit_at is None else f"stim-exit{exit_at}")
    syms = elf_symbols(fw.elf)
    return fw, {name: syms[(None, name)][0]
                for name in ("stim_count", "stim_errors", "stim_rest")}


def _s16(lo: int, hi: int) -> int:
    v = lo | hi << 8
    return v - (1 << 16) if v >> 15 else v


@pytest.mark.simavr
def test_adc_option_holds_channels_at_a_voltage(tmp_path: Path):
    fw, _ = _stim_firmware()
    log = tmp_path / "uart.bin"
    report = run_elf(fw.elf, TIMEOUT, max_cycles=200_000, uart_log=log,
                     adc={3: 3129, 5: 1000})
    assert report.status == "ok" and report.reason == "max cycles"
    # simavr converts mV x 1023 / AVcc (5000 mV), truncated: 640.2 -> 640, 204.6 -> 204
    assert log.read_bytes() == b"testfw mcusr=01\nadc=640 204\n"


@pytest.mark.simavr
def test_quad_option_steps_at_its_period_from_its_first_cycle():
    """100 steps forward, one every 1000 cycles from cycle 50000: the firmware counts
    them all, the edges are evenly spaced, and the 100th lands at 50000 + 99 x 1000."""
    fw, at = _stim_firmware(exit_at=100)
    c = at["stim_count"]
    report = run_elf(fw.elf, TIMEOUT, max_cycles=1_000_000,
                     quad=[("D", 2, 4, 100, 1000, 50_000)],
                     peek=[c, c + 1, at["stim_errors"], at["stim_rest"]])
    assert report.status == "done" and report.raw["exit_code"] == 0
    p = report.peeks
    assert _s16(p[c], p[c + 1]) == 100 and p[at["stim_errors"]] == 0
    assert p[at["stim_rest"]] == 0x14  # PD2 and PD4 rest high before the first step
    # the GPIOR2 write comes from the interrupt of the 100th edge: its latency only
    latency = report.cycles - (50_000 + 99 * 1000)
    assert 0 < latency < 300
    span = report.spans[3]  # from one edge's interrupt to the next (markers 2 cycles apart)
    assert span["count"] == 99 and span["min"] == span["max"]
    assert abs(span["min"] - 1000) <= 4


@pytest.mark.simavr
def test_quad_option_both_directions_on_two_ports():
    fw, at = _stim_firmware()
    c = at["stim_count"]
    report = run_elf(fw.elf, TIMEOUT, max_cycles=400_000,
                     quad=[("D", 2, 4, 100, 1000, 50_000), ("C", 0, 1, -37, 1500, 60_000)],
                     peek=[c, c + 1, c + 2, c + 3, at["stim_errors"], at["stim_rest"]])
    p = report.peeks
    assert (_s16(p[c], p[c + 1]), _s16(p[c + 2], p[c + 3])) == (100, -37)
    assert p[at["stim_errors"]] == 0 and p[at["stim_rest"]] == 0x17


@pytest.mark.simavr
def test_peek_option_reports_data_space_bytes_at_the_end():
    fw, _ = _stim_firmware()
    OCR0A, PORTB = 0x47, 0x25
    report = run_elf(fw.elf, TIMEOUT, max_cycles=100_000, peek=[OCR0A, PORTB])
    assert report.raw["peek"] == {"71": 0xA5, "37": 0}
    assert report.peeks == {OCR0A: 0xA5, PORTB: 0}


@pytest.mark.parametrize("args", [
    ["--quad", "D:2:4:10:100:0", "--joint", "pwm=OC0B,dir=D7,enc=D2:D5"],  # D2 twice
    ["--quad", "D:2:4:10:100:0", "--quad", "D:3:4:10:100:0"],
    ["--adc", "2:1000", "--joint", "pwm=OC0B,dir=D7,pot=2"],
    ["--quad", "E:0:1:10:100:0"], ["--quad", "D:2:2:10:100:0"], ["--quad", "D:2:4:10:0:0"],
    ["--adc", "8:100"], ["--peek", "0x900"], ["--peek", "x"],
])
@pytest.mark.simavr
def test_the_rig_refuses_bad_stimulus(args):
    import subprocess

    fw, _ = _stim_firmware()
    proc = subprocess.run([str(build_rig()), "--elf", str(fw.elf), "--max-cycles", "1000", *args],
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=TIMEOUT)
    assert proc.returncode == 2, proc.stderr
    assert "rig:" in proc.stderr


# ----------------------------------------------------------------------------- the pins


@pytest.mark.simavr
def test_real_runtime_at_the_pins_pushes_back_against_a_displacement():
    """The seed arm's firmware in lockstep: the rig reads its PWM/direction pins and
    drives its encoders; moved off its held pose, each joint is driven back."""
    from armloop.codegen import firmware_build as fb
    from armloop.host.model.arm import load_model
    from tests.support import SEED_ARM

    fw = fb.build_firmware(load_model(SEED_ARM), "uno")
    # the seed arm's wiring on the Uno (examples/seed_arm.toml, firmware/boards/uno.toml)
    joints = ("pwm=OC0B,dir=D7,enc=D2:D4", "pwm=OC0A,dir=B0,enc=C0:C1")
    with SimavrRig(fw.elf, hang_periods=50, joints=joints, lockstep=True) as rig:
        held = moved = None
        for k in range(40):
            ev = rig.wait_event("io", TIMEOUT)
            assert ev["n"] == k and all(ev["on"])
            if k == 19:
                held = ev["duty"]
            if k == 39:
                moved = ev["duty"]
            step = 0 if k < 20 else 200  # counts: joint 0 forward, joint 1 backward
            rig.send(f"sensors {step} {-step}")
        report = rig.quit()
    assert report.ok and report.tick["count"] >= 40
    # at rest only the gravity feed-forward drives (both up: direction pins high)
    assert held[0] > 0 and held[1] > 0
    # displaced, proportional action reverses joint 0 and raises joint 1
    assert moved[0] < 0 < held[1] < moved[1]
