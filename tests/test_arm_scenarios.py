"""The rig, its scenarios, the demo and the emulated port on arms nobody tuned them to.

The product's generated arms wired to the Uno's pins
(``armloop.codegen.arm_generator.generated_arm_dict``, what ``armloop generate-arm
--board uno`` writes), each seed found by searching the seeds for what the arm is: a
one-joint potentiometer arm at 500 Hz, a one-joint 16-bit quadrature arm at 250 Hz, a
two-joint arm at 1 kHz mixing an 11-bit quadrature joint with an 8-bit potentiometer,
and a one-joint potentiometer arm at 100 Hz. The generator makes only arms that can
hold and follow their moves; the unfit ones (an unstable loop, a drive too weak to
hold or to follow) are generated arms with one property changed. The scenarios' times
and bands come from each arm (armloop.hil.arm_timing); what an arm cannot run is
skipped with the reason before anything is built.

The suite runs the whole default set on the one-joint potentiometer arm and a subset
on the others (the file: 2 min 39 s and 3 min 24 s in two runs on a loaded machine);
``ARMLOOP_ARM_SCENARIOS=full`` runs every default scenario on all three.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os

import numpy as np
import pytest

from armloop.codegen.arm_generator import generated_arm_dict
from armloop.codegen.firmware_build import build_firmware
from armloop.hil.arm_timing import arm_timing, hold_band_counts
from armloop.hil.moves import MoveUnavailable, joint_target, start_pose, task_line
from armloop.hil.prediction import ProbeDriver, predict
from armloop.hil.scenarios import DEFAULT_SCENARIOS, SCENARIOS, plan_scenarios
from armloop.host.app.cli import main
from armloop.host.link.streamer import fixed_pieces
from armloop.host.model.arm import load_model, model_from_dict
from armloop.host.model.closed_loop import headline_table
from armloop.host.model.dynamics import gravity_torque
from armloop.host.model.generator import toml_text
from armloop.host.model.trajectory.planner import plan_move
from tests.support import SEED_ARM

FULL = os.environ.get("ARMLOOP_ARM_SCENARIOS") == "full"
#: (seed, joints) of generated arms on the Uno: what each one is
POT_500 = (120, 1)  # 10-bit potentiometer, 500 Hz
#: 16-bit quadrature, 250 Hz; the headline move's demand would collapse its supply
QUAD16_250 = (3, 1)
MIXED_1K = (26, 2)  # 11-bit quadrature + 8-bit potentiometer, 1 kHz
POT_100 = (23, 1)  # 8-bit potentiometer, 100 Hz
FINE_HOLD = (74, 1)  # 16-bit quadrature, 100 Hz: half a duty step is 3.95 counts
#: follows its move, but not with the first joint blocked: the second joint, dragged by
#: the coupling, leaves the drive watch's bound
COUPLED_BLOCK = (33, 2)


def _unstable(data: dict) -> dict:
    """Kp raised 30-fold on the first joint: its sampled loop is unstable at the rate."""
    data["joint"][0]["gains"]["kp"] *= 30
    return data


def _too_heavy(data: dict) -> dict:
    """The first joint's torque limit 0.8 x the gravity at its start pose."""
    m = model_from_dict(data, "generated")
    need = 0.8 * abs(float(gravity_torque(m, start_pose(m))[0]))
    jd = data["joint"][0]
    jd["drive"]["torque_limit"] = need
    jd["gains"]["i_limit"] = min(jd["gains"]["i_limit"], need)
    return data


def _too_weak(data: dict) -> dict:
    """Every torque limit a sixth of the generated one (which brakes at a_max with a margin
    of 1.3-2.5), and at least 1.5 x the gravity at the start pose: the arm holds, but lags
    its own v_max/a_max beyond the drive watch."""
    m = model_from_dict(data, "generated")
    g = np.abs(gravity_torque(m, start_pose(m)))
    for jd, gj in zip(data["joint"], g, strict=True):
        limit = max(jd["drive"]["torque_limit"] / 6, 1.5 * float(gj))
        jd["drive"]["torque_limit"] = limit
        jd["gains"]["i_limit"] = min(jd["gains"]["i_limit"], limit)
    return data


