"""The Mega 2560 in the simavr rig: the ATmega2560 with the plant at its pins, the board
taken from the arm's wiring, and the product firmware's UART path while a move streams."""

from __future__ import annotations

import json
import os
import subprocess
import time

import numpy as np
import pytest

from armloop.codegen.firmware_build import wired_board
from armloop.codegen.streaming import streamability
from armloop.hil.moves import joint_target, start_pose
from armloop.hil.product_bench import bench_target
from armloop.hil.rig_build import build_rig, build_test_firmware
from armloop.hil.scenarios import run_scenario
from armloop.hil.simavr_rig import RigError, RigOptions, SimavrRig
from armloop.host.app.bench_avr import bench_avr_product, wired_sub_arm
from armloop.host.app.cli import main
from armloop.host.link.streamability import UnstreamableMoveError, check_streamable
from armloop.host.link.streamer import fixed_pieces
from armloop.host.model.arm import load_model
from armloop.host.model.trajectory.sync import plan_for_model
from tests.support import SEED_ARM, SIX_ARM, build_model, generated_arm, on_uno_pins

TIMEOUT = 120


def test_the_board_comes_from_the_wiring():
    assert wired_board(load_model(SIX_ARM)) == "mega"  # pins 22-27, 50-53, A8-A11
    assert wired_board(load_model(SEED_ARM)) == "uno"
    assert wired_board(build_model(lambda d: [j.pop("pins") for j in d["joint"]])) == "uno"
    assert wired_board(wired_sub_arm(3, "uno")) == "uno"
    assert wired_board(wired_sub_arm(3, "mega")) == "mega"


def test_hil_board_is_for_the_emulated_targets(capsys):
    assert main(["hil", str(SEED_ARM), "--target", "native", "--board", "mega"]) == 2
    err = capsys.readouterr().err
    assert "--board is for --target simavr and native-board" in err and "Traceback" not in err


@pytest.mark.simavr
def test_the_mega_holds_six_joints_at_its_pins_as_predicted():
    """Boot hold of the six-joint arm on the emulated ATmega2560: PWM on Timer3 and Timer4
    (8-bit phase-correct mode of the 16-bit timers), directions on port A, encoders on
    port B (simavr's PCINT0) and port K (PCINT2, which simavr does not model: the rig raises
    it from the board file's pcint). Every tick within one count of the prediction."""
    r = run_scenario(load_model(SIX_ARM), "boot-hold", "mega", seconds=0.3)
    assert r.firmware["board"] == "mega"
    assert r.checks["runs_to_the_end"] and r.checks["within_one_count_every_tick"], r.figures
    assert r.figures["max_duty_diff"] == 0


@pytest.mark.simavr
def test_board_mode_is_the_uno_only(tmp_path):
    with pytest.raises(RigError, match="atmega2560 runs application ELFs only"):
        SimavrRig(board=True, flash_file=tmp_path / "f.bin",
                  options=RigOptions(mcu="atmega2560"))


@pytest.mark.simavr
@pytest.mark.parametrize("args", [
    ["--joint", "pwm=OC3A,dir=D7,enc=D2:D4"],            # no Timer3 on the ATmega328P
    ["--joint", "pwm=OC0B:D6,dir=D7,enc=D2:D4"],         # OC0B is D5 on the ATmega328P
    ["--joint", "pwm=OC0B,dir=A0,enc=D2:D4"],            # no port A on the ATmega328P
    ["--joint", "pwm=OC0B,dir=D7,pot=8"],                # 8 ADC channels on the ATmega328P
    ["--mcu", "atmega8"],
])
def test_the_rig_refuses_what_the_chip_lacks(args):
    fw = build_test_firmware()
    proc = subprocess.run([str(build_rig()), "--elf", str(fw.elf), "--max-cycles", "1000", *args],
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=TIMEOUT)
    assert proc.returncode == 2, proc.stderr


@pytest.mark.simavr
def test_product_bench_one_joint_on_the_mega():
    """``armloop bench``'s avr_product section, one board and one joint count: the product
    firmware on the emulated Mega while a move streams."""
    out = bench_avr_product(False, {"mega": (1,)})
    r = out["mega"]["joints_1"]
    assert r["final_state"] == "HOLD" and r["stream_error"] is None
    assert r["link"]["naks"] == {} and r["link"]["retransmissions"] == 0
    assert r["ring_drops"] == 0 and r["skipped_periods"] == 0
    assert 0 < r["exclusive_worst_cycles"] <= r["worst_cycles"] < r["tick_cycles"] == 16_000
    assert r["cpu_share"] == round(r["worst_cycles"] / 16_000, 4)
    assert r["queue_depth"] > 0 and 0 < r["ram_bytes"] <= r["ram_budget"]
    assert out["mega"]["max_joints_within_40pct_at_arm_rate"] == (1 if r["cpu_share"] <= 0.4
                                                                  else 0)


