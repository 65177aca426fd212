"""Opening the board's port (host/link/port.py): one process at a time, the holder named,
and the DTR handling of --no-reset. Real ptys; the CLI case runs `armloop monitor` in a
second process against the native board."""

from __future__ import annotations

import os
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

from armloop.hil.rig_build import build_test_firmware
from armloop.hil.simavr_rig import SimavrRig
from armloop.hil.targets import native_board
from armloop.host.app.cli import main
from armloop.host.link import port as port_mod
from armloop.host.link.messages import BAUD
from armloop.host.link.port import PortInUseError, open_port, port_holders
from armloop.host.link.session import POLL_S
from tests.support import raw_pty

ARMLOOP = Path(sys.executable).with_name("armloop")


@pytest.fixture
def pty():
    m, s, name = raw_pty()
    yield name, s
    os.close(m)
    os.close(s)


def test_a_second_open_is_refused_naming_the_holder(pty):
    name, _ = pty
    first = open_port(name, BAUD, POLL_S)
    try:
        with pytest.raises(PortInUseError) as exc:
            open_port(name, BAUD, POLL_S)
        me = os.getpid()
        assert str(exc.value).startswith(f"{name} is in use by PID {me} (")
        assert "pyserial" not in str(exc.value) and "Errno" not in str(exc.value)
        holder = exc.value.holders[0]
        assert holder.pid == me and holder.locked
    finally:
        first.close()
    open_port(name, BAUD, POLL_S).close()  # free again once closed


def test_a_symlink_to_the_port_is_the_same_port(pty, tmp_path):
    name, _ = pty
    link = tmp_path / "ttyARM"
    link.symlink_to(name)
    first = open_port(str(link), BAUD, POLL_S)
    try:
        with pytest.raises(PortInUseError, match=f"^{name} is in use by PID {os.getpid()}"):
            open_port(name, BAUD, POLL_S)
        with pytest.raises(PortInUseError, match=f"^{link} is in use by PID {os.getpid()}"):
            open_port(str(link), BAUD, POLL_S)
    finally:
        first.close()


def test_the_lock_itself_refuses_when_the_early_look_misses_it(pty, monkeypatch):
    # Between the look at /proc/locks and the open another process may take the port:
    # the flock at open refuses it then, with the same message.
    name, _ = pty
    first = open_port(name, BAUD, POLL_S)
    monkeypatch.setattr(port_mod, "check_free", lambda port: None)
    try:
        with pytest.raises(PortInUseError, match=f"^{name} is in use by PID {os.getpid()}"):
            open_port(name, BAUD, POLL_S)
    finally:
        first.close()


def test_holders_lists_every_process_with_the_device_open_lock_first(pty):
    name, _ = pty  # this process holds the pty's slave fd itself, unlocked
    assert [(h.pid, h.locked) for h in port_holders(name)] == [(os.getpid(), False)]
    first = open_port(name, BAUD, POLL_S)
    try:
        assert [(h.pid, h.locked) for h in port_holders(name)] == [(os.getpid(), True)]
    finally:
        first.close()
    assert port_holders("/nonexistent/port") == []


def test_not_exclusive_when_asked(pty):
    name, _ = pty
    first = open_port(name, BAUD, POLL_S)
    try:
        open_port(name, BAUD, POLL_S, exclusive=False).close()
    finally:
        first.close()


def test_no_reset_clears_hupcl_and_the_default_leaves_it(pty):
    name, slave = pty
    attrs = termios.tcgetattr(slave)
    attrs[2] |= termios.HUPCL  # a serial port's default (a pty's is without)
    termios.tcsetattr(slave, termios.TCSANOW, attrs)
    open_port(name, BAUD, POLL_S).close()
    assert termios.tcgetattr(slave)[2] & termios.HUPCL
    ser = open_port(name, BAUD, POLL_S, no_reset=True)
    try:
        assert not termios.tcgetattr(slave)[2] & termios.HUPCL
        assert ser.dtr  # left raised as the open raised it: no edge at the next open
    finally:
        ser.close()
    assert not termios.tcgetattr(slave)[2] & termios.HUPCL  # for the next open too