#: arms the generator never makes, each a generated arm with one property changed
UNSTABLE = (_unstable, POT_100)  # its sampled loop is unstable at 100 Hz
TOO_HEAVY = (_too_heavy, QUAD16_250)  # gravity needs more than its drive gives
TOO_WEAK_FOR_ITS_MOVES = (_too_weak, (5, 2))  # holds, but lags its own v_max/a_max


def arm_data(which) -> dict:
    if callable(which[0]):
        return which[0](copy.deepcopy(arm_data(which[1])))
    return generated_arm_dict(*which, board="uno")[0]


def _name(which) -> str:
    return (f"{which[0].__name__.strip('_')}-{_name(which[1])}" if callable(which[0])
            else f"{which[0]}-{which[1]}")


def arm(which):
    return model_from_dict(arm_data(which), f"generated {_name(which)}")


@pytest.fixture
def arm_file(tmp_path):
    def make(which):
        path = tmp_path / f"arm-{_name(which)}.toml"
        path.write_text(toml_text(arm_data(which)))
        return path
    return make


# ----------------------------------------------------------------------------- derived


def test_the_arm_test_set_is_what_it_claims():
    kinds = {w: [(j.encoder.kind, j.encoder.bits) for j in arm(w).joints]
             for w in (POT_500, QUAD16_250, MIXED_1K, POT_100, FINE_HOLD)}
    assert kinds[POT_500] == [("potentiometer", 10)] and arm(POT_500).control.rate_hz == 500
    assert kinds[QUAD16_250] == [("quadrature", 16)] and arm(QUAD16_250).control.rate_hz == 250
    assert kinds[MIXED_1K] == [("quadrature", 11), ("potentiometer", 8)]
    assert arm(MIXED_1K).control.rate_hz == 1000 and arm(POT_100).control.rate_hz == 100
    assert kinds[POT_100] == [("potentiometer", 8)]
    assert kinds[FINE_HOLD] == [("quadrature", 16)] and arm(FINE_HOLD).control.rate_hz == 100


def test_the_seed_arm_keeps_the_seed_articles_moves():
    seed = load_model(SEED_ARM)
    assert np.degrees(joint_target(seed)) == pytest.approx([90.0, 0.0])
    s = task_line(seed).sample(np.array([0.0]))
    assert np.degrees(s.q[0]) == pytest.approx([0.0, 0.0], abs=1e-9)


@pytest.mark.parametrize("which", [POT_500, QUAD16_250, MIXED_1K, POT_100, (0, 2), (7, 2)],
                         ids=_name)
def test_every_scenario_is_derived_from_the_arm_and_stays_within_it(which):
    """Moves within the limits from the start pose (a potentiometer joint where it reads,
    the middle of its range); the block shorter than the drive watch's times; every length
    covers the arm's own move, brake and settling."""
    m = arm(which)
    t = arm_timing(m)
    q0 = start_pose(m)
    for i, j in enumerate(m.joints):
        if j.encoder.kind == "potentiometer":
            assert q0[i] == pytest.approx((j.limits.q_min + j.limits.q_max) / 2)
    runnable, skipped = plan_scenarios(m, list(SCENARIOS))
    assert runnable, skipped
    for sc in runnable:
        if sc.move is not None:
            traj = sc.move(m)
            q = traj.sample(np.linspace(0, traj.duration, 200)).q
            assert np.all(q >= m.q_min - 1e-9) and np.all(q <= m.q_max + 1e-9), sc.name
            assert traj.sample(np.array([0.0])).q[0] == pytest.approx(q0, abs=1e-9)
        assert math.isfinite(sc.seconds) and sc.seconds > 0, sc.name
        if sc.name == "blocked-release":
            a, b = sc.block[1], sc.block[2]
            assert b - a == pytest.approx(t.block_s)
            assert b - a < m.joints[0].safety.stuck_time
    for name, why in skipped.items():
        assert why and "Traceback" not in why, name