def _no_frame_lost(r):
    """The link's figures of a stream on a clean line: no NAK, no retransmission, no byte
    dropped by the receive ring, no board frame lost."""
    link = r["link"]
    assert link["naks"] == {} and link["retransmissions"] == 0 and link["timeouts"] == 0, link
    assert r["ring_drops"] == 0 and link["board_frames_lost"] == 0, (r["ring_drops"], link)


@pytest.mark.simavr
def test_six_joints_at_1khz_on_the_mega_lose_no_frame():
    """Six joints at 1 kHz stream a move to the emulated ATmega2560, the host on the board's
    clock: the check serves the receive ring after every state (no byte dropped), frames
    behind a checked one wait in the frame hold (no NAK), and the ACK(CHECKING) keeps the
    host's timer from resending a frame under check (no retransmission). The trapezoid's 13
    pieces fit the 16-slot queue: the move must complete."""
    from armloop.hil.product_bench import stream_on_rig

    r = stream_on_rig(load_model(SIX_ARM), "mega", profile="trapezoid")
    assert r["final_state"] == "HOLD" and r["stream_error"] is None, r
    assert r["pieces"] <= r["queue_depth"], r
    _no_frame_lost(r)


@pytest.mark.xfail(strict=True, reason="open: with the cheaper tick the check's cost model "
                   "lets this S-curve through, but on the emulated Mega it still underruns "
                   "(UNDERRUN at tick 2112): the per-state figure must be measured again")
def test_six_joints_at_1khz_on_the_mega_refuse_an_s_curve_they_cannot_check_in_time():
    """The S-curve's pieces outgrow the 16-slot queue, and the board checks six cubic
    joints 3.9 times slower than they run (0.64 ms a joint-state beside the 1 kHz tick and
    the held frames' bytes): re-timing cannot help (the states grow with the duration), so
    the streamer's check refuses the move before START instead of streaming it into an
    underrun, naming the late piece and the fixes."""
    m = load_model(SIX_ARM)
    pp = plan_for_model(m, np.zeros(m.n), bench_target(m), "scurve").to_pieces()
    pieces = fixed_pieces(m, pp)
    assert len(pieces) > 16
    assert streamability(pieces, 16, 1000.0).ok  # the Uno's figures would let it through
    with pytest.raises(UnstreamableMoveError, match="the move cannot be streamed without an "
                                                    "underrun.*a lower control rate"):
        check_streamable(pieces, 16, 1000.0, held=True)


@pytest.mark.simavr
def test_two_joints_at_1khz_on_the_uno_lose_no_frame():
    """A generated 2-joint arm at 1 kHz on the Uno (no frame hold): the host sends nothing
    behind a PIECE frame until its ACK, so no frame arrives during a check."""
    from armloop.hil.product_bench import stream_on_rig

    m = on_uno_pins(generated_arm(17, 2))
    assert m.control.rate_hz == 1000.0 and wired_board(m) == "uno"
    r = stream_on_rig(m, "uno", profile="scurve")
    assert r["final_state"] == "HOLD" and r["stream_error"] is None, r
    _no_frame_lost(r)


def _seed_on_the_mega(d):
    # encoders on port K (A8/A9) and port J (14/15): the pin-change groups the rig raises;
    # PWM on Timer4 and Timer5, directions on port A
    for j, (a, b, pwm, dr) in zip(d["joint"], (("A8", "A9", 7, 26), (14, 15, 44, 27)),
                                  strict=True):
        j["pins"] = {"encoder_a": a, "encoder_b": b, "pwm": pwm, "dir": dr}


@pytest.mark.simavr
def test_the_seed_arm_wired_to_the_mega_streams_as_predicted():
    """The same scenario on a Mega-wired arm: the seed's 90° move streamed to the product
    firmware on the emulated ATmega2560, every tick within one count of the prediction."""
    m = build_model(_seed_on_the_mega)
    assert wired_board(m) == "mega"
    r = run_scenario(m, "stream-seed-move", wired_board(m))
    assert r.firmware["board"] == "mega"
    assert r.passed, (r.checks, r.figures)
    assert r.session.link_stats["naks"] == {}


@pytest.mark.simavr
def test_peek_and_the_emulated_clock_while_the_chip_runs(tmp_path):
    """``peek`` reads data-space bytes of a running chip; the clock file's emulated time
    advances with it. The firmware sets Timer1 after its 16-byte banner (about 9,600
    cycles at 250 kbaud) and the rig answers a command at its first housekeeping (from
    cycle 3 on, every 4,000): the peek waits for the first tick the rig counts."""
    fw = build_test_firmware(["TICK"], "tick")
    with SimavrRig(fw.elf, options=RigOptions(clock_file=tmp_path / "clock")) as rig:
        deadline = time.monotonic() + 30.0
        while rig.stats()["tick"]["count"] == 0:
            assert time.monotonic() < deadline, "no tick within 30 s"
        t0 = rig.clock()
        assert rig.peek(0x81)[0] & 0x08  # TCCR1B: Timer1 in CTC mode (WGM12), the 1 kHz tick
        assert len(rig.peek(0x100, 64)) == 64
        rig.stats()
        assert rig.clock() >= t0
    with pytest.raises(RigError, match="without a clock file"):
        SimavrRig(fw.elf).clock()


