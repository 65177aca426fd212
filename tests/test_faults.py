"""The fault-injection proxy, and the link under faults against the real native board.

Unit part: the per-byte fault model (rates, fixed seed, order kept under delays) and the
proxy's forwarding and cable pull over pty pairs. End to end, on the real-time native
board: with 1 % of bytes corrupted and 1 % dropped in both directions, S-curves, task
lines and ten-waypoint moves of the seed arm and of a generated arm, far longer than the
board's queue, complete and execute the fault-free run's setpoints tick for tick (which
equal the integer reference); beyond the error rate the link keeps up with, the board
stops and holds; with the cable pulled mid-move the board decelerates and holds while the
host exits non-zero with a clear message.
"""

from __future__ import annotations

import os
import select
import time
import tty

import numpy as np
import pytest

from armloop.hil.targets import native_board
from armloop.host.link.faults import FaultProxy, Faults, _Direction
from armloop.host.link.messages import WINDOW, FaultCode, State
from armloop.host.model.errors import ArmloopError
from tests.support import raw_pty as _pty

# ----------------------------------------------------------------------------- unit


def test_no_faults_pass_bytes_unchanged():
    d = _Direction(Faults(), seed=3)
    data = bytes(range(256)) * 10
    d.mangle(data, 0.0)
    assert d.ready(0.0) == data


def test_rates_and_fixed_seed():
    data = bytes(200_000)
    f = Faults(drop=0.01, corrupt=0.01, duplicate=0.005)
    a, b = _Direction(f, seed=7), _Direction(f, seed=7)
    a.mangle(data, 0.0)
    b.mangle(data, 0.0)
    out = a.ready(0.0)
    assert out == b.ready(0.0)  # the same seed, the same faults
    c = a.counts
    # Binomial(200000, 0.01): sd ~ 45 bytes; 5 sd either side.
    assert abs(c.dropped - 2000) < 225 and abs(c.corrupted - 2000) < 225
    assert abs(c.duplicated - 1000) < 160
    assert len(out) == len(data) - c.dropped + c.duplicated
    assert sum(1 for x in out if x) == c.corrupted  # corruption never leaves a byte as it was


def test_delay_keeps_order_and_holds_the_rest():
    d = _Direction(Faults(delay=1.0, delay_s=0.05), seed=1)
    d.mangle(b"abc", 10.0)
    assert d.ready(10.0) == b""  # the first byte stalls, and all behind it
    assert d.ready(10.049) == b""
    assert d.ready(10.051) == b"abc"


def test_rates_are_checked():
    with pytest.raises(ArmloopError, match="drop must be within 0..1"):
        Faults(drop=1.5)


def _read(fd, n, timeout=5.0):
    out = b""
    end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        r, _, _ = select.select([fd], [], [], 0.05)
        if r:
            out += os.read(fd, 4096)
    return out


def test_proxy_forwards_both_ways_and_the_cable_can_be_pulled():
    bm, bs, board_path = _pty()  # bm plays the board
    try:
        with FaultProxy(board_path) as proxy:
            host = os.open(proxy.port, os.O_RDWR | os.O_NOCTTY)
            tty.setraw(host)
            try:
                os.write(host, b"to the board")
                assert _read(bm, 12) == b"to the board"
                os.write(bm, b"to the host")
                assert _read(host, 11) == b"to the host"
                proxy.pull_cable()
                os.write(host, b"lost")
                os.write(bm, b"lost too")
                assert _read(bm, 1, 0.3) == b"" and _read(host, 1, 0.3) == b""
                assert proxy.cable_pulled
                time.sleep(0.05)
                assert proxy.counts["to_board"].cut == 4
                assert proxy.counts["to_host"].cut == 8
            finally:
                os.close(host)
    finally:
        os.close(bm)
        os.close(bs)


# ----------------------------------------------------------------------------- end to end

@pytest.fixture(scope="module")
def seed_model():
    from armloop.host.model.arm import load_model
    from tests.support import SEED_ARM

    model = load_model(SEED_ARM)
    native_board.build_board_native(model)
    return model


#: The cable of the noisy-line tests: 1 % of the bytes dropped and 1 % corrupted, each
#: way (a 66-byte PIECE frame and its 13-byte ACK both arrive with p ~ 0.2).
NOISY = Faults(drop=0.01, corrupt=0.01)


def _noisy_moves():
    """(arm, move name, trajectory): the seed's S-curve 0,0 -> 90,30 deg, its task line and
    ten waypoints; a generated arm's moves from its limits (2 joints at 1 kHz, a
    potentiometer among them, a 4-slot queue on the Uno)."""
    from armloop.hil.lossy_stream import arm_moves
    from armloop.hil.moves import task_line
    from armloop.host.model.arm import load_model
    from armloop.host.model.trajectory.planner import plan_move
    from tests.support import SEED_ARM, generated_arm

    seed = load_model(SEED_ARM)
    gen = generated_arm(4)
    gen_moves = arm_moves(gen)
    return [
        ("seed", "scurve", seed,
         plan_move(seed, np.zeros(2), np.radians([90.0, 30.0]), "scurve").trajectory),
        ("seed", "task-line", seed, task_line(seed)),
        ("seed", "waypoints", seed, arm_moves(seed)["waypoints"]),
        *((gen.name, name, gen, gen_moves[name]) for name in ("scurve", "task-line",
                                                               "waypoints")),
    ]


_NOISY = _noisy_moves()