def test_what_an_arm_cannot_run_is_skipped_with_the_reason():
    _, skipped = plan_scenarios(arm(POT_500))
    assert set(skipped) == {"stream-task-line"}
    assert "two joints" in skipped["stream-task-line"]
    with pytest.raises(MoveUnavailable):
        task_line(arm(POT_500))
    _, skipped = plan_scenarios(arm(UNSTABLE))
    assert "unstable" in skipped["boot-hold"] and "armloop analyze" in skipped["boot-hold"]
    runnable, skipped = plan_scenarios(arm(TOO_WEAK_FOR_ITS_MOVES))
    assert [sc.name for sc in runnable] == ["boot-hold"]
    assert "cannot follow the joint move" in skipped["stop"]
    assert "drive watch" in skipped["stop"] and "a_max" in skipped["stop"]
    _, skipped = plan_scenarios(arm(COUPLED_BLOCK))
    assert set(skipped) == {"stream-blocked-release"}
    assert "with the first joint blocked" in skipped["stream-blocked-release"]
    assert skipped["stream-blocked-release"].startswith("joint 'j1'")  # the dragged one
    _, skipped = plan_scenarios(arm(TOO_HEAVY))
    assert set(skipped) == set(DEFAULT_SCENARIOS)
    assert "cannot hold" in skipped["boot-hold"] and "torque_limit" in skipped["boot-hold"]


def test_hold_bands_come_from_the_drive_resolution():
    """Half a duty step of proportional torque: under a count on the seed arm (the old
    two-count band stands), three counts on a 16-bit arm at 100 Hz."""
    seed = load_model(SEED_ARM)
    assert hold_band_counts(seed, 0) < 1.0
    assert 3.0 < hold_band_counts(arm(FINE_HOLD), 0) < 4.0


def test_the_headline_uses_the_arms_own_figures():
    """The seed arm's 90° move and 3 N·m supply stay; an arm whose supply would collapse
    under the move's demand, or cannot carry its load, gets no supply row, and says why."""
    rows = headline_table(arm(QUAD16_250), step=1e-3, duration=1.5)
    labels = [r.label for r in rows]
    assert "full stack + supply" not in labels and "collapse" in rows.notes[0]
    rows = headline_table(arm(TOO_HEAVY), step=1e-3, duration=1.0)
    assert "static load" in rows.notes[0]
    for r in rows:  # nothing falls 200°: the rows that are printed are the arm's
        assert all(math.degrees(x.peak_error) < 120 for x in r.metrics), r.label


def test_hil_refuses_an_arm_that_can_run_no_scenario_before_building(arm_file, capsys):
    assert main(["hil", str(arm_file(TOO_HEAVY)), "--target", "simavr"]) == 2
    err = capsys.readouterr().err
    assert "no closed-loop scenario can run" in err and "cannot hold" in err
    assert "Traceback" not in err


# ----------------------------------------------------------------------------- simavr


def _hil(path, capsys, scenarios=None):
    args = ["hil", str(path), "--target", "simavr", "--json", "--vectors", "500"]
    for s in scenarios or ():
        args += ["--scenario", s]
    rc = main(args)
    return rc, json.loads(capsys.readouterr().out)


def _passed(out):
    bad = {s["scenario"]: {k: v for k, v in s["checks"].items() if not v}
           for s in out["scenarios"] if s["verdict"] != "PASS"}
    assert not bad and out["failed"] == [], bad
    for s in out["scenarios"]:
        assert s["figures"]["max_count_diff"] <= 1 and s["figures"]["max_duty_diff"] == 0


