"""The product end to end on the emulated Uno: firmware flashed through Optiboot, the host
streamer over the UART pty, the plant at the pins, and the Python prediction of the run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from armloop.codegen.runtime_ref import FAULT, HOLD, LINK_LOSS, STOPPING
from armloop.hil.prediction import RAM_WATCH, TickInputs
from tests.support import build_model

SEED = build_model()
CPR = 4096 / (2 * math.pi)

def test_tick_inputs_decode_known_cases():
    # start and link_lost pending, head 7 tail 5 (wrapping indices), tick 0x01020304, RUN
    mem = [1, 0, 0, 0, 0, 1, 7, 5, 4, 3, 2, 1, 2, 0]
    x = TickInputs.decode(mem)
    assert x.requests == {"start", "link_lost"} and x.queue_used == 2
    assert x.tick == 0x01020304 and x.state == "RUN" and x.fault == 0
    # the indices count modulo 256
    assert TickInputs.decode([0] * 6 + [1, 255] + [0] * 4 + [4, 2]).queue_used == 2
    assert TickInputs.decode([0] * 6 + [1, 255] + [0] * 4 + [4, 2]).state == "FAULT"
    assert sum(w[2] for w in RAM_WATCH) == len(mem)
    with pytest.raises(ValueError):
        TickInputs.decode(mem[:-1])


@pytest.mark.avr
def test_runtime_watches_come_from_the_elf():
    from armloop.codegen.firmware_build import build_firmware
    from armloop.hil.session import elf_symbols, runtime_watches

    fw = build_firmware(SEED, "uno")
    syms = elf_symbols(fw.elf)
    w = runtime_watches(fw.elf)
    assert len(w) == len(RAM_WATCH)
    # a static of queue.c (link-time optimisation drops the file: the name is unique),
    # not the UART ring's head
    head = syms.get(("queue.c", "head")) or syms[(None, "head")]
    assert w[6] == f"{head[0]}:1" and head != syms.get((None, "rx_head"))
    rt_s = syms[(None, "rt_s")]
    assert w[-1] == f"{rt_s[0] + rt_s[1] - 9}:2"
    assert all(0x100 <= int(x.split(":")[0]) < 0x900 for x in w)  # in the Uno's SRAM


def test_symbols_of_link_time_optimised_statics():
    from armloop.hil.session import parse_readelf_symbols

    out = """
    11: 00000000     0 FILE    LOCAL  DEFAULT  ABS queue.c
    12: 00800380     1 OBJECT  LOCAL  DEFAULT    3 head
    13: 00000000     0 FILE    LOCAL  DEFAULT  ABS
    84: 00800485     1 OBJECT  GLOBAL HIDDEN     3 req_stop.lto_priv.31
    90: 008004ca     1 OBJECT  GLOBAL HIDDEN     3 count.lto_priv.26
    91: 008004cb     1 OBJECT  GLOBAL HIDDEN     3 count.lto_priv.27
    92: 008003c9    83 OBJECT  GLOBAL DEFAULT    3 rt_s
