"""Ctrl-C during `armloop stream`: the first stops the move with STOP and waits for the
board to come to rest, the second sends ESTOP; exit 130 with a clear line, never a
traceback. `armloop stream` runs in a subprocess against the native board (real time),
and gets SIGINT while the board runs the move; the board's record of every tick and a
status query afterwards say how it ended."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from armloop.hil.targets import native_board
from armloop.host.app.cli import main
from armloop.host.link.messages import FaultCode, State
from armloop.host.link.session import BoardLink
from tests.support import ARMLOOP, SEED_ARM, StreamProcess, wait_running

pytestmark = pytest.mark.native

END_Q8 = round(120 / 360 * 4096) * 256  # the move's end: shoulder at 120°


@pytest.fixture(scope="module")
def board_exe(seed_model):
    return native_board.build_board_native(seed_model)


def board_fault(port: str, model) -> tuple[int, int]:
    """(state, fault) from a STATUS of a fresh session on ``port``."""
    link = BoardLink.open(port, model, "seed_arm.toml")
    try:
        seen = link.status_count
        assert link.wait_for(lambda: link.status_count > seen, 2.0)
        return link.state, link.fault
    finally:
        link.close()


def test_first_ctrl_c_stops_the_move_and_waits_for_rest(board_exe, seed_model, tmp_path):
    rec = tmp_path / "run.bin"
    with native_board.NativeBoard(seed_model, record=rec) as board:
        s = StreamProcess(board.port)
        wait_running(rec)
        s.proc.send_signal(signal.SIGINT)
        rc, out, err = s.finish()
        r = native_board.read_record(rec, 2)
        state, fault = board_fault(board.port, seed_model)
    assert rc == 130, err
    assert ("interrupted: stopping the move (STOP) and waiting for the board to come to rest; "
            "Ctrl-C again sends ESTOP") in err
    assert ("armloop: interrupted: the move was stopped (STOP): the board is at rest in state "
            "HOLD and holds shoulder ") in err
    assert "Traceback" not in err and "done:" not in out
    # the board: RUN, then a controlled stop (STOPPING at a_max), then HOLD short of the end
    run = np.flatnonzero(r["state"] == State.RUN)
    after = r[run[-1] + 1:]
    assert after["state"][0] == State.STOPPING
    stopping = np.flatnonzero(after["state"] == State.STOPPING)
    assert np.all(np.diff(stopping) == 1) and stopping.size > 10  # decelerating, not a jump
    hold = after[stopping[-1] + 1]
    assert hold["state"] == State.HOLD and hold["fault"] == FaultCode.NONE
    assert 0 < hold["q_des"][0] < END_Q8 - 256 * 100
    assert not np.any(r["fault"] == FaultCode.ESTOP)
    # afterwards no ESTOP latched: at most the LINK_LOSS the host's leaving latches
    assert fault in (FaultCode.NONE, FaultCode.LINK_LOSS), (state, fault)


def test_second_ctrl_c_sends_estop(board_exe, seed_model, tmp_path):
    rec = tmp_path / "run.bin"
    with native_board.NativeBoard(seed_model, record=rec) as board:
        s = StreamProcess(board.port)
        wait_running(rec)
        s.proc.send_signal(signal.SIGINT)
        s.wait_line("Ctrl-C again sends ESTOP")
        s.proc.send_signal(signal.SIGINT)
        rc, out, err = s.finish()
        r = native_board.read_record(rec, 2)
        state, fault = board_fault(board.port, seed_model)
    assert rc == 130, err
    assert ("armloop: interrupted: ESTOP sent 3 times (a second Ctrl-C): the board reports "
            "fault ESTOP in state FAULT") in err
    assert "Traceback" not in err
    estop = np.flatnonzero(r["fault"] == FaultCode.ESTOP)
    assert estop.size and r["state"][estop[0]] == State.FAULT
    assert r["q_des"][-1][0] < END_Q8 - 256 * 100  # held short of the end
    # the latched fault survives the host's leaving (LINK_LOSS does not replace it)
    assert (state, fault) == (State.FAULT, FaultCode.ESTOP)


@pytest.mark.simavr
def test_ctrl_c_at_a_terminal_reaches_armloop_and_not_the_emulated_board(tmp_path, capsys):
    # A terminal's Ctrl-C goes to the whole foreground process group: the emulated Uno
    # must not die with it, or the STOP could not be taken.
    # the emulated port has no arm behind it: the drive watch would rightly fault STUCK
    # within 0.25 s at full torque, so this arm's thresholds are set beyond the run
    arm = tmp_path / "seed_no_arm.toml"
    parts = SEED_ARM.read_text().split("\n[[joint]]")
    safety = ("\n[joint.safety]\ntracking_error_deg = 36000.0\ntracking_time = 1000.0\n"
              "stuck_time = 1000.0\n")
    arm.write_text(parts[0] + "".join(f"\n[[joint]]{p}{safety}" for p in parts[1:]))
    flash = tmp_path / "uno.bin"
    assert main(["flash", str(arm), "--flash-file", str(flash)]) == 0
    capsys.readouterr()
    env = dict(os.environ, ARMLOOP_EMULATED_FLASH=str(flash))
    # SIGINT as a terminal leaves it (not ignored, as in a background job), then armloop
    keep_sigint = ("import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
                   "os.execv(sys.argv[1], sys.argv[1:])")
    proc = subprocess.Popen(
        [sys.executable, "-c", keep_sigint, str(ARMLOOP), "stream", str(arm), "--port",
         "emulated", "--from", "0,0", "--to", "120,0", "--deg"],
        stderr=subprocess.PIPE, text=True, env=env, process_group=0)
    try:
        head = proc.stderr.readline()
        assert "board on" in head, head + proc.stderr.read()
        time.sleep(1.5)  # START goes out within 0.5 s; the move lasts 2.6 s
        os.killpg(proc.pid, signal.SIGINT)
        err = head + proc.stderr.read()
        rc = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 130, err
    assert "the move was stopped (STOP): the board is at rest in state HOLD" in err
    assert "Traceback" not in err