@pytest.mark.simavr
def test_hil_simavr_default_scenarios_on_a_one_joint_potentiometer_arm(arm_file, capsys):
    rc, out = _hil(arm_file(POT_500), capsys)
    assert rc == 0
    _passed(out)
    assert [s["scenario"] for s in out["scenarios"]] == [
        s for s in DEFAULT_SCENARIOS if s != "stream-task-line"]
    assert "two joints" in out["skipped"]["stream-task-line"]
    hold = out["scenarios"][0]
    assert hold["scenario"] == "boot-hold"
    assert hold["figures"]["hold_max_counts_after_settle"] <= hold["figures"]["hold_band_counts"][0]


@pytest.mark.simavr
@pytest.mark.xfail(strict=True, reason="open: stream-seed-move's at_rest_at_the_end fails on "
                   "this arm (0 counts from the prediction): the arm's settle window against "
                   "its whole-tick move end is to be derived again")
def test_hil_simavr_on_a_16_bit_one_joint_arm(arm_file, capsys):
    subset = None if FULL else ["boot-hold", "stream-seed-move", "stop"]
    rc, out = _hil(arm_file(QUAD16_250), capsys, subset)
    assert rc == 0
    _passed(out)


#: The block the derivation judges followable (the float closed loop lags 9.7° of a 10°
#: bound) but the firmware, and its integer prediction with it (0 counts apart), lag
#: 20.3° and stop with TRACKING on j0: the float model of a blocked joint is not the
#: firmware's loop; open.
BLOCK_MISJUDGED = "the block's derivation misjudges this arm (TRACKING on j0): open"


@pytest.mark.simavr
@pytest.mark.parametrize("subset", [
    ["stream-task-line"],
    pytest.param(["stream-blocked-release"],
                 marks=pytest.mark.xfail(strict=True, reason=BLOCK_MISJUDGED))],
    ids=["task-line", "blocked-release"])
def test_hil_simavr_on_a_two_joint_arm_of_mixed_encoders(subset, arm_file, capsys):
    """An 11-bit encoder beside an 8-bit potentiometer at 1 kHz: the pieces in each joint's
    counts, the tip line and the block derived from the arm."""
    if FULL and subset == ["stream-task-line"]:  # every default, the block apart
        subset = [n for n in DEFAULT_SCENARIOS if n != "stream-blocked-release"]
    rc, out = _hil(arm_file(MIXED_1K), capsys, subset)
    assert rc == 0 and out["skipped"] == {}
    _passed(out)
    for line in (s for s in out["scenarios"] if s["scenario"] == "stream-task-line"):
        assert line["figures"]["streamer"] == "ok"
    assert out["pil"]["mismatches"] == 0


@pytest.mark.simavr
def test_demo_on_a_one_joint_arm(arm_file, tmp_path, capsys):
    rc = main(["demo", str(arm_file(QUAD16_250)), "--out", str(tmp_path / "demo"), "--quiet"])
    assert rc == 0
    report = (tmp_path / "demo" / "report.md").read_text()
    assert "On the emulated Arduino Uno" in report and "**FAIL**" not in report