"""
    syms = parse_readelf_symbols(out)
    assert syms[("queue.c", "head")] == (0x380, 1)
    assert syms[(None, "req_stop")] == (0x485, 1)
    assert (None, "count") not in syms  # two files' statics: ambiguous, left out
    assert syms[(None, "rt_s")] == (0x3C9, 83)


@pytest.fixture(scope="module")
def seed_session():
    from armloop.hil.moves import seed_move
    from armloop.hil.session import StreamMove, predict_session, run_session

    s = run_session(SEED, [StreamMove("seed-move", seed_move(SEED))], flash=True,
                    settle_s=0.5)
    p, drv = predict_session(s)
    return s, p, drv


@pytest.mark.simavr
def test_streamed_seed_move_matches_the_prediction_at_every_tick(seed_session):
    s, p, drv = seed_session
    e = s.emulated
    assert s.flash is not None and s.flash["verified"]
    assert s.moves[0].error is None and s.moves[0].result["final_state"] == "HOLD"
    assert drv.mismatches == [] and len(s.start_ticks) == 1
    assert len(e.tick_counts) == len(p.tick_counts) > 400
    assert np.abs(e.tick_counts - p.tick_counts).max() <= 1
    assert np.array_equal(e.tick_duty, p.tick_duty)  # 0 LSB: the same loop, the same inputs
    n = len(e.tick_state)
    assert e.tick_state == p.tick_state[:n]
    # the move really ran: RUN from the tick that found START, then HOLD at 90°
    k0 = s.start_ticks[0]
    assert p.tick_state[k0] == "RUN" and p.tick_state[k0 - 1] == HOLD
    assert e.status["state"] == HOLD and e.status["fault"] == 0
    assert abs(int(e.tick_counts[-1][0]) - 1024) <= 1  # 90° of 4096 counts per turn
    assert abs(int(e.tick_counts[-1][1])) <= 1
    assert len(s.telemetry) > 50  # JOINTS rows recorded by the streamer


@pytest.mark.simavr
def test_link_pulled_mid_move_decelerates_and_holds():
    from armloop.hil.moves import seed_move
    from armloop.hil.session import StreamMove, predict_session, run_session

    s = run_session(SEED, [StreamMove("pulled", seed_move(SEED), "pull", pull_after_s=0.6)],
                    settle_s=1.5)
    p, drv = predict_session(s)
    e = s.emulated
    assert s.moves[0].error_type == "LinkLostError"
    assert drv.mismatches == []
    assert np.abs(e.tick_counts - p.tick_counts).max() <= 1
    assert e.status["state"] == FAULT and e.status["fault"] == LINK_LOSS
    states = p.tick_state
    assert STOPPING in states and states[-1] == FAULT
    stop = [k for k, st in enumerate(states) if st == STOPPING]
    sp = p.tick_setpoint_q8[stop[0]:stop[-1] + 1, 0]
    assert np.all(np.diff(sp) >= 0)  # decelerates forward, never back
    # from the fault on it holds one pose, short of the target, under gravity (duty kept,
    # not cut); the arm settles onto it (the integral still building: within 8 counts)
    f0 = states.index(FAULT)
    held = p.tick_setpoint_q8[f0:, 0]
    assert np.all(held == held[0]) and held[0] / 256 < 1024 - 20
    assert abs(int(e.tick_counts[-1][0]) - held[0] / 256) <= 8
    assert e.tick_duty[-1][0] > 0  # gravity feedforward on the loaded shoulder


@pytest.mark.simavr
def test_noisy_line_streams_the_seed_scurve_on_the_emulated_uno():
    """The seed's S-curve 0,0 -> 90,30 deg (more pieces than the queue holds) through 1 %
    dropped and 1 % corrupted bytes each way to the product firmware on the emulated Uno:
    the move completes, and the board's every tick equals the prediction from the pieces
    sent, whose setpoints are the pieces' integer reference."""
    from armloop.codegen.firmware_build import load_board, queue_depth
    from armloop.codegen.pieces_fixed import evaluate_ticks
    from armloop.hil.session import StreamMove, predict_session, run_session
    from armloop.host.link.faults import Faults
    from armloop.host.link.streamer import fixed_pieces
    from armloop.host.model.trajectory.planner import plan_move

    traj = plan_move(SEED, np.zeros(2), np.radians([90.0, 30.0]), "scurve").trajectory
    pieces = fixed_pieces(SEED, traj)
    assert len(pieces) > queue_depth(SEED, load_board("uno"))
    noise = Faults(drop=0.01, corrupt=0.01)
    s = run_session(SEED, [StreamMove("noisy-scurve", traj, noise=noise, noise_seed=5)],
                    settle_s=0.5)
    out = s.moves[0]
    assert out.error is None, out.error
    assert out.result["final_state"] == "HOLD"
    assert out.result["stats"]["retransmissions"] > 0  # the noise was there
    p, drv = predict_session(s)
    e = s.emulated
    assert drv.mismatches == [] and len(s.start_ticks) == 1
    assert np.array_equal(e.tick_duty, p.tick_duty)  # 0 LSB, every tick
    k0 = s.start_ticks[0]
    ref = (evaluate_ticks(pieces) >> 32).astype(np.int64)
    got = np.asarray(p.tick_setpoint_q8[k0:k0 + len(ref)], dtype=np.int64)
    assert np.array_equal(got, ref)
    assert e.status["state"] == HOLD and e.status["fault"] == 0