def test_no_reset_keeps_dtr_and_rts_low_from_the_open_where_it_can(monkeypatch):
    seen = {}

    class FakeSerial:
        def open(self):
            seen.update(dtr=self.dtr, rts=self.rts, exclusive=getattr(self, "exclusive", None))

    monkeypatch.setattr(port_mod, "DTR_BEFORE_OPEN", True)  # as on Windows
    monkeypatch.setattr(port_mod, "EXCLUSIVE_SUPPORTED", False)
    monkeypatch.setattr(port_mod.serial, "Serial", FakeSerial)
    open_port("COM3", BAUD, POLL_S, no_reset=True)
    assert seen == {"dtr": False, "rts": False, "exclusive": None}


@pytest.fixture(scope="module")
def board_exe(seed_model):
    return native_board.build_board_native(seed_model)


def _wait_locked(port: str, pid: int, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(h.pid == pid and h.locked for h in port_holders(port)):
            return
        time.sleep(0.05)
    raise AssertionError(f"PID {pid} never locked {port}")


@pytest.mark.native
def test_cli_monitor_is_refused_while_another_monitor_holds_the_port(board_exe, seed_model,
                                                                      capsys):
    with native_board.NativeBoard(seed_model) as board:
        holder = subprocess.Popen([str(ARMLOOP), "monitor", "--port", board.port,
                                   "--duration", "60", "--quiet"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            _wait_locked(board.port, holder.pid)
            rc = main(["monitor", "--port", board.port, "--duration", "0.5"])
            err = capsys.readouterr().err
            assert rc == 2, err
            assert (f"armloop: error: {board.port} is in use by PID {holder.pid} (armloop "
                    f"monitor --port {board.port} --duration 60 --quiet)") in err
            assert "Traceback" not in err and "exclusively lock" not in err
        finally:
            holder.terminate()
            holder.wait(10)
        # the holder gone, the port is free again
        assert main(["monitor", "--port", board.port, "--duration", "0.3", "--quiet"]) == 0


@pytest.mark.simavr
def test_the_emulated_uno_is_not_reset_by_an_open_that_is_refused():
    # The rig resets the chip whenever its pty is opened (as DTR does on a Uno): the port
    # in use is refused from /proc/locks before it is opened, so the board runs on.
    fw = build_test_firmware(["BANNER=\"lock\""], "lock")
    with SimavrRig(fw.elf, reset_on_open=True, hold=False) as rig:
        first = open_port(rig.pty, BAUD, POLL_S)
        try:
            ev = rig.wait_event("reset", 120.0)
            assert ev is not None and ev["cause"] == "port-opened"
            with pytest.raises(PortInUseError, match=f"^{rig.pty} is in use by PID "
                                                     f"{os.getpid()}"):
                open_port(rig.pty, BAUD, POLL_S)
            time.sleep(0.5)  # a reset would be reported by now
            first.timeout = 120.0
            first.write(b"x")
            assert first.read_until(b"X", 64).endswith(b"X")  # the program echoes, upper case
        finally:
            first.close()
        report = rig.quit()
    assert report.ok and report.resets["external"] == 1


def test_cli_flash_refuses_a_port_in_use(pty, tmp_path, capsys):
    # avrdude takes no lock of its own: armloop looks before it starts it
    name, _ = pty
    hex_file = tmp_path / "app.hex"
    hex_file.write_text(":00000001FF\n")  # an empty image: the port is refused before it
    first = open_port(name, BAUD, POLL_S)
    try:
        rc = main(["flash", "seed_arm", "--hex", str(hex_file), "--port", name])
    finally:
        first.close()
    err = capsys.readouterr().err
    assert rc == 2 and f"{name} is in use by PID {os.getpid()}" in err