@pytest.mark.simavr
@pytest.mark.parametrize("which", [POT_100, MIXED_1K], ids=["pot-100Hz", "mixed-1kHz"])
def test_stream_on_the_emulated_port_runs_the_arm_and_tracks_as_predicted(
        which, arm_file, tmp_path, capsys, monkeypatch):
    """`armloop stream --port emulated` with the arm at the pins: a potentiometer joint
    holds where it reads, the move runs, and the telemetry's tracking figures agree with
    the prediction (the runtime's integer reference against the same plant).

    Bounds: the emulated board equals its prediction within a count at every tick (the
    scenarios' check). Telemetry samples every P ticks at a phase the test does not know,
    so its peak lies between the smallest peak any phase of the prediction shows and the
    prediction's true peak, each widened by a count. The last row (the host stops at HOLD,
    some status frames after the move's end) is placed in the prediction by its tick
    counted from the first row whose setpoint moved, which is within a period after
    START, so the final error lies within the prediction's range over that period, widened
    by a count. The prediction runs with the emulated board's median tick delay and its
    first tick (the delay varies by a few hundred cycles: far below a count)."""
    path = arm_file(which)
    m = load_model(path)
    monkeypatch.setenv("ARMLOOP_EMULATED_FLASH", str(tmp_path / "flash.bin"))
    assert main(["flash", str(path)]) == 0
    capsys.readouterr()
    q0, q1 = start_pose(m), joint_target(m)
    tel = tmp_path / "run.csv"
    rc = main(["stream", str(path), "--port", "emulated", "--from",
               ",".join(f"{x:.9f}" for x in q0), "--to", ",".join(f"{x:.9f}" for x in q1),
               "--telemetry", str(tel), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["final_state"] == "HOLD"
    board = out["emulated_board"]
    assert board["start_pose_deg"] == pytest.approx(np.degrees(q0), abs=1e-3)
    # the prediction of the same move
    pieces = fixed_pieces(m, plan_move(m, q0, q1, profile="trapezoid").trajectory)
    fw = build_firmware(m, "uno")
    ticks = sum(p.ticks for p in pieces) + 2 * round(m.control.rate_hz)
    p = predict(m, ticks, board["first_tick_cycle"], board["tick_delay_cycles"][1],
                ProbeDriver(pieces, fw.queue_depth), q0=q0)
    run = [k for k, s in enumerate(p.tick_state) if s in ("RUN", "STOPPING")]
    k0, k1 = run[0], run[-1]
    with tel.open() as f:
        rows = list(csv.DictReader(f))
    ticks_of = [int(r["tick"]) for r in rows]
    period = int(np.median(np.diff(ticks_of)))
    # the board's START lies within the period before the first row whose setpoint left
    # the start pose; the last row is that many ticks (to a period) into the prediction
    first = next(i for i, r in enumerate(rows) if any(
        r[f"{n}.q_des_q8"] != rows[0][f"{n}.q_des_q8"] for n in m.joint_names))
    k_last = k0 + ticks_of[-1] - ticks_of[first]
    for j, name in enumerate(m.joint_names):
        cpr = m.joints[j].encoder.counts / (2 * math.pi)
        err = (p.tick_setpoint_q8[:, j] / 256.0 - p.tick_counts[:, j]) / cpr  # rad
        count = 1.0 / cpr
        phases = [np.abs(err[k0 + ph:k1 + 1:period]).max() for ph in range(period)]
        peak = math.radians(out["tracking"]["peak_deg"][j])
        assert min(phases) - count <= peak <= np.abs(err[k0:]).max() + count, name
        tail = err[max(k0, k_last - 1):k_last + period + 2]
        final = math.radians(out["tracking"]["final_deg"][j])
        assert tail.min() - count <= final <= tail.max() + count, name
        # the arm really moved: the last row's pose is the target's within the error there
        q_end = float(rows[-1][f"{name}.q"])
        assert abs(q_end - q1[j]) <= abs(final) + 2 * count, name
    if which == POT_100:
        # monitor powers a new emulated board up: the arm at its start pose, held there
        mon = tmp_path / "monitor.csv"
        assert main(["monitor", "--port", "emulated", "--model", str(path), "--duration",
                     "0.6", "--quiet", "--csv", str(mon)]) == 0
        with mon.open() as f:
            held = list(csv.DictReader(f))
        # the board boots LIMP and holds from its boot hold on; the host's timers on the
        # emulated clock open the session within the boot, so the first rows may be LIMP
        first = next(i for i, r in enumerate(held) if r["state"] == "HOLD")
        assert {r["state"] for r in held[:first]} <= {"LIMP"}
        assert all(r["state"] == "HOLD" for r in held[first:]) and len(held) - first > 10
        band = (2 + math.floor(hold_band_counts(m, 0))) / (m.joints[0].encoder.counts
                                                           / (2 * math.pi))
        assert all(abs(float(r[f"{m.joint_names[0]}.q"]) - q0[0]) <= band for r in held)


def test_monitor_on_the_emulated_port_needs_the_model_or_bare(capsys):
    assert main(["monitor", "--port", "emulated", "--duration", "0.1"]) == 2
    assert "--model" in capsys.readouterr().err
