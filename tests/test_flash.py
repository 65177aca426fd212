"""Flashing through Optiboot with avrdude: the emulated Uno takes avrdude over its pty,
avrdude verifies, the program runs after the bootloader and survives a rig restart;
``armloop flash`` end to end. A real port is tried only when one is named."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import serial

from armloop.hil.flash import FlashError, avrdude_command, flash_emulated, flash_port
from armloop.hil.rig_build import build_test_firmware
from armloop.hil.simavr_rig import RigOptions, SimavrRig
from armloop.host.app.cli import main
from tests.support import SEED_ARM

TIMEOUT = 120.0


def _hex_bytes(path: Path) -> int:
    n = 0
    for line in path.read_text().splitlines():
        if line.startswith(":") and line[7:9] == "00":
            n += int(line[1:3], 16)
    return n


def _banner(flash: Path) -> bytes:
    """Boot the emulated Uno from ``flash`` and read the first line its program prints."""
    # powered up when the port opens (no output from before); Optiboot waits 1 s as on a Uno
    opts = RigOptions(reset_on_open=True, realtime=True, hold=True)
    with SimavrRig(board=True, flash_file=flash, options=opts) as rig:
        with serial.Serial(rig.pty, 250000, timeout=TIMEOUT) as port:
            # opening the port resets into Optiboot; it times out into the program
            line = port.readline()
        rig.quit()
    return line


@pytest.mark.simavr
def test_flash_the_emulated_uno_verify_and_persist(tmp_path: Path):
    flash = tmp_path / "uno.bin"
    first = build_test_firmware(["BANNER=\"first\""], "flash-first")
    res = flash_emulated(first.hex, flash)
    assert res.emulated and res.verified
    assert res.bytes_written == res.bytes_verified == _hex_bytes(first.hex)
    assert flash.stat().st_size == 32768
    image = flash.read_bytes()
    # the application at 0, erased flash above it, Optiboot at 0x7E00
    elf_hex = first.hex.read_text()
    assert image[:4] == bytes.fromhex(elf_hex.splitlines()[0][9:17])
    assert image[0x4000:0x4100] == b"\xff" * 256
    assert image[0x7E00:0x7E02] != b"\xff\xff"

    # a new rig process boots what is in the file: Optiboot hands over to the program
    # (Optiboot clears MCUSR before it does)
    assert _banner(flash) == b"first mcusr=00\n"

    # flashing again replaces it
    second = build_test_firmware(["BANNER=\"second\""], "flash-second")
    assert flash_emulated(second.hex, flash).verified
    assert _banner(flash) == b"second mcusr=00\n"


def test_flash_refuses_a_missing_or_bad_hex(tmp_path: Path):
    with pytest.raises(FlashError, match="no such hex file"):
        flash_emulated(tmp_path / "none.hex", tmp_path / "f.bin")
    bad = tmp_path / "bad.hex"
    bad.write_text("not a hex file\n")
    with pytest.raises(FlashError, match="not an Intel hex"):
        flash_emulated(bad, tmp_path / "f.bin")


@pytest.mark.simavr  # avrdude comes with this tier
def test_avrdude_command_for_an_uno(tmp_path: Path):
    cmd = avrdude_command(tmp_path / "a.hex", "/dev/ttyACM0")
    assert cmd[1:] == ["-c", "arduino", "-p", "m328p", "-b", "115200", "-P", "/dev/ttyACM0",
                       "-U", f"flash:w:{tmp_path / 'a.hex'}:i"]
    assert "-V" in avrdude_command("a.hex", "p", verify=False)


@pytest.mark.simavr
def test_cli_flash_hex_to_the_emulated_uno(tmp_path: Path, capsys):
    fw = build_test_firmware(["BANNER=\"cli\""], "flash-cli")
    flash = tmp_path / "uno.bin"
    code = main(["flash", str(SEED_ARM), "--hex", str(fw.hex), "--flash-file", str(flash),
                 "--json"])
    out = capsys.readouterr().out
    assert code == 0
    info = json.loads(out)
    assert info["verified"] and info["emulated"] and not info["built"]
    assert info["bytes_written"] == _hex_bytes(fw.hex)
    assert _banner(flash) == b"cli mcusr=00\n"


@pytest.mark.simavr
def test_cli_flash_builds_the_firmware_and_it_runs(tmp_path: Path, capsys):
    flash = tmp_path / "uno.bin"
    code = main(["flash", str(SEED_ARM), "--flash-file", str(flash), "--json"])
    info = json.loads(capsys.readouterr().out)
    assert code == 0 and info["built"] and info["verified"]
    assert info["bytes_written"] == info["flash_bytes"]
    # the flashed runtime ticks on the emulated board: Timer1 at the model's rate
    with SimavrRig(board=True, flash_file=flash, options=RigOptions(hang_periods=50)) as rig:
        while True:
            st = rig.stats()
            if st["tick"]["count"] >= 20:
                break
        report = rig.quit()
    assert report.ok and report.resets["watchdog"] == 0
    assert report.tick["period"] > 0 and report.tick["skipped_periods"] == 0
    assert 0 < report.tick["worst_cycles"] < report.tick["period"]


def test_cli_flash_errors_are_clean(tmp_path: Path, capsys):
    code = main(["flash", str(SEED_ARM), "--hex", str(tmp_path / "none.hex"),
                 "--flash-file", str(tmp_path / "f.bin")])
    assert code == 2
    assert "--hex" in (err := capsys.readouterr().err) and "no such file" in err
    (tmp_path / "x.hex").write_text(":00000001FF\n")
    code = main(["flash", str(SEED_ARM), "--board", "mega", "--hex", str(tmp_path / "x.hex"),
                 "--flash-file", str(tmp_path / "mega.hex")])
    assert code == 2
    assert "holds no data" in (err := capsys.readouterr().err) and "Traceback" not in err
    assert not (tmp_path / "mega.hex").exists()


@pytest.mark.board
@pytest.mark.avr
def test_flash_a_real_uno():
    fw = build_test_firmware(["BANNER=\"real\""], "flash-real")
    res = flash_port(fw.hex, os.environ["ARMLOOP_TEST_PORT"])
    assert res.verified and not res.emulated
