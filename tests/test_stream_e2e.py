"""End to end: the host streamer against the real native board program over a pty.

``board_native`` (hil/targets/native_board.py) runs the firmware's link layer, queue,
safety and piece evaluation natively and records the setpoint of every tick; the
setpoints of the RUN ticks must equal the integer reference of the pieces sent
(``armloop.codegen.pieces_fixed.evaluate_ticks``, D0 >> 32): 0 LSB.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from armloop.codegen.pieces_fixed import evaluate_ticks
from armloop.hil.targets import native_board
from armloop.host.app.cli import main
from armloop.host.link.messages import WINDOW, HandshakeError, State
from armloop.host.link.session import BoardLink
from armloop.host.link.streamer import fixed_pieces, stream_move
from armloop.host.link.telemetry import TelemetryLog
from armloop.host.model.trajectory.planner import plan_move
from tests.support import EXAMPLES, SEED_ARM, build_model

pytestmark = pytest.mark.native


@pytest.fixture(scope="module")
def board_exe(seed_model):
    return native_board.build_board_native(seed_model)


@pytest.fixture(scope="module")
def seed_model():
    from armloop.host.model.arm import load_model

    return load_model(SEED_ARM)


def seed_move(model):
    return plan_move(model, np.zeros(2), np.radians([90.0, 0.0]), profile="trapezoid")


def reference_q8(pieces) -> np.ndarray:
    return (evaluate_ticks(pieces) >> 32).astype(np.int64)


def executed(record: Path, n: int) -> np.ndarray:
    """The setpoints of the ticks the board ran in state RUN, then the first HOLD tick
    after them (the move's final output)."""
    rec = native_board.read_record(record, n)
    run = np.flatnonzero(rec["state"] == State.RUN)
    assert run.size, "the board never ran the move"
    assert np.all(np.diff(run) == 1), "the move was interrupted"
    return rec["q_des"][run[0]:run[-1] + 2].astype(np.int64)


def test_seed_move_setpoints_equal_the_integer_reference(board_exe, seed_model, tmp_path):
    pieces = fixed_pieces(seed_model, seed_move(seed_model).trajectory)
    rec = tmp_path / "run.bin"
    log = TelemetryLog.for_model(seed_model)
    with native_board.NativeBoard(seed_model, fast=True, record=rec) as board:
        link = BoardLink.open(board.port, seed_model, "seed_arm.toml", telemetry=log)
        try:
            assert link.banner.boot_id == board.info["boot_id"]
            link.prepare()
            result = stream_move(link, pieces, timeout=60.0)
        finally:
            link.close()
    ref = reference_q8(pieces)
    got = executed(rec, 2)
    # 2.0708 s at 200 Hz run to the next whole tick (its last tick at the end pose): 0..415
    assert got.shape == ref.shape == (416, 2)
    assert np.array_equal(got, ref)  # 0 LSB
    assert result.final_state == "HOLD"
    # a clean line: nothing refused, corrupted or lost; a retransmission can only be an
    # ACK later than the timeout on a busy machine (wall-clock timing, not the link), and
    # each timeout resends the oldest frame and those after it: at most a window's worth
    st = result.stats
    assert st["naks"] == {} and st["bad_messages"] == 0 and st["board_frames_lost"] == 0
    assert st["retransmissions"] <= WINDOW * st["timeouts"]
    # Ends at 90° of a 4096-count encoder in Q8 (D0 >> 32 floors: within one LSB below).
    assert 0 <= 1024 * 256 - got[-1, 0] <= 1


def test_cli_stream_real_time_with_telemetry(board_exe, seed_model, tmp_path, capsys):
    rec = tmp_path / "run.bin"
    tele = tmp_path / "tele.csv"
    with native_board.NativeBoard(seed_model, record=rec) as board:
        rc = main(["stream", str(SEED_ARM), "--port", board.port, "--from", "0,0",
                   "--to", "90,0", "--deg", "--telemetry", str(tele), "--json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    info = json.loads(out)
    assert info["pieces"] == 3 and info["final_state"] == "HOLD"
    pieces = fixed_pieces(seed_model, seed_move(seed_model).trajectory)
    assert np.array_equal(executed(rec, 2), reference_q8(pieces))
    # Telemetry: real-time JOINTS at 50 Hz over a 2.07 s move; q_des ends at 90°.
    lines = tele.read_text().splitlines()
    header = lines[0].split(",")
    assert "shoulder.q_des" in header and "elbow.effort" in header
    assert len(lines) > 60
    last = dict(zip(header, lines[-1].split(","), strict=True))
    assert float(last["shoulder.q_des"]) == pytest.approx(np.pi / 2, abs=2 * np.pi / 4096)


def test_cli_stream_planned_csv_and_waypoints(board_exe, seed_model, tmp_path, capsys,
                                              board_state):
    plan_csv = tmp_path / "move.csv"
    assert main(["plan", str(SEED_ARM), "--from", "0,0", "--to", "60,-30", "--deg",
                 "--profile", "scurve", "--csv", str(plan_csv)]) == 0
    wp = tmp_path / "poses.toml"
    wp.write_text("deg = true\ndwell = 0.1\nposes = [[0, 0], [20, 10], [0, -10]]\n")
    from armloop.host.app.commands.stream import load_waypoints, refit_planned
    from armloop.host.model.trajectory.waypoints import plan_waypoints_for_model

    for args, pp in (
        (["--planned", str(plan_csv)], refit_planned(plan_csv, seed_model)),
        (["--waypoints", str(wp)],
         plan_waypoints_for_model(seed_model, load_waypoints(wp, seed_model)[0],
                                  dwell=0.1).trajectory),
    ):
        rec = tmp_path / "run.bin"
        # each board is a new one, powered up with the arm at rest, though its pty may have
        # the last one's path: the host's memory of that port is not about this arm
        board_state.unlink(missing_ok=True)
        # Real time: these moves have more pieces than the queue holds, and a free-running
        # board would run out of them (an underrun) before the host could send more.
        with native_board.NativeBoard(seed_model, record=rec) as board:
            rc = main(["stream", str(SEED_ARM), "--port", board.port, *args])
        err = capsys.readouterr().err
        assert rc == 0, err
        assert np.array_equal(executed(rec, 2), reference_q8(fixed_pieces(seed_model, pp)))


def test_board_of_another_model_is_refused(board_exe, seed_model, capsys):
    other = build_model(lambda d: d["joint"][0]["gains"].update(kp=21.0))
    with native_board.NativeBoard(seed_model, fast=True) as board:
        with pytest.raises(HandshakeError) as exc:
            BoardLink.open(board.port, other, "other.toml")
        want = other.model_hash()[:32]
        assert f"generated from model {seed_model.model_hash()[:32]}" in str(exc.value)
        assert f"other.toml hashes to {want}: regenerate the firmware from other.toml and " \
               f"flash it" in str(exc.value)
        # The same through the command line: exit 2 and the message, no traceback.
        toml = EXAMPLES / "six_joint_arm.toml"
        rc = main(["stream", str(toml), "--port", board.port, "--from", "0,0,0,0,0,0",
                   "--to", "10,0,0,0,0,0", "--deg"])
    err = capsys.readouterr().err
    assert rc == 2 and "regenerate the firmware from six_joint_arm.toml" in err
    assert "Traceback" not in err


def test_move_from_another_pose_is_refused(board_exe, seed_model, capsys):
    with native_board.NativeBoard(seed_model, fast=True) as board:
        rc = main(["stream", str(SEED_ARM), "--port", board.port, "--from", "10,0",
                   "--to", "90,0", "--deg"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "the move starts at shoulder 10.000°" in err and "board holds shoulder 0.000°" in err


def test_monitor_records_and_plots(board_exe, seed_model, tmp_path, capsys):
    csv_out, png = tmp_path / "mon.csv", tmp_path / "mon.png"
    with native_board.NativeBoard(seed_model) as board:
        rc = main(["monitor", "--port", board.port, "--model", str(SEED_ARM), "--duration",
                   "0.6", "--csv", str(csv_out), "--plot", str(png)])
    out = capsys.readouterr().out
    assert rc == 0
    assert f"boot id {board.info['boot_id']}" in out and "state HOLD" in out
    lines = csv_out.read_text().splitlines()
    assert len(lines) > 10  # JOINTS at 50 Hz for 0.6 s
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_monitor_replays_a_stream_telemetry_file(board_exe, seed_model, tmp_path, capsys):
    tele, png = tmp_path / "tele.csv", tmp_path / "replay.png"
    with native_board.NativeBoard(seed_model, fast=True) as board:
        assert main(["stream", str(SEED_ARM), "--port", board.port, "--from", "0,0", "--to",
                     "30,0", "--deg", "--telemetry", str(tele)]) == 0
    assert main(["monitor", "--replay", str(tele), "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["monitor", "--replay", str(SEED_ARM), "--plot", str(png)]) == 2
    assert "not a telemetry CSV" in capsys.readouterr().err


def test_link_bench_figures(board_exe):
    from armloop.host.app.bench_link import host_cost_per_piece, native_round_trip

    host = host_cost_per_piece(repeats=1)
    assert host["pieces"] == 27 and host["frames"] == 158  # the 6-joint S-curve of the budget
    assert host["total_us_per_piece"] == pytest.approx(
        host["quantize_us_per_piece"] + host["frame_us_per_piece"]
        + host["session_us_per_piece"])
    assert min(host.values()) > 0
    rt = native_round_trip(samples=20)
    assert rt["samples"] == 20
    assert 0 < rt["rtt_median_ms"] <= rt["rtt_p95_ms"] <= rt["rtt_max_ms"]
    assert rt["rto_ms"] >= 25.0
