"""`armloop estop` against the native board on a pty: ESTOP three times (and again after
the handshake), the board's report of fault ESTOP, exit 0; a fault latched before is
replaced, so the next stream needs --clear-fault; a move another process streams is
stopped through the port it holds; no board is exit 1 with a clear line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from armloop.hil.targets import native_board
from armloop.host.app.cli import main
from armloop.host.link.messages import FaultCode, State
from armloop.host.link.port import port_holders
from tests.support import SEED_ARM, StreamProcess, raw_pty, wait_running

pytestmark = pytest.mark.native


@pytest.fixture(scope="module")
def board_exe(seed_model):
    return native_board.build_board_native(seed_model)


def last_fault(rec) -> tuple[int, int]:
    r = native_board.read_record(rec, 2)
    return int(r["state"][-1]), int(r["fault"][-1])


def test_estop_a_holding_board(board_exe, seed_model, tmp_path, capsys):
    rec = tmp_path / "run.bin"
    with native_board.NativeBoard(seed_model, record=rec) as board:
        rc = main(["estop", str(SEED_ARM), "--port", board.port])
        out, err = capsys.readouterr()
        time.sleep(0.1)
        assert last_fault(rec) == (State.FAULT, FaultCode.ESTOP)
    assert rc == 0, err
    assert out.startswith(f"ESTOP confirmed: the board on {board.port} reports fault ESTOP in "
                          f"state FAULT at tick ")
    assert f"(boot id {board.info['boot_id']}); it holds shoulder 0.000°, elbow 0.000° with " \
           f"gravity feed-forward. `armloop stream seed_arm.toml ... --clear-fault` releases " \
           f"it." in out
    assert "Traceback" not in err


def test_estop_replaces_the_link_loss_the_last_host_left(board_exe, seed_model, capsys):
    with native_board.NativeBoard(seed_model) as board:
        assert main(["monitor", "--port", board.port, "--duration", "0.2", "--quiet"]) == 0
        time.sleep(0.8)  # 500 ms without the host: the board latches LINK_LOSS
        rc = main(["estop", str(SEED_ARM), "--port", board.port, "--json"])
        out, err = capsys.readouterr()
        assert rc == 0, err
        info = json.loads(out)
        assert info["confirmed"] and info["fault"] == "ESTOP" and info["state"] == "FAULT"
        assert info["replaced_fault"] == "LINK_LOSS" and info["session"]
        assert info["sent"] == 9  # 3 at the open, 3 after the handshake, 3 after the clear
        assert info["boot_id"] == board.info["boot_id"] and info["reset_cause"] == "power-on"
        assert info["restart"] is None  # the same boot the monitor saw
        # A LINK_LOSS would be cleared by the next stream on its own; ESTOP is not.
        rc = main(["stream", str(SEED_ARM), "--port", board.port, "--from", "0,0", "--to",
                   "10,0", "--deg"])
        err = capsys.readouterr().err
        assert rc == 2 and "the board reported fault ESTOP" in err and "--clear-fault" in err


def test_estop_stops_a_move_another_process_streams(board_exe, seed_model, tmp_path, capsys):
    rec = tmp_path / "run.bin"
    with native_board.NativeBoard(seed_model, record=rec) as board:
        s = StreamProcess(board.port)
        try:
            wait_running(rec, after_s=0.3)
            rc = main(["estop", str(SEED_ARM), "--port", board.port])
            out, err = capsys.readouterr()
            src, _, serr = s.finish()
        finally:
            if s.proc.poll() is None:
                s.proc.kill()
        r = native_board.read_record(rec, 2)
    assert (f"armloop: warning: {board.port} is in use by PID {s.proc.pid} (armloop stream "
            in err) and "sending ESTOP anyway" in err
    assert rc == 0, err
    assert "reports fault ESTOP" in out
    # the board took the ESTOP while it ran the move, and held short of its end
    first = np.flatnonzero(r["fault"] == FaultCode.ESTOP)[0]
    assert r["state"][first - 1] in (State.RUN, State.STOPPING)
    assert r["state"][first] == State.FAULT
    assert r["q_des"][-1][0] < round(120 / 360 * 4096) * 256 - 25600
    # and the streaming host stopped with an error, not silently
    assert src != 0 and "Traceback" not in serr


def test_estop_through_a_port_held_by_an_idle_process(board_exe, seed_model, capsys):
    with native_board.NativeBoard(seed_model) as board:
        holder = subprocess.Popen(
            [sys.executable, "-c", "import sys, time; from armloop.host.link.port import "
             "open_port; p = open_port(sys.argv[1], 250000, 0.01); time.sleep(60)",
             board.port])
        try:
            deadline = time.monotonic() + 30
            while not any(h.pid == holder.pid and h.locked for h in port_holders(board.port)):
                assert time.monotonic() < deadline and holder.poll() is None
                time.sleep(0.05)
            rc = main(["estop", str(SEED_ARM), "--port", board.port])
            out, err = capsys.readouterr()
        finally:
            holder.kill()
            holder.wait()
    assert f"{board.port} is in use by PID {holder.pid}" in err
    assert rc == 0 and "ESTOP confirmed" in out


def test_estop_without_a_board_is_a_clear_failure(capsys):
    m, s, name = raw_pty()
    try:
        rc = main(["estop", str(SEED_ARM), "--port", name, "--timeout", "0.3"])
    finally:
        os.close(m)
        os.close(s)
    err = capsys.readouterr().err
    assert rc == 1
    assert (f"armloop: error: ESTOP sent 6 times to {name}, but the board did not report fault "
            f"ESTOP (last state unknown, fault unknown: no handshake with a board on {name}"
            ) in err
    assert err.rstrip().endswith("If the arm still moves, cut its power.")
    assert "Traceback" not in err
