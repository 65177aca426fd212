"""The simavr rig: it builds, runs an ELF with its UART on a pty read through pyserial,
reports crashes and hangs as failures, and measures the tick's cycles and jitter."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from codegen.build import SIMAVR_INCLUDE
from hil.rig_build import (
    OPTIBOOT_DIR,
    BootloaderError,
    build_rig,
    build_test_firmware,
    check_bootloader,
    hex_ranges,
    optiboot_hex,
)
from hil.simavr_rig import RigFailure, RigOptions, SimavrRig, run_elf

serial = pytest.importorskip("serial")

pytestmark = pytest.mark.skipif(
    not ((SIMAVR_INCLUDE / "sim_avr.h").exists() and shutil.which("gcc")
         and shutil.which("avr-gcc")),
    reason="needs libsimavr-dev (headers in /usr/include/simavr), gcc and gcc-avr")

TICK = 16_000  # testfw: Timer1 CTC, OCR1A 1999, prescaler 8
TIMEOUT = 120.0  # generous: a loaded 2-core machine


def test_rig_builds_and_is_cached():
    rig = build_rig()
    assert rig.is_file() and rig.stat().st_mode & 0o111
    assert build_rig() == rig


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


def test_reset_on_open_resets_the_chip_like_the_uno():
    fw = build_test_firmware(["BANNER=\"open\""], "open")
    with SimavrRig(fw.elf, reset_on_open=True, hold=False) as rig:
        with serial.Serial(rig.pty, 250000, timeout=TIMEOUT):
            ev = rig.wait_event("reset", TIMEOUT)
        assert ev is not None and ev["cause"] == "port-opened"
        assert ev["mcusr"] & 0x02
        rig.quit()


def test_a_crashing_firmware_is_a_failure():
    fw = build_test_firmware(["CRASH"], "crash")
    report = run_elf(fw.elf, TIMEOUT)
    assert report.status == "crash" and report.rc == 4 and not report.ok
    with SimavrRig(fw.elf) as rig, pytest.raises(RigFailure, match="crashed at pc"):
        rig.wait_event("never", TIMEOUT)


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


def test_no_first_tick_is_a_hang():
    fw = build_test_firmware([], "notick")
    report = run_elf(fw.elf, TIMEOUT, first_tick_cycles=10 * TICK)
    assert report.status == "hang" and "no first tick" in report.reason
    assert report.cycles >= 10 * TICK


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


def test_optiboot_built_from_source_fits(tmp_path: Path):
    if not (OPTIBOOT_DIR / "optiboot.c").exists():
        pytest.skip("arduino-core-avr (Optiboot source) is not installed")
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


# ----------------------------------------------------------------------------- the pins


def test_real_runtime_at_the_pins_pushes_back_against_a_displacement():
    """The seed arm's firmware in lockstep: the rig reads its PWM/direction pins and
    drives its encoders; moved off its held pose, each joint is driven back."""
    fb = pytest.importorskip("codegen.firmware_build")
    from host.model import load_model
    from tests.conftest import SEED_ARM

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