@pytest.mark.native
@pytest.mark.parametrize(("model", "trajectory"), [(m, t) for _, _, m, t in _NOISY],
                         ids=[f"{a}-{n}" for a, n, _, _ in _NOISY])
def test_noisy_line_streams_moves_longer_than_the_queue(model, trajectory):
    """Through 1 % dropped and 1 % corrupted bytes each way, a move of more pieces than the
    queue holds completes (exit 0, the board back in HOLD) and the board executes exactly
    the setpoints of the clean run, which are the integer reference's, tick for tick."""
    from armloop.codegen.firmware_build import load_board, queue_depth
    from armloop.hil.lossy_stream import stream_run
    from armloop.host.link.streamer import fixed_pieces

    # more pieces than the queue holds: the rest are refilled over the noisy line while the
    # move runs (the S-curves: 11 and 9 pieces, 4 and 2 of them refilled, on 7 slots)
    assert len(fixed_pieces(model, trajectory)) > queue_depth(model, load_board("uno"))
    clean = stream_run(model, trajectory)
    assert clean.ok, clean.error
    assert clean.exact  # 0 LSB from the pieces' integer reference
    # The clean run's line loses nothing; a retransmission there can only be an ACK later
    # than the timeout on a busy machine (wall-clock timing, not the link): at most a
    # window's worth per timeout, never a NAK or a corrupted frame.
    st = clean.stats
    assert st["naks"] == {} and st["bad_messages"] == 0 and st["board_frames_lost"] == 0
    assert st["retransmissions"] <= WINDOW * st["timeouts"] and st["copies_sent"] == 0
    noisy = stream_run(model, trajectory, NOISY, seed=11)
    for d in ("to_board", "to_host"):
        assert noisy.faults[d]["dropped"] > 0 and noisy.faults[d]["corrupted"] > 0
    assert noisy.ok, noisy.error
    assert np.array_equal(noisy.setpoints, clean.setpoints)  # tick for tick
    assert noisy.stats["retransmissions"] > 0 and noisy.stats["credit_reports"] > 0


@pytest.mark.native
def test_pulled_cable_mid_move(seed_model, tmp_path, capsys):
    """The cable goes 0.3 s after START: the board (real time) notices after 500 ms,
    decelerates at a_max and holds with LINK_LOSS latched; the host exits non-zero."""
    from armloop.host.app.cli import main
    from tests.support import SEED_ARM

    rec = tmp_path / "run.bin"
    with native_board.NativeBoard(seed_model, record=rec) as board:
        with FaultProxy(board.port, cut_after_start_s=0.3) as proxy:
            rc = main(["stream", str(SEED_ARM), "--port", proxy.port, "--from", "0,0",
                       "--to", "90,0", "--deg"])
            assert proxy.cable_pulled
        # Let the board finish its stop and hold for a while (it is real time).
        end = time.monotonic() + 10.0
        while time.monotonic() < end:
            r = native_board.read_record(rec, 2)
            if r.size > 200 and np.all(r["state"][-100:] == State.FAULT):
                break
            time.sleep(0.1)
    err = capsys.readouterr().err
    assert rc == 2
    assert "link is lost" in err and "Traceback" not in err
    r = native_board.read_record(rec, 2)
    assert r["fault"][-1] == FaultCode.LINK_LOSS and r["state"][-1] == State.FAULT
    q = r["q_des"][:, 0].astype(np.int64)
    tail = q[-100:]
    assert np.all(tail == tail[-1])  # at rest, holding
    target = 1024 * 256
    assert 0 < tail[-1] < target - 100 * 256  # stopped well short of 90°
    # No jump anywhere: never faster than v_max (1 rad/s) plus one count per tick.
    cpr = 4096 / (2 * np.pi)
    assert np.max(np.abs(np.diff(q))) <= (1.0 * cpr / 200.0 + 1) * 256
    # And it decelerated: the last moving ticks are slower than the cruise.
    v = np.diff(q)
    moving = np.flatnonzero(v != 0)
    assert abs(v[moving[-1]]) < 0.5 * np.max(np.abs(v))


@pytest.mark.native
def test_beyond_the_noise_the_link_keeps_up_with_the_board_stops_and_holds():
    """The cable gets far worse (10 % + 10 % of the bytes each way: nothing gets through)
    half a second into the seed's S-curve: the board runs the setpoints it has, then stops
    on its own (UNDERRUN, or LINK_LOSS when not a frame arrives for 500 ms), decelerating,
    and holds the pose with gravity feed-forward; the host exits with a clear error."""
    from armloop.hil.lossy_stream import stream_run
    from armloop.host.model.arm import load_model
    from armloop.host.model.trajectory.planner import plan_move
    from tests.support import SEED_ARM

    seed = load_model(SEED_ARM)
    traj = plan_move(seed, np.zeros(2), np.radians([90.0, 30.0]), "scurve").trajectory
    r = stream_run(seed, traj, NOISY, seed=3, worse=Faults(drop=0.1, corrupt=0.1),
                   worse_after_start_s=0.5)
    assert not r.ok
    assert ("UNDERRUN" in r.error or "link is lost" in r.error) and "Traceback" not in r.error
    assert r.state == State.FAULT and r.fault in (FaultCode.UNDERRUN, FaultCode.LINK_LOSS)
    assert r.held_still and r.torque[0] != 0  # holds, the shoulder against gravity
    # what it ran before the stop is the move's own setpoints, tick for tick
    ran = r.setpoints[:-1]
    assert 0 < len(ran) < len(r.reference) and np.array_equal(ran, r.reference[:len(ran)])