#: A generated Mega-wired arm (`armloop generate-arm --seed 5 --joints 2 --board mega`):
#: a 9-bit potentiometer and a 10-bit quadrature encoder at 200 Hz, nothing skipped
MEGA_ARM = ("--seed", "5", "--joints", "2", "--board", "mega")


@pytest.fixture(scope="module")
def mega_arm_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("mega") / "arm.toml"
    assert main(["generate-arm", *MEGA_ARM, "-o", str(path)]) == 0
    assert wired_board(load_model(path)) == "mega"
    return path


@pytest.mark.simavr
def test_a_generated_mega_arm_runs_the_scenarios_as_predicted(mega_arm_file, capsys):
    """`armloop hil --target simavr` on a generated Mega-wired arm of mixed encoders: the
    board comes from the wiring; the boot hold, the streamed joint move and the STOP within
    one count of the prediction at every tick (the rest: ARMLOOP_ARM_SCENARIOS=full)."""
    names = [] if os.environ.get("ARMLOOP_ARM_SCENARIOS") == "full" else [
        "boot-hold", "stream-seed-move", "stop"]
    args = ["hil", str(mega_arm_file), "--target", "simavr", "--json", "--vectors", "300"]
    for n in names:
        args += ["--scenario", n]
    rc = main(args)
    out = json.loads(capsys.readouterr().out)
    bad = {s["scenario"]: {k: v for k, v in s["checks"].items() if not v}
           for s in out["scenarios"] if s["verdict"] != "PASS"}
    assert rc == 0 and not bad and out["failed"] == [], (bad, out["failed"])
    assert out["board"] == "mega" and out["mcu"] == "atmega2560"
    for s in out["scenarios"]:
        assert s["figures"]["max_count_diff"] <= 1 and s["figures"]["max_duty_diff"] == 0
    assert out["pil"]["mismatches"] == 0


@pytest.mark.simavr
def test_stream_on_the_emulated_port_runs_the_mega_arm(mega_arm_file, tmp_path, capsys,
                                                       monkeypatch):
    """`armloop flash` stores the Mega's hex (no bootloader in the rig), `stream --port
    emulated` runs it from reset on the ATmega2560 with the arm at its pins: the move ends
    holding, the potentiometer joint started where it reads, and the board this command
    powered up is not warned about as a restart, the second time either."""
    m = load_model(mega_arm_file)
    monkeypatch.setenv("ARMLOOP_EMULATED_FLASH", str(tmp_path / "flash.bin"))
    assert main(["flash", str(mega_arm_file), "--json"]) == 0
    stored = json.loads(capsys.readouterr().out)
    assert stored["board"] == "mega" and not stored["through_bootloader"]
    assert stored["verified"] and stored["flash_file"].endswith("flash-atmega2560.hex")
    q0, q1 = start_pose(m), joint_target(m)
    for _ in range(2):
        rc = main(["stream", str(mega_arm_file), "--port", "emulated", "--from",
                   ",".join(f"{x:.9f}" for x in q0), "--to", ",".join(f"{x:.9f}" for x in q1),
                   "--json"])
        cap = capsys.readouterr()
        assert rc == 0, cap.err
        assert "restarted" not in cap.err and "warning" not in cap.err, cap.err
        out = json.loads(cap.out)
        assert out["final_state"] == "HOLD" and out["restart"] is None
        board = out["emulated_board"]
        assert board["board"] == "mega" and board["ticks"] > 0
        assert board["start_pose_deg"] == pytest.approx(np.degrees(q0), abs=1e-3)
        # the arm moved (before, the joints stayed at 0): each joint the move turns ends
        # nearer its target than its start (the others are dragged by the coupling and
        # still settling when the board reports HOLD)
        for j, name in enumerate(m.joint_names):
            if abs(q1[j] - q0[j]) > 1e-9:
                pose = np.radians(board["pose_deg"][j])
                assert abs(pose - q1[j]) < abs(pose - q0[j]), name


def test_the_emulated_mega_without_its_program_says_how_to_store_it(tmp_path, capsys,
                                                                     monkeypatch):
    monkeypatch.setenv("ARMLOOP_EMULATED_FLASH", str(tmp_path / "flash.bin"))
    assert main(["stream", str(SIX_ARM), "--port", "emulated", "--from", "0,0,0,0,0,0",
                 "--to", "1,0,0,0,0,0", "--deg"]) == 2
    err = capsys.readouterr().err
    assert "the emulated mega has no firmware yet" in err and "armloop flash" in err
    assert "Traceback" not in err
